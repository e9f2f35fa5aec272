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
    #[error("the listener's host is lost (its liveliness ended): stopping")]
    ListenerLost,
    #[error("the listener sent what this host refuses: {0}")]
    Refused(String),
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
    #[error("interrupted (SIGINT or SIGTERM)")]
    Interrupted,
}
