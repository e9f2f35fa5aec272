//! One error enum an operation, a variant a cause, the source kept.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SecretError {
    #[error("the run's secret {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the run's secret {}: {why}", path.display())]
    Open { path: PathBuf, why: String },
}

/// What stops a Zenoh session from opening or a key from being declared.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("Zenoh's config: {what}: {source}")]
    Config { what: String, source: zenoh::Error },
    #[error(
        "no session with {endpoint}: {source} (is the listener up, and is this the run's secret?)"
    )]
    Open {
        endpoint: String,
        source: zenoh::Error,
    },
    #[error("declaring {what}: {source}")]
    Declare { what: String, source: zenoh::Error },
    #[error(transparent)]
    Secret(#[from] SecretError),
}

/// What ends a listener's run before its report.
#[derive(Debug, thiserror::Error)]
pub enum ListenError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(transparent)]
    Config(#[from] world::ConfigError),
    #[error("--{flag} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        flag: &'static str,
        value: String,
        allowed: &'static str,
    },
    #[error("the weights file {}: {source}", path.display())]
    Weights {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("no actor host joined within {0} s (skyfleet actor --connect ... on each)")]
    NoHost(u64),
    #[error("every actor host left with parts unplayed ({left} episodes): {lost}")]
    AllLost { left: u64, lost: String },
    #[error("interrupted (SIGINT or SIGTERM)")]
    Interrupted,
}

/// What ends an actor host's part in a run.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("--name `{0}` must be 1 to 64 characters of [A-Za-z0-9_.-]")]
    Name(String),
    #[error("no listener of run {run} answered within {secs} s")]
    NoListener { run: String, secs: u64 },
    #[error("the listener's host is lost (its session or its beat ended): stopping")]
    ListenerLost,
    #[error("the listener sent what this host refuses: {0}")]
    Refused(String),
    #[error("the listener refused this host: {0}")]
    NotTaken(String),
    #[error(
        "this host's rollout of part {part} failed ({why}): the listener gives the part to another host"
    )]
    PartFailed { part: u64, why: String },
    #[error("the listener's answer does not parse: {0}")]
    Garbled(#[source] serde_json::Error),
    #[error("asking the listener for work: {0}")]
    Query(#[source] zenoh::Error),
    #[error("{what} {}: {source}", path.display())]
    Io {
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{who} stopped with {status}")]
    ChildStopped { who: String, status: String },
    #[error("this host's daemon did not start: {0}")]
    DaemonNotStarted(#[source] shm_schemas::transport::TransportError),
    #[error(
        "this host's {what} is {here:#x}, the learner's {learner:#x}: build both from the same skyfleet"
    )]
    OtherBuild {
        what: &'static str,
        here: u64,
        learner: u64,
    },
    #[error("the learner's host sent unreadable weights: {0}")]
    BadWeights(String),
    #[error(transparent)]
    Token(#[from] shm_schemas::run::TokenError),
    #[error("sending to the learner's host: {source}")]
    Send { source: zenoh::Error },
    #[error(transparent)]
    Transport(#[from] shm_schemas::transport::TransportError),
    #[error("interrupted (SIGINT or SIGTERM)")]
    Interrupted,
}

/// What ends the learner's host of a training run over rollout hosts.
#[derive(Debug, thiserror::Error)]
pub enum TrainListenError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(transparent)]
    Transport(#[from] shm_schemas::transport::TransportError),
    #[error(transparent)]
    Config(#[from] world::ConfigError),
    #[error("--{flag} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        flag: &'static str,
        value: String,
        allowed: String,
    },
    #[error(
        "the rollout hosts took {taken} of the run's {worlds} worlds within {secs} s (skyfleet actor --connect ... --envs N on each)"
    )]
    NotHosted { taken: u32, worlds: u32, secs: u64 },
    #[error("rollout host {host} was given its worlds but did not start within {secs} s")]
    NotReady { host: String, secs: u64 },
    #[error("rollout host {host} sent what this side cannot read: {why}")]
    Garbled { host: String, why: String },
    #[error(
        "rollout host {host} failed: {why}; the run was stopped (skyfleet train --resume goes on from its last checkpoint)"
    )]
    HostFailed { host: String, why: String },
    #[error(
        "rollout host {host} (worlds {first}..{end}) is lost{}; the run was stopped: skyfleet train --resume with the same flags goes on from its last checkpoint",
        .window.map(|w| format!(" in window {w}")).unwrap_or_default()
    )]
    HostLost {
        host: String,
        first: u32,
        end: u32,
        window: Option<u64>,
    },
    #[error("the learner did not join within {0} s")]
    LearnerLate(u64),
    #[error("the learner sent weights this side cannot read: {0}")]
    LearnerWeights(String),
    #[error("the learner is gone")]
    LearnerGone,
    #[error("this side's Zenoh session ended")]
    LinkGone,
    #[error("sending the weights to the rollout hosts: {source}")]
    Send { source: zenoh::Error },
    #[error("{what} {}: {source}", path.display())]
    Io {
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("interrupted (SIGINT or SIGTERM)")]
    Interrupted,
}

/// What ends a shard's export: the daemon's side of a shard whose agent
/// is on another host.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(transparent)]
    Transport(#[from] shm_schemas::transport::TransportError),
    #[error("refused to join run {run_id}: {why}")]
    Schema { run_id: String, why: String },
    #[error("run {run_id} is {what}: a remote agent serves rollouts (not batched, not training)")]
    Unsupported { run_id: String, what: &'static str },
    #[error("shard {shard} does not exist: the run has {shards} shards")]
    NoShard { shard: u32, shards: u32 },
    #[error("asking the agent host for shard {shard}: {source}")]
    Query { shard: u32, source: zenoh::Error },
    #[error(
        "no agent host answered for shard {shard} within {secs} s (is agent-host up with this secret?)"
    )]
    NoAnswer { shard: u32, secs: u64 },
    #[error("the agent host refused shard {shard}: {why}")]
    Refused { shard: u32, why: String },
    #[error("the agent host's answer does not parse: {0}")]
    Garbled(#[source] serde_json::Error),
    #[error(
        "the agent of shard {shard} on the agent host is gone (its host lost, or the agent ended)"
    )]
    AgentLost { shard: u32 },
    #[error("{0}; exiting")]
    DaemonLost(#[source] shm_schemas::transport::TransportError),
    #[error("sending to the agent host: {0}")]
    Send(#[source] zenoh::Error),
    #[error("interrupted (SIGINT or SIGTERM)")]
    Interrupted,
}

/// What ends an agent host.
#[derive(Debug, thiserror::Error)]
pub enum AgentHostError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(transparent)]
    Transport(#[from] shm_schemas::transport::TransportError),
    #[error("no agent command: give it after `--`, e.g. -- agent-worker --policy random")]
    NoCommand,
    #[error("{what} {}: {source}", path.display())]
    Io {
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("interrupted (SIGINT or SIGTERM)")]
    Interrupted,
}
