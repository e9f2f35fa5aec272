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
            let word = !v.is_empty()
                && v.len() <= 64
                && !v.starts_with('-')
                && v.chars().all(|c| c.is_ascii_alphanumeric() || c == '-');
            if !word {
                return Err(format!("{what} `{v}` is not a word"));
            }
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
    /// The request was refused (and counted); `why` says what was wrong.
    Refused {
        why: String,
    },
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
    Some(
        bytes
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect(),
    )
}
