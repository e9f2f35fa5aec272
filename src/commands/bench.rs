//! `skyfleet bench`: the in-process world's decisions per second, and with
//! `--rollout` the same over shared memory beside it.

use super::{load, progress_bar};
use crate::error::CommandError;
use crate::rollout;
use clap::Args;
use indicatif::ProgressBar;
use policy::{NetArgs, PolicyName};
use world::cli::WorldChoice;

#[derive(Args)]
pub struct BenchArgs {
    #[command(flatten)]
    pub world: WorldChoice,
    #[command(flatten)]
    pub net: NetArgs,
    #[arg(long, value_enum, default_value = "random")]
    pub policy: PolicyName,
    /// How long to measure.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Also measure multi-process rollouts (random agents) for W = 1, 2, 4 and
    /// several world counts, beside the in-process rate, plus the round-trip
    /// latency of a single world.
    #[arg(long)]
    pub rollout: bool,
    /// Episodes per rollout measurement.
    #[arg(long, default_value_t = 4000)]
    pub rollout_episodes: u64,
}

/// Plays whole episodes until `seconds` have passed; one core.
pub fn run(args: &BenchArgs) -> Result<(), CommandError> {
    let cfg = load(&args.world)?;
    let mut controller = args.net.controller(args.policy)?;
    let mut runner = world::Runner::new(&cfg, args.seed);
    let bar = progress_bar((args.seconds * 10.0) as u64, "bench", args.json);
    let start = std::time::Instant::now();
    let (mut episodes, mut decisions) = (0u64, 0u64);
    while start.elapsed().as_secs_f64() < args.seconds {
        decisions += runner.play(&mut controller, episodes).decisions;
        episodes += 1;
        bar.set_position((start.elapsed().as_secs_f64() * 10.0) as u64);
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let rate = decisions as f64 / secs;
    let mut out = serde_json::json!({
        "bench": "world-in-process", "policy": args.policy.name(), "episodes": episodes,
        "decisions": decisions, "seconds": secs, "decisions_per_s": rate,
    });
    if !args.json {
        println!(
            "world in-process, policy {}: {decisions} decisions in {episodes} episodes, {secs:.2} s: {rate:.0} decisions/s",
            args.policy
        );
    }
    if args.rollout {
        out["rollouts"] = bench_rollouts(args, rate)?;
    }
    if args.json {
        println!("{out}");
    }
    Ok(())
}

/// End-to-end rollouts with random agents beside the in-process `base` rate.
fn bench_rollouts(args: &BenchArgs, base: f64) -> Result<serde_json::Value, CommandError> {
    let world_args = args.world.as_args();
    // A single world first: its time per round trip is the latency.
    // (workers, worlds, daemon threads, episodes)
    let e = args.rollout_episodes;
    let plans = [
        (1u32, 1u32, 1u32, (e / 8).max(1)),
        (1, 32, 1, e),
        (1, 256, 1, e),
        (2, 64, 2, e),
        (2, 256, 2, e),
        (4, 128, 2, e),
        (4, 512, 2, e),
    ];
    if !args.json {
        println!(
            "{:>3} {:>5} {:>7} {:>14} {:>22} {:>16}",
            "W", "envs", "threads", "decisions/s", "ratio to in-process", "round trip (us)"
        );
    }
    let mut rows = Vec::new();
    for (workers, envs, threads, episodes) in plans {
        let r = rollout::Rollout {
            world_args: world_args.clone(),
            workers,
            envs,
            threads,
            policy: "random".into(),
            label: "random".into(),
            episodes,
            seed: args.seed,
            agent_cmd: None,
            run_id: None,
            action_timeout_ms: 10_000,
            busy_poll: false,
            agent_args: vec![],
            daemon_args: vec![],
        };
        let result = rollout::run(&r, &ProgressBar::hidden())?;
        let rate = result.report.decisions_per_s;
        let trips = result.round_trips as f64;
        let secs = result.seconds;
        // Each world waits for its own round trips, all worlds at once.
        let latency_us = if trips > 0.0 {
            1e6 * secs * envs as f64 / trips
        } else {
            0.0
        };
        if !args.json {
            println!(
                "{workers:>3} {envs:>5} {threads:>7} {rate:>14.0} {:>22.2} {latency_us:>16.1}",
                rate / base
            );
        }
        rows.push(serde_json::json!({
            "workers": workers, "envs": envs, "threads": threads, "decisions_per_s": rate,
            "ratio_to_in_process": rate / base, "round_trip_us": latency_us,
        }));
    }
    Ok(serde_json::Value::Array(rows))
}
