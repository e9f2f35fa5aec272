//! Adam for the policy's parameters: burn's Adam, the same arithmetic in the
//! same order, but on the CPU backend one pass over host memory per
//! parameter. burn's takes some fifteen tensor operations per parameter,
//! which at this network's size (some ninety small parameters) was a sixth
//! of a minibatch update. The state is burn's `AdamState`, so optimiser
//! records are burn's too; off the CPU burn's Adam runs unchanged.

use crate::batch::on_cpu;
use burn::optim::{
    Adam, AdamConfig, AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer,
};
use burn::tensor::{Device, Tensor, TensorData};
use burn_flex::Flex;

/// Adam's constants; the defaults are burn's `AdamConfig`'s.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamSettings {
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
}

impl Default for AdamSettings {
    fn default() -> AdamSettings {
        AdamSettings {
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: 1e-5,
        }
    }
}

impl AdamSettings {
    /// burn's `AdamConfig` with the same constants.
    pub fn burn_config(self) -> AdamConfig {
        AdamConfig::new()
            .with_beta_1(self.beta_1)
            .with_beta_2(self.beta_2)
            .with_epsilon(self.epsilon)
    }
}

/// The optimiser for a whole module (`step(lr, module, grads)`).
pub fn adam(settings: AdamSettings) -> ModuleOptimizer {
    ModuleOptimizer::from(HostAdam {
        settings,
        burn: settings.burn_config().build(),
    })
}

/// One step's constants.
#[derive(Clone, Copy)]
struct Step {
    beta_1: f32,
    beta_2: f32,
    /// sqrt(1 - beta_2^t) / (1 - beta_1^t)
    factor: f32,
    /// epsilon sqrt(1 - beta_2^t)
    eps: f32,
    lr: f32,
}

impl Step {
    /// The moments in place and the parameter into `out`, in burn's order
    /// of operations. The parameter is read where it lies: the module the
    /// caller keeps shares it, so taking it would copy it.
    fn apply(self, theta: &[f32], g: &[f32], m1: &mut [f32], m2: &mut [f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(theta.len());
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            #[target_feature(enable = "avx2")]
            unsafe fn wide(
                s: Step,
                theta: &[f32],
                g: &[f32],
                m1: &mut [f32],
                m2: &mut [f32],
                out: &mut Vec<f32>,
            ) {
                s.pass(theta, g, m1, m2, out)
            }
            // SAFETY: the CPU has AVX2.
            unsafe { wide(self, theta, g, m1, m2, &mut out) };
            return out;
        }
        self.pass(theta, g, m1, m2, &mut out);
        out
    }

    /// Plain loops that vectorise (AVX2 where the CPU has it; no FMA
    /// contraction, so the same bits either way).
    #[inline(always)]
    fn pass(self, theta: &[f32], g: &[f32], m1: &mut [f32], m2: &mut [f32], out: &mut Vec<f32>) {
        let (f1, f2) = (1.0 - self.beta_1, 1.0 - self.beta_2);
        let moments = m1.iter_mut().zip(m2.iter_mut());
        out.extend(
            theta
                .iter()
                .zip(g)
                .zip(moments)
                .map(|((theta, g), (m1, m2))| {
                    *m1 = *m1 * self.beta_1 + g * f1;
                    *m2 = *m2 * self.beta_2 + g * g * f2;
                    theta - *m1 * self.factor / (m2.sqrt() + self.eps) * self.lr
                }),
        );
    }
}

#[derive(Clone)]
struct HostAdam {
    settings: AdamSettings,
    /// For tensors off the CPU backend.
    burn: Adam,
}

/// A tensor's values, without a copy where the tensor holds the only reference.
fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("the policy's parameters are f32")
}

impl Optimizer for HostAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<AdamState<D>>,
    ) -> (Tensor<D>, Option<AdamState<D>>) {
        let device = tensor.device();
        if !on_cpu(&device) {
            return self.burn.step(lr, tensor, grad, state);
        }
        let AdamSettings {
            beta_1,
            beta_2,
            epsilon,
        } = self.settings;
        let shape = tensor.shape();
        let theta = tensor
            .try_into_primitive::<Flex>()
            .expect("a tensor of burn's CPU backend");
        let theta = match theta.as_slice::<f32>() {
            Some(_) => theta,
            None => theta.to_contiguous(),
        };
        let theta = theta
            .as_slice::<f32>()
            .expect("the policy's parameters are f32");
        let g = host(grad);
        // The first step's moments start from zeros: 0 * beta + g * (1 - beta)
        // is burn's first step, g * (1 - beta).
        let (time, mut m1, mut m2) = match state {
            Some(s) => {
                let AdaptiveMomentumState {
                    time,
                    moment_1,
                    moment_2,
                    ..
                } = s.momentum;
                (time + 1, host(moment_1), host(moment_2))
            }
            None => (1, vec![0.0; g.len()], vec![0.0; g.len()]),
        };
        let bias_correction_2 = (1.0 - beta_2.powi(time as i32)).sqrt();
        let step = Step {
            beta_1,
            beta_2,
            factor: bias_correction_2 / (1.0 - beta_1.powi(time as i32)),
            eps: epsilon * bias_correction_2,
            lr: lr as f32,
        };
        let theta = step.apply(theta, &g, &mut m1, &mut m2);
        let tensor_of =
            |v: Vec<f32>| Tensor::<D>::from_data(TensorData::new(v, shape.clone()), &device);
        let state = AdamState::new(AdaptiveMomentumState::new(
            time,
            tensor_of(m1),
            tensor_of(m2),
        ));
        (tensor_of(theta), Some(state))
    }

    fn to_device<const D: usize>(state: AdamState<D>, device: &Device) -> AdamState<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
}
