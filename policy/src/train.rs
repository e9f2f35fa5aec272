//! The gradient of one minibatch computed on all cores: the minibatch in
//! parts, each part's forward and backward pass on its own core against its
//! own copy of the parameters, the parts' gradients summed.
//!
//! Separate copies matter: burn's autodiff merges the graphs of passes that
//! share a parameter tensor and runs a graph's backward pass under one lock,
//! so passes over the same parameters would take turns.

use crate::{GraphBatch, PolicyNet, in_small_pool};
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

/// One thread per core for the parts, whatever pool the caller runs in.
fn parts_pool() -> &'static rayon::ThreadPool {
    static POOL: OnceLock<rayon::ThreadPool> = OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .thread_name(|i| format!("minibatch-part-{i}"))
            .build()
            .expect("a thread pool for minibatch parts")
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
    // Part k always runs on the same thread (k modulo the threads), each
    // with a one-thread tensor pool of its own: a part's tensors then stay
    // in one core's cache from one update to the next.
    let mut done: Vec<(usize, GradientsParams)> = parts_pool()
        .broadcast(|ctx| {
            let (thread, threads) = (ctx.index(), ctx.num_threads());
            in_small_pool(|| {
                (thread..parts.len())
                    .step_by(threads)
                    .map(|k| {
                        let own = net.clone().map(&mut OwnLeaves);
                        let grads = loss(&own, &parts[k]).backward();
                        (k, GradientsParams::from_grads(grads, &own))
                    })
                    .collect::<Vec<_>>()
            })
        })
        .into_iter()
        .flatten()
        .collect();
    done.sort_by_key(|(k, _)| *k);
    let mut parts = done.into_iter().map(|(_, g)| g);
    let mut sum = parts.next().unwrap_or_default();
    for mut from in parts {
        net.visit(&mut AddInto {
            into: &mut sum,
            from: &mut from,
        });
    }
    sum
}
