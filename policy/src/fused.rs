//! One destination type's update in a HetGAT / HetGCN layer on burn's CPU
//! backend, as a single autodiff operation with a hand-written backward.
//!
//! Why: composed from burn operations, a layer records some two hundred
//! small operations, each paying autodiff bookkeeping and an allocation,
//! which is most of a minibatch update's time at PPO's minibatch sizes. Here
//! the projections are three matrix products (gemm, the crate burn's CPU
//! backend uses) and the attention is a pass over each destination's
//! incoming edges. The math is [`crate::layer`]'s, term for term; the tests
//! compare outputs and gradients with the composed form.

use crate::batch::HostEdges;
use crate::layer::SLOPE;
use burn::tensor::Tensor;
use burn_autodiff::Autodiff;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, NodeGuard, Ops, OpsKind};
use burn_backend::tensor::FloatTensor;

/// A float tensor of burn's CPU backend under autodiff.
type AutodiffTensor = FloatTensor<Autodiff<Flex>>;
use burn_backend::TensorData;
use burn_flex::{Flex, FlexTensor};
use std::sync::Arc;

/// One relation into the destination type; the numbers are input slots.
pub struct RelationSpec {
    /// The source nodes' features, [rows_s, F_s].
    pub src: usize,
    /// W_phi, [F_s, width].
    pub project: usize,
    /// (a_src, a_dst), each [heads, width / heads]; None: HetGCN's mean, or a self loop.
    pub attention: Option<(usize, usize)>,
    pub edges: Arc<HostEdges>,
}

pub struct Spec {
    pub heads: usize,
    /// Output [B, N_d, width]; rows = B * N_d.
    pub shape: [usize; 3],
    /// (destination features, W of the destination type) when any relation has attention.
    pub dst: Option<(usize, usize)>,
    pub relations: Vec<RelationSpec>,
}

/// An input: a tensor of the CPU backend, tracked by autodiff or not.
enum Input {
    Plain(FlexTensor),
    Tracked(AutodiffTensor),
}

impl Input {
    fn flex(&self) -> &FlexTensor {
        match self {
            Input::Plain(t) => t,
            Input::Tracked(t) => t.primitive(),
        }
    }
}

/// The inputs of one fused update, in slot order.
#[derive(Default)]
pub struct Inputs {
    inputs: Vec<Input>,
}

impl Inputs {
    /// Adds a tensor; returns its slot. Panics off the CPU backend (the
    /// batch gives host edge lists only there).
    pub fn add<const D: usize>(&mut self, t: Tensor<D>) -> usize {
        let input = if t.device().is_autodiff() {
            Input::Tracked(
                t.try_into_primitive::<Autodiff<Flex>>()
                    .expect("the fused layer runs on burn's CPU backend without gradient checkpointing"),
            )
        } else {
            Input::Plain(
                t.try_into_primitive::<Flex>()
                    .expect("the fused layer runs on burn's CPU backend"),
            )
        };
        self.inputs.push(input);
        self.inputs.len() - 1
    }
}

/// A contiguous copy-free view of an input, as [rows, cols].
struct View {
    data: FlexTensor,
    dims: Vec<usize>,
}

impl View {
    fn of(t: &FlexTensor) -> View {
        let dims = t.layout().shape().to_vec();
        let data = if t.as_slice::<f32>().is_some() {
            t.clone()
        } else {
            t.to_contiguous()
        };
        View { data, dims }
    }
    fn s(&self) -> &[f32] {
        self.data.as_slice::<f32>().expect("contiguous f32")
    }
    fn cols(&self) -> usize {
        *self.dims.last().unwrap()
    }
    fn rows(&self) -> usize {
        self.dims[..self.dims.len() - 1].iter().product()
    }
}

/// Runs the update; the output is tracked when any input is.
pub fn update(inputs: Inputs, spec: Spec) -> Tensor<3> {
    let views: Vec<View> = inputs.inputs.iter().map(|i| View::of(i.flex())).collect();
    let (out, saved) = forward(&views, &spec);
    let shape = spec.shape;
    let out = FlexTensor::from_data(TensorData::new(out, shape));
    let tracked: Vec<AutodiffTensor> = inputs
        .inputs
        .into_iter()
        .filter_map(|i| match i {
            Input::Tracked(t) => Some(t),
            Input::Plain(_) => None,
        })
        .collect();
    if tracked.is_empty() {
        return Tensor::from_primitive::<Flex>(out);
    }
    assert_eq!(tracked.len(), views.len(), "all inputs on one device");
    let state = Arc::new(Saved {
        views,
        spec,
        relations: saved,
    });
    let nodes: Vec<NodeGuard> = tracked.iter().map(|t| t.node()).collect();
    let out = register(nodes, state, out);
    Tensor::from_primitive::<Autodiff<Flex>>(out)
}

/// Registers the step for N parents (N is a type parameter of burn's `Backward`).
fn register(nodes: Vec<NodeGuard>, state: Arc<Saved>, out: FlexTensor) -> AutodiffTensor {
    fn with<const N: usize>(
        nodes: Vec<NodeGuard>,
        state: Arc<Saved>,
        out: FlexTensor,
    ) -> AutodiffTensor {
        let nodes: [NodeGuard; N] = nodes.try_into().expect("N parents");
        match FusedBackward::<N>
            .prepare::<NoCheckpointing>(nodes)
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(state, out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }
    match nodes.len() {
        1 => with::<1>(nodes, state, out),
        2 => with::<2>(nodes, state, out),
        3 => with::<3>(nodes, state, out),
        4 => with::<4>(nodes, state, out),
        5 => with::<5>(nodes, state, out),
        6 => with::<6>(nodes, state, out),
        7 => with::<7>(nodes, state, out),
        8 => with::<8>(nodes, state, out),
        9 => with::<9>(nodes, state, out),
        10 => with::<10>(nodes, state, out),
        11 => with::<11>(nodes, state, out),
        12 => with::<12>(nodes, state, out),
        n => panic!("a fused update with {n} inputs: at most 12 are wired"),
    }
}

/// What the backward pass reads of one relation's forward pass.
struct SavedRelation {
    /// Projected sources V = h_s W, [rows_s, width].
    values: Vec<f32>,
    /// The aggregate before the outer LeakyReLU, [rows, width].
    agg: Vec<f32>,
    /// Per edge and head: attention weight and the logit before its LeakyReLU.
    alpha: Vec<f32>,
    pre: Vec<f32>,
    /// The destination projection folded with a_dst, [F_d, heads].
    fold_dst: Vec<f32>,
}

struct Saved {
    views: Vec<View>,
    spec: Spec,
    relations: Vec<SavedRelation>,
}

impl std::fmt::Debug for Saved {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "fused layer update, output {:?}", self.spec.shape)
    }
}

#[derive(Debug)]
struct FusedBackward<const N: usize>;

impl<const N: usize> Backward<Flex, N> for FusedBackward<N> {
    type State = Arc<Saved>;

    fn backward(self, ops: Ops<Self::State, N>, grads: &mut Gradients, _: &mut Checkpointer) {
        let dout = grads.consume::<Flex>(&ops.node);
        let dout = View::of(&dout);
        let saved = &ops.state;
        let wanted: Vec<bool> = ops.parents.iter().map(|p| p.is_some()).collect();
        let mut g = backward(saved, dout.s(), &wanted);
        for (k, parent) in ops.parents.iter().enumerate() {
            if let (Some(parent), Some(grad)) = (parent, g[k].take()) {
                let dims = saved.views[k].dims.clone();
                grads.register::<Flex>(
                    parent.id,
                    FlexTensor::from_data(TensorData::new(grad, dims)),
                );
            }
        }
    }
}

/// Destination row i's edges: `lo..hi` into the source list.
#[inline(always)]
fn incoming(offsets: &[u32], i: usize) -> (usize, usize) {
    (offsets[i] as usize, offsets[i + 1] as usize)
}

fn leaky(x: f32) -> f32 {
    if x > 0.0 { x } else { SLOPE as f32 * x }
}

fn leaky_slope(x: f32) -> f32 {
    if x > 0.0 { 1.0 } else { SLOPE as f32 }
}

/// c [m, n] (+)= a [m, k] b [k, n]; `ta` / `tb`: a is stored as [k, m] / b
/// as [n, k] (row-major throughout), so transposes cost nothing.
#[allow(clippy::too_many_arguments)]
fn matmul(c: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize, ta: bool, tb: bool, acc: bool) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !acc {
            c[..m * n].fill(0.0);
        }
        return;
    }
    debug_assert!(c.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    let (a_rs, a_cs) = if ta { (1, m as isize) } else { (k as isize, 1) };
    let (b_rs, b_cs) = if tb { (1, k as isize) } else { (n as isize, 1) };
    // SAFETY: the slices hold the m*k, k*n and m*n elements these strides reach.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            acc,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// y += w x
#[inline(always)]
fn axpy(y: &mut [f32], w: f32, x: &[f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += w * x;
    }
}

/// dst += alpha_h v_h per head of width `c` (known widths get unrolled code).
#[inline(always)]
fn heads_axpy(dst: &mut [f32], v: &[f32], alpha: &[f32], c: usize) {
    #[inline(always)]
    fn fixed<const C: usize>(dst: &mut [f32], v: &[f32], alpha: &[f32]) {
        for ((d, x), &w) in dst.chunks_exact_mut(C).zip(v.chunks_exact(C)).zip(alpha) {
            for k in 0..C {
                d[k] += w * x[k];
            }
        }
    }
    match c {
        4 => fixed::<4>(dst, v, alpha),
        6 => fixed::<6>(dst, v, alpha),
        8 => fixed::<8>(dst, v, alpha),
        _ => {
            for ((d, x), &w) in dst.chunks_exact_mut(c).zip(v.chunks_exact(c)).zip(alpha) {
                axpy(d, w, x);
            }
        }
    }
}

/// Per head of width `c`: dv += alpha_h di_h, and da_h = di_h . v_h.
#[inline(always)]
fn heads_back(dv: &mut [f32], di: &[f32], v: &[f32], alpha: &[f32], da: &mut [f32], c: usize) {
    #[inline(always)]
    fn fixed<const C: usize>(dv: &mut [f32], di: &[f32], v: &[f32], alpha: &[f32], da: &mut [f32]) {
        let chunks = dv.chunks_exact_mut(C).zip(di.chunks_exact(C)).zip(v.chunks_exact(C));
        for (((d, x), y), (&w, g)) in chunks.zip(alpha.iter().zip(da.iter_mut())) {
            let mut acc = 0.0;
            for k in 0..C {
                d[k] += w * x[k];
                acc += x[k] * y[k];
            }
            *g = acc;
        }
    }
    match c {
        4 => fixed::<4>(dv, di, v, alpha, da),
        6 => fixed::<6>(dv, di, v, alpha, da),
        8 => fixed::<8>(dv, di, v, alpha, da),
        _ => {
            let chunks = dv.chunks_exact_mut(c).zip(di.chunks_exact(c)).zip(v.chunks_exact(c));
            for (((d, x), y), (&w, g)) in chunks.zip(alpha.iter().zip(da.iter_mut())) {
                axpy(d, w, x);
                *g = dot(x, y);
            }
        }
    }
}

/// x . y with eight running sums (a fixed order: the same result on every
/// run), so the compiler can keep them in one vector register.
#[inline(always)]
fn dot(x: &[f32], y: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (xc, yc) = (x.chunks_exact(8), y.chunks_exact(8));
    let tail: f32 = xc.remainder().iter().zip(yc.remainder()).map(|(a, b)| a * b).sum();
    for (a, b) in xc.zip(yc) {
        for k in 0..8 {
            acc[k] += a[k] * b[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// a [heads, C] as the block-diagonal [heads*C, heads] matrix whose product
/// with a row of V gives a_h . V_h per head.
fn block_diagonal(a: &[f32], heads: usize, c: usize) -> Vec<f32> {
    let mut m = vec![0.0; heads * c * heads];
    for k in 0..heads * c {
        m[k * heads + k / c] = a[k];
    }
    m
}

/// W [F, heads*C] with a [heads, C] gives [F, heads]: (W_h a_h) per head.
fn fold(w: &[f32], a: &[f32], f: usize, heads: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0.0; f * heads];
    for i in 0..f {
        for h in 0..heads {
            out[i * heads + h] = (0..c).map(|k| w[i * heads * c + h * c + k] * a[h * c + k]).sum();
        }
    }
    out
}

/// The kernels are plain loops written to vectorise; where the CPU has
/// AVX2 they are compiled a second time for it (the build targets baseline
/// x86-64). No FMA contraction happens, so both give the same bits.
fn forward(views: &[View], spec: &Spec) -> (Vec<f32>, Vec<SavedRelation>) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn wide(views: &[View], spec: &Spec) -> (Vec<f32>, Vec<SavedRelation>) {
            forward_loops(views, spec)
        }
        // SAFETY: the CPU has AVX2.
        return unsafe { wide(views, spec) };
    }
    forward_loops(views, spec)
}

#[inline(always)]
fn forward_loops(views: &[View], spec: &Spec) -> (Vec<f32>, Vec<SavedRelation>) {
    let [b, n, width] = spec.shape;
    let rows = b * n;
    let heads = spec.heads;
    let c = width / heads;
    let share = 1.0 / spec.relations.len() as f32;
    let mut out = vec![0.0; rows * width];
    let mut saved = Vec::with_capacity(spec.relations.len());
    for rel in &spec.relations {
        let hs = &views[rel.src];
        let (rs, fs) = (hs.rows(), hs.cols());
        let mut values = vec![0.0; rs * width];
        matmul(&mut values, hs.s(), views[rel.project].s(), rs, fs, width, false, false, false);
        let mut agg = vec![0.0; rows * width];
        let (mut alpha, mut pre, mut fold_dst) = (Vec::new(), Vec::new(), Vec::new());
        match &*rel.edges {
            HostEdges::SelfLoop { present } => {
                for i in 0..rows {
                    let p = present[i];
                    for k in 0..width {
                        agg[i * width + k] = values[i * width + k] * p;
                    }
                }
            }
            HostEdges::Lists { offsets, src } => match rel.attention {
                Some((a_src, a_dst)) => {
                    let (hd_slot, wd_slot) = spec.dst.expect("attention needs the destination");
                    let (hd, wd) = (&views[hd_slot], &views[wd_slot]);
                    let a_src = views[a_src].s();
                    // a_src . (W h_j) per head, from the projected values.
                    let mut s_src = vec![0.0; rs * heads];
                    let a_src = block_diagonal(a_src, heads, c);
                    matmul(&mut s_src, &values, &a_src, rs, width, heads, false, false, false);
                    fold_dst = fold(wd.s(), views[a_dst].s(), hd.cols(), heads, c);
                    let mut s_dst = vec![0.0; rows * heads];
                    matmul(&mut s_dst, hd.s(), &fold_dst, rows, hd.cols(), heads, false, false, false);
                    let edges = src.len();
                    let (mut top, mut total) = (vec![0.0; heads], vec![0.0; heads]);
                    alpha = vec![0.0; edges * heads];
                    pre = vec![0.0; edges * heads];
                    for i in 0..rows {
                        let (lo, hi) = incoming(offsets, i);
                        if lo == hi {
                            continue;
                        }
                        // Per head, shifted by its largest logit: the same softmax, no overflow.
                        let sd = &s_dst[i * heads..][..heads];
                        top.fill(f32::MIN);
                        for e in lo..hi {
                            let ss = &s_src[src[e] as usize * heads..][..heads];
                            let p = &mut pre[e * heads..][..heads];
                            for h in 0..heads {
                                p[h] = ss[h] + sd[h];
                                top[h] = top[h].max(leaky(p[h]));
                            }
                        }
                        total.fill(0.0);
                        for e in lo..hi {
                            let (p, a) = (&pre[e * heads..][..heads], &mut alpha[e * heads..][..heads]);
                            for h in 0..heads {
                                a[h] = (leaky(p[h]) - top[h]).exp();
                                total[h] += a[h];
                            }
                        }
                        for e in lo..hi {
                            for (a, t) in alpha[e * heads..][..heads].iter_mut().zip(&total) {
                                *a /= t;
                            }
                        }
                        let dst = &mut agg[i * width..][..width];
                        for e in lo..hi {
                            let v = &values[src[e] as usize * width..][..width];
                            heads_axpy(dst, v, &alpha[e * heads..][..heads], c);
                        }
                    }
                }
                None => {
                    for i in 0..rows {
                        let (lo, hi) = incoming(offsets, i);
                        if lo == hi {
                            continue;
                        }
                        let w = 1.0 / (hi - lo) as f32;
                        let dst = &mut agg[i * width..][..width];
                        for e in lo..hi {
                            axpy(dst, w, &values[src[e] as usize * width..][..width]);
                        }
                    }
                }
            },
        }
        for (o, a) in out.iter_mut().zip(&agg) {
            *o += leaky(*a) * share;
        }
        saved.push(SavedRelation {
            values,
            agg,
            alpha,
            pre,
            fold_dst,
        });
    }
    (out, saved)
}

/// Gradients per input slot (None where not wanted).
fn backward(saved: &Saved, dout: &[f32], wanted: &[bool]) -> Vec<Option<Vec<f32>>> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn wide(saved: &Saved, dout: &[f32], wanted: &[bool]) -> Vec<Option<Vec<f32>>> {
            backward_loops(saved, dout, wanted)
        }
        // SAFETY: the CPU has AVX2.
        return unsafe { wide(saved, dout, wanted) };
    }
    backward_loops(saved, dout, wanted)
}

#[inline(always)]
fn backward_loops(saved: &Saved, dout: &[f32], wanted: &[bool]) -> Vec<Option<Vec<f32>>> {
    let views = &saved.views;
    let spec = &saved.spec;
    let [b, n, width] = spec.shape;
    let rows = b * n;
    let heads = spec.heads;
    let c = width / heads;
    let share = 1.0 / spec.relations.len() as f32;
    let mut g: Vec<Option<Vec<f32>>> = views
        .iter()
        .zip(wanted)
        .map(|(v, &w)| w.then(|| vec![0.0; v.rows() * v.cols()]))
        .collect();
    for (rel, s) in spec.relations.iter().zip(&saved.relations) {
        let hs = &views[rel.src];
        let (rs, fs) = (hs.rows(), hs.cols());
        let dagg: Vec<f32> = dout
            .iter()
            .zip(&s.agg)
            .map(|(d, a)| d * share * leaky_slope(*a))
            .collect();
        let mut dv = vec![0.0; rs * width];
        match &*rel.edges {
            HostEdges::SelfLoop { present } => {
                for i in 0..rows {
                    for k in 0..width {
                        dv[i * width + k] = dagg[i * width + k] * present[i];
                    }
                }
            }
            HostEdges::Lists { offsets, src } => match rel.attention {
                Some((a_src_slot, a_dst_slot)) => {
                    let (hd_slot, wd_slot) = spec.dst.expect("attention needs the destination");
                    let a_src = views[a_src_slot].s();
                    let mut ds_src = vec![0.0; rs * heads];
                    let mut ds_dst = vec![0.0; rows * heads];
                    let mut dalpha = vec![0.0; heads];
                    let mut da = Vec::new();
                    for i in 0..rows {
                        let (lo, hi) = incoming(offsets, i);
                        if lo == hi {
                            continue;
                        }
                        let di = &dagg[i * width..][..width];
                        // Through the weighted sum: to the values and to each weight.
                        da.clear();
                        da.resize((hi - lo) * heads, 0.0);
                        for e in lo..hi {
                            let j = src[e] as usize;
                            let v = &s.values[j * width..][..width];
                            let dvj = &mut dv[j * width..][..width];
                            let a = &s.alpha[e * heads..][..heads];
                            let dae = &mut da[(e - lo) * heads..][..heads];
                            heads_back(dvj, di, v, a, dae, c);
                        }
                        // Through the softmax and the logits' LeakyReLU.
                        dalpha.fill(0.0);
                        for e in lo..hi {
                            let (a, d) = (&s.alpha[e * heads..][..heads], &da[(e - lo) * heads..][..heads]);
                            for h in 0..heads {
                                dalpha[h] += a[h] * d[h];
                            }
                        }
                        let dsd = &mut ds_dst[i * heads..][..heads];
                        for e in lo..hi {
                            let dss = &mut ds_src[src[e] as usize * heads..][..heads];
                            let (a, d) = (&s.alpha[e * heads..][..heads], &da[(e - lo) * heads..][..heads]);
                            let p = &s.pre[e * heads..][..heads];
                            for h in 0..heads {
                                let dp = a[h] * (d[h] - dalpha[h]) * leaky_slope(p[h]);
                                dss[h] += dp;
                                dsd[h] += dp;
                            }
                        }
                    }
                    // s_src = V a_src per head.
                    let a_block = block_diagonal(a_src, heads, c);
                    matmul(&mut dv, &ds_src, &a_block, rs, heads, width, false, true, true);
                    let mut dblock = vec![0.0; width * heads];
                    matmul(&mut dblock, &s.values, &ds_src, width, rs, heads, true, false, false);
                    let da_src: Vec<f32> = (0..width).map(|k| dblock[k * heads + k / c]).collect();
                    add(&mut g[a_src_slot], &da_src);
                    // s_dst = h_d (W_d a_dst) per head.
                    let (hd, wd) = (&views[hd_slot], &views[wd_slot]);
                    let fd = hd.cols();
                    if let Some(gh) = g[hd_slot].as_mut() {
                        matmul(gh, &ds_dst, &s.fold_dst, rows, heads, fd, false, true, true);
                    }
                    if wanted[wd_slot] || wanted[a_dst_slot] {
                        let mut dfold = vec![0.0; fd * heads];
                        matmul(&mut dfold, hd.s(), &ds_dst, fd, rows, heads, true, false, false);
                        let (w, a) = (wd.s(), views[a_dst_slot].s());
                        if let Some(gw) = g[wd_slot].as_mut() {
                            for f in 0..fd {
                                for h in 0..heads {
                                    let d = dfold[f * heads + h];
                                    for k in h * c..(h + 1) * c {
                                        gw[f * width + k] += d * a[k];
                                    }
                                }
                            }
                        }
                        if let Some(ga) = g[a_dst_slot].as_mut() {
                            for f in 0..fd {
                                for h in 0..heads {
                                    let d = dfold[f * heads + h];
                                    for k in h * c..(h + 1) * c {
                                        ga[k] += d * w[f * width + k];
                                    }
                                }
                            }
                        }
                    }
                }
                None => {
                    for i in 0..rows {
                        let (lo, hi) = incoming(offsets, i);
                        if lo == hi {
                            continue;
                        }
                        let w = 1.0 / (hi - lo) as f32;
                        for e in lo..hi {
                            let j = src[e] as usize;
                            axpy(&mut dv[j * width..][..width], w, &dagg[i * width..][..width]);
                        }
                    }
                }
            },
        }
        // V = h_s W.
        if let Some(gw) = g[rel.project].as_mut() {
            matmul(gw, hs.s(), &dv, fs, rs, width, true, false, true);
        }
        if let Some(gh) = g[rel.src].as_mut() {
            matmul(gh, &dv, views[rel.project].s(), rs, width, fs, false, true, true);
        }
    }
    g
}

fn add(into: &mut Option<Vec<f32>>, grad: &[f32]) {
    if let Some(into) = into.as_mut() {
        for (a, b) in into.iter_mut().zip(grad) {
            *a += b;
        }
    }
}
