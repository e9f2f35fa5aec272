//! Replay files: the decisions of recorded episodes. The world is a function
//! of its config, the run seed and the decisions, so a replay holds only
//! those and plays each episode again exactly, frame by frame.
//!
//! Layout (docs/replay.md): the 16-byte magic `skyfleet-replay\0`, the
//! format version (u32, little-endian), the body ([`Replay`] in bincode 2's
//! standard encoding), then a trailer: CRC-32 of every byte before it (u32)
//! and the file's whole length (u64), both little-endian.

use crate::config::{Config, ConfigError};
use crate::world::{Decision, EpisodeStats, VehicleId, World};
use serde::{Deserialize, Serialize};

pub const MAGIC: &[u8; 16] = b"skyfleet-replay\0";
/// The format this build writes and reads; any other is refused. bincode
/// encodes fields by position: a change to [`Replay`], [`EpisodeRecord`],
/// [`Step`], `Decision` or `EpisodeStats` needs a new number (the golden
/// file in world/tests/golden/ fails until it gets one).
pub const FORMAT: u32 = 1;
const HEADER: usize = 20;
const TRAILER: usize = 12;

/// Recorded episodes of one run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Replay {
    /// The world's config, as TOML (the form users read and write).
    pub config_toml: String,
    pub seed: u64,
    /// Who decided (a policy name, or an agent command's).
    pub policy: String,
    /// In episode order.
    pub episodes: Vec<EpisodeRecord>,
}

/// One episode: every active timestep's decisions, and what it came to.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode: u64,
    pub world_slot: u32,
    pub steps: Vec<Step>,
    /// The recorded outcome; playing again must give the same.
    pub stats: EpisodeStats,
}

/// The decisions applied at one active timestep.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub time: u32,
    pub decisions: Vec<(VehicleId, Decision)>,
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("not a skyfleet replay file (no `skyfleet-replay` magic)")]
    NotAReplay,
    #[error("replay format {found}: this skyfleet reads format {FORMAT} only")]
    OtherFormat { found: u32 },
    #[error("the replay is damaged: {0}")]
    Damaged(String),
    #[error("the replay's config: {0}")]
    Config(#[from] ConfigError),
    #[error("the replay has no episode {0} (it holds {1})")]
    NoSuchEpisode(u64, String),
    #[error("episode {episode} does not play again as recorded: {what}")]
    Diverged { episode: u64, what: String },
    /// The file could not be read, written or made.
    #[error("{what} {}: {source}", path.display())]
    Io {
        what: &'static str,
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Replay file `path` is not one this skyfleet plays.
    #[error("replay {}: {source}", path.display())]
    In {
        path: std::path::PathBuf,
        #[source]
        source: Box<ReplayError>,
    },
    /// What the caller's frame said stopped the replay.
    #[error(transparent)]
    Frame(FrameError),
}

/// Whatever a caller's frame (drawing, writing) fails with.
pub type FrameError = Box<dyn std::error::Error + Send + Sync>;

fn io<'a>(
    what: &'static str,
    path: &'a std::path::Path,
) -> impl FnOnce(std::io::Error) -> ReplayError + 'a {
    move |source| ReplayError::Io {
        what,
        path: path.to_path_buf(),
        source,
    }
}

fn bincode_config() -> bincode::config::Configuration {
    bincode::config::standard()
}

impl Replay {
    pub fn new(config: &Config, seed: u64, policy: &str) -> Replay {
        Replay {
            config_toml: config.to_toml(),
            seed,
            policy: policy.to_string(),
            episodes: Vec::new(),
        }
    }

    pub fn config(&self) -> Result<Config, ReplayError> {
        Ok(Config::from_toml(&self.config_toml)?)
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER + 64 * self.episodes.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT.to_le_bytes());
        bincode::serde::encode_into_std_write(self, &mut out, bincode_config())
            .expect("a replay encodes into memory");
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        let len = (out.len() + 8) as u64;
        out.extend_from_slice(&len.to_le_bytes());
        out
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Replay, ReplayError> {
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            return Err(ReplayError::NotAReplay);
        }
        if bytes.len() < HEADER + TRAILER {
            return Err(ReplayError::Damaged(format!(
                "{} bytes, shorter than a header and trailer",
                bytes.len()
            )));
        }
        let found = u32::from_le_bytes(bytes[16..20].try_into().unwrap());
        if found != FORMAT {
            return Err(ReplayError::OtherFormat { found });
        }
        let n = bytes.len();
        let len = u64::from_le_bytes(bytes[n - 8..].try_into().unwrap());
        if len != n as u64 {
            return Err(ReplayError::Damaged(format!(
                "the trailer says {len} bytes, the file has {n}"
            )));
        }
        let crc = u32::from_le_bytes(bytes[n - TRAILER..n - 8].try_into().unwrap());
        if crc32fast::hash(&bytes[..n - TRAILER]) != crc {
            return Err(ReplayError::Damaged("checksum mismatch".into()));
        }
        let body = &bytes[HEADER..n - TRAILER];
        let (replay, used): (Replay, usize) =
            bincode::serde::decode_from_slice(body, bincode_config())
                .map_err(|e| ReplayError::Damaged(e.to_string()))?;
        if used != body.len() {
            return Err(ReplayError::Damaged(format!(
                "{} bytes after the body",
                body.len() - used
            )));
        }
        replay.config()?;
        Ok(replay)
    }

    /// Writes beside the target, then renames: a reader never sees half.
    pub fn write(&self, path: &std::path::Path) -> Result<(), ReplayError> {
        use std::io::Write as _;
        let mut aside = path.as_os_str().to_owned();
        aside.push(format!(".partial-{}", std::process::id()));
        let aside = std::path::PathBuf::from(aside);
        let written = std::fs::File::create(&aside)
            .and_then(|mut f| {
                f.write_all(&self.to_bytes())?;
                f.sync_all()
            })
            .and_then(|_| std::fs::rename(&aside, path));
        written.map_err(|e| {
            let _ = std::fs::remove_file(&aside);
            io("writing replay", path)(e)
        })
    }

    /// Refuses a target that cannot be written, before the run that fills
    /// it; an existing file is left as it is.
    pub fn check_target(path: &std::path::Path) -> Result<(), ReplayError> {
        let opened = if path.exists() {
            std::fs::OpenOptions::new()
                .append(true)
                .open(path)
                .map(|_| ())
        } else {
            std::fs::File::create(path).and_then(|_| std::fs::remove_file(path))
        };
        opened.map_err(io("replay", path))
    }

    pub fn read(path: &std::path::Path) -> Result<Replay, ReplayError> {
        let bytes = std::fs::read(path).map_err(io("reading replay", path))?;
        Replay::from_bytes(&bytes).map_err(|e| ReplayError::In {
            path: path.to_path_buf(),
            source: Box::new(e),
        })
    }

    pub fn episode(&self, episode: u64) -> Result<&EpisodeRecord, ReplayError> {
        self.episodes
            .iter()
            .find(|e| e.episode == episode)
            .ok_or_else(|| {
                let held: Vec<String> = self
                    .episodes
                    .iter()
                    .map(|e| e.episode.to_string())
                    .collect();
                ReplayError::NoSuchEpisode(episode, held.join(", "))
            })
    }

    /// Plays `episode` again. `frame` sees the world at each active
    /// timestep before its decisions, then once at the end.
    pub fn play(
        &self,
        episode: u64,
        mut frame: impl FnMut(&World) -> Result<(), FrameError>,
    ) -> Result<EpisodeStats, ReplayError> {
        let record = self.episode(episode)?;
        let diverged = |what: String| ReplayError::Diverged { episode, what };
        let mut world = World::new(self.config()?);
        world.reset(self.seed, record.episode, record.world_slot);
        let mut steps = record.steps.iter();
        while world.next_deciders().is_some() {
            let Some(step) = steps.next() else {
                return Err(diverged(format!(
                    "the world decides at t={} after the last recorded step",
                    world.time()
                )));
            };
            if step.time != world.time() {
                return Err(diverged(format!(
                    "recorded step at t={}, the world decides at t={}",
                    step.time,
                    world.time()
                )));
            }
            frame(&world).map_err(ReplayError::Frame)?;
            world
                .apply(&step.decisions)
                .map_err(|e| diverged(format!("t={}: {e}", step.time)))?;
        }
        if steps.next().is_some() {
            return Err(diverged("the episode ended before its last step".into()));
        }
        frame(&world).map_err(ReplayError::Frame)?;
        if world.stats() != &record.stats {
            return Err(diverged(format!(
                "it ends {:?}, recorded {:?}",
                world.stats(),
                record.stats
            )));
        }
        Ok(world.stats().clone())
    }
}

/// Records episodes as they are played: `start` at the reset, `step` after
/// each applied decision set, `finish` at the end.
#[derive(Default)]
pub struct Recorder {
    playing: Option<EpisodeRecord>,
    pub done: Vec<EpisodeRecord>,
}

impl Recorder {
    pub fn start(&mut self, episode: u64, world_slot: u32) {
        self.playing = Some(EpisodeRecord {
            episode,
            world_slot,
            steps: Vec::new(),
            stats: EpisodeStats::default(),
        });
    }

    pub fn step(&mut self, time: u32, decisions: &[(VehicleId, Decision)]) {
        if let Some(e) = &mut self.playing {
            e.steps.push(Step {
                time,
                decisions: decisions.to_vec(),
            });
        }
    }

    pub fn finish(&mut self, stats: &EpisodeStats) {
        if let Some(mut e) = self.playing.take() {
            e.stats = stats.clone();
            self.done.push(e);
        }
    }
}
