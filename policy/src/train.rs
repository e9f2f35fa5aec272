//! The gradient of one minibatch computed on all cores: the minibatch in
//! parts, each part's forward and backward pass on its own core against its
//! own copy of the parameters, the parts' gradients summed.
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
    let part_gradients = |k: usize| {
        let own = net.clone().map(&mut OwnLeaves);
        let grads = loss(&own, &parts[k]).backward();
        GradientsParams::from_grads(grads, &own)
    };
    // The calling thread runs every `threads`-th part itself and the helper
    // threads the others; with two cores, part 1 is always the helper's,
    // so each part's tensors stay in one core's cache from one update to
    // the next. No thread waits on another pool's work while it has its own
    // part to run: rayon's waiting yields the processor in a loop, and the
    // earlier form (every part handed from a pool thread to a one-thread
    // pool) made some 230 context switches an update, against 10 now.
    let pool = helpers();
    let threads = pool.current_num_threads() + 1;
    let mut done: Vec<Option<GradientsParams>> = (0..parts.len()).map(|_| None).collect();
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
    let mut done = done.into_iter().map(|g| g.expect("every part ran"));
    let mut sum = done.next().unwrap_or_default();
    for mut from in done {
        net.visit(&mut AddInto {
            into: &mut sum,
            from: &mut from,
        });
    }
    sum
}
