//! The gradient of one minibatch computed on all cores: the minibatch in
//! parts, each part's forward and backward pass on its own core against its
//! own copy of the parameters, the parts' gradients summed.
//!
//! Separate copies matter: burn's autodiff merges the graphs of passes that
//! share a parameter tensor and runs a graph's backward pass under one lock,
//! so passes over the same parameters would take turns.

use crate::{GraphBatch, PolicyNet, in_tensor_pool};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use rayon::prelude::*;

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

/// The gradient of the sum of `loss` over `parts`, the parts run in
/// parallel. `loss` must give each part its share of the minibatch's loss
/// (a mean over the minibatch: the part's sum divided by the minibatch
/// size), so the summed gradient is the minibatch's.
pub fn minibatch_gradients<L>(net: &PolicyNet, parts: &[GraphBatch], loss: L) -> GradientsParams
where
    L: Fn(&PolicyNet, &GraphBatch) -> Tensor<1> + Sync,
{
    in_tensor_pool(|| {
        parts
            .par_iter()
            .map(|part| {
                let own = net.clone().map(&mut OwnLeaves);
                let grads = loss(&own, part).backward();
                GradientsParams::from_grads(grads, &own)
            })
            .reduce_with(|mut into, mut from| {
                net.visit(&mut AddInto {
                    into: &mut into,
                    from: &mut from,
                });
                into
            })
            .unwrap_or_default()
    })
}
