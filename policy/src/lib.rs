//! The graph-attention policies of the paper in burn: the HetGAT layer,
//! HetGAT Enc-Dec (with and without the rebalancing mask), and the HetGAT and
//! HetGCN baselines. One network type serves every backend: the device
//! (`cpu` = burn's flex backend, `wgpu` = the GPU, or a software Vulkan
//! device where there is none) is chosen at run time.

pub mod batch;
mod fused;
pub mod layer;
pub mod nets;
pub mod optim;
pub mod record_file;
pub mod registry;
pub mod train;
pub mod weights;

pub use batch::GraphBatch;
pub use nets::{Architecture, PolicyNet, PolicyOutput};
pub use registry::{NetArgs, PolicyName};

use burn::module::Module;
use burn::tensor::Device;
use rayon::prelude::*;
use shm_schemas::ObsReader;
use std::path::Path;
use world::{ActionChoice, Policy, keyed};

/// The command that builds skyfleet with the GPU backend.
pub const GPU_BUILD: &str = "cargo build --release --workspace --features gpu";

/// Why a device name gives no device.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("this build has no GPU backend (wgpu); build it with `{GPU_BUILD}`")]
    NoGpuBuild,
    #[error("unknown device `{name}`; known: cpu, wgpu")]
    Unknown { name: String },
}

/// burn's CPU backend, which every build has.
pub fn cpu() -> Device {
    Device::flex()
}

/// `cpu` (burn's flex backend) or `wgpu` (in a build with the `gpu` feature).
pub fn device(name: &str) -> Result<Device, DeviceError> {
    match name {
        "cpu" => Ok(cpu()),
        #[cfg(feature = "gpu")]
        "wgpu" => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "gpu"))]
        "wgpu" => Err(DeviceError::NoGpuBuild),
        other => Err(DeviceError::Unknown { name: other.into() }),
    }
}

/// How a network turns its distribution over depots into a decision.
#[derive(clap::ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ActionRule {
    /// A draw from the distribution, with the decision's keyed draw (PPO's
    /// behaviour policy; what training and every shipped figure use).
    #[default]
    Sample,
    /// The most probable depot (the first of equals): the policy's mode.
    Mode,
}

/// A network acting as a POSG policy: it samples with the keyed draw of
/// each decision, or plays its mode.
pub struct NetPolicy {
    pub net: PolicyNet,
    pub device: Device,
    name: &'static str,
    rule: ActionRule,
}

/// Why a weights file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// It cannot be read or written.
    #[error("weights file {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// Its trailer is missing or does not match its bytes.
    #[error("weights file {path}: {source}")]
    Damaged {
        path: String,
        #[source]
        source: record_file::TrailerError,
    },
    /// It is whole but holds another network's parameters (or none burn reads).
    #[error("weights file {path}: {source}")]
    OtherNetwork {
        path: String,
        #[source]
        source: RecordError,
    },
    /// burn could not encode the network's record.
    #[error("weights file {path}: {why}")]
    Encode { path: String, why: String },
    /// `seal-weights` of a file that has its trailer already.
    #[error("weights file {path}: is sealed already")]
    SealedAlready { path: String },
}

impl NetPolicy {
    /// A seeded random initialisation, or the weights in `weights`.
    pub fn new(
        arch: Architecture,
        weights: Option<&Path>,
        device: Device,
        seed: u64,
    ) -> Result<NetPolicy, WeightsError> {
        let mut net = PolicyNet::seeded(arch, &device, seed);
        if let Some(path) = weights {
            net = load_weights(net, path)?;
        }
        Ok(NetPolicy {
            net,
            device,
            name: arch.name(),
            rule: ActionRule::Sample,
        })
    }

    /// The same network deciding by `rule`.
    pub fn deciding_by(self, rule: ActionRule) -> NetPolicy {
        NetPolicy { rule, ..self }
    }
}

impl NetPolicy {
    /// Swaps in new parameters (a new policy version), refusing a vector
    /// of another network or length.
    pub fn load_flat(&mut self, arch: u32, flat: &[f32]) -> Result<(), weights::FlatError> {
        let ours = self.net.architecture();
        if Architecture::from_index(arch) != Some(ours) {
            return Err(weights::FlatError::OtherNetwork {
                given: arch,
                network: ours.name(),
            });
        }
        self.net = weights::load_flat(self.net.clone(), flat)?;
        Ok(())
    }
}

fn shown(path: &Path) -> String {
    path.display().to_string()
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> WeightsError + '_ {
    move |source| WeightsError::Io {
        path: shown(path),
        source,
    }
}

fn damaged(path: &Path) -> impl Fn(record_file::TrailerError) -> WeightsError + '_ {
    move |source| WeightsError::Damaged {
        path: shown(path),
        source,
    }
}

fn other_network(path: &Path) -> impl Fn(RecordError) -> WeightsError + '_ {
    move |source| WeightsError::OtherNetwork {
        path: shown(path),
        source,
    }
}

/// Why a whole record does not load into a network.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// burn cannot read the bytes as a record at all.
    #[error(transparent)]
    Decode(burn::store::RecordError),
    #[error(
        "holds {holds} tensors, but a {network} network has {expected}: it is not this network's"
    )]
    Count {
        holds: usize,
        network: &'static str,
        expected: usize,
    },
    /// burn refuses a tensor (a shape or name of another network).
    #[error("does not fit a {network} network: {source}")]
    Fit {
        network: &'static str,
        #[source]
        source: burn::store::RecordError,
    },
}

/// Loads `path` into `net`, refusing a damaged file or one of another network.
pub fn load_weights(net: PolicyNet, path: &Path) -> Result<PolicyNet, WeightsError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    load_weights_bytes(net, path, &bytes)
}

/// As [`load_weights`], from the file's bytes already read (`path` names
/// it in the errors).
pub fn load_weights_bytes(
    net: PolicyNet,
    path: &Path,
    bytes: &[u8],
) -> Result<PolicyNet, WeightsError> {
    let record = record_file::open(bytes).map_err(damaged(path))?;
    load_record(net, record).map_err(other_network(path))
}

/// `net` with the parameters of burn's record bytes `record`.
fn load_record(net: PolicyNet, record: &[u8]) -> Result<PolicyNet, RecordError> {
    let bytes = burn::tensor::Bytes::from_bytes_vec(record.to_vec());
    let record = burn::store::ModuleRecord::from_bytes(bytes).map_err(RecordError::Decode)?;
    let expected = net.clone().into_record().len();
    let network = net.architecture().name();
    if record.len() != expected {
        return Err(RecordError::Count {
            holds: record.len(),
            network,
            expected,
        });
    }
    net.try_load_record(record.validate(true))
        .map_err(|source| RecordError::Fit { network, source })
}

/// Writes `net`'s weights, sealed (see [`record_file`]), whole or not at all.
pub fn save_weights(net: &PolicyNet, path: &Path) -> Result<(), WeightsError> {
    let record = net
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|e| WeightsError::Encode {
            path: shown(path),
            why: e.to_string(),
        })?;
    record_file::write(path, &record_file::seal(&record)).map_err(io(path))
}

/// Seals a weights file an older skyfleet wrote (burn's record without
/// the trailer), after checking it loads into `net`'s network.
pub fn seal_legacy_weights(net: PolicyNet, path: &Path) -> Result<PolicyNet, WeightsError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    if record_file::has_trailer(&bytes) {
        // Sealed already, or sealed and since damaged: never re-sealed.
        return Err(match record_file::open(&bytes) {
            Err(why) => damaged(path)(why),
            Ok(_) => WeightsError::SealedAlready { path: shown(path) },
        });
    }
    let net = load_record(net, &bytes).map_err(other_network(path))?;
    save_weights(&net, path)?;
    Ok(net)
}

/// The index of the largest log-probability (the first of equals); a masked
/// entry (-inf) is chosen only if every entry is.
pub fn mode(log_probs: &[f32]) -> usize {
    let mut best = 0;
    for (i, &l) in log_probs.iter().enumerate() {
        if l > log_probs[best] {
            best = i;
        }
    }
    best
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
        let outputs = forward_observations(&self.net, obs, &self.device);
        for ((row, value), &draw) in outputs.iter().flat_map(BatchOutput::rows).zip(draws) {
            let depot = match self.rule {
                ActionRule::Sample => {
                    let probs: Vec<f32> = row.iter().map(|l| l.exp()).collect();
                    sample(&probs, keyed::uniform(draw))
                }
                ActionRule::Mode => mode(row),
            };
            out.push(ActionChoice {
                depot: depot as u16,
                log_prob: row[depot],
                value,
            });
        }
    }
}

/// The network's outputs for consecutive observations, read back to the host.
pub struct BatchOutput {
    /// Depots per row (the padded depot count of this part of the batch).
    pub depots: usize,
    /// [rows * depots] log-probabilities.
    pub log_probs: Vec<f32>,
    /// `[rows]` critic values.
    pub values: Vec<f32>,
}

impl BatchOutput {
    /// (log-probabilities over depots, value) per observation.
    pub fn rows(&self) -> impl Iterator<Item = (&[f32], f32)> {
        self.log_probs
            .chunks(self.depots)
            .zip(self.values.iter().copied())
    }
}

/// A large batch runs as parts of at most this many observations: each
/// part's tensors then stay in a core's cache, and each is padded only to
/// its own largest graph.
const PART_MAX: usize = 128;
/// Parts are not made smaller than this (each costs a task hand-off and the
/// fixed cost of a pass's few hundred operations).
const PART_MIN: usize = 32;

/// Runs `f` on a worker of the rayon pool burn's CPU backend parallelises
/// its operations on. Its softmax (and a few other operations) always go
/// through the current pool, whatever their size; called from outside a
/// pool, each such operation hands its work to a pool thread and sleeps
/// until it is done, which costs more than a small operation itself. Work
/// run inside the pool pays that hand-off once.
pub fn in_tensor_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    rayon::scope(|_| f())
}

/// As [`in_tensor_pool`], on a one-thread pool of the calling thread's own:
/// for a small forward pass, where even waking the other workers of a
/// larger pool at each operation costs more than the operations, and for a
/// training step (see [`train::minibatch_gradients`] for its parts). The
/// same thread then runs it every time, so the parameters, the optimiser's
/// state and the batch stay in one core's cache; run on whichever worker of
/// a larger pool is free, an update took a third longer one time in two.
pub fn in_small_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    thread_local! {
        static POOL: rayon::ThreadPool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|_| "tensor-pool-1".into())
            .build()
            .expect("a one-thread pool");
    }
    POOL.with(|pool| pool.install(f))
}

/// Forward passes over `obs` in order. On the CPU a large batch is split
/// into parts run on all cores: burn's CPU backend parallelises single large
/// operations only, while these are many and mid-sized, and smaller parts
/// keep their tensors in cache. A GPU gets one batch.
pub fn forward_observations(
    net: &PolicyNet,
    obs: &[ObsReader<'_>],
    device: &Device,
) -> Vec<BatchOutput> {
    let run = |part: &[ObsReader<'_>]| {
        let batch = GraphBatch::for_network(net.architecture(), part, device);
        let depots = batch.nodes[batch::DEPOT];
        let out = net.forward(&batch);
        BatchOutput {
            depots,
            log_probs: out
                .log_probs
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32 log-probabilities"),
            values: out
                .value
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32 values"),
        }
    };
    let parts = if batch::on_cpu(device) {
        let cores = rayon::current_num_threads();
        obs.len()
            .div_ceil(PART_MAX)
            .max((obs.len() / PART_MIN).min(cores))
            .max(1)
    } else {
        1
    };
    if parts == 1 {
        return vec![in_small_pool(|| run(obs))];
    }
    // Each part on a worker of the global pool.
    let size = obs.len().div_ceil(parts);
    in_tensor_pool(|| obs.par_chunks(size).map(run).collect())
}
