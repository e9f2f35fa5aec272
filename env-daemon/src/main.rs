//! env-daemon: the world side of a multi-process rollout. Usually started by
//! `skyfleet rollout`; its stdout carries `progress N` lines and one final
//! `result {json}` line, its stderr the log.

use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "env-daemon",
    version,
    about = "Advances AAM worlds and serves their observations over shared memory"
)]
struct Args {
    /// Names every service of the run.
    #[arg(long)]
    run_id: String,
    #[command(flatten)]
    world: world::cli::WorldChoice,
    /// Shards, one agent each.
    #[arg(long, default_value_t = 1)]
    workers: u32,
    /// Worlds played at once (world i belongs to shard i % workers).
    #[arg(long, default_value_t = 1)]
    envs: u32,
    /// Threads stepping the worlds (each owns whole shards).
    #[arg(long, default_value_t = 1)]
    threads: u32,
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The policy the agents run, for the report.
    #[arg(long, default_value = "agent")]
    policy_name: String,
    /// An observation not answered within this long gets the fallback action.
    #[arg(long, default_value_t = shm_schemas::run::ACTION_TIMEOUT_MS)]
    action_timeout_ms: u64,
    /// How long to wait for every agent's hello.
    #[arg(long, default_value_t = shm_schemas::run::HELLO_TIMEOUT_MS)]
    hello_timeout_ms: u64,
    /// An agent sent observations that answers nothing for this long is
    /// named and the run stops (default: 10 s, at least four action timeouts).
    #[arg(long)]
    stall_timeout_ms: Option<u64>,
    /// Spin instead of sleeping on events (benchmarks only).
    #[arg(long)]
    busy_poll: bool,
    /// After answers arrive, look for the next ones this many microseconds
    /// before sleeping on the actions event (at most 10,000).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=shm_schemas::run::MAX_SPIN_US))]
    spin_us: u64,
    /// A training run: decisions per synchronous PPO window. Episodes are
    /// then played until the learner publishes its last version.
    #[arg(long)]
    train_batch: Option<u64>,
    /// Training: write every world's state into DIR/vNNNNN/ at the close of
    /// each window after which the learner checkpoints.
    #[arg(long, requires = "train_batch")]
    checkpoint_dir: Option<PathBuf>,
    /// Training: the learner's checkpoint interval, in versions.
    #[arg(long, default_value_t = shm_schemas::training::DEFAULT_CHECKPOINT_EVERY)]
    checkpoint_every: u64,
    /// Training: continue from the checkpoint of this version in --checkpoint-dir.
    #[arg(long, requires = "checkpoint_dir")]
    resume_version: Option<u64>,
    /// One observation sample per shard and pass (every block of the pass,
    /// back to back) and the `outcomes` stream: for batched agents.
    #[arg(long, conflicts_with = "train_batch")]
    batched: bool,
    /// Training across hosts: step only the worlds A..B of the run's
    /// `--envs` (each host's daemon its own range; series and window shares
    /// stay the whole run's).
    #[arg(long, value_parser = parse_range, requires = "train_batch")]
    world_range: Option<(u32, u32)>,
    /// The index of the first episode played.
    #[arg(long, default_value_t = 0)]
    first_episode: u64,
    /// Writes each world's state to DIR/world-W.json before its
    /// observations go out (batched runs), for rendering.
    #[arg(long, requires = "batched")]
    snapshot_dir: Option<PathBuf>,
    /// Record every episode's decisions into this replay file.
    #[arg(long, conflicts_with = "train_batch")]
    record: Option<PathBuf>,
    /// Write each ended episode's statistics to this file, a JSON line
    /// each: a host's part of a rollout spread over hosts.
    #[arg(long, conflicts_with = "train_batch")]
    episode_log: Option<PathBuf>,
}

/// `A..B`, two world indices.
fn parse_range(s: &str) -> Result<(u32, u32), String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("`{s}` is not A..B"))?;
    let n = |x: &str| x.parse::<u32>().map_err(|e| format!("`{x}` in `{s}`: {e}"));
    Ok((n(a)?, n(b)?))
}

fn main() -> ExitCode {
    let a = Args::parse();
    let config = match a.world.load() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("env-daemon: {e}");
            return ExitCode::from(2);
        }
    };
    let mut plan = match env_daemon::RunPlan::new(config, &a.run_id, a.workers, a.envs) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("env-daemon: {e}");
            return ExitCode::from(2);
        }
    };
    if let Some((first, end)) = a.world_range {
        plan = match plan.with_world_range(first, end) {
            Ok(p) => p,
            Err(e) => {
                eprintln!("env-daemon: {e}");
                return ExitCode::from(2);
            }
        };
    }
    plan.threads = a.threads.max(1);
    plan.episodes = a.episodes;
    plan.seed = a.seed;
    plan.policy_name = a.policy_name.clone();
    plan.action_timeout = Duration::from_millis(a.action_timeout_ms);
    plan.hello_timeout = Duration::from_millis(a.hello_timeout_ms);
    plan.stall_timeout = match a.stall_timeout_ms {
        Some(ms) => {
            if let Err(e) = shm_schemas::run::check_stall_timeout(ms, a.action_timeout_ms) {
                eprintln!("env-daemon: {e}");
                return ExitCode::from(2);
            }
            Duration::from_millis(ms)
        }
        None => env_daemon::RunPlan::default_stall_timeout(plan.action_timeout),
    };
    // From the environment, not the command line, where any user's `ps` sees it.
    plan.token = shm_schemas::run::run_token_from_env();
    plan.busy_poll = a.busy_poll;
    plan.spin = Duration::from_micros(a.spin_us);
    if a.batched {
        plan.mode = env_daemon::Mode::Batched;
    }
    if a.batched && plan.threads < plan.shards {
        // A thread of a batched run owning two shards waits on both while
        // its agent, answering one, waits for the other: refused, not hung.
        eprintln!(
            "env-daemon: --threads = {} with --batched is out of range: allowed {} (one thread a shard)",
            plan.threads, plan.shards
        );
        return ExitCode::from(2);
    }
    plan.first_episode = a.first_episode;
    plan.snapshot_dir = a.snapshot_dir.clone();
    if let Some(path) = &a.record {
        // Refused now, not after the whole run.
        if let Err(e) = world::replay::Replay::check_target(path) {
            eprintln!("env-daemon: --record: {e}");
            return ExitCode::from(2);
        }
    }
    plan.record = a.record.clone();
    plan.episode_log = a.episode_log.clone();
    if let Some(batch) = a.train_batch {
        if batch == 0 {
            eprintln!("env-daemon: --train-batch = 0 is out of range: allowed 1..");
            return ExitCode::from(2);
        }
        plan.mode = env_daemon::Mode::Training { batch };
        plan.episodes = u64::MAX;
    }
    if let Some(dir) = &a.checkpoint_dir {
        plan.checkpoint = Some(env_daemon::checkpoint::CheckpointPlan {
            dir: dir.clone(),
            every: a.checkpoint_every,
        });
        if let Some(v) = a.resume_version {
            let range = plan.world_range.clone();
            match env_daemon::checkpoint::load_range(dir, v, range, plan.worlds, &plan.config) {
                Ok(r) => plan.resume = Some(r),
                Err(e) => {
                    eprintln!("env-daemon: {e}");
                    return ExitCode::from(2);
                }
            }
        }
    }
    let result = env_daemon::run(&plan, |done| println!("progress {done}"));
    match result {
        Ok(r) => {
            println!(
                "result {}",
                serde_json::to_string(&r).expect("a result serialises")
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("env-daemon: {e}");
            ExitCode::from(1)
        }
    }
}
