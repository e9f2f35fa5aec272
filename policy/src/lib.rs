//! The graph-attention policies of the paper in burn: the HetGAT layer,
//! HetGAT Enc-Dec (with and without the rebalancing mask), and the HetGAT and
//! HetGCN baselines. One network type serves every backend: the device
//! (`cpu` = burn's flex backend, `wgpu` = the GPU, or a software Vulkan
//! device where there is none) is chosen at run time.

pub mod batch;
pub mod layer;
pub mod nets;

pub use batch::GraphBatch;
pub use nets::{Architecture, PolicyNet, PolicyOutput};

use burn::module::Module;
use burn::tensor::{Device, DeviceKind};
use shm_schemas::ObsReader;
use std::path::Path;
use world::{ActionChoice, Policy, keyed};

/// `cpu` (burn's flex backend) or `wgpu`.
pub fn device(name: &str) -> Result<Device, String> {
    match name {
        "cpu" => Ok(Device::flex()),
        "wgpu" => Ok(Device::wgpu(DeviceKind::DefaultDevice)),
        other => Err(format!("unknown device `{other}`; known: cpu, wgpu")),
    }
}

/// A network acting as a POSG policy, sampling with the keyed draw of each decision.
pub struct NetPolicy {
    pub net: PolicyNet,
    pub device: Device,
    name: &'static str,
}

/// Why a weights file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("weights file {path}: {message}")]
    Refused { path: String, message: String },
}

impl NetPolicy {
    /// A seeded random initialisation, or the weights in `weights`.
    pub fn new(
        arch: Architecture,
        weights: Option<&Path>,
        device: Device,
        seed: u64,
    ) -> Result<NetPolicy, WeightsError> {
        device.seed(seed);
        let mut net = PolicyNet::new(arch, &device);
        if let Some(path) = weights {
            net = load_weights(net, path)?;
        }
        Ok(NetPolicy {
            net,
            device,
            name: arch.name(),
        })
    }
}

/// Loads `path` into `net`, refusing a file of another network.
pub fn load_weights(net: PolicyNet, path: &Path) -> Result<PolicyNet, WeightsError> {
    let refuse = |message: String| WeightsError::Refused {
        path: path.display().to_string(),
        message,
    };
    let record = burn::store::ModuleRecord::load(path).map_err(|e| refuse(e.to_string()))?;
    let expected = net.clone().into_record().len();
    if record.len() != expected {
        return Err(refuse(format!(
            "holds {} tensors, but a {} network has {expected}: it is not this network's",
            record.len(),
            net.architecture().name()
        )));
    }
    let name = net.architecture().name();
    net.try_load_record(record.validate(true))
        .map_err(|e| refuse(format!("does not fit a {name} network: {e}")))
}

pub fn save_weights(net: &PolicyNet, path: &Path) -> Result<(), WeightsError> {
    net.clone()
        .save_file(path)
        .map_err(|e| WeightsError::Refused {
            path: path.display().to_string(),
            message: e.to_string(),
        })
}

/// Inverse-CDF sampling from `probs` with the uniform `u` in [0, 1); zero
/// entries are never chosen.
pub fn sample(probs: &[f32], u: f64) -> usize {
    let total: f64 = probs.iter().map(|&p| p as f64).sum();
    let target = u * total;
    let mut acc = 0.0;
    let mut last = 0;
    for (i, &p) in probs.iter().enumerate() {
        if p > 0.0 {
            acc += p as f64;
            last = i;
            if target < acc {
                return i;
            }
        }
    }
    last
}

impl Policy for NetPolicy {
    fn name(&self) -> &'static str {
        self.name
    }

    fn act(&mut self, obs: &ObsReader<'_>, draw: u64) -> ActionChoice {
        let mut out = Vec::with_capacity(1);
        self.act_batch(std::slice::from_ref(obs), &[draw], &mut out);
        out[0]
    }

    fn act_batch(&mut self, obs: &[ObsReader<'_>], draws: &[u64], out: &mut Vec<ActionChoice>) {
        out.clear();
        if obs.is_empty() {
            return;
        }
        let batch = GraphBatch::from_observations(obs, &self.device);
        let nd = batch.nodes[batch::DEPOT];
        let result = self.net.forward(&batch);
        let log_probs: Vec<f32> = result
            .log_probs
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 log-probabilities");
        let values: Vec<f32> = result
            .value
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 values");
        for (b, &draw) in draws.iter().enumerate() {
            let row = &log_probs[b * nd..(b + 1) * nd];
            let probs: Vec<f32> = row.iter().map(|l| l.exp()).collect();
            let depot = sample(&probs, keyed::uniform(draw));
            out.push(ActionChoice {
                depot: depot as u16,
                log_prob: row[depot],
                value: values[b],
            });
        }
    }
}

/// Every POSG policy by name: the baselines `random`, `greedy`, and the
/// networks (`weights` and `device` apply to those; without weights a
/// network starts from the seeded random initialisation `init_seed`).
pub fn posg_policy(
    name: &str,
    weights: Option<&Path>,
    device_name: &str,
    init_seed: u64,
) -> Result<Box<dyn Policy>, String> {
    match name {
        "random" => Ok(Box::new(world::baselines::RandomPolicy)),
        "greedy" => Ok(Box::new(world::baselines::Greedy)),
        other => {
            let arch = Architecture::from_name(other).ok_or_else(|| {
                format!(
                    "unknown policy `{other}`; known: random, greedy, {}",
                    Architecture::NAMES.join(", ")
                )
            })?;
            let dev = device(device_name)?;
            Ok(Box::new(
                NetPolicy::new(arch, weights, dev, init_seed).map_err(|e| e.to_string())?,
            ))
        }
    }
}
