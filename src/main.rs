//! `skyfleet`: the launcher and command line of the simulator-and-trainer.

mod curve;
mod render;
mod reproduce;
mod rollout;
mod train;

use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use policy::PolicyName;
use std::path::PathBuf;
use std::process::ExitCode;
use world::Config;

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
    Eval(EvalArgs),
    /// Print a preset's (or a file's) full config as TOML.
    ShowConfig(WorldArgs),
    /// Measure the in-process world's decisions per second on one core.
    Bench(BenchArgs),
    /// Render the world at an active timestep of an episode as SVG or PNG.
    Snapshot(SnapshotArgs),
    /// Draw a recorded episode (or one played now): a frame (SVG, PNG), an
    /// animated GIF, or a sequence of frames.
    Render(RenderArgs),
    /// Play episodes over shared memory: env-daemon and W agent processes.
    Rollout(RolloutArgs),
    /// Print the wire schema: version, layout hash and, for a world, every section's offset.
    Schema(WorldArgs),
    /// Write a network's seeded random initialisation as a weights file.
    InitWeights(InitWeightsArgs),
    /// Add the checksum trailer to a weights file an older skyfleet wrote
    /// (after checking that it loads into the network named).
    SealWeights(SealWeightsArgs),
    /// Train a network with PPO over shared memory: env-daemon, W agent
    /// processes and the learner.
    Train(TrainArgs),
    /// Draw the training curves of one or more runs into one PNG (or SVG).
    Curves(CurvesArgs),
    /// Run the paper's experiments with the shipped models: DIR/report.md
    /// (Table I beside the paper's, Figs. 7, 8, 10, 11, 12), a PNG a figure
    /// and DIR/figures.json.
    Reproduce(ReproduceArgs),
}

#[derive(Args)]
struct ReproduceArgs {
    #[arg(long)]
    out: PathBuf,
    /// Small budgets (one episode a point, short episodes, fewer sweep
    /// points): tests the pipeline in minutes; not the paper's figures.
    #[arg(long)]
    quick: bool,
    /// Where the shipped models are.
    #[arg(long, default_value = "models")]
    models: PathBuf,
    /// Evaluations run at once (default: one a core).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Args)]
struct TrainArgs {
    /// The training world: a named preset.
    #[arg(long, default_value = "train-oneshot", conflicts_with = "world")]
    preset: String,
    /// The training world: a TOML world config file instead of a preset.
    #[arg(long)]
    world: Option<PathBuf>,
    /// The network to train.
    #[arg(long, value_enum, default_value = "hetgat-encdec-masked")]
    policy: policy::Architecture,
    /// Train until this many decisions were used (SPEC: 300,000).
    #[arg(long, default_value_t = 300_000)]
    decisions: u64,
    /// Agent processes, one shard of the worlds each.
    #[arg(long, default_value_t = 1)]
    workers: u32,
    /// Worlds played at once.
    #[arg(long, default_value_t = 16)]
    envs: u32,
    /// Where the learner's update runs: cpu | wgpu (agents stay on the CPU).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Seeds the episodes and the minibatch shuffles.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seeds the network's initialisation.
    #[arg(long, default_value_t = 0)]
    init_seed: u64,
    /// The training config (TOML; see `skyfleet train-config`); SPEC's settings where left out.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where metrics, the curve, checkpoints and weights go.
    #[arg(long, default_value = "runs/train")]
    out: PathBuf,
    /// Continue the interrupted run in --out from its last checkpoint (the
    /// same settings; its result equals an uninterrupted run's).
    #[arg(long)]
    resume: bool,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct CurvesArgs {
    /// NAME=DIR pairs: each DIR holds a run's metrics.jsonl.
    #[arg(required = true)]
    runs: Vec<String>,
    /// The chart: PNG for a .png name, SVG otherwise.
    #[arg(long, default_value = "curves.png")]
    out: PathBuf,
}

#[derive(Args)]
struct InitWeightsArgs {
    /// The network.
    #[arg(long, value_enum)]
    policy: policy::Architecture,
    #[arg(long, default_value_t = 0)]
    init_seed: u64,
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct SealWeightsArgs {
    /// The network the file holds.
    #[arg(long, value_enum)]
    policy: policy::Architecture,
    /// The file, sealed in place.
    file: PathBuf,
}

#[derive(Args)]
struct RolloutArgs {
    #[command(flatten)]
    world: WorldChoice,
    #[command(flatten)]
    net: NetArgs,
    /// Agent processes, one shard of the worlds each.
    #[arg(long, default_value_t = 1)]
    workers: u32,
    /// Worlds played at once (at least one per worker).
    #[arg(long, default_value_t = 4)]
    envs: u32,
    /// Daemon threads stepping the worlds.
    #[arg(long, default_value_t = 1)]
    threads: u32,
    /// What agent-worker runs (passed to --agent-cmd as SKYFLEET_POLICY).
    #[arg(long, value_enum, default_value = "greedy")]
    policy: PolicyName,
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Start this command for each worker slot instead of agent-worker;
    /// `--run-id R --shard S` are appended (and set as SKYFLEET_RUN_ID, SKYFLEET_SHARD).
    #[arg(long)]
    agent_cmd: Option<String>,
    /// Names the run's services (default: a fresh id).
    #[arg(long)]
    run_id: Option<String>,
    /// An observation unanswered this long gets the fallback action.
    #[arg(long, default_value_t = shm_schemas::run::ACTION_TIMEOUT_MS)]
    action_timeout_ms: u64,
    /// Spin instead of sleeping on events (benchmarks).
    #[arg(long)]
    busy_poll: bool,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Record every episode's decisions to this replay file (`skyfleet render --replay`).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Test hook: extra arguments for each agent-worker.
    #[arg(long, hide = true, allow_hyphen_values = true)]
    agent_arg: Vec<String>,
    /// Test hook: extra arguments for env-daemon.
    #[arg(long, hide = true, allow_hyphen_values = true)]
    daemon_arg: Vec<String>,
}

#[derive(Args)]
struct SnapshotArgs {
    #[command(flatten)]
    world: WorldChoice,
    /// Who plays up to the snapshot.
    #[arg(long, value_enum, default_value = "greedy")]
    policy: PolicyName,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 0)]
    episode: u64,
    /// The first active timestep at or after this dt is drawn.
    #[arg(long, default_value_t = 0)]
    time: u32,
    /// Draw this saved world state (`env-daemon --snapshot-dir`'s
    /// world-W.json) instead of playing up to --time.
    #[arg(long, conflicts_with_all = ["episode", "time"])]
    state: Option<PathBuf>,
    #[arg(long, default_value = "world.svg")]
    out: PathBuf,
}

#[derive(Args)]
struct BenchArgs {
    #[command(flatten)]
    world: WorldChoice,
    #[command(flatten)]
    net: NetArgs,
    #[arg(long, value_enum, default_value = "random")]
    policy: PolicyName,
    /// How long to measure.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Also measure multi-process rollouts (random agents) for W = 1, 2, 4 and
    /// several world counts, beside the in-process rate, plus the round-trip
    /// latency of a single world.
    #[arg(long)]
    rollout: bool,
    /// Episodes per rollout measurement.
    #[arg(long, default_value_t = 4000)]
    rollout_episodes: u64,
}

#[derive(Args)]
#[group(required = true, multiple = false)]
struct WorldChoice {
    /// A named preset: train-oneshot, table1-row1 ... table1-row6, low-yield.
    #[arg(long)]
    preset: Option<String>,
    /// A TOML config file (fields left out take SPEC's defaults).
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Args)]
struct WorldArgs {
    #[command(flatten)]
    world: WorldChoice,
}

/// How a network policy is made.
#[derive(Args, Clone)]
struct NetArgs {
    /// Weights for a network policy (burn's record file); without, a seeded random initialisation.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Where a network runs: cpu (burn's flex backend) | wgpu.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Seed of a network's random initialisation.
    #[arg(long, default_value_t = 0)]
    init_seed: u64,
}

impl NetArgs {
    /// The controller for `name`: ODLA, a baseline, or a network.
    fn controller(&self, name: PolicyName) -> Result<world::Controller, String> {
        name.controller(self.weights.as_deref(), &self.device, self.init_seed)
    }
}

#[derive(Args)]
struct EvalArgs {
    #[command(flatten)]
    world: WorldChoice,
    #[command(flatten)]
    net: NetArgs,
    #[arg(long, value_enum, default_value = "greedy")]
    policy: PolicyName,
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Record every episode's decisions to this replay file (`skyfleet render --replay`).
    #[arg(long)]
    record: Option<PathBuf>,
}

#[derive(Args)]
struct RenderArgs {
    /// A replay file (`eval --record`, `rollout --record`); the world, seed
    /// and policy are the recorded ones.
    #[arg(long, conflicts_with_all = ["preset", "config", "policy", "seed", "weights", "init_seed", "device"])]
    replay: Option<PathBuf>,
    /// Otherwise an episode is played now: a preset ...
    #[arg(long, conflicts_with = "config")]
    preset: Option<String>,
    /// ... or a TOML world config.
    #[arg(long)]
    config: Option<PathBuf>,
    #[command(flatten)]
    net: NetArgs,
    #[arg(long, value_enum)]
    policy: Option<PolicyName>,
    #[arg(long)]
    seed: Option<u64>,
    /// The episode (of the replay, or to play).
    #[arg(long, default_value_t = 0)]
    episode: u64,
    /// Draw one frame: the first active timestep at or after this dt
    /// (`--out` .svg or .png). Without it, the whole episode.
    #[arg(long)]
    time: Option<u32>,
    /// A frame every this many active timesteps (the last is always drawn).
    #[arg(long, default_value_t = 1, conflicts_with = "time")]
    every: usize,
    /// The file: .svg or .png (with --time), .gif (the episode, animated).
    #[arg(long, required_unless_present = "frames")]
    out: Option<PathBuf>,
    /// The episode as numbered frames in this directory, instead of --out.
    #[arg(long, conflicts_with_all = ["out", "time"])]
    frames: Option<PathBuf>,
    /// The frames' format with --frames: svg | png (default png).
    #[arg(long)]
    format: Option<String>,
    /// Print what was drawn as one JSON object.
    #[arg(long)]
    json: bool,
}

impl WorldChoice {
    /// The same choice as arguments for env-daemon.
    fn as_args(&self) -> Vec<String> {
        match (&self.preset, &self.config) {
            (Some(p), _) => vec!["--preset".into(), p.clone()],
            (_, Some(f)) => vec!["--config".into(), f.display().to_string()],
            (None, None) => unreachable!("clap requires one"),
        }
    }
}

fn load(choice: &WorldChoice) -> Result<Config, String> {
    match (&choice.preset, &choice.config) {
        (Some(name), _) => Config::preset(name).map_err(|e| e.to_string()),
        (None, Some(path)) => Config::from_file(path).map_err(|e| e.to_string()),
        (None, None) => Err("give --preset NAME or --config FILE".into()),
    }
}

fn progress_bar(len: u64, what: &str, hidden: bool) -> ProgressBar {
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

fn eval(args: &EvalArgs) -> Result<(), String> {
    let cfg = load(&args.world)?;
    let bar = progress_bar(args.episodes, "episodes", args.json);
    let mut controller = args.net.controller(args.policy)?;
    if let Some(path) = &args.record {
        world::replay::Replay::check_target(path)?;
    }
    let mut replay = args
        .record
        .as_ref()
        .map(|_| world::replay::Replay::new(&cfg, args.seed, args.policy.name()));
    let report = world::evaluate_recording(
        &cfg,
        &mut controller,
        args.policy.name(),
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
        println!(
            "{}",
            serde_json::to_string(&report).map_err(|e| e.to_string())?
        );
    } else {
        if let Some(p) = &args.world.preset {
            println!("preset            {p}");
        }
        println!("{report}");
    }
    Ok(())
}

/// Plays whole episodes until `seconds` have passed; one core.
fn bench(args: &BenchArgs) -> Result<(), String> {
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
fn bench_rollouts(args: &BenchArgs, base: f64) -> Result<serde_json::Value, String> {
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

/// The replay to draw: the file, or one episode played now and kept in memory.
fn replay_for(args: &RenderArgs) -> Result<world::replay::Replay, String> {
    if let Some(path) = &args.replay {
        return world::replay::Replay::read(path);
    }
    let choice = WorldChoice {
        preset: args.preset.clone(),
        config: args.config.clone(),
    };
    if choice.preset.is_none() && choice.config.is_none() {
        return Err("render needs --replay FILE, or --preset / --config to play an episode".into());
    }
    let cfg = load(&choice)?;
    let policy = args.policy.unwrap_or(PolicyName::Greedy);
    let seed = args.seed.unwrap_or(0);
    let mut controller = args.net.controller(policy)?;
    let mut replay = world::replay::Replay::new(&cfg, seed, policy.name());
    let mut runner = world::Runner::new(&cfg, seed);
    runner.recorder = Some(Default::default());
    runner.play(&mut controller, args.episode);
    replay.episodes = runner.recorder.take().expect("recording").done;
    Ok(replay)
}

fn render_cmd(args: &RenderArgs) -> Result<(), String> {
    if args.format.is_some() && args.frames.is_none() {
        return Err(
            "--format names the format of --frames DIR; --out takes it from its extension".into(),
        );
    }
    let replay = replay_for(args)?;
    // Played through once first: a replay that diverges draws nothing.
    replay.play(args.episode, |_| Ok(()))?;
    let who = replay.policy.clone();
    let steps = replay
        .episode(args.episode)
        .map_err(|e| e.to_string())?
        .steps
        .len();
    let (written, drawn, frames) = if let Some(t) = args.time {
        let out = args.out.as_ref().expect("clap requires --out with --time");
        let mut drawn = None;
        replay.play(args.episode, |w| {
            if drawn.is_none() && (w.time() >= t || w.is_done()) {
                drawn = Some(render::frame(w, &render::caption(w, &who), out)?);
            }
            Ok(())
        })?;
        (out.clone(), drawn, 1)
    } else {
        let every = args.every.max(1);
        let total = (steps + 1).div_ceil(every) + usize::from(steps % every != 0);
        let bar = progress_bar(total as u64, "frames", args.json);
        let tick = || bar.inc(1);
        let (out, n) = match (&args.frames, &args.out) {
            (Some(dir), _) => (
                dir,
                render::write_frames(
                    &replay,
                    args.episode,
                    every,
                    dir,
                    args.format.as_deref().unwrap_or("png"),
                    tick,
                )?,
            ),
            (None, Some(out)) if render::extension(out) == "gif" => (
                out,
                render::animate_gif(&replay, args.episode, every, out, tick)?,
            ),
            (None, Some(out)) => {
                return Err(format!(
                    "{}: a whole episode is drawn as .gif or with --frames DIR; one frame needs --time",
                    out.display()
                ));
            }
            (None, None) => unreachable!("clap requires --out or --frames"),
        };
        bar.finish_and_clear();
        (out.clone(), None, n)
    };
    if args.json {
        let v = serde_json::json!({
            "out": written, "episode": args.episode, "frames": frames,
            "steps": steps, "drawn": drawn,
        });
        println!("{v}");
    } else {
        println!(
            "wrote {} ({frames} frame{})",
            written.display(),
            if frames == 1 { "" } else { "s" }
        );
    }
    Ok(())
}

fn reproduce_cmd(args: &ReproduceArgs) -> Result<(), String> {
    let bar = progress_bar(0, "evaluations", false);
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let report = reproduce::run(
        &reproduce::Options {
            out: args.out.clone(),
            models: args.models.clone(),
            quick: args.quick,
            threads,
        },
        &bar,
    );
    bar.finish_and_clear();
    println!("wrote {}", report?.display());
    Ok(())
}

fn snapshot(args: &SnapshotArgs) -> Result<(), String> {
    let cfg = load(&args.world)?;
    if let Some(path) = &args.state {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("reading {}: {e}", path.display()))?;
        let snap: world::world::WorldSnapshot = serde_json::from_str(&text)
            .map_err(|e| format!("{} is not a world state: {e}", path.display()))?;
        let w = world::World::restore(cfg, snap).map_err(|e| format!("{}: {e}", path.display()))?;
        let s = w.stats();
        let title = format!(
            "episode {} t = {}  requests {}  delivered {}  fleet reward {:.1}",
            w.episode(),
            w.time(),
            s.requests,
            s.delivered,
            s.fleet_reward
        );
        render::frame(&w, &title, &args.out)?;
        println!("wrote {}", args.out.display());
        return Ok(());
    }
    let mut controller = args.policy.controller(None, "cpu", 0)?;
    let mut runner = world::Runner::new(&cfg, args.seed);
    if !runner.play_until(&mut controller, args.episode, args.time) {
        return Err(format!(
            "episode {} ended at t = {} before t = {}",
            args.episode,
            runner.world.stats().end_time,
            args.time
        ));
    }
    let w = &runner.world;
    let s = w.stats();
    let title = format!(
        "episode {} t = {}  requests {}  delivered {}  fleet reward {:.1}  ({})",
        args.episode,
        w.time(),
        s.requests,
        s.delivered,
        s.fleet_reward,
        args.policy
    );
    render::frame(w, &title, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn rollout(args: &RolloutArgs) -> Result<(), String> {
    // Refuse a bad config here, before any process starts.
    load(&args.world)?;
    if args.agent_cmd.is_none() {
        // Refuse an unknown policy or a bad weights file before any process starts.
        args.net.controller(args.policy)?;
    }
    let mut agent_args = args.agent_arg.clone();
    if let Some(w) = &args.net.weights {
        agent_args.extend(["--weights".to_string(), w.display().to_string()]);
    }
    agent_args.extend(["--device".to_string(), args.net.device.clone()]);
    agent_args.extend(["--init-seed".to_string(), args.net.init_seed.to_string()]);
    if let Some(path) = &args.record {
        world::replay::Replay::check_target(path)?;
    }
    let world_args = args.world.as_args();
    let plan = rollout::Rollout {
        world_args,
        workers: args.workers,
        envs: args.envs,
        threads: args.threads,
        // A plugged-in agent is reported (and recorded) as what it is.
        policy: match &args.agent_cmd {
            Some(_) => "agent".to_string(),
            None => args.policy.name().to_string(),
        },
        episodes: args.episodes,
        seed: args.seed,
        agent_cmd: args.agent_cmd.clone(),
        run_id: args.run_id.clone(),
        action_timeout_ms: args.action_timeout_ms,
        busy_poll: args.busy_poll,
        agent_args,
        daemon_args: args
            .record
            .iter()
            .flat_map(|f| ["--record".to_string(), f.display().to_string()])
            .chain(args.daemon_arg.iter().cloned())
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

fn train(args: &TrainArgs) -> Result<(), String> {
    let world_args = match &args.world {
        Some(f) => {
            Config::from_file(f).map_err(|e| e.to_string())?;
            vec!["--config".to_string(), f.display().to_string()]
        }
        None => {
            Config::preset(&args.preset).map_err(|e| e.to_string())?;
            vec!["--preset".to_string(), args.preset.clone()]
        }
    };
    policy::device(&args.device)?;
    let config = match &args.config {
        Some(p) => learner::TrainConfig::from_file(p).map_err(|e| e.to_string())?,
        None => learner::TrainConfig::default(),
    };
    if args.envs < args.workers || args.workers == 0 {
        return Err(format!(
            "--envs = {} is out of range: allowed {}..=65536 (at least one world per worker)",
            args.envs,
            args.workers.max(1)
        ));
    }
    let launch = train::Launch {
        policy: args.policy.name().to_string(),
        world_args: world_args.clone(),
        envs: args.envs,
        seed: args.seed,
        init_seed: args.init_seed,
    };
    let resume = if args.resume {
        Some(train::resume_point(&args.out, &launch)?)
    } else {
        train::fresh_out(&args.out, &launch)?;
        None
    };
    let plan = train::Training {
        world_args,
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
        out: args.out.clone(),
        train_config: args.config.clone(),
    };
    let bar = progress_bar(args.decisions, "decisions", args.json);
    let result = train::run(&plan, |p| train::show(&bar, p));
    bar.finish_and_clear();
    let result = result?;
    let rows = curve::read_metrics(&args.out.join("metrics.jsonl"))?;
    let runs = [(args.policy.name().to_string(), rows)];
    curve::draw(&runs, &args.out.join("curve.svg"))?;
    curve::draw(&runs, &args.out.join("curve.png"))?;
    if args.json {
        println!("{result}");
        return Ok(());
    }
    let f = |k: &str| result[k].as_f64().unwrap_or(f64::NAN);
    println!("policy             {}", args.policy);
    println!(
        "decisions          {} in {} updates",
        result["decisions"], result["updates"]
    );
    println!("episodes           {}", result["episodes"]);
    println!(
        "wall               {:.1} s ({:.0} decisions/s, {:.2} updates/s)",
        f("wall_s"),
        f("decisions_per_s"),
        f("updates_per_s")
    );
    println!(
        "time               collect {:.0} %, update {:.0} %, publish {:.0} %",
        100.0 * f("collect_share"),
        100.0 * f("update_share"),
        100.0 * f("publish_share")
    );
    println!(
        "samples            published {} = used {} + dropped {}",
        result["published"], result["used"], result["dropped"]
    );
    if let Some(v) = result["resumed_from_version"].as_u64() {
        println!(
            "resumed            from the checkpoint of version {v}; the {} decisions after it were played again",
            result["decisions_redone"]
        );
    }
    println!(
        "last window reward {:.1}; best evaluation {:.1}",
        f("last_fleet_reward"),
        f("best_eval_fleet_reward")
    );
    println!(
        "wrote              {} (metrics.csv, metrics.jsonl, curve.png, curve.svg, final.bpk, best.bpk, checkpoints/)",
        args.out.display()
    );
    println!(
        "evaluate with      skyfleet eval --preset {} --policy {} --weights {}",
        args.world
            .as_ref()
            .map_or(args.preset.clone(), |_| "NAME".into()),
        args.policy,
        args.out.join("final.bpk").display()
    );
    Ok(())
}

fn curves(args: &CurvesArgs) -> Result<(), String> {
    let mut runs = Vec::new();
    for r in &args.runs {
        let (name, dir) = r
            .split_once('=')
            .ok_or_else(|| format!("`{r}` is not NAME=DIR"))?;
        runs.push((
            name.to_string(),
            curve::read_metrics(&PathBuf::from(dir).join("metrics.jsonl"))?,
        ));
    }
    curve::draw(&runs, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn schema(args: &WorldArgs) -> Result<(), String> {
    let cfg = load(&args.world)?;
    let layout = world::observation::layout_for(&cfg);
    println!("schema_version {}", shm_schemas::SCHEMA_VERSION);
    println!("layout_hash    {:#018x}", shm_schemas::LAYOUT_HASH);
    let c = layout.capacity;
    println!(
        "capacity       vehicles {} depots {} payloads {}",
        c.vehicles, c.depots, c.payloads
    );
    println!(
        "block          {} bytes ({} u64 words)",
        layout.total_bytes,
        layout.words()
    );
    let sections = [
        ("vehicle_features", layout.vehicle_features),
        ("vehicle_ids", layout.vehicle_ids),
        ("depot_features", layout.depot_features),
        ("depot_in_view", layout.depot_in_view),
        ("action_mask", layout.action_mask),
        ("payload_features", layout.payload_features),
        ("payload_ids", layout.payload_ids),
        ("communicates", layout.communicates),
        ("visits", layout.visits),
        ("has", layout.has),
        ("assigned_to", layout.assigned_to),
        ("depends", layout.depends),
    ];
    for (name, s) in sections {
        println!("  {name:<17} offset {:>6}  bytes {:>6}", s.offset, s.len);
    }
    Ok(())
}

fn init_weights(args: &InitWeightsArgs) -> Result<(), String> {
    let arch = args.policy;
    let net = policy::NetPolicy::new(arch, None, policy::device("cpu")?, args.init_seed)
        .map_err(|e| e.to_string())?;
    policy::save_weights(&net.net, &args.out).map_err(|e| e.to_string())?;
    println!(
        "wrote {} ({}, init seed {})",
        args.out.display(),
        args.policy,
        args.init_seed
    );
    Ok(())
}

fn seal_weights(args: &SealWeightsArgs) -> Result<(), String> {
    let device = policy::device("cpu")?;
    let net = policy::PolicyNet::new(args.policy, &device);
    policy::seal_legacy_weights(net, &args.file).map_err(|e| e.to_string())?;
    println!("sealed {} ({})", args.file.display(), args.policy);
    Ok(())
}

/// burn's CPU backend allocates a buffer for nearly every tensor operation:
/// mimalloc serves those faster than glibc (see docs/PERFORMANCE.md).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Eval(args) => eval(args),
        Command::ShowConfig(args) => load(&args.world).map(|cfg| print!("{}", cfg.to_toml())),
        Command::Bench(args) => bench(args),
        Command::Snapshot(args) => snapshot(args),
        Command::Render(args) => render_cmd(args),
        Command::Reproduce(args) => reproduce_cmd(args),
        Command::Rollout(args) => rollout(args),
        Command::Schema(args) => schema(args),
        Command::InitWeights(args) => init_weights(args),
        Command::SealWeights(args) => seal_weights(args),
        Command::Train(args) => train(args),
        Command::Curves(args) => curves(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("skyfleet: {e}");
            ExitCode::from(2)
        }
    }
}
