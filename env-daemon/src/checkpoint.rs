//! Training checkpoints of the world side: at the close of a window, every
//! world's state, so that a resumed run plays on exactly where it stopped.
//! A checkpoint of version k (taken as window k - 1 closes) is the folder
//! `DIR/vKKKKK/`, one `world-W.json` a world; the learner adds its own files
//! to the same folder.

use crate::DaemonError;
use serde::{Deserialize, Serialize};
use shm_schemas::training::{checkpoint_folder as folder, checkpoint_world_file as world_file};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use world::{Config, World, WorldSnapshot};

/// Where checkpoints go, and how often (every `every` versions).
#[derive(Clone, Debug)]
pub struct CheckpointPlan {
    pub dir: PathBuf,
    pub every: u64,
}

/// A training run continued from the checkpoint of version `version`.
#[derive(Clone, Debug)]
pub struct Resumed {
    pub version: u64,
    pub worlds: HashMap<u32, WorldState>,
}

/// One world at a window's close.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldState {
    pub world: u32,
    /// The episode in play, if any.
    pub episode: Option<u64>,
    /// Episodes of its series it has started.
    pub played: u64,
    pub snapshot: WorldSnapshot,
}

/// Writes one world's state (to a temporary name first, so a reader never
/// sees half a file).
pub fn save(dir: &Path, version: u64, state: &WorldState) -> Result<(), DaemonError> {
    let path = world_file(dir, version, state.world);
    let folder = folder(dir, version);
    std::fs::create_dir_all(&folder).map_err(|source| DaemonError::CreateDir {
        path: folder,
        source,
    })?;
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string(state).expect("a world state serialises");
    std::fs::write(&tmp, text).map_err(|source| DaemonError::Write {
        path: tmp.clone(),
        source,
    })?;
    std::fs::rename(&tmp, &path).map_err(|source| DaemonError::Write { path, source })
}

/// Reads the states of worlds `0..worlds` of version `version`'s checkpoint,
/// each checked against the run's config.
pub fn load(
    dir: &Path,
    version: u64,
    worlds: u32,
    config: &Config,
) -> Result<Resumed, DaemonError> {
    let mut states = HashMap::new();
    for w in 0..worlds {
        let path = world_file(dir, version, w);
        let text = std::fs::read_to_string(&path).map_err(|source| DaemonError::ResumeRead {
            path: path.clone(),
            worlds,
            source,
        })?;
        let state: WorldState =
            serde_json::from_str(&text).map_err(|source| DaemonError::NotAState {
                path: path.clone(),
                source,
            })?;
        if state.world != w {
            return Err(DaemonError::WrongWorld {
                path,
                world: state.world,
            });
        }
        World::restore(config.clone(), state.snapshot.clone()).map_err(|e| {
            DaemonError::BadState {
                path: path.clone(),
                why: e.to_string(),
            }
        })?;
        states.insert(w, state);
    }
    if folder(dir, version)
        .join(format!("world-{worlds}.json"))
        .exists()
    {
        return Err(DaemonError::TooManyWorlds {
            path: folder(dir, version),
            worlds,
        });
    }
    Ok(Resumed {
        version,
        worlds: states,
    })
}
