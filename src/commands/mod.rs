//! One module a subcommand: its arguments and what it does. What several
//! share (the world choice, a progress bar) is here.

use crate::error::CommandError;

pub mod bench;
pub mod curves;
pub mod eval;
pub mod hosts;
pub mod render;
pub mod reproduce;
pub mod rollout;
pub mod schema;
pub mod snapshot;
pub mod train;
pub mod weights;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use world::Config;
use world::cli::WorldChoice;

#[derive(Args)]
pub struct WorldArgs {
    #[command(flatten)]
    pub world: WorldChoice,
}

pub fn load(choice: &WorldChoice) -> Result<Config, CommandError> {
    Ok(choice.load()?)
}

pub fn progress_bar(len: u64, what: &str, hidden: bool) -> ProgressBar {
    if hidden {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:40}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(what.to_string());
    bar
}
