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

mod attention;
mod gemm;
mod heads;
mod mean;
mod self_loop;

use self::attention::SavedAttention;
use self::gemm::{Product, product};
use self::heads::{Heads, MAX_HEADS};
use crate::batch::HostEdges;
use crate::layer::SLOPE;
use burn::tensor::Tensor;
use burn_autodiff::Autodiff;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, NodeGuard, Ops, OpsKind};
use burn_backend::TensorData;
use burn_backend::tensor::FloatTensor;
use burn_flex::{Flex, FlexTensor};
use std::sync::Arc;

/// A float tensor of burn's CPU backend under autodiff.
type AutodiffTensor = FloatTensor<Autodiff<Flex>>;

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
    /// Projected sources V = h_s W, [rows_s, width].
    values: Vec<f32>,
    /// The aggregate before the outer LeakyReLU, [rows, width].
    agg: Vec<f32>,
    /// The attention's weights and scores (empty without attention).
    attention: SavedAttention,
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

/// A relation's edge lists and sizes: destination row i's sources are
/// `src[lo..hi]` ([`incoming`]); `rows` destinations and `rs` sources, rows
/// of `width`.
#[derive(Clone, Copy)]
struct Lists<'a> {
    offsets: &'a [u32],
    src: &'a [u32],
    rows: usize,
    rs: usize,
    width: usize,
}

fn leaky(x: f32) -> f32 {
    if x > 0.0 { x } else { SLOPE as f32 * x }
}

fn leaky_slope(x: f32) -> f32 {
    if x > 0.0 { 1.0 } else { SLOPE as f32 }
}

/// Writes `fn $name`, which runs `$loops` over the layout `$layout`. The
/// kernels are plain loops written to vectorise; where the CPU has AVX2
/// they are compiled a second time for it (the build targets baseline
/// x86-64). No FMA contraction happens, so both give the same bits. A macro,
/// as a closure would not inherit the target feature. In each, the
/// networks' head counts (eight, and one) get code of their own.
macro_rules! dispatch {
    (
        $(#[$attr:meta])*
        fn $name:ident($($arg:ident: $ty:ty),*) -> $ret:ty;
        layout: $layout:expr;
        loops: $loops:ident;
    ) => {
        $(#[$attr])*
        fn $name($($arg: $ty),*) -> $ret {
            #[inline(always)]
            fn any($($arg: $ty,)* hw: Heads<MAX_HEADS>) -> $ret {
                match (hw.heads, hw.lanes) {
                    (8, 8) => $loops($($arg,)* hw.one_vector(8)),
                    (1, 8) => $loops($($arg,)* hw.one_vector(1)),
                    _ => $loops($($arg,)* hw),
                }
            }
            let hw = $layout;
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                #[target_feature(enable = "avx2")]
                unsafe fn wide($($arg: $ty,)* hw: Heads<MAX_HEADS>) -> $ret {
                    any($($arg,)* hw)
                }
                // SAFETY: the CPU has AVX2.
                return unsafe { wide($($arg,)* hw) };
            }
            any($($arg,)* hw)
        }
    };
}

dispatch! {
    /// The output, in burn's layout, and what the backward pass reads.
    fn forward(views: &[View], spec: &Spec) -> (Vec<f32>, Vec<SavedRelation>);
    layout: Heads::new(spec.heads, spec.shape[2]);
    loops: forward_loops;
}

/// Each relation's aggregate, by its kind; the output is the mean over the
/// relations of their LeakyReLU.
#[inline(always)]
fn forward_loops<const L: usize>(
    views: &[View],
    spec: &Spec,
    hw: Heads<L>,
) -> (Vec<f32>, Vec<SavedRelation>) {
    let [b, n, width] = spec.shape;
    let rows = b * n;
    let share = 1.0 / spec.relations.len() as f32;
    // Interleaved until the end.
    let mut out = vec![0.0; rows * width];
    let mut saved = Vec::with_capacity(spec.relations.len());
    for rel in &spec.relations {
        let hs = &views[rel.src];
        let (rs, fs) = (hs.rows(), hs.cols());
        let project = hw.interleave(views[rel.project].s());
        let values = product(rs, fs, width, false, false).of(hs.s(), &project);
        let (agg, attention) = match &*rel.edges {
            HostEdges::SelfLoop { present } => (
                self_loop::forward(&values, present),
                SavedAttention::default(),
            ),
            HostEdges::Lists { offsets, src } => {
                let lists = Lists {
                    offsets,
                    src,
                    rows,
                    rs,
                    width,
                };
                match rel.attention {
                    Some(slots) => attention::forward(hw, views, spec, slots, lists, &values),
                    None => (mean::forward(lists, &values), SavedAttention::default()),
                }
            }
        };
        for (o, a) in out.iter_mut().zip(&agg) {
            *o += leaky(*a) * share;
        }
        saved.push(SavedRelation {
            project,
            values,
            agg,
            attention,
        });
    }
    (hw.deinterleave(out), saved)
}

dispatch! {
    /// Gradients per input slot (None where not wanted).
    fn backward(saved: &Saved, dout: &[f32], wanted: &[bool]) -> Vec<Option<Vec<f32>>>;
    layout: Heads::new(saved.spec.heads, saved.spec.shape[2]);
    loops: backward_loops;
}

/// Each relation's gradient to its values, by its kind, then to W_phi and h_s.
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
        let dv = match &*rel.edges {
            HostEdges::SelfLoop { present } => self_loop::backward(&dagg, present),
            HostEdges::Lists { offsets, src } => {
                let lists = Lists {
                    offsets,
                    src,
                    rows,
                    rs,
                    width,
                };
                match rel.attention {
                    Some(slots) => attention::backward(hw, saved, s, slots, lists, &dagg, &mut g),
                    None => mean::backward(lists, &dagg),
                }
            }
        };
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
/// gemm products, which need no zeroing).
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

    /// Whether input k's gradient is wanted.
    #[inline(always)]
    fn wants(&self, k: usize) -> bool {
        self.wanted[k]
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
