//! learner: joins a training run as its learner (usually started by
//! `skyfleet train`). Its stdout carries one `progress {json}` line per
//! update and a final `result {json}` line; everything it writes goes under
//! `--out`.

use clap::Parser;
use learner::TrainConfig;
use learner::buffer::Dropped;
use learner::ppo::{Ppo, UpdateStats};
use learner::source::{Source, SourceError};
use policy::Architecture;
use serde::{Deserialize, Serialize};
use shm_schemas::training::WEIGHTS_LAST;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

/// burn's CPU backend allocates a buffer for nearly every tensor operation.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Episode seeds of the periodic evaluation: fixed, whatever the run.
pub const EVAL_SEED: u64 = 9_000_001;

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
    /// Seed of the minibatch shuffles.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train until this many decisions have been used.
    #[arg(long, default_value_t = 300_000)]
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
}

/// What a checkpoint keeps of the loop's own state.
#[derive(Default, Serialize, Deserialize)]
struct Progress {
    outcome: Outcome,
    best: Option<f64>,
    collect_s: f64,
    update_s: f64,
    publish_s: f64,
    wall_s: f64,
}

/// One line of metrics.jsonl (and a row of metrics.csv), per update.
#[derive(Clone, Debug, Default, Serialize)]
struct Row {
    update: u64,
    version: u64,
    decisions: u64,
    episodes: u64,
    /// Over the episodes that ended in this update's window.
    fleet_reward: f64,
    fulfilment_pct: f64,
    window_episodes: usize,
    published: u64,
    used: u64,
    dropped: u64,
    #[serde(flatten)]
    stats: UpdateStats,
    collect_s: f64,
    update_s: f64,
    publish_s: f64,
    wall_s: f64,
    decisions_per_s: f64,
    eval_fleet_reward: Option<f64>,
    eval_fulfilment_pct: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Outcome {
    policy: String,
    updates: u64,
    decisions: u64,
    episodes: u64,
    wall_s: f64,
    decisions_per_s: f64,
    updates_per_s: f64,
    /// Shares of wall time.
    collect_share: f64,
    update_share: f64,
    publish_share: f64,
    /// Every observation published for acting: used + dropped.
    published: u64,
    used: u64,
    dropped: Dropped,
    /// Observations the learner never received (must be 0).
    not_received: u64,
    boundary_observations: u64,
    fallbacks: u64,
    final_weights: String,
    best_weights: Option<String>,
    best_eval_fleet_reward: Option<f64>,
    last_fleet_reward: f64,
    /// The checkpoint this run was resumed from, and the decisions of the
    /// interrupted run after it (trained again, from the same worlds).
    resumed_from_version: Option<u64>,
    decisions_redone: u64,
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

fn eval(
    arch: Architecture,
    flat: &[f32],
    world: &world::Config,
    episodes: u64,
) -> Result<world::EvalReport, String> {
    let device = policy::device("cpu")?;
    let mut p = policy::NetPolicy::new(arch, None, device, 0).map_err(|e| e.to_string())?;
    p.load_flat(arch.index(), flat)?;
    let mut c = world::Controller::Posg(Box::new(p));
    Ok(world::evaluate_with(
        world,
        &mut c,
        arch.name(),
        episodes,
        EVAL_SEED,
        |_| learner::alive::beat(),
    ))
}

/// A metrics file: new, or (resuming) its first `keep` lines, to append
/// to; also returns the lines cut off after them.
fn open_metrics(
    path: &Path,
    resumed: bool,
    keep: usize,
) -> Result<(std::fs::File, String), String> {
    let err = |e: std::io::Error| format!("{}: {e}", path.display());
    if !resumed {
        return Ok((std::fs::File::create(path).map_err(err)?, String::new()));
    }
    let text = std::fs::read_to_string(path).map_err(err)?;
    let kept: String = text.split_inclusive('\n').take(keep).collect();
    if kept.split_inclusive('\n').count() < keep {
        return Err(format!(
            "resuming: {} holds fewer rows than the checkpoint's updates",
            path.display()
        ));
    }
    let cut = text[kept.len()..].to_string();
    std::fs::write(path, kept).map_err(err)?;
    let file = std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(err)?;
    Ok((file, cut))
}

fn save(net: &policy::PolicyNet, path: &Path) -> Result<(), String> {
    policy::save_weights(net, path).map_err(|e| e.to_string())
}

fn train(args: &Args) -> Result<(), String> {
    let arch = args.policy;
    let config = match &args.config {
        Some(p) => TrainConfig::from_file(p).map_err(|e| e.to_string())?,
        None => TrainConfig::default(),
    };
    let device = policy::device(&args.device)?;
    std::fs::create_dir_all(args.out.join("checkpoints"))
        .map_err(|e| format!("creating {}: {e}", args.out.display()))?;
    let mut ppo = Ppo::new(arch, &device, config.clone(), args.init_seed, args.seed);
    let mut source =
        Source::join(&args.run_id, policy::weights::count(&ppo.net)).map_err(|e| e.to_string())?;
    if source.meta.n_depots as usize > u16::MAX as usize {
        return Err("too many depots".into());
    }
    let world_cfg =
        world::Config::from_toml(&source.meta.config_toml).map_err(|e| e.to_string())?;
    let checkpoints = args.out.join("checkpoints");
    let mut progress = Progress {
        outcome: Outcome {
            policy: arch.name().into(),
            ..Outcome::default()
        },
        ..Progress::default()
    };
    let files = [
        ("train-config.toml", config.to_toml()),
        ("world.toml", world_cfg.to_toml()),
    ];
    match args.resume_version {
        None => {
            for (name, text) in &files {
                std::fs::write(args.out.join(name), text)
                    .map_err(|e| format!("writing {name}: {e}"))?;
            }
        }
        Some(v) => {
            // A resumed run is the same run: its configs must not change.
            for (name, text) in &files {
                let before = std::fs::read_to_string(args.out.join(name))
                    .map_err(|e| format!("resuming: {name}: {e}"))?;
                if &before != text {
                    return Err(format!(
                        "resuming: {name} differs from the interrupted run's; resume with the same settings"
                    ));
                }
            }
            let saved = learner::checkpoint::restore(&checkpoints, v, &mut ppo)?;
            progress = serde_json::from_value(saved)
                .map_err(|e| format!("resuming: the checkpoint's progress: {e}"))?;
        }
    }
    let resumed = args.resume_version.is_some();
    progress.outcome.resumed_from_version = args.resume_version;
    // The metrics of the updates after the checkpoint are lost with them;
    // their decisions are played again.
    let kept = progress.outcome.updates as usize;
    let (mut jsonl, lost) = open_metrics(&args.out.join("metrics.jsonl"), resumed, kept)?;
    let reached = lost
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["decisions"].as_u64())
        .max()
        .unwrap_or(0);
    progress.outcome.decisions_redone += reached.saturating_sub(ppo.decisions);
    let (csv_file, _) = open_metrics(
        &args.out.join("metrics.csv"),
        resumed,
        kept + usize::from(kept > 0),
    )?;
    let mut csv = csv::Writer::from_writer(csv_file);
    let mut csv_header = kept > 0;
    let mut events = if resumed {
        learner::tensorboard::EventWriter::resume(&args.out, ppo.decisions as i64)
    } else {
        learner::tensorboard::EventWriter::create(&args.out)
    }
    .map_err(|e| {
        format!(
            "opening the TensorBoard event file in {}: {e}",
            args.out.display()
        )
    })?;

    // Wall time and its shares run on from the checkpoint's.
    let t0 = Instant::now() - std::time::Duration::from_secs_f64(progress.wall_s);
    let (mut collect_s, mut update_s, mut publish_s) =
        (progress.collect_s, progress.update_s, progress.publish_s);
    let mut out = std::mem::take(&mut progress.outcome);
    if !resumed {
        save(&ppo.net, &args.out.join("initial.bpk"))?;
    }
    // A run resumed from its last checkpoint has nothing left to train:
    // its version goes out as the last, and the daemon stops at once.
    let mut last = ppo.decisions >= args.decisions;
    source.publish(
        arch.index(),
        ppo.version,
        if last { WEIGHTS_LAST } else { 0 },
        &policy::weights::flatten(&ppo.net),
    )?;
    if last {
        // Nothing collected, so the daemon may not have read the version yet.
        source
            .await_daemon_end(std::time::Duration::from_secs(30))
            .map_err(|e| e.to_string())?;
    }
    let mut best: Option<f64> = progress.best;
    while !last {
        let t = Instant::now();
        let data = match source.collect(ppo.version) {
            Ok(d) => d,
            Err(SourceError::Interrupted) => return Err("interrupted; the run was stopped".into()),
            Err(e) => return Err(e.to_string()),
        };
        let end = data.end.expect("a collected window is closed");
        let not_received = end.decisions.saturating_sub(data.obs.len() as u64);
        let c = &ppo.config;
        let (gamma, lambda) = (c.gamma, c.gae_lambda);
        let batch = data.assemble(
            ppo.version,
            gamma,
            lambda,
            ppo.value_norm.as_ref(),
            |blocks, depots| ppo.evaluate(blocks, depots),
        );
        let collected = t.elapsed().as_secs_f64();
        collect_s += collected;

        let t = Instant::now();
        let mut stats = policy::in_small_pool(|| ppo.update(&batch.samples));
        stats.acting_log_prob_gap = batch.acting_log_prob_gap;
        update_s += t.elapsed().as_secs_f64();
        last = ppo.decisions >= args.decisions;

        let t = Instant::now();
        let flat = policy::weights::flatten(&ppo.net);
        source.publish(
            arch.index(),
            ppo.version,
            if last { WEIGHTS_LAST } else { 0 },
            &flat,
        )?;
        publish_s += t.elapsed().as_secs_f64();

        out.updates += 1;
        out.published += end.decisions;
        out.used += batch.samples.len() as u64;
        out.dropped.add(&batch.dropped);
        out.not_received += not_received;
        out.boundary_observations += end.boundary;
        out.fallbacks += end.fallbacks;
        out.episodes += batch.episodes.len() as u64;
        let n_ep = batch.episodes.len().max(1) as f64;
        let mut row = Row {
            update: out.updates,
            version: ppo.version,
            decisions: ppo.decisions,
            episodes: out.episodes,
            fleet_reward: batch
                .episodes
                .iter()
                .map(|e| e.fleet_reward as f64)
                .sum::<f64>()
                / n_ep,
            fulfilment_pct: batch
                .episodes
                .iter()
                .map(|e| {
                    if e.requests == 0 {
                        100.0
                    } else {
                        100.0 * e.delivered as f64 / e.requests as f64
                    }
                })
                .sum::<f64>()
                / n_ep,
            window_episodes: batch.episodes.len(),
            published: end.decisions,
            used: batch.samples.len() as u64,
            dropped: batch.dropped.total() + not_received,
            stats,
            collect_s: collected,
            wall_s: t0.elapsed().as_secs_f64(),
            decisions_per_s: ppo.decisions as f64 / t0.elapsed().as_secs_f64(),
            ..Row::default()
        };
        row.update_s = update_s;
        row.publish_s = publish_s;
        if config.eval_every > 0 && (out.updates.is_multiple_of(config.eval_every) || last) {
            let r = eval(arch, &flat, &world_cfg, config.eval_episodes)?;
            row.eval_fleet_reward = Some(r.fleet_reward.mean);
            row.eval_fulfilment_pct = Some(r.fulfilment_pct.mean);
            if best.is_none_or(|b| r.fleet_reward.mean > b) {
                best = Some(r.fleet_reward.mean);
                save(&ppo.net, &args.out.join("best.bpk"))?;
            }
        }
        out.last_fleet_reward = row.fleet_reward;
        let line = serde_json::to_string(&row).expect("a row serialises");
        writeln!(jsonl, "{line}").map_err(|e| e.to_string())?;
        // One column per field, in the JSON's (sorted) key order.
        let value = serde_json::to_value(&row).expect("a row serialises");
        let fields = value.as_object().expect("a row is an object");
        if !csv_header {
            csv.write_record(fields.keys()).map_err(|e| e.to_string())?;
            csv_header = true;
        }
        csv.write_record(fields.values().map(|v| match v {
            serde_json::Value::Null => String::new(),
            other => other.to_string(),
        }))
        .map_err(|e| e.to_string())?;
        csv.flush().map_err(|e| e.to_string())?;
        let s = &row.stats;
        let mut scalars = vec![
            ("train/fleet_reward", row.fleet_reward),
            ("train/fulfilment_pct", row.fulfilment_pct),
            ("loss/policy", s.policy_loss),
            ("loss/value", s.value_loss),
            ("loss/entropy", s.entropy),
            ("ppo/approx_kl", s.approx_kl),
            ("ppo/clip_fraction", s.clip_fraction),
            ("ppo/explained_variance", s.explained_variance),
            ("ppo/grad_norm", s.grad_norm),
            ("ppo/learning_rate", s.learning_rate),
            ("speed/decisions_per_s", row.decisions_per_s),
        ];
        if let (Some(r), Some(f)) = (row.eval_fleet_reward, row.eval_fulfilment_pct) {
            scalars.push(("eval/fleet_reward", r));
            scalars.push(("eval/fulfilment_pct", f));
        }
        events
            .scalars(row.decisions as i64, &scalars)
            .map_err(|e| format!("writing {}: {e}", events.path.display()))?;
        if config.checkpoint_every > 0
            && (ppo.version.is_multiple_of(config.checkpoint_every) || last)
        {
            let state = Progress {
                outcome: out.clone(),
                best,
                collect_s,
                update_s,
                publish_s,
                wall_s: t0.elapsed().as_secs_f64(),
            };
            let progress = serde_json::to_value(&state).expect("progress serialises");
            learner::alive::beat();
            learner::checkpoint::save(&checkpoints, &ppo, progress)?;
        }
        say(&format!("progress {line}"))?;
    }
    let final_path = args.out.join("final.bpk");
    save(&ppo.net, &final_path)?;
    let wall = t0.elapsed().as_secs_f64();
    out.decisions = ppo.decisions;
    out.wall_s = wall;
    out.decisions_per_s = ppo.decisions as f64 / wall;
    out.updates_per_s = out.updates as f64 / wall;
    out.collect_share = collect_s / wall;
    out.update_share = update_s / wall;
    out.publish_share = publish_s / wall;
    out.final_weights = final_path.display().to_string();
    out.best_weights = best.map(|_| args.out.join("best.bpk").display().to_string());
    out.best_eval_fleet_reward = best;
    let text = serde_json::to_string(&out).expect("an outcome serialises");
    std::fs::write(args.out.join("result.json"), &text).map_err(|e| e.to_string())?;
    say(&format!("result {text}"))?;
    Ok(())
}

/// A line for the launcher; an error, not a panic, once it is gone (its
/// pipe closed: killed, the learner follows on its own SIGTERM).
fn say(line: &str) -> Result<(), String> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "{line}")
        .and_then(|_| out.flush())
        .map_err(|e| format!("the launcher is gone (stdout: {e})"))
}
