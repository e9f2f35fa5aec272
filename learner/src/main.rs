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
use serde::Serialize;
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
    /// hetgat-encdec-masked | hetgat-encdec | hetgat | hetgcn
    #[arg(long)]
    policy: String,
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

#[derive(Debug, Default, Serialize)]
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
}

fn main() -> ExitCode {
    let args = Args::parse();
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
        |_| {},
    ))
}

fn save(net: &policy::PolicyNet, path: &Path) -> Result<(), String> {
    policy::save_weights(net, path).map_err(|e| e.to_string())
}

fn train(args: &Args) -> Result<(), String> {
    let arch = Architecture::from_name(&args.policy).ok_or_else(|| {
        format!(
            "unknown network `{}`; known: {}",
            args.policy,
            Architecture::NAMES.join(", ")
        )
    })?;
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
    let write = |name: &str, text: &str| {
        std::fs::write(args.out.join(name), text).map_err(|e| format!("writing {name}: {e}"))
    };
    write("train-config.toml", &config.to_toml())?;
    write("world.toml", &world_cfg.to_toml())?;
    let mut jsonl =
        std::fs::File::create(args.out.join("metrics.jsonl")).map_err(|e| e.to_string())?;
    let mut csv =
        csv::Writer::from_path(args.out.join("metrics.csv")).map_err(|e| e.to_string())?;
    let mut csv_header = false;
    let mut events = learner::tensorboard::EventWriter::create(&args.out).map_err(|e| {
        format!(
            "creating the TensorBoard event file in {}: {e}",
            args.out.display()
        )
    })?;

    let t0 = Instant::now();
    let (mut collect_s, mut update_s, mut publish_s) = (0.0, 0.0, 0.0);
    let mut out = Outcome {
        policy: arch.name().into(),
        ..Outcome::default()
    };
    save(&ppo.net, &args.out.join("initial.bpk"))?;
    source.publish(arch.index(), 0, 0, &policy::weights::flatten(&ppo.net))?;
    let mut best: Option<f64> = None;
    let mut last = false;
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
            |blocks| ppo.values(blocks),
        );
        let collected = t.elapsed().as_secs_f64();
        collect_s += collected;

        let t = Instant::now();
        let stats = policy::in_small_pool(|| ppo.update(&batch.samples));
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
        if config.eval_every > 0 && (out.updates % config.eval_every == 0 || last) {
            let r = eval(arch, &flat, &world_cfg, config.eval_episodes)?;
            row.eval_fleet_reward = Some(r.fleet_reward.mean);
            row.eval_fulfilment_pct = Some(r.fulfilment_pct.mean);
            if best.is_none_or(|b| r.fleet_reward.mean > b) {
                best = Some(r.fleet_reward.mean);
                save(&ppo.net, &args.out.join("best.bpk"))?;
            }
        }
        if config.checkpoint_every > 0 && (out.updates % config.checkpoint_every == 0 || last) {
            save(
                &ppo.net,
                &args
                    .out
                    .join(format!("checkpoints/v{:05}.bpk", ppo.version)),
            )?;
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
        println!("progress {line}");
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
    println!("result {text}");
    Ok(())
}
