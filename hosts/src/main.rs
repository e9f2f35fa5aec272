//! skyfleet-hosts: a run across hosts over Zenoh (docs/DISTRIBUTED.md).
//! `skyfleet rollout --listen` and `skyfleet actor` start it; it is the
//! one binary of skyfleet that links Zenoh.

mod actor;
mod agent_host;
mod child;
mod error;
mod export;
mod link;
mod listen;
mod secret;
mod train_host;
mod train_listen;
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
    /// The learner's host of a training run over rollout hosts (`skyfleet
    /// train --listen` starts it): mirrors the hosts' worlds here for the learner.
    TrainListen(train_listen::TrainListenArgs),
    /// Play parts of a run whose listener is on another host.
    Actor(actor::ActorArgs),
    /// The daemon's side of a shard whose agent is on another host (the
    /// launcher starts it as the shard's agent: `skyfleet rollout --remote-agent`).
    ExportShard(export::ExportArgs),
    /// Serve shards of runs whose daemons are on other hosts: mirror each
    /// here and start the agent command after `--` against it.
    AgentHost(agent_host::AgentHostArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let (who, result): (&str, Result<(), Box<dyn std::error::Error>>) = match &cli.command {
        Command::Rollout(a) => ("skyfleet-hosts", listen::run(a).map_err(Into::into)),
        Command::TrainListen(a) => (
            "skyfleet-hosts train-listen",
            train_listen::run(a).map_err(Into::into),
        ),
        Command::Actor(a) => ("skyfleet-hosts actor", actor::run(a).map_err(Into::into)),
        Command::ExportShard(a) => (
            "skyfleet-hosts export-shard",
            export::run(a).map_err(Into::into),
        ),
        Command::AgentHost(a) => (
            "skyfleet-hosts agent-host",
            agent_host::run(a).map_err(Into::into),
        ),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{who}: {e}");
            ExitCode::from(2)
        }
    }
}
