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

/// Saves the trainer's state as version `ppo.version`'s checkpoint.
pub fn save(dir: &Path, ppo: &Ppo, progress: serde_json::Value) -> Result<PathBuf, String> {
    let f = folder(dir, ppo.version);
    std::fs::create_dir_all(&f).map_err(|e| format!("creating {}: {e}", f.display()))?;
    policy::save_weights(&ppo.net, &f.join(WEIGHTS)).map_err(|e| e.to_string())?;
    ppo.optim
        .save(f.join(OPTIM))
        .map_err(|e| format!("writing {}: {e}", f.join(OPTIM).display()))?;
    let state = LearnerState {
        policy: ppo.arch.name().into(),
        version: ppo.version,
        decisions: ppo.decisions,
        value_norm: ppo.value_norm.clone(),
        progress,
        optim_crc32: Some(file_crc(&f.join(OPTIM))?),
    };
    let tmp = f.join("learner.json.tmp");
    std::fs::write(
        &tmp,
        serde_json::to_string_pretty(&state).expect("a state serialises"),
    )
    .map_err(|e| format!("writing {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, f.join(STATE)).map_err(|e| format!("writing {STATE}: {e}"))?;
    Ok(f)
}

fn file_crc(path: &Path) -> Result<u32, String> {
    std::fs::read(path)
        .map(|b| crc32fast::hash(&b))
        .map_err(|e| format!("{}: {e}", path.display()))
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
pub fn restore(dir: &Path, version: u64, ppo: &mut Ppo) -> Result<serde_json::Value, String> {
    let f = folder(dir, version);
    let text = std::fs::read_to_string(f.join(STATE))
        .map_err(|e| format!("resuming: {}: {e}", f.join(STATE).display()))?;
    let state: LearnerState = serde_json::from_str(&text)
        .map_err(|e| format!("resuming: {} is not a learner state: {e}", f.display()))?;
    if state.policy != ppo.arch.name() || state.version != version {
        return Err(format!(
            "resuming: {} is version {} of {}, not version {version} of {}",
            f.display(),
            state.version,
            state.policy,
            ppo.arch.name()
        ));
    }
    if state.value_norm.is_some() != ppo.value_norm.is_some() {
        return Err(
            "resuming: value_norm differs from the checkpoint's training config".to_string(),
        );
    }
    // Every file is checked before any is loaded.
    let Some(recorded) = state.optim_crc32 else {
        return Err(format!(
            "resuming: {} predates checksummed checkpoints (no optim_crc32): refused",
            f.join(STATE).display()
        ));
    };
    if file_crc(&f.join(OPTIM))? != recorded {
        return Err(format!(
            "resuming: {} is damaged: its checksum is not the one learner.json recorded",
            f.join(OPTIM).display()
        ));
    }
    // The record restores each parameter's id, which Adam's state is keyed by.
    let net = policy::load_weights(ppo.net.clone(), &f.join(WEIGHTS)).map_err(|e| e.to_string())?;
    let optim = std::mem::replace(&mut ppo.optim, policy::optim::adam(Default::default()));
    ppo.optim = optim
        .load(f.join(OPTIM))
        .map_err(|e| format!("resuming: {}: {e}", f.join(OPTIM).display()))?;
    ppo.net = net;
    ppo.version = state.version;
    ppo.decisions = state.decisions;
    ppo.value_norm = state.value_norm;
    Ok(state.progress)
}
