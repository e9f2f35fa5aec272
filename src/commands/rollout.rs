//! `skyfleet rollout`: episodes over shared memory, env-daemon and W agents.

use super::{load, progress_bar};
use crate::error::CommandError;
use crate::rollout;
use clap::Args;
use policy::{NetArgs, PolicyName};
use std::path::PathBuf;
use world::cli::WorldChoice;

#[derive(Args)]
pub struct RolloutArgs {
    #[command(flatten)]
    pub world: WorldChoice,
    #[command(flatten)]
    pub net: NetArgs,
    /// Agent processes, one shard of the worlds each.
    #[arg(long, default_value_t = 1)]
    pub workers: u32,
    /// Worlds played at once (at least one per worker).
    #[arg(long, default_value_t = 4)]
    pub envs: u32,
    /// Daemon threads stepping the worlds.
    #[arg(long, default_value_t = 1)]
    pub threads: u32,
    /// What agent-worker runs (passed to --agent-cmd as SKYFLEET_POLICY).
    #[arg(long, value_enum, default_value = "greedy")]
    pub policy: PolicyName,
    #[arg(long, default_value_t = 20)]
    pub episodes: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Start this command for each worker slot instead of agent-worker;
    /// `--run-id R --shard S` are appended (and set as SKYFLEET_RUN_ID, SKYFLEET_SHARD).
    #[arg(long)]
    pub agent_cmd: Option<String>,
    /// Names the run's services (default: a fresh id).
    #[arg(long)]
    pub run_id: Option<String>,
    /// An observation unanswered this long gets the fallback action.
    #[arg(long, default_value_t = shm_schemas::run::ACTION_TIMEOUT_MS)]
    pub action_timeout_ms: u64,
    /// Spin instead of sleeping on events (benchmarks).
    #[arg(long)]
    pub busy_poll: bool,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Record every episode's decisions to this replay file (`skyfleet render --replay`).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// An agent that was sent observations and answers nothing for this
    /// long is named and the run stops (default: 10 s, at least four action timeouts).
    #[arg(long)]
    pub stall_timeout_ms: Option<u64>,
    /// Play the episodes FIRST..FIRST + --episodes of the run's series (a
    /// host's part of a rollout spread over hosts).
    #[arg(long, default_value_t = 0)]
    pub first_episode: u64,
    /// Write each ended episode's statistics to this file, a JSON line each.
    #[arg(long)]
    pub episode_log: Option<PathBuf>,
    /// Share the episodes among the hosts that connect here (a Zenoh
    /// endpoint, e.g. tcp/0.0.0.0:7447) with `skyfleet actor --connect`;
    /// played by skyfleet-hosts (docs/DISTRIBUTED.md).
    #[arg(long)]
    pub listen: Option<String>,
    /// Each shard's agent plays on the agent host at this Zenoh endpoint
    /// (`skyfleet agent-host` there), carried by skyfleet-hosts
    /// export-shard as the shard's agent here (docs/DISTRIBUTED.md).
    #[arg(long, conflicts_with_all = ["listen", "agent_cmd"], requires = "secret_file")]
    pub remote_agent: Option<String>,
    /// With --listen: the run's secret, made there if missing; each actor
    /// host is given a copy. With --remote-agent: a copy of the agent
    /// host's secret.
    #[arg(long)]
    pub secret_file: Option<PathBuf>,
    /// With --listen: episodes a part a host plays at a time (default: an
    /// eighth of the run).
    #[arg(long, requires = "listen")]
    pub part: Option<u64>,
}

pub fn run(args: &RolloutArgs) -> Result<(), CommandError> {
    // Refuse a bad config here, before any process starts.
    load(&args.world)?;
    if let Some(endpoint) = &args.listen {
        return super::hosts::listen(args, endpoint);
    }
    if args.secret_file.is_some() && args.remote_agent.is_none() {
        return Err(refused!(
            "--secret-file goes with --listen or --remote-agent"
        ));
    }
    let agent_cmd = match (&args.remote_agent, &args.secret_file) {
        (Some(endpoint), Some(secret)) => Some(super::hosts::export_cmd(endpoint, secret)?),
        _ => args.agent_cmd.clone(),
    };
    if let Some(ms) = args.stall_timeout_ms {
        shm_schemas::run::check_stall_timeout(ms, args.action_timeout_ms)?;
    }
    if agent_cmd.is_none() {
        // Refuse an unknown policy or a bad weights file before any process starts.
        args.net.controller(args.policy)?;
    }
    if let Some(path) = &args.record {
        world::replay::Replay::check_target(path)?;
    }
    let world_args = args.world.as_args();
    // A plugged-in agent is reported (and recorded) as what it is.
    let (policy, label) = match &agent_cmd {
        Some(_) => ("agent".to_string(), "agent".to_string()),
        None => (args.policy.name().to_string(), args.net.label(args.policy)),
    };
    let plan = rollout::Rollout {
        world_args,
        workers: args.workers,
        envs: args.envs,
        threads: args.threads,
        policy,
        label,
        episodes: args.episodes,
        seed: args.seed,
        agent_cmd,
        run_id: args.run_id.clone(),
        action_timeout_ms: args.action_timeout_ms,
        busy_poll: args.busy_poll,
        agent_args: args.net.as_args(),
        daemon_args: args
            .record
            .iter()
            .flat_map(|f| ["--record".to_string(), f.display().to_string()])
            .chain(
                args.stall_timeout_ms
                    .iter()
                    .flat_map(|ms| ["--stall-timeout-ms".to_string(), ms.to_string()]),
            )
            .chain(
                args.episode_log
                    .iter()
                    .flat_map(|f| ["--episode-log".to_string(), f.display().to_string()]),
            )
            .chain([
                "--first-episode".to_string(),
                args.first_episode.to_string(),
            ])
            .collect(),
    };
    let bar = progress_bar(args.episodes, "episodes", args.json);
    let result = rollout::run(&plan, &bar);
    bar.finish_and_clear();
    let result = result?;
    let rejected = serde_json::to_value(&result.rejected).expect("counts serialise");
    if args.json {
        let mut report = serde_json::to_value(&result.report).expect("a report serialises");
        let obj = report.as_object_mut().expect("a report is an object");
        obj.insert("workers".into(), args.workers.into());
        obj.insert("envs".into(), args.envs.into());
        obj.insert("rejected".into(), rejected);
        obj.insert("published".into(), result.published.into());
        obj.insert(
            "unbalanced_episodes".into(),
            result.unbalanced_episodes.into(),
        );
        println!("{report}");
    } else {
        if let Some(p) = &args.world.preset {
            println!("preset            {p}");
        }
        println!("workers           {} ({} worlds)", args.workers, args.envs);
        println!("{}", result.report);
        println!("rejected actions  {rejected}");
        println!(
            "books             {} observations published, {} episodes unbalanced",
            result.published, result.unbalanced_episodes
        );
    }
    Ok(())
}
