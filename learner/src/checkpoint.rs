//! The learner's half of a training checkpoint, in the folder the daemon
//! writes its worlds into (`checkpoints/vKKKKK/`): the weights and Adam's
//! state as burn records, and `learner.json` (the schedule's clock, value
//! normalisation and the run's counters). `learner.json` is written last, so
//! a folder holding it is a whole checkpoint.

use crate::gae::ValueNorm;
use crate::ppo::Ppo;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const STATE: &str = "learner.json";
const WEIGHTS: &str = "weights.bpk";
const OPTIM: &str = "optim.bpk";

/// What `learner.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LearnerState {
    pub policy: String,
    pub version: u64,
    pub decisions: u64,
    pub value_norm: Option<ValueNorm>,
    /// The binary's counters and timings, as it wrote them.
    pub progress: serde_json::Value,
    /// CRC-32 of `optim.bpk` (burn's optimizer record has no check of its
    /// own; the weights file carries its trailer). None: a checkpoint older
    /// than the check, refused.
    #[serde(default)]
    pub optim_crc32: Option<u32>,
}

pub use shm_schemas::training::checkpoint_folder as folder;

/// Why a checkpoint could not be saved or restored; each names its file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Weights(#[from] policy::WeightsError),
    /// burn's optimizer record could not be written or read.
    #[error("{}: {message}", path.display())]
    Optimizer { path: PathBuf, message: String },
    #[error("{} is not a learner state: {source}", path.display())]
    NotAState {
        path: PathBuf,
        source: serde_json::Error,
    },
    /// A checkpoint of another network or version.
    #[error("{} is version {found_version} of {found_policy}, not version {version} of {policy}", path.display())]
    OtherRun {
        path: PathBuf,
        found_policy: String,
        found_version: u64,
        policy: &'static str,
        version: u64,
    },
    #[error("value_norm differs from the checkpoint's training config")]
    ValueNormDiffers,
    #[error("{} predates checksummed checkpoints (no optim_crc32): refused", path.display())]
    Unchecked { path: PathBuf },
    #[error("{} is damaged: its checksum is not the one learner.json recorded", path.display())]
    Damaged { path: PathBuf },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// burn's recorder errors are kept as their message.
fn optimizer<E: std::fmt::Display>(path: &Path) -> impl FnOnce(E) -> CheckpointError + '_ {
    move |e| CheckpointError::Optimizer {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Saves the trainer's state as version `ppo.version`'s checkpoint.
pub fn save(
    dir: &Path,
    ppo: &Ppo,
    progress: serde_json::Value,
) -> Result<PathBuf, CheckpointError> {
    let f = folder(dir, ppo.version);
    std::fs::create_dir_all(&f).map_err(io(&f))?;
    policy::save_weights(&ppo.net, &f.join(WEIGHTS))?;
    let optim = f.join(OPTIM);
    ppo.optim.save(&optim).map_err(optimizer(&optim))?;
    let state = LearnerState {
        policy: ppo.arch.name().into(),
        version: ppo.version,
        decisions: ppo.decisions,
        value_norm: ppo.value_norm.clone(),
        progress,
        optim_crc32: Some(file_crc(&optim)?),
    };
    let tmp = f.join("learner.json.tmp");
    std::fs::write(
        &tmp,
        serde_json::to_string_pretty(&state).expect("a state serialises"),
    )
    .map_err(io(&tmp))?;
    let state = f.join(STATE);
    std::fs::rename(&tmp, &state).map_err(io(&state))?;
    Ok(f)
}

fn file_crc(path: &Path) -> Result<u32, CheckpointError> {
    std::fs::read(path)
        .map(|b| crc32fast::hash(&b))
        .map_err(io(path))
}

/// The versions in `dir` whose learner state is whole, oldest first.
pub fn versions(dir: &Path) -> Vec<u64> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut found: Vec<u64> = entries
        .filter_map(|e| {
            let e = e.ok()?;
            let v: u64 = e.file_name().to_str()?.strip_prefix('v')?.parse().ok()?;
            e.path().join(STATE).is_file().then_some(v)
        })
        .collect();
    found.sort_unstable();
    found
}

/// The newest whole learner state in `dir`, if any.
pub fn latest(dir: &Path) -> Option<u64> {
    versions(dir).last().copied()
}

/// Puts version `version`'s checkpoint into `ppo` (weights, Adam's moments,
/// the clock); returns the binary's progress. A checkpoint of another
/// network is refused.
pub fn restore(
    dir: &Path,
    version: u64,
    ppo: &mut Ppo,
) -> Result<serde_json::Value, CheckpointError> {
    let f = folder(dir, version);
    let path = f.join(STATE);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let state: LearnerState = serde_json::from_str(&text)
        .map_err(|source| CheckpointError::NotAState { path, source })?;
    if state.policy != ppo.arch.name() || state.version != version {
        return Err(CheckpointError::OtherRun {
            path: f,
            found_policy: state.policy,
            found_version: state.version,
            policy: ppo.arch.name(),
            version,
        });
    }
    if state.value_norm.is_some() != ppo.value_norm.is_some() {
        return Err(CheckpointError::ValueNormDiffers);
    }
    // Every file is checked before any is loaded.
    let Some(recorded) = state.optim_crc32 else {
        return Err(CheckpointError::Unchecked {
            path: f.join(STATE),
        });
    };
    let optim_path = f.join(OPTIM);
    if file_crc(&optim_path)? != recorded {
        return Err(CheckpointError::Damaged { path: optim_path });
    }
    // The record restores each parameter's id, which Adam's state is keyed by.
    let net = policy::load_weights(ppo.net.clone(), &f.join(WEIGHTS))?;
    let optim = std::mem::replace(&mut ppo.optim, policy::optim::adam(Default::default()));
    ppo.optim = optim.load(&optim_path).map_err(optimizer(&optim_path))?;
    ppo.net = net;
    ppo.version = state.version;
    ppo.decisions = state.decisions;
    ppo.value_norm = state.value_norm;
    Ok(state.progress)
}
