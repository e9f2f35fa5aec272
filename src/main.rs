//! `skyfleet`: the launcher and command line of the simulator-and-trainer.
//! Each subcommand lives in `commands/`; the modules beside it do the work.

#[macro_use]
mod error;
mod commands;
mod curve;
mod render;
mod reproduce;
mod rollout;
mod serial;
mod train;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "skyfleet",
    version,
    about = "Multi-agent fleet autonomy for advanced air mobility"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Play episodes in-process and print the evaluation metrics.
    Eval(commands::eval::EvalArgs),
    /// Print a preset's (or a file's) full config as TOML.
    ShowConfig(commands::WorldArgs),
    /// Measure the in-process world's decisions per second on one core.
    Bench(commands::bench::BenchArgs),
    /// Render the world at an active timestep of an episode as SVG or PNG.
    Snapshot(commands::snapshot::SnapshotArgs),
    /// Draw a recorded episode (or one played now): a frame (SVG, PNG), an
    /// animated GIF, or a sequence of frames.
    Render(commands::render::RenderArgs),
    /// Play episodes over shared memory: env-daemon and W agent processes
    /// (with --listen, on the hosts that join: docs/DISTRIBUTED.md).
    Rollout(commands::rollout::RolloutArgs),
    /// Play parts of a run whose listener is on another host (skyfleet-hosts).
    Actor(commands::hosts::HostsArgs),
    /// Play the shards of runs whose daemons are on other hosts
    /// (`rollout --remote-agent` there; skyfleet-hosts).
    AgentHost(commands::hosts::HostsArgs),
    /// Print the wire schema: version, layout hash and, for a world, every
    /// section's offset; or, with --python, the Python package's wire module.
    Schema(commands::schema::SchemaArgs),
    /// Write a network's seeded random initialisation as a weights file.
    InitWeights(commands::weights::InitWeightsArgs),
    /// Add the checksum trailer to a weights file an older skyfleet wrote
    /// (after checking that it loads into the network named).
    SealWeights(commands::weights::SealWeightsArgs),
    /// A digest of each weights file's parameters: equal digests, equal networks.
    WeightsDigest(commands::weights::DigestWeightsArgs),
    /// Train a network with PPO over shared memory: env-daemon, W agent
    /// processes and the learner.
    Train(commands::train::TrainArgs),
    /// Draw the training curves of one or more runs into one PNG (or SVG).
    Curves(commands::curves::CurvesArgs),
    /// Run the paper's experiments with the shipped models: DIR/report.md
    /// (Table I beside the paper's, Figs. 7, 8, 10, 11, 12), a PNG a figure
    /// and DIR/figures.json.
    Reproduce(commands::reproduce::ReproduceArgs),
}

/// burn's CPU backend allocates a buffer for nearly every tensor operation:
/// mimalloc serves those faster than glibc (see docs/PERFORMANCE.md).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Eval(args) => commands::eval::run(args),
        Command::ShowConfig(args) => {
            commands::load(&args.world).map(|cfg| print!("{}", cfg.to_toml()))
        }
        Command::Bench(args) => commands::bench::run(args),
        Command::Snapshot(args) => commands::snapshot::run(args),
        Command::Render(args) => commands::render::run(args),
        Command::Reproduce(args) => commands::reproduce::run(args),
        Command::Rollout(args) => commands::rollout::run(args),
        Command::Actor(args) => commands::hosts::actor(args),
        Command::AgentHost(args) => commands::hosts::agent_host(args),
        Command::Schema(args) => commands::schema::run(args),
        Command::InitWeights(args) => commands::weights::init(args),
        Command::SealWeights(args) => commands::weights::seal(args),
        Command::WeightsDigest(args) => commands::weights::digest(args),
        Command::Train(args) => commands::train::run(args),
        Command::Curves(args) => commands::curves::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("skyfleet: {e}");
            ExitCode::from(2)
        }
    }
}
