//! `skyfleet eval`: episodes played in-process, their metrics printed.

use super::{load, progress_bar};
use crate::error::CommandError;
use clap::Args;
use policy::{NetArgs, PolicyName};
use std::path::PathBuf;
use world::cli::WorldChoice;

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub world: WorldChoice,
    #[command(flatten)]
    pub net: NetArgs,
    #[arg(long, value_enum, default_value = "greedy")]
    pub policy: PolicyName,
    #[arg(long, default_value_t = 20)]
    pub episodes: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Record every episode's decisions to this replay file (`skyfleet render --replay`).
    #[arg(long)]
    pub record: Option<PathBuf>,
}

pub fn run(args: &EvalArgs) -> Result<(), CommandError> {
    let cfg = load(&args.world)?;
    let bar = progress_bar(args.episodes, "episodes", args.json);
    let mut controller = args.net.controller(args.policy)?;
    let label = args.net.label(args.policy);
    if let Some(path) = &args.record {
        world::replay::Replay::check_target(path)?;
    }
    let mut replay = args
        .record
        .as_ref()
        .map(|_| world::replay::Replay::new(&cfg, args.seed, &label));
    let report = world::evaluate_recording(
        &cfg,
        &mut controller,
        &label,
        args.episodes,
        args.seed,
        replay.as_mut(),
        |n| bar.set_position(n),
    );
    bar.finish_and_clear();
    if let (Some(path), Some(replay)) = (&args.record, &replay) {
        replay.write(path)?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        if let Some(p) = &args.world.preset {
            println!("preset            {p}");
        }
        println!("{report}");
    }
    Ok(())
}
