//! What stops a run, as the daemon's callers see it: one variant a cause,
//! each with the sentence the binary prints.

use shm_schemas::transport::TransportError;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// A setting out of range: nothing was started.
    #[error("--{flag} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        flag: &'static str,
        value: u64,
        allowed: String,
    },
    /// A host's share of the run's worlds that is no share of them.
    #[error(
        "--world-range = {first}..{end} is out of range: allowed A..B within 0..{worlds}, at least {shards} worlds (one per worker)"
    )]
    WorldRange {
        first: u32,
        end: u32,
        worlds: u32,
        shards: u32,
    },
    #[error("run id `{0}` must be 1 to 32 characters of [A-Za-z0-9_-]")]
    RunId(String),
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// SIGINT or SIGTERM while playing ...
    #[error("interrupted (SIGINT or SIGTERM)")]
    Interrupted,
    /// ... or at another step of the run.
    #[error("interrupted (SIGINT or SIGTERM) {0}")]
    InterruptedWhile(&'static str),
    #[error("no hello from the agents of shards {missing:?} within {waited:?}")]
    NoHello {
        missing: Vec<usize>,
        waited: Duration,
    },
    /// The run's own agent speaks another schema: the run cannot be played.
    #[error("refused: {0}")]
    Refused(String),
    /// An agent process died or left.
    #[error(
        "the agent of shard {shard} {what}; stopping the run (its worlds are not moved to other agents)"
    )]
    AgentGone { shard: usize, what: &'static str },
    /// An agent alive but answering nothing while its observations wait.
    #[error(
        "the agent of shard {shard} (pid {pid}) is alive but has answered nothing for {:.1} s \
         while its observations waited (hung, or not reading them); stopping the run",
        silent.as_secs_f64()
    )]
    AgentHung {
        shard: u32,
        pid: u32,
        silent: Duration,
    },
    /// A reader held the daemon's sends past its bound (the shard, and who).
    #[error("shard {shard}: {why}")]
    ReaderStalled { shard: u32, why: String },
    /// A reader held the run's sends past its bound.
    #[error("{0}")]
    Stalled(String),
    #[error("no learner opened {service} within {waited:?}")]
    NoLearner { service: String, waited: Duration },
    /// The learner died, or broke the weights protocol.
    #[error("the learner {0}")]
    Learner(String),
    /// A world refused the decisions it was given.
    #[error("world {world}: {source}")]
    World {
        world: u32,
        #[source]
        source: world::world::DecisionError,
    },
    /// A world refused the state a checkpoint holds for it.
    #[error("world {world}: {source}")]
    WorldState {
        world: u32,
        #[source]
        source: world::RestoreError,
    },
    /// An observation block could not be written.
    #[error("{0}")]
    Observation(#[from] shm_schemas::SchemaError),
    #[error("writing {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("creating {}: {source}", path.display())]
    CreateDir {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A checkpoint that cannot be resumed from: a world's file missing ...
    #[error(
        "resuming: {}: {source} (was the checkpoint taken with --envs {worlds}?)",
        path.display()
    )]
    ResumeRead {
        path: PathBuf,
        worlds: u32,
        source: std::io::Error,
    },
    /// ... not a world state ...
    #[error("resuming: {} is not a world state: {source}", path.display())]
    NotAState {
        path: PathBuf,
        source: serde_json::Error,
    },
    /// ... another world's ...
    #[error("resuming: {} holds world {world}", path.display())]
    WrongWorld { path: PathBuf, world: u32 },
    /// ... damaged (its checksum does not hold) ...
    #[error(
        "resuming: {} is damaged: its crc32 trailer does not match (or is missing)",
        path.display()
    )]
    Damaged { path: PathBuf },
    /// ... a state the world refuses ...
    #[error("resuming: {}: {why}", path.display())]
    BadState { path: PathBuf, why: String },
    /// ... or more worlds than the run has.
    #[error(
        "resuming: {} holds more than {worlds} worlds (was the checkpoint taken with another --envs?)",
        path.display()
    )]
    TooManyWorlds { path: PathBuf, worlds: u32 },
    /// The episode log (`--episode-log`) could not be written.
    #[error("the episode log {}: {source}", path.display())]
    EpisodeLog {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    /// The replay could not be written at the end of the run.
    #[error(transparent)]
    Replay(#[from] world::replay::ReplayError),
    #[error("a daemon thread panicked")]
    ThreadPanicked,
    #[error(
        "daemon thread {thread} (shards {shards}) has shown no life for {:.1} s, {doing}: stuck; stopping the run",
        silent.as_secs_f64()
    )]
    ThreadStuck {
        thread: usize,
        shards: String,
        doing: crate::Activity,
        silent: std::time::Duration,
    },
    #[error("a daemon thread did not end after the run stopped")]
    ThreadsHung,
}
