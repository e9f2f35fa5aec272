//! One destination type's update in a HetGAT / HetGCN layer on burn's CPU
//! backend, as a single autodiff operation with a hand-written backward.
//!
//! Why: composed from burn operations, a layer records some two hundred
//! small operations, each paying autodiff bookkeeping and an allocation,
//! which is most of a minibatch update's time at PPO's minibatch sizes. Here
//! the projections are three matrix products (gemm, the crate burn's CPU
//! backend uses) and the attention is a pass over each destination's
//! incoming edges, in a layout with the heads interleaved ([`Heads`]) so
//! that its loops are vector code. The math is [`crate::layer`]'s, term for
//! term; the tests compare outputs and gradients with the composed form.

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
            Input::Tracked(t.try_into_primitive::<Autodiff<Flex>>().expect(
                "the fused layer runs on burn's CPU backend without gradient checkpointing",
            ))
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
        13 => with::<13>(nodes, state, out),
        14 => with::<14>(nodes, state, out),
        15 => with::<15>(nodes, state, out),
        16 => with::<16>(nodes, state, out),
        n => panic!("a fused update with {n} inputs: at most 16 are wired"),
    }
}

/// What the backward pass reads of one relation's forward pass.
/// Rows of the layer's width are in the kernels' interleaved layout ([`Heads`]).
struct SavedRelation {
    /// W_phi with its columns interleaved, [F_s, width].
    project: Vec<f32>,
    /// a_src interleaved, [width] (empty without attention).
    a_src: Vec<f32>,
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

/// Where gemm writes c [m, n] = a [m, k] b [k, n] (or adds to it, `acc`);
/// `ta` / `tb`: a is stored as [k, m] / b as [n, k] (row-major throughout),
/// so transposes cost nothing.
#[derive(Clone, Copy)]
struct Product {
    m: usize,
    k: usize,
    n: usize,
    ta: bool,
    tb: bool,
}

impl Product {
    /// c += a b
    fn add_to(self, c: &mut [f32], a: &[f32], b: &[f32]) {
        assert!(c.len() >= self.m * self.n);
        // SAFETY: c holds the m*n elements (checked above).
        unsafe { self.run(c.as_mut_ptr(), a, b, true) }
    }

    /// a b in a new buffer, written once (not zeroed first).
    fn of(self, a: &[f32], b: &[f32]) -> Vec<f32> {
        let len = self.m * self.n;
        let mut c = Vec::with_capacity(len);
        // SAFETY: the buffer has room for m*n elements, and gemm (which does
        // not read c when not accumulating) writes every one of them.
        unsafe {
            self.run(c.as_mut_ptr(), a, b, false);
            c.set_len(len);
        }
        c
    }

    /// SAFETY: c points to m*n writable elements (initialised where `acc`).
    unsafe fn run(self, c: *mut f32, a: &[f32], b: &[f32], acc: bool) {
        let Product { m, k, n, ta, tb } = self;
        if m == 0 || n == 0 {
            return;
        }
        if k == 0 {
            if !acc {
                // SAFETY: as the caller promises.
                unsafe { std::ptr::write_bytes(c, 0, m * n) };
            }
            return;
        }
        assert!(a.len() >= m * k && b.len() >= k * n);
        let (a_rs, a_cs) = if ta { (1, m as isize) } else { (k as isize, 1) };
        let (b_rs, b_cs) = if tb { (1, k as isize) } else { (n as isize, 1) };
        // SAFETY: a and b hold the m*k and k*n elements these strides reach
        // (checked above), c the m*n the caller promises.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c,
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
}

/// The product of a [m, k] and b [k, n], with a or b stored transposed.
fn product(m: usize, k: usize, n: usize, ta: bool, tb: bool) -> Product {
    Product { m, k, n, ta, tb }
}

/// Row i of x times present[i] (a self loop's message, and its gradient).
#[inline(always)]
fn present_rows(x: &[f32], present: &[f32]) -> Vec<f32> {
    let width = x.len() / present.len().max(1);
    let mut out = vec![0.0; x.len()];
    for ((o, x), &p) in out
        .chunks_exact_mut(width)
        .zip(x.chunks_exact(width))
        .zip(present)
    {
        for (o, x) in o.iter_mut().zip(x) {
            *o = x * p;
        }
    }
    out
}

/// y += w x
#[inline(always)]
fn axpy(y: &mut [f32], w: f32, x: &[f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += w * x;
    }
}

/// The most lanes a run of interleaved columns has (the most heads a layer may have).
const MAX_HEADS: usize = 64;

/// How the kernels lay out a layer's width: heads interleaved, column
/// k * heads + h holding head h's k-th feature (burn's tensors hold each
/// head's columns together). Then a run of `lanes` columns holds features of
/// every head, one per-head weight spread over the run scales it, and a
/// per-head dot product is a sum of lanes: every loop over the width is a
/// loop over whole vectors, whatever the head count.
#[derive(Clone, Copy)]
struct Heads<const L: usize> {
    heads: usize,
    /// Features per head.
    c: usize,
    /// Columns per run (at most L): 8 (a vector of AVX) where the heads
    /// divide it, else the heads.
    lanes: usize,
}

impl Heads<MAX_HEADS> {
    fn new(heads: usize, width: usize) -> Heads<MAX_HEADS> {
        assert!(
            (1..=MAX_HEADS).contains(&heads) && width.is_multiple_of(heads),
            "a layer of width {width} with {heads} heads: 1..={MAX_HEADS} heads that divide the width"
        );
        let lanes = if 8 % heads == 0 && width.is_multiple_of(8) {
            8
        } else {
            heads
        };
        Heads {
            heads,
            c: width / heads,
            lanes,
        }
    }

    /// The networks' head counts as constants the compiler sees (with
    /// lanes of one vector), so that their loops become vector code.
    #[inline(always)]
    fn one_vector(self, heads: usize) -> Heads<8> {
        Heads {
            heads,
            c: self.c,
            lanes: 8,
        }
    }
}

impl<const L: usize> Heads<L> {
    /// x [rows, heads * c], each head's columns together, interleaved.
    #[inline(always)]
    fn interleave(self, x: &[f32]) -> Vec<f32> {
        let (heads, c) = (self.heads, self.c);
        if heads == 1 {
            return x.to_vec();
        }
        let width = heads * c;
        let mut out = vec![0.0; x.len()];
        for (o, x) in out.chunks_exact_mut(width).zip(x.chunks_exact(width)) {
            for h in 0..heads {
                for k in 0..c {
                    o[k * heads + h] = x[h * c + k];
                }
            }
        }
        out
    }

    /// Interleaved rows back in burn's layout.
    #[inline(always)]
    fn deinterleave(self, x: Vec<f32>) -> Vec<f32> {
        let (heads, c) = (self.heads, self.c);
        if heads == 1 {
            return x;
        }
        let width = heads * c;
        let mut out = vec![0.0; x.len()];
        for (o, x) in out.chunks_exact_mut(width).zip(x.chunks_exact(width)) {
            for k in 0..c {
                for h in 0..heads {
                    o[h * c + k] = x[k * heads + h];
                }
            }
        }
        out
    }

    /// One weight per head spread over a run: lane l gets head l % heads.
    #[inline(always)]
    fn spread(self, w: &[f32]) -> [f32; L] {
        let mut s = [0.0; L];
        for l in 0..self.lanes {
            s[l] = w[l % self.heads];
        }
        s
    }

    /// y += w_h x per head, over an interleaved row.
    #[inline(always)]
    fn axpy(self, y: &mut [f32], w: &[f32], x: &[f32]) {
        let lanes = self.lanes;
        let s = self.spread(w);
        for (y, x) in y.chunks_exact_mut(lanes).zip(x.chunks_exact(lanes)) {
            // A run's loads before its stores: the compiler cannot tell that
            // y and x never overlap, and this way it need not.
            let (mut t, mut v) = ([0.0f32; L], [0.0f32; L]);
            t[..lanes].copy_from_slice(y);
            v[..lanes].copy_from_slice(x);
            for l in 0..lanes {
                t[l] += s[l] * v[l];
            }
            y.copy_from_slice(&t[..lanes]);
        }
    }

    /// dst = sum over k of w_k x_{rows_k}, per head (w: [k, heads]; x: rows
    /// of the width). Run by run, so that each run's sum stays in a register
    /// across the rows; the rows are added in order.
    #[inline(always)]
    fn weighted_sum(
        self,
        dst: &mut [f32],
        w: &[f32],
        rows: impl Iterator<Item = usize> + Clone,
        x: &[f32],
    ) {
        let (lanes, heads) = (self.lanes, self.heads);
        let width = dst.len();
        for (m, d) in dst.chunks_exact_mut(lanes).enumerate() {
            let mut acc = [0.0f32; L];
            for (w, j) in w.chunks_exact(heads).zip(rows.clone()) {
                let s = self.spread(w);
                let v = &x[j * width + m * lanes..][..lanes];
                for l in 0..lanes {
                    acc[l] += s[l] * v[l];
                }
            }
            d.copy_from_slice(&acc[..lanes]);
        }
    }

    /// out_h = x_h . y_h per head of two interleaved rows, summed in a
    /// fixed order (lane sums, then the lanes of each head in turn).
    #[inline(always)]
    fn dots(self, x: &[f32], y: &[f32], out: &mut [f32]) {
        let lanes = self.lanes;
        let mut acc = [0.0f32; L];
        for (x, y) in x.chunks_exact(lanes).zip(y.chunks_exact(lanes)) {
            for l in 0..lanes {
                acc[l] += x[l] * y[l];
            }
        }
        for (h, o) in out.iter_mut().enumerate().take(self.heads) {
            *o = acc[h..lanes].iter().step_by(self.heads).sum();
        }
    }
}

/// e^x for x <= 88 (0 below -87.3), within 2 ulp: Cephes' expf, written
/// as plain arithmetic so that a loop of it becomes vector code (libm's
/// `expf` is one call per number) and gives the same bits in every build.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LO: f32 = -87.33654;
    let x = if x > 88.0 { 88.0 } else { x };
    let clamped = if x < LO { LO } else { x };
    // n = round(x / ln 2): adding 1.5 * 2^23 rounds to an integer, and
    // leaves n in the low bits of the sum.
    const MAGIC: f32 = 12_582_912.0;
    let shifted = clamped * std::f32::consts::LOG2_E + MAGIC;
    let n = shifted - MAGIC;
    // x - n ln 2, with ln 2 in two parts so the product is exact.
    let r = clamped - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * (r * r) + r + 1.0;
    // 2^n: n + 127 into the exponent field.
    let scale = f32::from_bits(
        shifted
            .to_bits()
            .wrapping_add(127u32.wrapping_sub(0x4B40_0000))
            << 23,
    );
    if x < LO { 0.0 } else { e * scale }
}

/// W [F, heads*C] with a [heads, C] gives [F, heads]: (W_h a_h) per head.
fn fold(w: &[f32], a: &[f32], f: usize, heads: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0.0; f * heads];
    for i in 0..f {
        for h in 0..heads {
            out[i * heads + h] = (0..c)
                .map(|k| w[i * heads * c + h * c + k] * a[h * c + k])
                .sum();
        }
    }
    out
}

/// The kernels are plain loops written to vectorise; where the CPU has
/// AVX2 they are compiled a second time for it (the build targets baseline
/// x86-64). No FMA contraction happens, so both give the same bits.
fn forward(views: &[View], spec: &Spec) -> (Vec<f32>, Vec<SavedRelation>) {
    let hw = Heads::new(spec.heads, spec.shape[2]);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn wide(
            views: &[View],
            spec: &Spec,
            hw: Heads<MAX_HEADS>,
        ) -> (Vec<f32>, Vec<SavedRelation>) {
            forward_any(views, spec, hw)
        }
        // SAFETY: the CPU has AVX2.
        return unsafe { wide(views, spec, hw) };
    }
    forward_any(views, spec, hw)
}

/// The networks' head counts (eight, and one) get code of their own.
#[inline(always)]
fn forward_any(
    views: &[View],
    spec: &Spec,
    hw: Heads<MAX_HEADS>,
) -> (Vec<f32>, Vec<SavedRelation>) {
    match (hw.heads, hw.lanes) {
        (8, 8) => forward_loops(views, spec, hw.one_vector(8)),
        (1, 8) => forward_loops(views, spec, hw.one_vector(1)),
        _ => forward_loops(views, spec, hw),
    }
}

#[inline(always)]
fn forward_loops<const L: usize>(
    views: &[View],
    spec: &Spec,
    hw: Heads<L>,
) -> (Vec<f32>, Vec<SavedRelation>) {
    let [b, n, width] = spec.shape;
    let rows = b * n;
    let heads = hw.heads;
    let share = 1.0 / spec.relations.len() as f32;
    // Interleaved until the end.
    let mut out = vec![0.0; rows * width];
    let mut saved = Vec::with_capacity(spec.relations.len());
    for rel in &spec.relations {
        let hs = &views[rel.src];
        let (rs, fs) = (hs.rows(), hs.cols());
        let project = hw.interleave(views[rel.project].s());
        let values = product(rs, fs, width, false, false).of(hs.s(), &project);
        let mut agg;
        let (mut alpha, mut pre, mut fold_dst, mut a_src) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        match &*rel.edges {
            HostEdges::SelfLoop { present } => agg = present_rows(&values, present),
            HostEdges::Lists { offsets, src } => {
                agg = vec![0.0; rows * width];
                match rel.attention {
                    Some((a_src_slot, a_dst_slot)) => {
                        let (hd_slot, wd_slot) = spec.dst.expect("attention needs the destination");
                        let (hd, wd) = (&views[hd_slot], &views[wd_slot]);
                        // a_src . (W h_j) per head, from the projected values.
                        a_src = hw.interleave(views[a_src_slot].s());
                        let mut s_src = vec![0.0; rs * heads];
                        for (s, v) in s_src
                            .chunks_exact_mut(heads)
                            .zip(values.chunks_exact(width))
                        {
                            hw.dots(v, &a_src, s);
                        }
                        fold_dst = fold(wd.s(), views[a_dst_slot].s(), hd.cols(), heads, hw.c);
                        let s_dst =
                            product(rows, hd.cols(), heads, false, false).of(hd.s(), &fold_dst);
                        let edges = src.len();
                        let mut top = [0.0f32; MAX_HEADS];
                        alpha = vec![0.0; edges * heads];
                        pre = vec![0.0; edges * heads];
                        // Logits, each destination's shifted by its largest per
                        // head: the same softmax, no overflow.
                        for i in 0..rows {
                            let (lo, hi) = incoming(offsets, i);
                            let sd = &s_dst[i * heads..][..heads];
                            let top = &mut top[..heads];
                            top.fill(f32::MIN);
                            for e in lo..hi {
                                let ss = &s_src[src[e] as usize * heads..][..heads];
                                let p = &mut pre[e * heads..][..heads];
                                for h in 0..heads {
                                    p[h] = ss[h] + sd[h];
                                    let l = leaky(p[h]);
                                    top[h] = if l > top[h] { l } else { top[h] };
                                }
                            }
                            for e in lo..hi {
                                let (p, a) =
                                    (&pre[e * heads..][..heads], &mut alpha[e * heads..][..heads]);
                                for h in 0..heads {
                                    a[h] = leaky(p[h]) - top[h];
                                }
                            }
                        }
                        // One loop over every edge and head: vector code for any head count.
                        for a in alpha.iter_mut() {
                            *a = exp(*a);
                        }
                        for i in 0..rows {
                            let (lo, hi) = incoming(offsets, i);
                            let total = &mut top[..heads];
                            total.fill(0.0);
                            for e in lo..hi {
                                for (t, a) in total.iter_mut().zip(&alpha[e * heads..][..heads]) {
                                    *t += a;
                                }
                            }
                            for a in alpha[lo * heads..hi * heads].chunks_exact_mut(heads) {
                                for (a, t) in a.iter_mut().zip(total.iter()) {
                                    *a /= t;
                                }
                            }
                            hw.weighted_sum(
                                &mut agg[i * width..][..width],
                                &alpha[lo * heads..hi * heads],
                                src[lo..hi].iter().map(|&j| j as usize),
                                &values,
                            );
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
                }
            }
        }
        for (o, a) in out.iter_mut().zip(&agg) {
            *o += leaky(*a) * share;
        }
        saved.push(SavedRelation {
            project,
            a_src,
            values,
            agg,
            alpha,
            pre,
            fold_dst,
        });
    }
    (hw.deinterleave(out), saved)
}

/// Gradients per input slot (None where not wanted).
fn backward(saved: &Saved, dout: &[f32], wanted: &[bool]) -> Vec<Option<Vec<f32>>> {
    let hw = Heads::new(saved.spec.heads, saved.spec.shape[2]);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn wide(
            saved: &Saved,
            dout: &[f32],
            wanted: &[bool],
            hw: Heads<MAX_HEADS>,
        ) -> Vec<Option<Vec<f32>>> {
            backward_any(saved, dout, wanted, hw)
        }
        // SAFETY: the CPU has AVX2.
        return unsafe { wide(saved, dout, wanted, hw) };
    }
    backward_any(saved, dout, wanted, hw)
}

/// As [`forward_any`].
#[inline(always)]
fn backward_any(
    saved: &Saved,
    dout: &[f32],
    wanted: &[bool],
    hw: Heads<MAX_HEADS>,
) -> Vec<Option<Vec<f32>>> {
    match (hw.heads, hw.lanes) {
        (8, 8) => backward_loops(saved, dout, wanted, hw.one_vector(8)),
        (1, 8) => backward_loops(saved, dout, wanted, hw.one_vector(1)),
        _ => backward_loops(saved, dout, wanted, hw),
    }
}

#[inline(always)]
fn backward_loops<const L: usize>(
    saved: &Saved,
    dout: &[f32],
    wanted: &[bool],
    hw: Heads<L>,
) -> Vec<Option<Vec<f32>>> {
    let views = &saved.views;
    let spec = &saved.spec;
    let [b, n, width] = spec.shape;
    let rows = b * n;
    let heads = hw.heads;
    let c = hw.c;
    let share = 1.0 / spec.relations.len() as f32;
    let mut g = Grads::new(views, wanted);
    let dout = hw.interleave(dout);
    for (rel, s) in spec.relations.iter().zip(&saved.relations) {
        let hs = &views[rel.src];
        let (rs, fs) = (hs.rows(), hs.cols());
        let dagg: Vec<f32> = dout
            .iter()
            .zip(&s.agg)
            .map(|(d, a)| d * share * leaky_slope(*a))
            .collect();
        let mut dv;
        match &*rel.edges {
            HostEdges::SelfLoop { present } => dv = present_rows(&dagg, present),
            HostEdges::Lists { offsets, src } => {
                dv = vec![0.0; rs * width];
                match rel.attention {
                    Some((a_src_slot, a_dst_slot)) => {
                        let (hd_slot, wd_slot) = spec.dst.expect("attention needs the destination");
                        let mut ds_src = vec![0.0; rs * heads];
                        let mut ds_dst = vec![0.0; rows * heads];
                        let mut dalpha = [0.0f32; MAX_HEADS];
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
                                let a = &s.alpha[e * heads..][..heads];
                                hw.axpy(&mut dv[j * width..][..width], a, di);
                                hw.dots(
                                    di,
                                    &s.values[j * width..][..width],
                                    &mut da[(e - lo) * heads..][..heads],
                                );
                            }
                            // Through the softmax and the logits' LeakyReLU.
                            let dalpha = &mut dalpha[..heads];
                            dalpha.fill(0.0);
                            for e in lo..hi {
                                let (a, d) = (
                                    &s.alpha[e * heads..][..heads],
                                    &da[(e - lo) * heads..][..heads],
                                );
                                for h in 0..heads {
                                    dalpha[h] += a[h] * d[h];
                                }
                            }
                            let dsd = &mut ds_dst[i * heads..][..heads];
                            for e in lo..hi {
                                let dss = &mut ds_src[src[e] as usize * heads..][..heads];
                                let (a, d) = (
                                    &s.alpha[e * heads..][..heads],
                                    &da[(e - lo) * heads..][..heads],
                                );
                                let p = &s.pre[e * heads..][..heads];
                                for h in 0..heads {
                                    let dp = a[h] * (d[h] - dalpha[h]) * leaky_slope(p[h]);
                                    dss[h] += dp;
                                    dsd[h] += dp;
                                }
                            }
                        }
                        // s_src = V a_src per head.
                        for (dv, d) in dv.chunks_exact_mut(width).zip(ds_src.chunks_exact(heads)) {
                            hw.axpy(dv, d, &s.a_src);
                        }
                        let mut da_src = vec![0.0; width];
                        hw.weighted_sum(&mut da_src, &ds_src, 0..rs, &s.values);
                        if let Some(ga) = g.slot(a_src_slot) {
                            add(ga, &hw.deinterleave(da_src));
                        }
                        // s_dst = h_d (W_d a_dst) per head.
                        let (hd, wd) = (&views[hd_slot], &views[wd_slot]);
                        let fd = hd.cols();
                        g.add_product(
                            hd_slot,
                            product(rows, heads, fd, false, true),
                            &ds_dst,
                            &s.fold_dst,
                        );
                        if wanted[wd_slot] || wanted[a_dst_slot] {
                            let dfold = product(fd, rows, heads, true, false).of(hd.s(), &ds_dst);
                            let (w, a) = (wd.s(), views[a_dst_slot].s());
                            if let Some(gw) = g.slot(wd_slot) {
                                for f in 0..fd {
                                    for h in 0..heads {
                                        let d = dfold[f * heads + h];
                                        for k in h * c..(h + 1) * c {
                                            gw[f * width + k] += d * a[k];
                                        }
                                    }
                                }
                            }
                            if let Some(ga) = g.slot(a_dst_slot) {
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
                            for &j in &src[lo..hi] {
                                let j = j as usize;
                                axpy(
                                    &mut dv[j * width..][..width],
                                    w,
                                    &dagg[i * width..][..width],
                                );
                            }
                        }
                    }
                }
            }
        }
        // V = h_s W (W's columns interleaved).
        if let Some(gw) = g.slot(rel.project) {
            let d = product(fs, rs, width, true, false).of(hs.s(), &dv);
            add(gw, &hw.deinterleave(d));
        }
        g.add_product(
            rel.src,
            product(rs, width, fs, false, true),
            &dv,
            &s.project,
        );
    }
    g.finish()
}

fn add(into: &mut [f32], grad: &[f32]) {
    for (a, b) in into.iter_mut().zip(grad) {
        *a += b;
    }
}

/// One fused step's input gradients as they are summed. A gradient is
/// allocated at its first contribution, and a product that comes first is
/// written rather than added to zeros (the large ones, the features', are
/// gemm products: zeroing them first was a tenth of the backward pass).
struct Grads {
    sizes: Vec<usize>,
    wanted: Vec<bool>,
    g: Vec<Option<Vec<f32>>>,
}

impl Grads {
    fn new(views: &[View], wanted: &[bool]) -> Grads {
        Grads {
            sizes: views.iter().map(|v| v.rows() * v.cols()).collect(),
            wanted: wanted.to_vec(),
            g: vec![None; views.len()],
        }
    }

    /// Input k's gradient to add to, None where it is not wanted.
    fn slot(&mut self, k: usize) -> Option<&mut [f32]> {
        let size = self.sizes[k];
        self.wanted[k].then(|| {
            self.g[k]
                .get_or_insert_with(|| vec![0.0; size])
                .as_mut_slice()
        })
    }

    /// Input k's gradient += a b.
    fn add_product(&mut self, k: usize, p: Product, a: &[f32], b: &[f32]) {
        if !self.wanted[k] {
            return;
        }
        match &mut self.g[k] {
            Some(g) => p.add_to(g, a, b),
            None => self.g[k] = Some(p.of(a, b)),
        }
    }

    /// Every wanted gradient (zeros where nothing reached it).
    fn finish(self) -> Vec<Option<Vec<f32>>> {
        let Grads { sizes, wanted, g } = self;
        g.into_iter()
            .zip(wanted.iter().zip(sizes))
            .map(|(g, (&w, size))| w.then(|| g.unwrap_or_else(|| vec![0.0; size])))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    /// The softmax's exp against the standard library's, over the range a
    /// shifted logit takes and beyond.
    #[test]
    fn exp_is_within_two_ulp_and_zero_far_below() {
        let mut worst = 0.0f64;
        for i in -88_000..=88_000 {
            let x = i as f32 / 1000.0;
            let (got, want) = (super::exp(x) as f64, (x as f64).exp());
            if x < -87.3 {
                continue;
            }
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 2.5e-7, "largest relative error {worst}");
        assert_eq!(super::exp(-87.5), 0.0);
        assert_eq!(super::exp(-1e30), 0.0);
        assert_eq!(super::exp(0.0), 1.0);
    }
}
