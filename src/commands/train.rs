//! `skyfleet train`: PPO over shared memory, then the curve and a summary.

use super::{load, progress_bar};
use crate::error::CommandError;
use crate::{curve, train};
use clap::Args;
use std::path::PathBuf;
use world::cli::WorldChoice;

#[derive(Args)]
pub struct TrainArgs {
    /// The training world: a named preset.
    #[arg(long, default_value = "train-oneshot", conflicts_with = "world")]
    pub preset: String,
    /// The training world: a TOML world config file instead of a preset.
    #[arg(long)]
    pub world: Option<PathBuf>,
    /// The network to train.
    #[arg(long, value_enum, default_value = "hetgat-encdec-masked")]
    pub policy: policy::Architecture,
    /// Train until this many decisions were used (SPEC: 300,000).
    #[arg(long, default_value_t = learner::SPEC_DECISIONS)]
    pub decisions: u64,
    /// Agent processes, one shard of the worlds each.
    #[arg(long, default_value_t = 1)]
    pub workers: u32,
    /// Worlds played at once.
    #[arg(long, default_value_t = 16)]
    pub envs: u32,
    /// Where the learner's update runs: cpu | wgpu (agents stay on the CPU).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Seeds the episodes and the minibatch shuffles.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seeds the network's initialisation.
    #[arg(long, default_value_t = 0)]
    pub init_seed: u64,
    /// Start from this weights file instead of the seeded initialisation:
    /// a curriculum's later stage (fine-tuning a trained network on another
    /// world). Its parameters must fit --policy's network.
    #[arg(long, conflicts_with = "init_seed")]
    pub init_weights: Option<PathBuf>,
    /// The training config (TOML; see `skyfleet train-config`); SPEC's settings where left out.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where metrics, the curve, checkpoints and weights go.
    #[arg(long, default_value = "runs/train")]
    pub out: PathBuf,
    /// Continue the interrupted run in --out from its last checkpoint (the
    /// same settings; its result equals an uninterrupted run's).
    #[arg(long)]
    pub resume: bool,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// World, policy and learner in this one process: no shared memory, no
    /// child process (to step through an iteration in a debugger); the same
    /// windows, metrics rows and final weights as the default run.
    #[arg(long)]
    pub serial: bool,
    /// An agent that was sent observations and answers nothing, or the
    /// learner stopped (SIGSTOP), for this long is named and the run stops.
    #[arg(long, default_value_t = shm_schemas::run::STALL_TIMEOUT_MS)]
    pub stall_timeout_ms: u64,
    /// Train over rollout hosts: listen on this Zenoh endpoint (such as
    /// tcp/0.0.0.0:7447); each rollout host runs `skyfleet actor --connect
    /// ENDPOINT --envs N --workers W` and takes the next N of --envs
    /// worlds. This host runs only the learner (docs/DISTRIBUTED.md).
    #[arg(long, conflicts_with = "serial")]
    pub listen: Option<String>,
    /// The run's secret for --listen (made here, mode 0600, if missing; a
    /// copy goes to each rollout host).
    #[arg(long, requires = "listen", default_value = "skyfleet-run.secret")]
    pub secret_file: PathBuf,
    /// The learner showing no sign of life (it prints one at least once a
    /// second while it works) for this long is hung: the run stops, its
    /// last checkpoint kept.
    #[arg(long, default_value_t = 300)]
    pub learner_timeout_s: u64,
}

pub fn run(args: &TrainArgs) -> Result<(), CommandError> {
    let (plan, config) = plan(args)?;
    let bar = progress_bar(args.decisions, "decisions", args.json);
    let result = if args.serial {
        crate::serial::run(&plan, |p| train::show(&bar, p))
    } else {
        train::run(&plan, |p| train::show(&bar, p))
    };
    bar.finish_and_clear();
    let result = result?;
    let rows = curve::read_metrics(&args.out.join("metrics.jsonl"))?;
    let runs = [(args.policy.name().to_string(), rows)];
    curve::draw(&runs, &args.out.join("curve.svg"))?;
    curve::draw(&runs, &args.out.join("curve.png"))?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string(&result).expect("a result serialises")
        );
    } else {
        summary(args, &config, &result);
    }
    Ok(())
}

/// Every flag checked, and the run's folder made ready (fresh, or the
/// interrupted run's checked for `--resume`) before anything starts.
fn plan(args: &TrainArgs) -> Result<(train::Training, learner::TrainConfig), CommandError> {
    // --world, not --config: that flag names the training config here.
    let world = match &args.world {
        Some(f) => WorldChoice::file(f.clone()),
        None => WorldChoice::preset(&args.preset),
    };
    let world_cfg = load(&world)?;
    let world_args = world.as_args();
    let config = match &args.config {
        Some(p) => learner::TrainConfig::from_file(p)?,
        None => learner::TrainConfig::default(),
    };
    check(args)?;
    // A file that does not fit the network, or a damaged one, is refused
    // before anything starts.
    let init_weights = match &args.init_weights {
        Some(path) => Some(train::InitWeights::check(args.policy, path)?),
        None => None,
    };
    let launch = train::Launch {
        policy: args.policy.name().to_string(),
        world_args: world_args.clone(),
        envs: args.envs,
        seed: args.seed,
        init_seed: args.init_seed,
        init_weights,
    };
    let resume = if args.resume {
        // The learner checks these too, but only once every process runs.
        train::same_files(
            &args.out,
            &[
                ("--config", "train-config.toml", config.to_toml()),
                ("--preset/--world", "world.toml", world_cfg.to_toml()),
            ],
        )?;
        Some(train::resume_point(&args.out, &launch)?)
    } else {
        if let Some(w) = &launch.init_weights {
            w.outside(&args.out)?;
        }
        train::fresh_out(&args.out, &launch)?;
        None
    };
    let plan = train::Training {
        world_args,
        world: world_cfg,
        arch: args.policy,
        resume,
        checkpoint_every: config.checkpoint_every,
        policy: args.policy.name().to_string(),
        decisions: args.decisions,
        batch: config.batch_decisions,
        workers: args.workers,
        envs: args.envs,
        device: args.device.clone(),
        seed: args.seed,
        init_seed: args.init_seed,
        init_weights: args.init_weights.clone(),
        out: args.out.clone(),
        train_config: args.config.clone(),
        stall_timeout: std::time::Duration::from_millis(args.stall_timeout_ms),
        learner_timeout: std::time::Duration::from_secs(args.learner_timeout_s),
        listen: args
            .listen
            .clone()
            .map(|endpoint| (endpoint, args.secret_file.clone())),
    };
    Ok((plan, config))
}

/// The flags' ranges, each refused by name.
fn check(args: &TrainArgs) -> Result<(), CommandError> {
    use shm_schemas::run::{MAX_SHARDS, MAX_WORLDS};
    policy::device(&args.device)?;
    shm_schemas::run::check_stall_timeout(
        args.stall_timeout_ms,
        shm_schemas::run::ACTION_TIMEOUT_MS,
    )?;
    if !(1..=86_400).contains(&args.learner_timeout_s) {
        return Err(CommandError::OutOfRange {
            flag: "--learner-timeout-s",
            value: args.learner_timeout_s,
            allowed: "1..=86400".into(),
        });
    }
    if !(1..=MAX_SHARDS).contains(&args.workers) {
        return Err(CommandError::OutOfRange {
            flag: "--workers",
            value: args.workers.into(),
            allowed: format!("1..={MAX_SHARDS}"),
        });
    }
    if !(args.workers..=MAX_WORLDS).contains(&args.envs) {
        return Err(CommandError::OutOfRange {
            flag: "--envs",
            value: args.envs.into(),
            allowed: format!(
                "{}..={MAX_WORLDS} (at least one world per worker)",
                args.workers
            ),
        });
    }
    if args.decisions == 0 {
        return Err(CommandError::OutOfRange {
            flag: "--decisions",
            value: 0,
            allowed: "1..".into(),
        });
    }
    Ok(())
}

/// What a person reads at the end of a run.
fn summary(args: &TrainArgs, config: &learner::TrainConfig, result: &learner::report::Outcome) {
    println!("policy             {}", args.policy);
    println!(
        "decisions          {} in {} updates",
        result.decisions, result.updates
    );
    println!("episodes           {}", result.episodes);
    println!(
        "wall               {:.1} s ({:.0} decisions/s, {:.2} updates/s)",
        result.wall_s, result.decisions_per_s, result.updates_per_s
    );
    println!(
        "time               collect {:.0} %, update {:.0} %, publish {:.0} %",
        100.0 * result.collect_share,
        100.0 * result.update_share,
        100.0 * result.publish_share
    );
    println!(
        "samples            published {} = used {} + dropped {}",
        result.published,
        result.used,
        serde_json::to_string(&result.dropped).expect("counts serialise")
    );
    if let Some(v) = result.resumed_from_version {
        println!(
            "resumed            from the checkpoint of version {v}; the {} decisions after it were played again",
            result.decisions_redone
        );
    }
    // Only what this run evaluated and wrote (eval_every = 0 writes no best).
    let best = result.best_eval_fleet_reward;
    let evaluation = best.map_or("no evaluation (eval_every = 0)".to_string(), |b| {
        format!("best evaluation {b:.1}")
    });
    println!(
        "last window reward {:.1}; {evaluation}",
        result.last_fleet_reward
    );
    let checkpoints = if config.checkpoint_every > 0 {
        ", checkpoints/"
    } else {
        ""
    };
    println!(
        "wrote              {} (metrics.csv, metrics.jsonl, curve.png, curve.svg, final.bpk{}{checkpoints})",
        args.out.display(),
        if best.is_some() { ", best.bpk" } else { "" }
    );
    println!(
        "evaluate with      skyfleet eval --preset {} --policy {} --weights {}",
        args.world
            .as_ref()
            .map_or(args.preset.clone(), |_| "NAME".into()),
        args.policy,
        args.out.join("final.bpk").display()
    );
}
