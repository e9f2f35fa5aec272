//! The gradient of one minibatch computed on all cores: the minibatch in
//! parts, each part's forward and backward pass on its own core against its
//! own leaves of the parameters (part 0 the network's, the others fresh
//! ones), the parts' gradients summed.
//!
//! Separate copies matter: burn's autodiff merges the graphs of passes that
//! share a parameter tensor and runs a graph's backward pass under one lock,
//! so passes over the same parameters would take turns.

use crate::{GraphBatch, PolicyNet};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use std::sync::OnceLock;

/// The same parameters (same ids) as new leaves of a graph of their own.
struct OwnLeaves;

impl ModuleMapper for OwnLeaves {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| t.detach().require_grad())
    }
}

/// Adds `from`'s gradient into `into`'s, parameter by parameter.
struct AddInto<'a> {
    into: &'a mut GradientsParams,
    from: &'a mut GradientsParams,
}

impl ModuleVisitor for AddInto<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let id = param.id;
        let sum = match (self.into.remove::<D>(id), self.from.remove::<D>(id)) {
            (Some(a), Some(b)) => a + b,
            (Some(g), None) | (None, Some(g)) => g,
            (None, None) => return,
        };
        self.into.register(id, sum);
    }
}

/// Helper threads for the parts: one per core beside the caller's.
fn helpers() -> &'static rayon::ThreadPool {
    static POOL: OnceLock<rayon::ThreadPool> = OnceLock::new();
    POOL.get_or_init(|| {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        rayon::ThreadPoolBuilder::new()
            .num_threads(cores.saturating_sub(1).max(1))
            .thread_name(|i| format!("minibatch-part-{i}"))
            .build()
            .expect("threads for minibatch parts")
    })
}

/// The gradient of the sum of `loss` over `parts`, the parts run in
/// parallel. `loss` must give each part its share of the minibatch's loss
/// (a mean over the minibatch: the part's sum divided by the minibatch
/// size), so the summed gradient is the minibatch's. The sum runs in part
/// order, so the result does not depend on which thread ran which part.
pub fn minibatch_gradients<L>(net: &PolicyNet, parts: &[GraphBatch], loss: L) -> GradientsParams
where
    L: Fn(&PolicyNet, &GraphBatch) -> Tensor<1> + Sync,
{
    minibatch_gradients_with(net, parts, |n, p| (loss(n, p), ())).0
}

/// As [`minibatch_gradients`] over parts of any kind (a graph batch with
/// its per-sample targets, say), `loss` also handing back something of its
/// own per part (diagnostics), returned in part order.
pub fn minibatch_gradients_with<P, X, L>(
    net: &PolicyNet,
    parts: &[P],
    loss: L,
) -> (GradientsParams, Vec<X>)
where
    P: Sync,
    X: Send,
    L: Fn(&PolicyNet, &P) -> (Tensor<1>, X) + Sync,
{
    let part_gradients = |k: usize| {
        // Part 0 runs on the network's own leaves: only the others need
        // graphs of their own, so one copy fewer per parameter.
        let own = (k > 0).then(|| net.clone().map(&mut OwnLeaves));
        let own = own.as_ref().unwrap_or(net);
        let (l, extra) = loss(own, &parts[k]);
        let grads = l.backward();
        (GradientsParams::from_grads(grads, own), extra)
    };
    // The calling thread runs every `threads`-th part itself and the helper
    // threads the others; with two cores, part 1 is always the helper's,
    // so each part's tensors stay in one core's cache from one update to
    // the next. No thread waits on another pool's work while it has its own
    // part to run: rayon's waiting yields the processor in a loop, a
    // context switch each time (docs/PERFORMANCE.md has the counts).
    let pool = helpers();
    let threads = pool.current_num_threads() + 1;
    let mut done: Vec<Option<(GradientsParams, X)>> = (0..parts.len()).map(|_| None).collect();
    pool.in_place_scope(|scope| {
        let mut mine = Vec::new();
        for (k, slot) in done.iter_mut().enumerate() {
            if k % threads == 0 {
                mine.push((k, slot));
            } else {
                let part_gradients = &part_gradients;
                scope.spawn(move |_| *slot = Some(part_gradients(k)));
            }
        }
        for (k, slot) in mine {
            *slot = Some(part_gradients(k));
        }
    });
    let mut extras = Vec::with_capacity(parts.len());
    let mut sum: Option<GradientsParams> = None;
    for (mut from, extra) in done.into_iter().map(|g| g.expect("every part ran")) {
        extras.push(extra);
        match &mut sum {
            None => sum = Some(from),
            Some(into) => net.visit(&mut AddInto {
                into,
                from: &mut from,
            }),
        }
    }
    (sum.unwrap_or_default(), extras)
}

/// Scales `grads` so that their global L2 norm is at most `max_norm`
/// (CleanRL's `clip_grad_norm_`); returns the norm before.
pub fn clip_global_norm(net: &PolicyNet, grads: &mut GradientsParams, max_norm: f32) -> f32 {
    struct SumSquares<'a> {
        grads: &'a mut GradientsParams,
        sum: f64,
    }
    impl ModuleVisitor for SumSquares<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            // Taken out and put back: a gradient held only here is read in
            // place (a tensor shared with the map would be copied).
            if let Some(g) = self.grads.remove::<D>(param.id) {
                let device = g.device();
                let data = g.into_data();
                let v = data.as_slice::<f32>().expect("f32 gradients");
                self.sum += v.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>();
                self.grads
                    .register(param.id, Tensor::<D>::from_data(data, &device));
            }
        }
    }
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        factor: f32,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(param.id) {
                self.grads.register(param.id, g.mul_scalar(self.factor));
            }
        }
    }
    let mut s = SumSquares { grads, sum: 0.0 };
    net.visit(&mut s);
    let norm = s.sum.sqrt() as f32;
    if max_norm > 0.0 && norm > max_norm {
        net.visit(&mut Scale {
            grads,
            factor: max_norm / (norm + 1e-6),
        });
    }
    norm
}
