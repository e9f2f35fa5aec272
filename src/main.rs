//! `skyfleet`: the launcher and command line of the simulator-and-trainer.

mod render;

use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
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
    /// Render the world at an active timestep of an episode as SVG.
    Snapshot(SnapshotArgs),
}

#[derive(Args)]
struct SnapshotArgs {
    #[command(flatten)]
    world: WorldChoice,
    /// random | greedy | odla: who plays up to the snapshot.
    #[arg(long, default_value = "greedy")]
    policy: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 0)]
    episode: u64,
    /// The first active timestep at or after this dt is drawn.
    #[arg(long, default_value_t = 0)]
    time: u32,
    #[arg(long, default_value = "world.svg")]
    out: PathBuf,
}

#[derive(Args)]
struct BenchArgs {
    #[command(flatten)]
    world: WorldChoice,
    /// random | greedy | odla
    #[arg(long, default_value = "random")]
    policy: String,
    /// How long to measure.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    json: bool,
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

#[derive(Args)]
struct EvalArgs {
    #[command(flatten)]
    world: WorldChoice,
    /// random | greedy | odla
    #[arg(long, default_value = "greedy")]
    policy: String,
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    json: bool,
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
    let report = world::evaluate(&cfg, &args.policy, args.episodes, args.seed, |n| {
        bar.set_position(n)
    })?;
    bar.finish_and_clear();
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
    let mut controller = world::Controller::baseline(&args.policy)?;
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
    if args.json {
        let out = serde_json::json!({
            "bench": "world-in-process", "policy": args.policy, "episodes": episodes,
            "decisions": decisions, "seconds": secs, "decisions_per_s": rate,
        });
        println!("{out}");
    } else {
        println!(
            "world in-process, policy {}: {decisions} decisions in {episodes} episodes, {secs:.2} s: {rate:.0} decisions/s",
            args.policy
        );
    }
    Ok(())
}

fn snapshot(args: &SnapshotArgs) -> Result<(), String> {
    let cfg = load(&args.world)?;
    let mut controller = world::Controller::baseline(&args.policy)?;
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
    render::snapshot_svg(w, &title, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Eval(args) => eval(args),
        Command::ShowConfig(args) => load(&args.world).map(|cfg| print!("{}", cfg.to_toml())),
        Command::Bench(args) => bench(args),
        Command::Snapshot(args) => snapshot(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("skyfleet: {e}");
            ExitCode::from(2)
        }
    }
}
