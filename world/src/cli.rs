//! The world a command plays, as every binary's command line names it:
//! `--preset NAME` or `--config FILE` (flattened into each binary's
//! arguments, so the flags, their help and the loading are written once).

use crate::{Config, ConfigError};
use std::path::PathBuf;

#[derive(clap::Args, Clone, Debug)]
#[group(required = true, multiple = false)]
pub struct WorldChoice {
    /// A named preset: train-oneshot, table1-row1 ... table1-row6, low-yield.
    #[arg(long)]
    pub preset: Option<String>,
    /// A TOML config file (fields left out take SPEC's defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

impl WorldChoice {
    pub fn preset(name: &str) -> WorldChoice {
        WorldChoice {
            preset: Some(name.to_string()),
            config: None,
        }
    }

    pub fn file(path: PathBuf) -> WorldChoice {
        WorldChoice {
            preset: None,
            config: Some(path),
        }
    }

    /// The config chosen; an unknown preset or a bad file is refused.
    pub fn load(&self) -> Result<Config, ConfigError> {
        match (&self.preset, &self.config) {
            (Some(name), _) => Config::preset(name),
            (None, Some(path)) => Config::from_file(path),
            (None, None) => Err(ConfigError::Missing),
        }
    }

    /// The same choice as arguments for another binary (env-daemon).
    pub fn as_args(&self) -> Vec<String> {
        match (&self.preset, &self.config) {
            (Some(p), _) => vec!["--preset".into(), p.clone()],
            (_, Some(f)) => vec!["--config".into(), f.display().to_string()],
            (None, None) => unreachable!("clap requires --preset or --config"),
        }
    }
}
