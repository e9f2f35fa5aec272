//! The learner's loop as a library: collect a window, assemble it, update,
//! publish the new version, write its metrics row, checkpoint. Where the
//! windows come from is a [`Windows`]: the daemon over shared memory (the
//! learner binary, [`crate::source::Source`]) or worlds stepped in this
//! very process (`skyfleet train --serial`). Either way one command gives
//! one run: the same windows in the same order, the same rows.

use crate::buffer::WindowData;
use crate::ppo::{Ppo, UpdateStats};
use crate::report::{MetricsRow, Outcome};
use crate::{TrainConfig, checkpoint, tensorboard};
use policy::Architecture;
use serde::{Deserialize, Serialize};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Episode seeds of the periodic evaluation: fixed, whatever the run.
pub const EVAL_SEED: u64 = 9_000_001;

/// Why a training run stopped.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The device the update was to run on.
    #[error(transparent)]
    Device(#[from] policy::DeviceError),
    /// A file or folder of the run's could not be made, read or written.
    #[error("{what} {}: {source}", path.display())]
    File {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// `--resume` with settings other than the interrupted run's.
    #[error("resuming: {name} differs from the interrupted run's; resume with the same settings")]
    ResumeDiffers { name: &'static str },
    /// The interrupted run's metrics end before its checkpoint.
    #[error("resuming: {} holds fewer rows than the checkpoint's updates", path.display())]
    FewerRows { path: PathBuf },
    #[error("saving a checkpoint: {0}")]
    Save(#[source] checkpoint::CheckpointError),
    #[error("resuming: {0}")]
    Restore(#[source] checkpoint::CheckpointError),
    #[error("resuming: the checkpoint's progress: {0}")]
    Progress(#[source] serde_json::Error),
    #[error("writing metrics.csv: {0}")]
    Csv(#[from] csv::Error),
    #[error(transparent)]
    Weights(#[from] policy::WeightsError),
    /// The periodic evaluation's network.
    #[error("the periodic evaluation: {0}")]
    Eval(#[source] EvalError),
    /// Where the windows come from (the daemon gone, the run interrupted, ...).
    #[error("{0}")]
    Windows(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// The caller's `on_row` could not pass a row on (the learner
    /// binary's launcher is gone: its stdout closed).
    #[error("the launcher is gone (stdout: {0})")]
    Report(#[source] std::io::Error),
}

impl TrainError {
    fn file<'a>(
        what: &'static str,
        path: &'a Path,
    ) -> impl FnOnce(std::io::Error) -> TrainError + 'a {
        move |source| TrainError::File {
            what,
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Where a run's windows come from and where its versions go.
pub trait Windows {
    type Error: std::error::Error + Send + Sync + 'static;
    /// Hands out policy `version` (`last`: no window follows it).
    fn publish(
        &mut self,
        arch: u32,
        version: u64,
        last: bool,
        params: &[f32],
    ) -> Result<(), Self::Error>;
    /// Every observation, action record, boundary observation and episode
    /// end of window `version`, once it is closed.
    fn collect(&mut self, version: u64) -> Result<WindowData, Self::Error>;
    /// A run that had nothing left to train published its last version
    /// without collecting: waits until its readers have taken it.
    fn finish_unread(&mut self) -> Result<(), Self::Error> {
        Ok(())
    }
}

fn windows_error<E: std::error::Error + Send + Sync + 'static>(e: E) -> TrainError {
    TrainError::Windows(Box::new(e))
}

/// What one training run is: the learner's command line.
#[derive(Clone, Debug)]
pub struct Settings {
    pub policy: Architecture,
    /// Where the update runs: cpu | wgpu.
    pub device: String,
    /// Seeds the network's initialisation.
    pub init_seed: u64,
    /// Start from this weights file instead of the seeded initialisation
    /// (a curriculum's later stage: fine-tuning a trained network).
    pub init_weights: Option<PathBuf>,
    /// Seeds the minibatch shuffles.
    pub seed: u64,
    /// Train until this many decisions have been used.
    pub decisions: u64,
    pub config: TrainConfig,
    /// Where metrics, checkpoints and weights go.
    pub out: PathBuf,
    /// Continue from the checkpoint of this version in OUT/checkpoints.
    pub resume_version: Option<u64>,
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

/// The run's clocks: wall time and its shares, run on from a checkpoint's.
struct Clocks {
    t0: Instant,
    collect_s: f64,
    update_s: f64,
    publish_s: f64,
}

/// metrics.jsonl, metrics.csv and TensorBoard's event file.
struct MetricsFiles {
    /// The run's folder, which holds them.
    out: PathBuf,
    jsonl: std::fs::File,
    csv: csv::Writer<std::fs::File>,
    csv_header: bool,
    events: tensorboard::EventWriter,
}

/// Trains until `s.decisions`, calling `on_row` after each update; writes
/// everything under `s.out` and returns the run's outcome (also in
/// result.json).
pub fn train(
    s: &Settings,
    world: &world::Config,
    windows: &mut impl Windows,
    mut on_row: impl FnMut(&MetricsRow) -> std::io::Result<()>,
) -> Result<Outcome, TrainError> {
    let device = policy::device(&s.device)?;
    let checkpoints = s.out.join("checkpoints");
    std::fs::create_dir_all(&checkpoints).map_err(TrainError::file("creating", &s.out))?;
    let mut ppo = Ppo::new(s.policy, &device, s.config.clone(), s.init_seed, s.seed);
    if let (None, Some(path)) = (s.resume_version, &s.init_weights) {
        ppo.net = policy::load_weights(ppo.net.clone(), path)?;
    }
    let mut progress = begin(s, world, &mut ppo)?;
    let (mut files, redone) = MetricsFiles::open(s, &ppo, progress.outcome.updates as usize)?;
    progress.outcome.decisions_redone += redone;
    let mut clocks = Clocks {
        t0: Instant::now() - Duration::from_secs_f64(progress.wall_s),
        collect_s: progress.collect_s,
        update_s: progress.update_s,
        publish_s: progress.publish_s,
    };
    let mut best = progress.best;
    let mut out = progress.outcome;
    if s.resume_version.is_none() {
        save(&ppo.net, &s.out.join("initial.bpk"))?;
    }
    // A run resumed from its last checkpoint has nothing left to train:
    // its version goes out as the last, and its readers stop at once.
    let mut last = ppo.decisions >= s.decisions;
    let arch = s.policy.index();
    windows
        .publish(arch, ppo.version, last, &policy::weights::flatten(&ppo.net))
        .map_err(windows_error)?;
    if last {
        windows.finish_unread().map_err(windows_error)?;
    }
    while !last {
        let (mut row, flat) = update(&mut ppo, windows, &mut clocks, &mut out)?;
        last = ppo.decisions >= s.decisions;
        let t = Instant::now();
        windows
            .publish(arch, ppo.version, last, &flat)
            .map_err(windows_error)?;
        clocks.publish_s += t.elapsed().as_secs_f64();
        row.update_s = clocks.update_s;
        row.publish_s = clocks.publish_s;
        let c = &s.config;
        if c.eval_every > 0 && (out.updates.is_multiple_of(c.eval_every) || last) {
            let r = evaluate(s.policy, &flat, world, c.eval_episodes).map_err(TrainError::Eval)?;
            row.eval_fleet_reward = Some(r.fleet_reward.mean);
            row.eval_fulfilment_pct = Some(r.fulfilment_pct.mean);
            if best.is_none_or(|b| r.fleet_reward.mean > b) {
                best = Some(r.fleet_reward.mean);
                save(&ppo.net, &s.out.join("best.bpk"))?;
            }
        }
        out.last_fleet_reward = row.fleet_reward;
        files.write(&row)?;
        if c.checkpoint_every > 0 && (ppo.version.is_multiple_of(c.checkpoint_every) || last) {
            let state = Progress {
                outcome: out.clone(),
                best,
                collect_s: clocks.collect_s,
                update_s: clocks.update_s,
                publish_s: clocks.publish_s,
                wall_s: clocks.t0.elapsed().as_secs_f64(),
            };
            let progress = serde_json::to_value(&state).expect("progress serialises");
            crate::alive::beat();
            checkpoint::save(&checkpoints, &ppo, progress).map_err(TrainError::Save)?;
        }
        on_row(&row).map_err(TrainError::Report)?;
    }
    finish(s, &ppo, out, &clocks, best)
}

/// A fresh run writes its configs; a resumed one checks them and restores
/// the checkpoint. Returns the loop's state to go on from.
fn begin(s: &Settings, world: &world::Config, ppo: &mut Ppo) -> Result<Progress, TrainError> {
    let files = [
        ("train-config.toml", s.config.to_toml()),
        ("world.toml", world.to_toml()),
    ];
    let mut progress = Progress {
        outcome: Outcome {
            policy: s.policy.name().into(),
            ..Outcome::default()
        },
        ..Progress::default()
    };
    match s.resume_version {
        None => {
            for (name, text) in &files {
                let path = s.out.join(name);
                std::fs::write(&path, text).map_err(TrainError::file("writing", &path))?;
            }
        }
        Some(v) => {
            // A resumed run is the same run: its configs must not change.
            for (name, text) in &files {
                let path = s.out.join(name);
                let before = std::fs::read_to_string(&path)
                    .map_err(TrainError::file("resuming: reading", &path))?;
                if &before != text {
                    return Err(TrainError::ResumeDiffers { name });
                }
            }
            let saved = checkpoint::restore(&s.out.join("checkpoints"), v, ppo)
                .map_err(TrainError::Restore)?;
            progress = serde_json::from_value(saved).map_err(TrainError::Progress)?;
        }
    }
    progress.outcome.resumed_from_version = s.resume_version;
    Ok(progress)
}

/// One window: collected, assembled, trained on. Returns its metrics row
/// (evaluation and publication still to fill) and the new weights.
fn update(
    ppo: &mut Ppo,
    windows: &mut impl Windows,
    clocks: &mut Clocks,
    out: &mut Outcome,
) -> Result<(MetricsRow, Vec<f32>), TrainError> {
    let t = Instant::now();
    let data = windows.collect(ppo.version).map_err(windows_error)?;
    let end = data.end.expect("a collected window is closed");
    let not_received = end.decisions.saturating_sub(data.obs.len() as u64);
    let (gamma, lambda) = (ppo.config.gamma, ppo.config.gae_lambda);
    let batch = data.assemble(
        ppo.version,
        gamma,
        lambda,
        ppo.value_norm.as_ref(),
        |blocks, depots| ppo.evaluate(blocks, depots),
    );
    let collected = t.elapsed().as_secs_f64();
    clocks.collect_s += collected;

    let t = Instant::now();
    let mut stats: UpdateStats = policy::in_small_pool(|| ppo.update(&batch.samples));
    stats.acting_log_prob_gap = batch.acting_log_prob_gap;
    clocks.update_s += t.elapsed().as_secs_f64();
    let flat = policy::weights::flatten(&ppo.net);

    out.updates += 1;
    out.published += end.decisions;
    out.used += batch.samples.len() as u64;
    out.dropped.add(&batch.dropped);
    out.not_received += not_received;
    out.boundary_observations += end.boundary;
    out.fallbacks += end.fallbacks;
    out.episodes += batch.episodes.len() as u64;
    let n_ep = batch.episodes.len().max(1) as f64;
    let fulfilment = |e: &crate::buffer::EpisodeSummary| {
        if e.requests == 0 {
            100.0
        } else {
            100.0 * e.delivered as f64 / e.requests as f64
        }
    };
    let wall = clocks.t0.elapsed().as_secs_f64();
    let row = MetricsRow {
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
        fulfilment_pct: batch.episodes.iter().map(fulfilment).sum::<f64>() / n_ep,
        window_episodes: batch.episodes.len(),
        published: end.decisions,
        used: batch.samples.len() as u64,
        dropped: batch.dropped.total() + not_received,
        stats,
        collect_s: collected,
        wall_s: wall,
        decisions_per_s: ppo.decisions as f64 / wall,
        ..MetricsRow::default()
    };
    Ok((row, flat))
}

/// final.bpk, the outcome's totals and shares, result.json.
fn finish(
    s: &Settings,
    ppo: &Ppo,
    mut out: Outcome,
    clocks: &Clocks,
    best: Option<f64>,
) -> Result<Outcome, TrainError> {
    let final_path = s.out.join("final.bpk");
    save(&ppo.net, &final_path)?;
    let wall = clocks.t0.elapsed().as_secs_f64();
    out.decisions = ppo.decisions;
    out.wall_s = wall;
    out.decisions_per_s = ppo.decisions as f64 / wall;
    out.updates_per_s = out.updates as f64 / wall;
    out.collect_share = clocks.collect_s / wall;
    out.update_share = clocks.update_s / wall;
    out.publish_share = clocks.publish_s / wall;
    out.final_weights = final_path.display().to_string();
    out.best_weights = best.map(|_| s.out.join("best.bpk").display().to_string());
    out.best_eval_fleet_reward = best;
    let text = serde_json::to_string(&out).expect("an outcome serialises");
    let path = s.out.join("result.json");
    std::fs::write(&path, &text).map_err(TrainError::file("writing", &path))?;
    Ok(out)
}

/// Why the periodic evaluation's network could not be made.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Weights(#[from] policy::WeightsError),
    #[error(transparent)]
    Flat(#[from] policy::weights::FlatError),
}

/// The periodic evaluation: version `flat` on fixed seeds, in-process.
fn evaluate(
    arch: Architecture,
    flat: &[f32],
    world: &world::Config,
    episodes: u64,
) -> Result<world::EvalReport, EvalError> {
    let mut p = policy::NetPolicy::new(arch, None, policy::cpu(), 0)?;
    p.load_flat(arch.index(), flat)?;
    let mut c = world::Controller::Posg(Box::new(p));
    Ok(world::evaluate_with(
        world,
        &mut c,
        arch.name(),
        episodes,
        EVAL_SEED,
        |_| crate::alive::beat(),
    ))
}

fn save(net: &policy::PolicyNet, path: &Path) -> Result<(), TrainError> {
    Ok(policy::save_weights(net, path)?)
}

impl MetricsFiles {
    /// New files, or (resuming) the first `kept` rows of the interrupted
    /// run's; also returns the decisions of the rows cut off after them,
    /// which are played again.
    fn open(s: &Settings, ppo: &Ppo, kept: usize) -> Result<(MetricsFiles, u64), TrainError> {
        let resumed = s.resume_version.is_some();
        let (jsonl, lost) = open_metrics(&s.out.join("metrics.jsonl"), resumed, kept)?;
        let reached = lost
            .lines()
            .filter_map(|l| serde_json::from_str::<MetricsRow>(l).ok())
            .map(|r| r.decisions)
            .max()
            .unwrap_or(0);
        let (csv_file, _) = open_metrics(
            &s.out.join("metrics.csv"),
            resumed,
            kept + usize::from(kept > 0),
        )?;
        let events = if resumed {
            tensorboard::EventWriter::resume(&s.out, ppo.decisions as i64)
        } else {
            tensorboard::EventWriter::create(&s.out)
        }
        .map_err(TrainError::file(
            "opening the TensorBoard event file in",
            &s.out,
        ))?;
        let files = MetricsFiles {
            out: s.out.clone(),
            jsonl,
            csv: csv::Writer::from_writer(csv_file),
            csv_header: kept > 0,
            events,
        };
        Ok((files, reached.saturating_sub(ppo.decisions)))
    }

    /// One update's row into all three.
    fn write(&mut self, row: &MetricsRow) -> Result<(), TrainError> {
        let line = serde_json::to_string(row).expect("a row serialises");
        writeln!(self.jsonl, "{line}")
            .map_err(TrainError::file("writing", &self.out.join("metrics.jsonl")))?;
        // One column per field, in the JSON's (sorted) key order.
        let value = serde_json::to_value(row).expect("a row serialises");
        let fields = value.as_object().expect("a row is an object");
        if !self.csv_header {
            self.csv.write_record(fields.keys())?;
            self.csv_header = true;
        }
        self.csv.write_record(fields.values().map(|v| match v {
            serde_json::Value::Null => String::new(),
            other => other.to_string(),
        }))?;
        self.csv
            .flush()
            .map_err(TrainError::file("writing", &self.out.join("metrics.csv")))?;
        let st = &row.stats;
        let mut scalars = vec![
            ("train/fleet_reward", row.fleet_reward),
            ("train/fulfilment_pct", row.fulfilment_pct),
            ("loss/policy", st.policy_loss),
            ("loss/value", st.value_loss),
            ("loss/entropy", st.entropy),
            ("ppo/approx_kl", st.approx_kl),
            ("ppo/clip_fraction", st.clip_fraction),
            ("ppo/explained_variance", st.explained_variance),
            ("ppo/grad_norm", st.grad_norm),
            ("ppo/learning_rate", st.learning_rate),
            ("speed/decisions_per_s", row.decisions_per_s),
        ];
        if let (Some(r), Some(f)) = (row.eval_fleet_reward, row.eval_fulfilment_pct) {
            scalars.push(("eval/fleet_reward", r));
            scalars.push(("eval/fulfilment_pct", f));
        }
        let path = self.events.path.clone();
        self.events
            .scalars(row.decisions as i64, &scalars)
            .map_err(TrainError::file("writing", &path))
    }
}

/// A metrics file: new, or (resuming) its first `keep` lines, to append
/// to; also returns the lines cut off after them.
fn open_metrics(
    path: &Path,
    resumed: bool,
    keep: usize,
) -> Result<(std::fs::File, String), TrainError> {
    if !resumed {
        let file = std::fs::File::create(path).map_err(TrainError::file("creating", path))?;
        return Ok((file, String::new()));
    }
    let text = std::fs::read_to_string(path).map_err(TrainError::file("reading", path))?;
    let kept: String = text.split_inclusive('\n').take(keep).collect();
    if kept.split_inclusive('\n').count() < keep {
        return Err(TrainError::FewerRows {
            path: path.to_path_buf(),
        });
    }
    let cut = text[kept.len()..].to_string();
    std::fs::write(path, kept).map_err(TrainError::file("writing", path))?;
    let file = std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(TrainError::file("appending to", path))?;
    Ok((file, cut))
}
