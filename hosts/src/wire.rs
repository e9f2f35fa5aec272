//! What crosses the network between a listener and its actor hosts: the
//! key expressions of a run and the messages, JSON (an episode's counts
//! are a few hundred bytes; f64s round-trip exactly).
//!
//! - `skyfleet/<run>/work`, the listener's queryable: an actor asks for a
//!   part of the run ([`WorkRequest`], carrying the part it finished) and
//!   is answered [`WorkReply`].
//! - `skyfleet/<run>/weights`, the listener's queryable: the network's
//!   weights file, bytes as they are.
//! - liveliness tokens `skyfleet/<run>/listener` and
//!   `skyfleet/<run>/actor/<host>`: each side notices the other's loss
//!   (its process gone: at once; its link cut: within the lease).

use serde::{Deserialize, Serialize};
use world::EpisodeLine;

pub fn work_key(run: &str) -> String {
    format!("skyfleet/{run}/work")
}

pub fn weights_key(run: &str) -> String {
    format!("skyfleet/{run}/weights")
}

pub fn listener_token(run: &str) -> String {
    format!("skyfleet/{run}/listener")
}

pub fn actor_token(run: &str, host: &str) -> String {
    format!("skyfleet/{run}/actor/{host}")
}

pub fn actor_tokens(run: &str) -> String {
    format!("skyfleet/{run}/actor/*")
}

/// A host's name: what the listener's messages and the result call it.
pub fn valid_host(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
}

/// A contiguous part of the run's episodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Part {
    pub id: u64,
    pub first: u64,
    pub count: u64,
}

/// How every host plays: the world and the policy, as `skyfleet rollout`
/// takes them. Each field is checked by the actor before it is used.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlaySpec {
    /// The world's whole config as TOML (`skyfleet show-config`).
    pub world_toml: String,
    pub policy: String,
    pub device: String,
    pub init_seed: u64,
    pub actions: String,
    /// The network's weights are at the weights key; this many bytes.
    pub weights_bytes: Option<u64>,
    pub seed: u64,
    pub action_timeout_ms: u64,
    pub stall_timeout_ms: Option<u64>,
}

impl PlaySpec {
    /// A word each (policy, device, actions): nothing a command line could
    /// take as a flag of its own.
    pub fn check(&self) -> Result<(), String> {
        for (what, v) in [
            ("policy", &self.policy),
            ("device", &self.device),
            ("actions", &self.actions),
        ] {
            Self::check_word(what, v)?;
        }
        Ok(())
    }

    /// `v` is a word of [A-Za-z0-9-], not a flag.
    pub fn check_word(what: &str, v: &str) -> Result<(), String> {
        let word = !v.is_empty()
            && v.len() <= 64
            && !v.starts_with('-')
            && v.chars().all(|c| c.is_ascii_alphanumeric() || c == '-');
        if !word {
            return Err(format!("{what} `{v}` is not a word"));
        }
        Ok(())
    }
}

/// A finished part: every one of its episodes, in any order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartDone {
    pub part: u64,
    pub episodes: Vec<EpisodeLine>,
}

/// A part the host could not play, and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartFailed {
    pub part: u64,
    pub why: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkRequest {
    pub host: String,
    /// The worlds and agent processes this host offers (a training run
    /// gives it a range of at most `envs` worlds).
    #[serde(default)]
    pub envs: Option<u32>,
    #[serde(default)]
    pub workers: Option<u32>,
    #[serde(default)]
    pub done: Option<PartDone>,
    /// A host that reports a failure leaves the run after this request.
    #[serde(default)]
    pub failed: Option<PartFailed>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum WorkReply {
    Play {
        part: Part,
        spec: Box<PlaySpec>,
    },
    /// Every part is out: ask again after this long (a lost host's part
    /// comes back to the queue).
    Wait {
        ms: u64,
    },
    /// Every episode is in: leave.
    Finished,
    /// A training run: this host steps the worlds of its share until the
    /// learner's last version.
    Train {
        share: Box<TrainShare>,
    },
    /// The request was refused (and counted); `why` says what was wrong.
    Refused {
        why: String,
    },
}

// Training over rollout hosts (`skyfleet train --listen`, `skyfleet
// actor`): a host asks `work` as for a rollout and is answered `Train`
// with its share of the run's worlds; then its daemon's streams go up on
// `skyfleet/<run>/train/up/<host>` (one ordered stream of frames, below)
// and the learner's weights come down on `skyfleet/<run>/train/weights`.

pub fn train_up_key(run: &str, host: &str) -> String {
    format!("skyfleet/{run}/train/up/{host}")
}

pub fn train_weights_key(run: &str) -> String {
    format!("skyfleet/{run}/train/weights")
}

/// The learner's host's beat, and a rollout host's (`link::Beating`).
pub fn train_beat_key(run: &str) -> String {
    format!("skyfleet/{run}/train/beat")
}

pub fn train_host_beat_key(run: &str, host: &str) -> String {
    format!("skyfleet/{run}/train/beat/{host}")
}

/// How every rollout host of a training run plays.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSpec {
    /// The learner's build's wire schema: a host of another refuses.
    pub schema_version: u32,
    pub layout_hash: u64,
    /// The world's whole config as TOML.
    pub world_toml: String,
    /// The network the agents run (a word: `PlaySpec::check`'s rule).
    pub policy: String,
    pub seed: u64,
    /// Decisions a window, the whole run's.
    pub batch: u64,
    /// The run's worlds: world w plays the series w, w + worlds, ...
    pub worlds: u32,
    pub checkpoint_every: u64,
    pub stall_timeout_ms: u64,
    /// The observation block's words, checked against this host's build.
    pub obs_words: u64,
}

/// A host's share of a training run: the worlds `first..end`, and their
/// states when the run resumes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainShare {
    pub spec: TrainSpec,
    pub first: u32,
    pub end: u32,
    /// The checkpoint the run resumes from: its version and each world's
    /// file (sealed JSON, as the daemon wrote it).
    pub resume: Option<(u64, Vec<(u32, String)>)>,
}

/// Frames of a host's up stream: a tag, the payload's length in words,
/// the payload. A message holds any number, in the order they happened.
pub mod frame {
    /// Observation blocks, back to back, as the daemon published them.
    pub const OBS: u64 = 1;
    /// Action records, as the agents published them.
    pub const ACTIONS: u64 = 2;
    /// Boundary observation blocks.
    pub const BOUNDARY: u64 = 3;
    /// Episode ends (`EpisodeEnd` records).
    pub const ENDS: u64 = 4;
    /// The host's `WindowEnd` of a window: everything of it came before.
    pub const WINDOW: u64 = 5;
    /// A world's checkpoint file: version, world, byte length, the bytes.
    pub const STATE: u64 = 6;
    /// The host's daemon and agents are up and its bridge listens.
    pub const READY: u64 = 7;
    /// The host's daemon ended well on the last version.
    pub const DONE: u64 = 8;
    /// The host failed; the payload is why (UTF-8).
    pub const FAILED: u64 = 9;

    /// Appends one frame to `out`.
    pub fn push(out: &mut Vec<u64>, tag: u64, payload: &[u64]) {
        out.extend([tag, payload.len() as u64]);
        out.extend_from_slice(payload);
    }

    /// Bytes as words, zero-padded, their length first.
    pub fn bytes(data: &[u8]) -> Vec<u64> {
        let mut w = vec![data.len() as u64];
        w.extend(data.chunks(8).map(|c| {
            let mut b = [0u8; 8];
            b[..c.len()].copy_from_slice(c);
            u64::from_le_bytes(b)
        }));
        w
    }

    /// What [`bytes`] made, back.
    pub fn unbytes(words: &[u64]) -> Option<Vec<u8>> {
        let (&len, rest) = words.split_first()?;
        let len = usize::try_from(len).ok()?;
        if len.div_ceil(8) != rest.len() {
            return None;
        }
        let mut b: Vec<u8> = rest.iter().flat_map(|w| w.to_le_bytes()).collect();
        b.truncate(len);
        Some(b)
    }

    /// A message's frames, or why it is malformed.
    pub fn parse(words: &[u64]) -> Result<Vec<(u64, &[u64])>, String> {
        let mut frames = Vec::new();
        let mut rest = words;
        while !rest.is_empty() {
            let [tag, len, ..] = rest else {
                return Err("a frame cut short in its header".into());
            };
            let len = usize::try_from(*len).map_err(|_| "a frame's length overflows")?;
            if !(OBS..=FAILED).contains(tag) {
                return Err(format!("a frame of unknown kind {tag}"));
            }
            let (body, next) = rest[2..]
                .split_at_checked(len)
                .ok_or_else(|| format!("a frame of kind {tag} cut short"))?;
            frames.push((*tag, body));
            rest = next;
        }
        Ok(frames)
    }
}

// A shard's agent on another host (`export-shard` on the daemon's host,
// `agent-host` on the agent's): the agent host's queryable
// `skyfleet/<run>/agents/open` takes a shard ([`OpenShard`]) and answers
// once its agent has greeted ([`ShardOpened`]); then the shard's
// observation batches and action batches flow on
// `skyfleet/<run>/shard/<R>/<S>/obs` and `.../actions`, each side's
// liveliness token beside them (`.../export`, `.../agent`).

pub fn open_shard_key(run: &str) -> String {
    format!("skyfleet/{run}/agents/open")
}

/// One of a mirrored shard's keys: `obs`, `actions`, `export`, `agent`.
pub fn shard_key(run: &str, run_id: &str, shard: u32, what: &str) -> String {
    format!("skyfleet/{run}/shard/{run_id}/{shard}/{what}")
}

/// The first word of a message on the `obs` key: blocks follow, back to back.
pub const OBS_BATCH: u64 = 1;
/// The first word of a message on the `obs` key: the daemon said stop.
pub const OBS_STOP: u64 = 2;

/// A shard the daemon's host hands to an agent host: the run's metadata
/// as the daemon published it, and the sizes of the shard's services.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenShard {
    pub meta: shm_schemas::run::RunMeta,
    pub shard: u32,
    /// The observations the shard can have outstanding at once (the obs
    /// service's buffer and borrow limit).
    pub max_outstanding: usize,
    /// `SKYFLEET_POLICY` as the daemon's launcher set it.
    pub policy: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum ShardOpened {
    /// The agent greeted: observations may flow.
    Ready { agent: String, pid: u32 },
    /// The shard was refused (and counted); `why` says what was wrong.
    Refused { why: String },
}

/// u64 words as the wire carries them (little-endian, every supported target's order).
pub fn words_to_bytes(words: &[u64]) -> Vec<u8> {
    bytemuck::cast_slice(words).to_vec()
}

/// The words of a message, or `None` if its length is not a whole number of words.
pub fn bytes_to_words(bytes: &[u8]) -> Option<Vec<u64>> {
    if !bytes.len().is_multiple_of(8) {
        return None;
    }
    // One copy, whatever the bytes' alignment (little-endian targets only).
    Some(bytemuck::pod_collect_to_vec(bytes))
}

#[cfg(test)]
mod tests {
    use super::frame;

    #[test]
    fn frames_parse_back_and_hostile_lengths_are_refused() {
        let mut m = Vec::new();
        frame::push(&mut m, frame::OBS, &[1, 2, 3]);
        frame::push(&mut m, frame::READY, &[]);
        frame::push(&mut m, frame::FAILED, &frame::bytes(b"its daemon stopped"));
        let f = frame::parse(&m).unwrap();
        assert_eq!(f.len(), 3);
        assert_eq!(f[0], (frame::OBS, &[1u64, 2, 3][..]));
        assert_eq!(f[1], (frame::READY, &[][..]));
        assert_eq!(frame::unbytes(f[2].1).unwrap(), b"its daemon stopped");
        let bad: [&[u64]; 6] = [
            &[frame::OBS],
            &[frame::OBS, u64::MAX],
            &[frame::OBS, u64::MAX - 1, 0],
            &[frame::OBS, 4, 1, 2],
            &[99, 0],
            &[0, 0],
        ];
        for b in bad {
            assert!(frame::parse(b).is_err(), "{b:?}");
        }
        assert!(frame::unbytes(&[u64::MAX]).is_none());
        assert!(frame::unbytes(&[9, 0]).is_none());
        assert!(frame::unbytes(&[]).is_none());
    }
}
