//! Why a command stopped. The libraries' errors pass through whole (their
//! sources kept); the launcher's own causes are variants of their own.

use std::path::{Path, PathBuf};

/// `CommandError::Refused` with a `format!` sentence.
macro_rules! refused {
    ($($arg:tt)*) => {
        $crate::error::CommandError::Refused(format!($($arg)*))
    };
}

/// What ends a `skyfleet` command with an error (`main` prints it).
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    /// The command's own check of its flags, files or results refused: the
    /// sentence names the flag or file and what is allowed.
    #[error("{0}")]
    Refused(String),
    /// A flag's value outside what is allowed.
    #[error("{flag} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        flag: &'static str,
        value: u64,
        allowed: String,
    },
    /// A file operation failed: what was being done, on which path.
    #[error("{what} {}: {source}", path.display())]
    Io {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file's text is not what it should hold (JSON, a world state, ...):
    /// `why` says as what ("" or ends in ": ").
    #[error("{}: {why}{source}", path.display())]
    Parse {
        path: PathBuf,
        why: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// plotters could not draw or write a picture.
    #[error("drawing {}: {why}", path.display())]
    Draw { path: PathBuf, why: String },
    #[error(transparent)]
    Config(#[from] world::ConfigError),
    /// A figure's world (`skyfleet reproduce`) is out of range.
    #[error("{figure}: {source}")]
    Figure {
        figure: String,
        #[source]
        source: world::ConfigError,
    },
    #[error(transparent)]
    TrainConfig(#[from] learner::config::TrainConfigError),
    #[error(transparent)]
    Policy(#[from] policy::registry::PolicyError),
    #[error(transparent)]
    Weights(#[from] policy::WeightsError),
    #[error(transparent)]
    Device(#[from] policy::DeviceError),
    #[error(transparent)]
    Replay(#[from] world::replay::ReplayError),
    #[error(transparent)]
    Restore(#[from] world::RestoreError),
    #[error(transparent)]
    Rollout(#[from] crate::rollout::RolloutError),
    #[error(transparent)]
    Train(#[from] learner::trainer::TrainError),
    #[error(transparent)]
    TrainRun(#[from] crate::train::TrainRunError),
    #[error(transparent)]
    Daemon(#[from] env_daemon::DaemonError),
    #[error(transparent)]
    Serial(#[from] env_daemon::serial::SerialError),
    #[error(transparent)]
    Transport(#[from] shm_schemas::transport::TransportError),
    #[error(transparent)]
    StallTimeout(#[from] shm_schemas::run::StallTimeoutError),
    #[error(transparent)]
    Token(#[from] shm_schemas::run::TokenError),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

impl From<String> for CommandError {
    fn from(why: String) -> CommandError {
        CommandError::Refused(why)
    }
}

impl From<&str> for CommandError {
    fn from(why: &str) -> CommandError {
        CommandError::Refused(why.to_string())
    }
}

/// An io error on `path` while doing `what` ("reading", "writing", ...).
pub fn io(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> CommandError {
    let path = path.to_path_buf();
    move |source| CommandError::Io { what, path, source }
}

/// `path`'s text does not parse: `why` says as what.
pub fn parse<E: std::error::Error + Send + Sync + 'static>(
    path: &Path,
    why: impl std::fmt::Display,
) -> impl FnOnce(E) -> CommandError {
    let path = path.to_path_buf();
    let why = why.to_string();
    move |e| CommandError::Parse {
        why: if why.is_empty() {
            why
        } else {
            format!("{why}: ")
        },
        path,
        source: Box::new(e),
    }
}

/// plotters' error drawing `path`.
pub fn draw<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> CommandError + '_ {
    move |e| CommandError::Draw {
        path: path.to_path_buf(),
        why: e.to_string(),
    }
}
