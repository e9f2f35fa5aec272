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

impl CheckpointPlan {
    /// The version whose checkpoint pairs with the worlds as window
    /// `window` closes, if one is due then (the learner checkpoints
    /// version `window + 1` every `every` versions).
    pub fn due_after(&self, window: u64) -> Option<u64> {
        let version = window + 1;
        (self.every > 0 && version.is_multiple_of(self.every)).then_some(version)
    }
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

impl WorldState {
    /// World `id` as it stands, its episode in play and its series' count.
    pub fn of(id: u32, episode: Option<u64>, played: u64, world: &World) -> WorldState {
        WorldState {
            world: id,
            episode,
            played,
            snapshot: world.snapshot(),
        }
    }

    /// The world again, checked against the run's config.
    pub fn restore(&self, config: &Config) -> Result<World, world::RestoreError> {
        World::restore(config.clone(), self.snapshot.clone())
    }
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
    let text = seal(&serde_json::to_string(state).expect("a world state serialises"));
    std::fs::write(&tmp, text).map_err(|source| DaemonError::Write {
        path: tmp.clone(),
        source,
    })?;
    std::fs::rename(&tmp, &path).map_err(|source| DaemonError::Write { path, source })
}

/// The JSON of a world's state and a trailer line, `crc32 XXXXXXXX`, of it:
/// a damaged file that still parses (a digit changed) is refused, never
/// resumed from.
fn seal(body: &str) -> String {
    format!("{body}\ncrc32 {:08x}\n", crc32fast::hash(body.as_bytes()))
}

/// The body of a sealed file whose checksum holds.
fn unseal(text: &str) -> Option<&str> {
    let (body, trailer) = text.strip_suffix('\n')?.rsplit_once('\n')?;
    let crc = u32::from_str_radix(trailer.strip_prefix("crc32 ")?, 16).ok()?;
    (trailer.len() == 14 && crc == crc32fast::hash(body.as_bytes())).then_some(body)
}

/// Reads the states of worlds `0..worlds` of version `version`'s checkpoint,
/// each checked against the run's config.
pub fn load(
    dir: &Path,
    version: u64,
    worlds: u32,
    config: &Config,
) -> Result<Resumed, DaemonError> {
    load_range(dir, version, 0..worlds, worlds, config)
}

/// [`load`] for the worlds `range` of a run of `worlds` (a host's share of
/// a run spread over hosts).
pub fn load_range(
    dir: &Path,
    version: u64,
    range: std::ops::Range<u32>,
    worlds: u32,
    config: &Config,
) -> Result<Resumed, DaemonError> {
    let mut states = HashMap::new();
    for w in range {
        let path = world_file(dir, version, w);
        let text = std::fs::read_to_string(&path).map_err(|source| DaemonError::ResumeRead {
            path: path.clone(),
            worlds,
            source,
        })?;
        let body = unseal(&text).ok_or_else(|| DaemonError::Damaged { path: path.clone() })?;
        let state: WorldState =
            serde_json::from_str(body).map_err(|source| DaemonError::NotAState {
                path: path.clone(),
                source,
            })?;
        if state.world != w {
            return Err(DaemonError::WrongWorld {
                path,
                world: state.world,
            });
        }
        state.restore(config).map_err(|e| DaemonError::BadState {
            path: path.clone(),
            why: e.to_string(),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Every one-byte change of a saved state is refused, whether or not the
    /// file still parses; the whole file loads.
    #[test]
    fn a_damaged_world_state_is_refused_never_resumed() {
        let dir = std::env::temp_dir().join(format!("skyfleet-ckpt-{}", std::process::id()));
        let config = Config::preset("train-oneshot").unwrap();
        let mut world = World::new(config.clone());
        world.reset(9, 3, 0);
        let state = WorldState {
            world: 0,
            episode: Some(3),
            played: 4,
            snapshot: world.snapshot(),
        };
        save(&dir, 1, &state).unwrap();
        let resumed = load(&dir, 1, 1, &config).unwrap();
        assert_eq!(resumed.worlds[&0], state);
        let path = world_file(&dir, 1, 0);
        let good = std::fs::read(&path).unwrap();
        let mut refused = 0;
        for at in (0..good.len()).step_by(7) {
            let mut bad = good.clone();
            bad[at] = match bad[at] {
                d @ b'0'..=b'9' => b'0' + (d - b'0' + 1) % 10,
                b'x' => b'y',
                _ => b'x',
            };
            std::fs::write(&path, &bad).unwrap();
            let err = load(&dir, 1, 1, &config).unwrap_err();
            assert!(err.to_string().starts_with("resuming: "), "{err}");
            refused += 1;
        }
        // Without its trailer (an older skyfleet's file) too.
        let body = &good[..good.len() - 16];
        std::fs::write(&path, body).unwrap();
        assert!(matches!(
            load(&dir, 1, 1, &config),
            Err(DaemonError::Damaged { .. })
        ));
        // Sealed with a valid checksum, but impossible: refused by the world.
        let mut crafted = state.clone();
        crafted.snapshot.in_flight += 1;
        let text = seal(&serde_json::to_string(&crafted).unwrap());
        std::fs::write(&path, text).unwrap();
        let err = load(&dir, 1, 1, &config).unwrap_err();
        assert!(
            matches!(&err, DaemonError::BadState { .. }) && err.to_string().contains("in flight"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).ok();
        assert!(refused > 50, "{refused} damaged files tried");
    }
}
