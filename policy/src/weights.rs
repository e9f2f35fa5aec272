//! A network's parameters as one flat f32 vector, in the module's visiting
//! order: the form weights cross shared memory in (`shm_schemas::training`),
//! so a worker swaps in a new policy version without a file or a decoder.

use crate::PolicyNet;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};

struct Flatten(Vec<f32>);

impl ModuleVisitor for Flatten {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let data = param.val().into_data();
        self.0
            .extend(data.try_to_vec::<f32>().expect("f32 parameters"));
    }
}

/// Every parameter of `net`, concatenated.
pub fn flatten(net: &PolicyNet) -> Vec<f32> {
    let mut f = Flatten(Vec::new());
    net.visit(&mut f);
    f.0
}

/// How many parameters `net` has.
pub fn count(net: &PolicyNet) -> usize {
    struct Count(usize);
    impl ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0 += param.lazy_shape().num_elements();
        }
    }
    let mut c = Count(0);
    net.visit(&mut c);
    c.0
}

struct Unflatten<'a> {
    flat: &'a [f32],
    at: usize,
}

impl ModuleMapper for Unflatten<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| {
            let shape = t.shape();
            let n = shape.num_elements();
            let values = self.flat[self.at..self.at + n].to_vec();
            self.at += n;
            let grad = t.is_require_grad();
            let fresh = Tensor::<D>::from_data(TensorData::new(values, shape), &t.device());
            if grad { fresh.require_grad() } else { fresh }
        })
    }
}

/// Why a flat parameter vector does not fit a network.
#[derive(Debug, thiserror::Error)]
pub enum FlatError {
    #[error("weights of network {given} offered to a {network} policy")]
    OtherNetwork { given: u32, network: &'static str },
    #[error("{given} parameters given, but a {network} network has {expected}")]
    Length {
        given: usize,
        expected: usize,
        network: &'static str,
    },
}

/// `net` with its parameters taken from `flat` (ids kept), refusing a
/// vector of another length.
pub fn load_flat(net: PolicyNet, flat: &[f32]) -> Result<PolicyNet, FlatError> {
    let expected = count(&net);
    if flat.len() != expected {
        return Err(FlatError::Length {
            given: flat.len(),
            expected,
            network: net.architecture().name(),
        });
    }
    Ok(net.map(&mut Unflatten { flat, at: 0 }))
}
