//! skyfleet-hosts: a run across hosts over Zenoh (docs/DISTRIBUTED.md).
//! `skyfleet rollout --listen` and `skyfleet actor` start it; it is the
//! one binary of skyfleet that links Zenoh.

mod actor;
mod error;
mod link;
mod listen;
mod secret;
mod wire;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "skyfleet-hosts",
    version,
    about = "skyfleet's runs across hosts, over Zenoh"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Share a rollout's episodes among the actor hosts that connect; print one report.
    Rollout(listen::ListenArgs),
    /// Play parts of a run whose listener is on another host.
    Actor(actor::ActorArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let (who, result): (&str, Result<(), Box<dyn std::error::Error>>) = match &cli.command {
        Command::Rollout(a) => ("skyfleet-hosts", listen::run(a).map_err(Into::into)),
        Command::Actor(a) => ("skyfleet-hosts actor", actor::run(a).map_err(Into::into)),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{who}: {e}");
            ExitCode::from(2)
        }
    }
}
