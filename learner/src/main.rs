//! learner: joins a training run as its learner (usually started by
//! `skyfleet train`). Its stdout carries one `progress {json}` line per
//! update and a final `result {json}` line; everything it writes goes under
//! `--out`.

use clap::Parser;
use learner::TrainConfig;
use learner::source::{Source, SourceError};
use learner::trainer::Settings;
use policy::Architecture;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

/// burn's CPU backend allocates a buffer for nearly every tensor operation.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "learner",
    version,
    about = "PPO for skyfleet's shared policy over shared memory"
)]
struct Args {
    #[arg(long)]
    run_id: String,
    /// The network to train.
    #[arg(long, value_enum)]
    policy: Architecture,
    /// Where the update runs: cpu | wgpu.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Seed of the network's initialisation.
    #[arg(long, default_value_t = 0)]
    init_seed: u64,
    /// Start from this weights file instead of `--init-seed`'s
    /// initialisation (fine-tuning); a resumed run starts from its checkpoint.
    #[arg(long)]
    init_weights: Option<PathBuf>,
    /// Seed of the minibatch shuffles.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train until this many decisions have been used.
    #[arg(long, default_value_t = learner::SPEC_DECISIONS)]
    decisions: u64,
    /// The training config (TOML); SPEC's settings where left out.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where metrics, checkpoints and weights go.
    #[arg(long)]
    out: PathBuf,
    /// Continue from the checkpoint of this version in OUT/checkpoints (the
    /// daemon resumes from the same one).
    #[arg(long)]
    resume_version: Option<u64>,
    /// Benchmarks only: collect this many windows and publish the same
    /// weights as each next version, no update; print the decisions a
    /// second the windows brought (`scripts/hosts-bench.sh --train`).
    #[arg(long)]
    collect_only_windows: Option<u64>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    learner::alive::enable();
    match train(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("learner: {e}");
            ExitCode::from(1)
        }
    }
}

/// Why the learner binary stopped: the library's errors, passed through.
#[derive(Debug, thiserror::Error)]
enum LearnerError {
    #[error(transparent)]
    Config(#[from] learner::config::TrainConfigError),
    #[error(transparent)]
    Join(#[from] learner::source::SourceError),
    #[error("the run has {0} depots; a graph holds at most {max}", max = u16::MAX)]
    TooManyDepots(u32),
    #[error(transparent)]
    World(#[from] world::ConfigError),
    #[error(transparent)]
    Train(#[from] learner::trainer::TrainError),
}

/// `--collect-only-windows`: the windows' throughput with no update.
fn collect_only(args: &Args, windows: u64) -> Result<(), LearnerError> {
    let net = policy::PolicyNet::seeded(args.policy, &policy::cpu(), args.init_seed);
    let flat = policy::weights::flatten(&net);
    let mut source = Source::join(&args.run_id, flat.len())?;
    let arch = args.policy.index();
    let t0 = std::time::Instant::now();
    let (mut decisions, mut received) = (0u64, 0u64);
    let sent = |e: shm_schemas::transport::TransportError| LearnerError::from(SourceError::from(e));
    source.publish(arch, 0, 0, &flat).map_err(sent)?;
    for v in 0..windows {
        let data = source.collect(v)?;
        let end = data.end.expect("a collected window is closed");
        decisions += end.decisions;
        received += data.obs.len() as u64;
        let last = v + 1 == windows;
        let flags = if last {
            shm_schemas::training::WEIGHTS_LAST
        } else {
            0
        };
        source.publish(arch, v + 1, flags, &flat).map_err(sent)?;
    }
    let wall_s = t0.elapsed().as_secs_f64();
    source.await_daemon_end(std::time::Duration::from_millis(
        shm_schemas::run::DAEMON_END_MS,
    ))?;
    let line = serde_json::json!({
        "windows": windows, "decisions": decisions, "received": received,
        "wall_s": wall_s, "decisions_per_s": decisions as f64 / wall_s,
    });
    say(&format!("result {line}")).map_err(|e| learner::trainer::TrainError::Report(e).into())
}

fn train(args: &Args) -> Result<(), LearnerError> {
    if let Some(windows) = args.collect_only_windows {
        return collect_only(args, windows);
    }
    let config = match &args.config {
        Some(p) => TrainConfig::from_file(p)?,
        None => TrainConfig::default(),
    };
    let settings = Settings {
        policy: args.policy,
        device: args.device.clone(),
        init_seed: args.init_seed,
        init_weights: args.init_weights.clone(),
        seed: args.seed,
        decisions: args.decisions,
        config,
        out: args.out.clone(),
        resume_version: args.resume_version,
    };
    let n_params =
        policy::weights::count(&policy::PolicyNet::seeded(args.policy, &policy::cpu(), 0));
    let mut source = Source::join(&args.run_id, n_params)?;
    if source.meta.n_depots as usize > u16::MAX as usize {
        return Err(LearnerError::TooManyDepots(source.meta.n_depots));
    }
    let world = world::Config::from_toml(&source.meta.config_toml)?;
    let outcome = learner::trainer::train(&settings, &world, &mut source, |row| {
        let line = serde_json::to_string(row).expect("a row serialises");
        say(&format!("progress {line}"))
    })?;
    let text = serde_json::to_string(&outcome).expect("an outcome serialises");
    say(&format!("result {text}")).map_err(|e| learner::trainer::TrainError::Report(e).into())
}

/// A line for the launcher; an error, not a panic, once it is gone (its
/// pipe closed: killed, the learner follows on its own SIGTERM).
fn say(line: &str) -> std::io::Result<()> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "{line}").and_then(|_| out.flush())
}
