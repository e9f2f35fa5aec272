//! `skyfleet train`: starts env-daemon in training mode, one agent-worker
//! per shard and the learner as separate processes, shows the learner's
//! progress, and leaves no process and no shared memory behind.

use crate::error::CommandError;
use crate::rollout::{
    HeartbeatWatch, INTERRUPTED, binary, describe, end_run, first_failed, fresh_run_id,
};
use indicatif::ProgressBar;
use learner::report::{MetricsRow, Outcome};
use serde::{Deserialize, Serialize};
use shm_schemas::run::{self, Silence};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub struct Training {
    /// `--preset NAME` or `--config FILE`, for the daemon.
    pub world_args: Vec<String>,
    /// The same world, loaded (a serial run steps it itself).
    pub world: world::Config,
    pub arch: policy::Architecture,
    /// The checkpoint version to continue from.
    pub resume: Option<u64>,
    /// Versions between checkpoints (the training config's).
    pub checkpoint_every: u64,
    pub policy: String,
    pub decisions: u64,
    pub batch: u64,
    pub workers: u32,
    pub envs: u32,
    pub device: String,
    pub seed: u64,
    pub init_seed: u64,
    /// The weights the network starts from instead of `init_seed`'s.
    pub init_weights: Option<PathBuf>,
    pub out: PathBuf,
    pub train_config: Option<PathBuf>,
    /// An agent or the learner stopped (SIGSTOP) or silent this long is
    /// hung (the daemon's `--stall-timeout-ms`).
    pub stall_timeout: Duration,
    /// The learner printing no line (progress, or its `alive`) for this
    /// long is hung.
    pub learner_timeout: Duration,
    /// Over rollout hosts: the Zenoh endpoint to listen on and the run's
    /// secret; the worlds and agents are theirs, this host runs the learner.
    pub listen: Option<(String, PathBuf)>,
}

/// What makes a run the same run: a resumed one must match the interrupted
/// one's (`launch.json` in the run's folder). The number of workers may
/// differ: the episodes do not depend on it.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
pub struct Launch {
    pub policy: String,
    pub world_args: Vec<String>,
    pub envs: u32,
    pub seed: u64,
    pub init_seed: u64,
    /// Absent in the launch records of runs before the flag existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_weights: Option<InitWeights>,
}

/// The weights file a run started from: the same bytes make the same run,
/// wherever the file now lies.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
pub struct InitWeights {
    pub path: PathBuf,
    pub crc32: u32,
}

impl InitWeights {
    /// `path`, checked to load into `arch`'s network, and its checksum.
    pub fn check(arch: policy::Architecture, path: &Path) -> Result<InitWeights, TrainRunError> {
        let refused = |source| TrainRunError::InitWeights {
            path: path.to_path_buf(),
            source,
        };
        let bytes = std::fs::read(path).map_err(|source| {
            refused(policy::WeightsError::Io {
                path: path.display().to_string(),
                source,
            })
        })?;
        let net = policy::PolicyNet::new(arch, &policy::cpu());
        policy::load_weights_bytes(net, path, &bytes).map_err(refused)?;
        Ok(InitWeights {
            path: path.to_path_buf(),
            crc32: crc32fast::hash(&bytes),
        })
    }

    /// A fresh run clears its `--out` of a run's files: one of them cannot
    /// be where it starts from.
    pub fn outside(&self, out: &Path) -> Result<(), TrainRunError> {
        let (Ok(file), Ok(dir)) = (self.path.canonicalize(), out.canonicalize()) else {
            return Ok(());
        };
        let run_file = file.parent() == Some(dir.as_path())
            && file
                .file_name()
                .is_some_and(|n| cleared_by_a_fresh_run(&n.to_string_lossy()));
        if run_file || file.starts_with(dir.join("checkpoints")) {
            return Err(TrainRunError::InitWeightsInOut {
                path: self.path.clone(),
                out: out.to_path_buf(),
            });
        }
        Ok(())
    }
}

const LAUNCH: &str = "launch.json";
/// What each rollout host did (a run with `--listen`).
const HOSTS: &str = "hosts.json";

/// What a training run writes into its `--out`, besides `checkpoints/` and
/// TensorBoard's `events.out.tfevents.*`.
const RUN_FILES: [&str; 12] = [
    LAUNCH,
    HOSTS,
    "train-config.toml",
    "world.toml",
    "metrics.csv",
    "metrics.jsonl",
    "result.json",
    "initial.bpk",
    "best.bpk",
    "final.bpk",
    "curve.png",
    "curve.svg",
];

/// A file of `--out` that a fresh run removes (besides `checkpoints/`).
fn cleared_by_a_fresh_run(name: &str) -> bool {
    RUN_FILES.contains(&name) || name.starts_with("events.out.tfevents.")
}

/// A fresh run in `out`: what an earlier run wrote there is removed (its
/// checkpoints, so a later `--resume` cannot mix two runs; its weights,
/// metrics and event files, so none is taken for this run's). Nothing else
/// in the folder is touched.
pub fn fresh_out(out: &Path, launch: &Launch) -> Result<(), CommandError> {
    let checkpoints = out.join("checkpoints");
    if checkpoints.exists() {
        std::fs::remove_dir_all(&checkpoints)
            .map_err(crate::error::io("removing", &checkpoints))?;
    }
    if let Ok(entries) = std::fs::read_dir(out) {
        for e in entries.flatten() {
            if cleared_by_a_fresh_run(&e.file_name().to_string_lossy()) {
                std::fs::remove_file(e.path()).map_err(crate::error::io("removing", &e.path()))?;
            }
        }
    }
    std::fs::create_dir_all(out).map_err(crate::error::io("creating", out))?;
    std::fs::write(
        out.join(LAUNCH),
        serde_json::to_string_pretty(launch).expect("a launch serialises"),
    )
    .map_err(crate::error::io("writing", &out.join(LAUNCH)))
}

/// Why a training run could not start, resume or end well (the launcher's
/// own causes; a process's start and the transport are `RolloutError`s).
#[derive(Debug, thiserror::Error)]
pub enum TrainRunError {
    #[error("--resume: {}: {source}; is {} a training run's folder?", path.display(), out.display())]
    NotARun {
        out: PathBuf,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "--resume: {flag} differs from the interrupted run's ({}); resume with the same settings",
        path.display()
    )]
    Differs { flag: String, path: PathBuf },
    #[error("--resume: no whole checkpoint in {}", .0.display())]
    NoCheckpoint(PathBuf),
    #[error("--init-weights {}: {source}", path.display())]
    InitWeights {
        path: PathBuf,
        #[source]
        source: policy::WeightsError,
    },
    #[error(
        "--init-weights {} is a file of the run in --out {}, which a fresh run removes: copy it elsewhere or choose another --out",
        path.display(),
        out.display()
    )]
    InitWeightsInOut { path: PathBuf, out: PathBuf },
    #[error("interrupted; the run was stopped (its last checkpoint is kept)")]
    Interrupted,
    /// Over rollout hosts: one lost or failed, or the hosts never came.
    #[error("{0}")]
    HostsStopped(String),
    #[error("the learner (pid {pid}) stopped with {status}; the run was stopped")]
    LearnerFailed { pid: u32, status: String },
    #[error("the learner ended without a result")]
    NoResult,
    #[error("{who} stopped with {status} after the last update")]
    FailedAtEnd { who: String, status: String },
    #[error("{who} (pid {pid}) stopped with {status} during training; the run was stopped")]
    Failed {
        who: String,
        pid: u32,
        status: String,
    },
    #[error(
        "the learner (pid {pid}) has been stopped (SIGSTOP or a debugger) for {:.1} s: hung; the run was stopped",
        .stopped.as_secs_f64()
    )]
    LearnerStopped { pid: u32, stopped: Duration },
    #[error(
        "the learner (pid {pid}) showed no sign of life for {:.0} s (--learner-timeout-s): hung; the run was stopped",
        .quiet.as_secs_f64()
    )]
    LearnerSilent { pid: u32, quiet: Duration },
}

/// A file of the interrupted run in `out`, for `--resume`: its path and text.
fn run_file(out: &Path, name: &str) -> Result<(std::path::PathBuf, String), CommandError> {
    let path = out.join(name);
    let text = std::fs::read_to_string(&path).map_err(|source| TrainRunError::NotARun {
        out: out.to_path_buf(),
        path: path.clone(),
        source,
    })?;
    Ok((path, text))
}

/// Refuses a resume whose settings files would differ from the interrupted
/// run's: (flag, file in `out`, what this command resolves it to).
pub fn same_files(out: &Path, files: &[(&str, &str, String)]) -> Result<(), CommandError> {
    for (flag, name, now) in files {
        let (path, before) = run_file(out, name)?;
        if &before != now {
            return Err(TrainRunError::Differs {
                flag: flag.to_string(),
                path,
            }
            .into());
        }
    }
    Ok(())
}

/// The newest whole checkpoint of the run in `out` (the learner's state and
/// every world's), after checking that `launch` is that run's.
pub fn resume_point(out: &Path, launch: &Launch) -> Result<u64, CommandError> {
    let (path, text) = run_file(out, LAUNCH)?;
    let before: Launch = serde_json::from_str(&text)
        .map_err(crate::error::parse(&path, "not a launch record (--resume)"))?;
    let differs = [
        ("--policy", before.policy != launch.policy),
        ("--preset/--world", before.world_args != launch.world_args),
        ("--envs", before.envs != launch.envs),
        ("--seed", before.seed != launch.seed),
        ("--init-seed", before.init_seed != launch.init_seed),
        (
            "--init-weights",
            before.init_weights.as_ref().map(|w| w.crc32)
                != launch.init_weights.as_ref().map(|w| w.crc32),
        ),
    ];
    if let Some((flag, _)) = differs.iter().find(|(_, d)| *d) {
        return Err(TrainRunError::Differs {
            flag: flag.to_string(),
            path,
        }
        .into());
    }
    // The learner writes its state last, after the daemon wrote the worlds;
    // a folder with it but not every world is a run that ended there.
    let dir = out.join("checkpoints");
    learner::checkpoint::versions(&dir)
        .into_iter()
        .rev()
        .find(|&v| {
            (0..launch.envs)
                .all(|w| shm_schemas::training::checkpoint_world_file(&dir, v, w).is_file())
        })
        .ok_or_else(|| TrainRunError::NoCheckpoint(dir.clone()).into())
}

/// A line of the learner's stdout, as the launcher reads it.
pub enum LearnerLine {
    Progress(Box<MetricsRow>),
    Result(Box<Outcome>),
    /// A sign of life between progress lines (learner::alive).
    Alive,
}

fn spawn(cmd: &mut Command, name: &str) -> Result<Child, CommandError> {
    crate::rollout::dies_with_launcher(cmd)
        .stdin(Stdio::null())
        .spawn()
        .map_err(|source| {
            crate::rollout::RolloutError::Spawn {
                who: name.to_string(),
                source,
            }
            .into()
        })
}

/// Runs the training; returns the learner's result object.
pub fn run(
    t: &Training,
    mut on_progress: impl FnMut(&MetricsRow),
) -> Result<Outcome, CommandError> {
    let run_id = fresh_run_id();
    // This user's private iceoryx2 exists before any agent looks for it.
    shm_schemas::transport::config()?;
    // Only the agents started here may greet the daemon (docs/protocol.md).
    let token = shm_schemas::run::fresh_run_token()?;
    let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
    let mut children: Vec<(String, Child)> = Vec::new();
    if let Some((endpoint, secret)) = &t.listen {
        let mirror = start_mirror(t, &run_id, endpoint, secret)?;
        children.push((
            "the rollout hosts' side (skyfleet-hosts train-listen)".into(),
            mirror,
        ));
        if let Err(e) = await_mirror(&mut children[0].1, &t.out) {
            end_run(&mut children, &run_id, None);
            return Err(e);
        }
    } else {
        children.push(("env-daemon".into(), start_daemon(t, &run_id, &token)?));
    }
    let started = (|| -> Result<mpsc::Receiver<LearnerLine>, CommandError> {
        let worker = binary("agent-worker")?;
        // Over rollout hosts, their agents play.
        let local_agents = if t.listen.is_some() { 0 } else { t.workers };
        for shard in 0..local_agents {
            let mut c = Command::new(&worker);
            c.args([
                "--run-id",
                &run_id,
                "--shard",
                &shard.to_string(),
                "--policy",
                &t.policy,
            ])
            .args(["--device", "cpu"])
            .env(shm_schemas::run::RUN_TOKEN_ENV, &token)
            .stdout(Stdio::null());
            children.push((
                format!("agent of shard {shard}"),
                spawn(&mut c, "an agent")?,
            ));
        }
        let mut learner = Command::new(binary("learner")?);
        learner
            .args([
                "--run-id", &run_id, "--policy", &t.policy, "--device", &t.device,
            ])
            .args([
                "--decisions",
                &t.decisions.to_string(),
                "--seed",
                &t.seed.to_string(),
            ])
            .args(["--init-seed", &t.init_seed.to_string()])
            .args(
                t.init_weights
                    .iter()
                    .flat_map(|p| [std::ffi::OsStr::new("--init-weights"), p.as_os_str()]),
            )
            .arg("--out")
            .arg(&t.out)
            .stdout(Stdio::piped());
        if let Some(c) = &t.train_config {
            learner.arg("--config").arg(c);
        }
        if let Some(v) = t.resume {
            learner.args(["--resume-version", &v.to_string()]);
        }
        let mut child = spawn(&mut learner, "the learner")?;
        let stdout = child.stdout.take().expect("piped");
        children.push(("learner".into(), child));
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
            {
                let parsed = if line == "alive" {
                    Ok(LearnerLine::Alive)
                } else if let Some(j) = line.strip_prefix("progress ") {
                    serde_json::from_str(j).map(|r| LearnerLine::Progress(Box::new(r)))
                } else if let Some(j) = line.strip_prefix("result ") {
                    serde_json::from_str(j).map(|r| LearnerLine::Result(Box::new(r)))
                } else {
                    continue;
                };
                match parsed {
                    Ok(l) => {
                        if tx.send(l).is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        eprintln!(
                            "skyfleet: the learner printed a line this launcher cannot read: {e}"
                        )
                    }
                }
            }
        });
        Ok(rx)
    })();
    // The heartbeat watch outlives the play, as in a rollout (`end_run`).
    let watched = started.and_then(|rx| Ok((rx, HeartbeatWatch::new(&run_id)?)));
    let (outcome, heartbeat) = match watched {
        Ok((rx, mut heartbeat)) => {
            let watch = LearnerWatch::new(t.stall_timeout, t.learner_timeout);
            let outcome = supervise(&mut children, &rx, &mut on_progress, &mut heartbeat, watch);
            (outcome, Some(heartbeat))
        }
        Err(e) => (Err(e), None),
    };
    // Over rollout hosts, a failure most often starts there: named as the
    // mirror saw it (the learner then only saw its daemon go).
    let outcome = match outcome {
        Err(e) if t.listen.is_some() => Err(mirror_said(&mut children[0].1, &t.out).unwrap_or(e)),
        o => o,
    };
    end_run(&mut children, &run_id, heartbeat.as_ref());
    outcome
}

/// The mirror's failure, if it failed (given a second to end).
fn mirror_said(mirror: &mut Child, out: &Path) -> Option<CommandError> {
    let t0 = Instant::now();
    loop {
        match mirror.try_wait() {
            Ok(Some(status)) if !status.success() => {
                // A learner that failed on its own says more of it itself.
                return match mirror_stopped(out) {
                    Some(why) if why.starts_with("the learner") => None,
                    _ => Some(mirror_failed(out, mirror.id(), status)),
                };
            }
            Ok(None) if t0.elapsed() < Duration::from_secs(1) => {
                std::thread::sleep(Duration::from_millis(10))
            }
            _ => return None,
        }
    }
}

/// The run's env-daemon in training mode.
fn start_daemon(t: &Training, run_id: &str, token: &str) -> Result<Child, CommandError> {
    let mut daemon = Command::new(binary("env-daemon")?);
    daemon
        .args(["--run-id", run_id])
        .args(&t.world_args)
        .args([
            "--workers",
            &t.workers.to_string(),
            "--envs",
            &t.envs.to_string(),
        ])
        .args(["--seed", &t.seed.to_string(), "--policy-name", &t.policy])
        .args(["--train-batch", &t.batch.to_string()])
        .args([
            "--stall-timeout-ms",
            &t.stall_timeout.as_millis().to_string(),
        ])
        .env(shm_schemas::run::RUN_TOKEN_ENV, token)
        .stdout(Stdio::null());
    checkpoint_args(t, &mut daemon);
    spawn(&mut daemon, "env-daemon")
}

/// Where the worlds' checkpoints go, how often, and the one to resume
/// from: the same flags for the daemon and for skyfleet-hosts' mirror.
fn checkpoint_args(t: &Training, cmd: &mut Command) {
    if t.checkpoint_every > 0 {
        cmd.arg("--checkpoint-dir")
            .arg(t.out.join("checkpoints"))
            .args(["--checkpoint-every", &t.checkpoint_every.to_string()]);
    }
    if let Some(v) = t.resume {
        cmd.args(["--resume-version", &v.to_string()]);
    }
}

/// skyfleet-hosts' side of a run over rollout hosts: it takes the hosts'
/// worlds and mirrors them here as the learner's daemon.
fn start_mirror(
    t: &Training,
    run_id: &str,
    endpoint: &str,
    secret: &Path,
) -> Result<Child, CommandError> {
    // An interrupted run's books are not this one's (its `stopped` above all).
    let books = t.out.join(HOSTS);
    if books.exists() {
        std::fs::remove_file(&books).map_err(crate::error::io("removing", &books))?;
    }
    let mut cmd = Command::new(crate::commands::hosts::hosts_binary()?);
    cmd.args(["train-listen", "--listen", endpoint, "--run-id", run_id])
        .arg("--secret-file")
        .arg(secret)
        .args(&t.world_args)
        .args(["--policy", &t.policy, "--envs", &t.envs.to_string()])
        .args(["--seed", &t.seed.to_string()])
        .args(["--train-batch", &t.batch.to_string()])
        .args([
            "--stall-timeout-ms",
            &t.stall_timeout.as_millis().to_string(),
        ])
        .arg("--books")
        .arg(t.out.join(HOSTS))
        .stdout(Stdio::piped());
    checkpoint_args(t, &mut cmd);
    spawn(&mut cmd, "skyfleet-hosts train-listen")
}

/// Waits until every world is hosted (the mirror says `ready`), or the
/// mirror ends, or the run is interrupted.
fn await_mirror(mirror: &mut Child, out: &Path) -> Result<(), CommandError> {
    let stdout = mirror.stdout.take().expect("piped");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            if line == "ready" {
                let _ = tx.send(());
            }
        }
    });
    loop {
        if rx.recv_timeout(Duration::from_millis(50)).is_ok() {
            return Ok(());
        }
        if INTERRUPTED.load(Ordering::SeqCst) {
            return Err(TrainRunError::Interrupted.into());
        }
        if let Ok(Some(status)) = mirror.try_wait() {
            return Err(mirror_failed(out, mirror.id(), status));
        }
    }
}

/// The mirror's end, in its own words where it wrote them (hosts.json's
/// `stopped`: the host lost, failed or never come).
fn mirror_failed(out: &Path, pid: u32, status: std::process::ExitStatus) -> CommandError {
    match mirror_stopped(out) {
        Some(why) => TrainRunError::HostsStopped(why).into(),
        None => TrainRunError::Failed {
            who: "the rollout hosts' side (skyfleet-hosts train-listen)".into(),
            pid,
            status: describe(status),
        }
        .into(),
    }
}

/// Why the mirror says the run stopped (hosts.json's `stopped`).
fn mirror_stopped(out: &Path) -> Option<String> {
    std::fs::read_to_string(out.join(HOSTS))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["stopped"].as_str().map(str::to_string))
}

fn supervise(
    children: &mut [(String, Child)],
    rx: &mpsc::Receiver<LearnerLine>,
    on_progress: &mut impl FnMut(&MetricsRow),
    watch: &mut HeartbeatWatch,
    mut learner_watch: LearnerWatch,
) -> Result<Outcome, CommandError> {
    let learner = children.len() - 1;
    let mut result = None;
    loop {
        while let Ok(line) = rx.try_recv() {
            learner_watch.progressed();
            match line {
                LearnerLine::Progress(p) => on_progress(&p),
                LearnerLine::Result(r) => result = Some(*r),
                LearnerLine::Alive => {}
            }
        }
        if INTERRUPTED.load(Ordering::SeqCst) {
            return Err(TrainRunError::Interrupted.into());
        }
        // The learner's end decides; before it, any other exit is a failure.
        if let Ok(Some(status)) = children[learner].1.try_wait() {
            // Its reader ends with its stdout: take every last line.
            let t0 = Instant::now();
            while result.is_none() && t0.elapsed() < Duration::from_millis(run::END_GRACE_MS) {
                match rx.recv_timeout(Duration::from_millis(100)) {
                    Ok(LearnerLine::Result(r)) => result = Some(*r),
                    Ok(LearnerLine::Progress(p)) => on_progress(&p),
                    Ok(LearnerLine::Alive) => {}
                    Err(mpsc::RecvTimeoutError::Disconnected) => break,
                    Err(mpsc::RecvTimeoutError::Timeout) => {}
                }
            }
            if !status.success() {
                return Err(TrainRunError::LearnerFailed {
                    pid: children[learner].1.id(),
                    status: describe(status),
                }
                .into());
            }
            let result = result.ok_or(TrainRunError::NoResult)?;
            // The daemon and the agents end on the learner's last version.
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_millis(run::END_GRACE_MS)
                && children[..learner]
                    .iter_mut()
                    .any(|(_, c)| matches!(c.try_wait(), Ok(None)))
            {
                std::thread::sleep(Duration::from_millis(10));
            }
            if let Some((name, _, status)) = first_failed(&mut children[..learner]) {
                return Err(TrainRunError::FailedAtEnd { who: name, status }.into());
            }
            return Ok(result);
        }
        // The daemon and the agents end well on the learner's last version,
        // maybe before the learner has written its result; a failure is a
        // failure at once.
        if let Some((name, pid, status)) = first_failed(&mut children[..learner]) {
            return Err(TrainRunError::Failed {
                who: name,
                pid,
                status,
            }
            .into());
        }
        if matches!(children[0].1.try_wait(), Ok(None)) {
            watch.check(children[0].1.id())?;
        }
        learner_watch.check(children[learner].1.id())?;
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The launcher's look at a living learner: one stopped (SIGSTOP, a
/// debugger) for the stall bound, or printing no line (progress, or the
/// `alive` it prints at least once a second while it works) for the
/// learner timeout, is hung. The daemon waits for the learner as long as it
/// lives (its update and evaluations take what they take), so without this
/// a hung learner would hold the run for ever. A look long after the one
/// before (the launcher itself was stopped, Ctrl-Z with its children)
/// starts both clocks again.
pub(crate) struct LearnerWatch {
    stall: Duration,
    timeout: Duration,
    /// A line came since the last look.
    spoke: bool,
    quiet: Silence,
    /// Since the last look that found the learner running.
    stopped: Silence,
    last_look: Instant,
}

impl LearnerWatch {
    pub(crate) fn new(stall: Duration, timeout: Duration) -> LearnerWatch {
        let now = Instant::now();
        LearnerWatch {
            stall,
            timeout,
            spoke: false,
            quiet: Silence::new(now),
            stopped: Silence::new(now),
            last_look: now,
        }
    }

    fn progressed(&mut self) {
        self.spoke = true;
    }

    /// Looks (every [`run::LOOK_MS`], as every watcher of a run) at the learner `pid`.
    fn check(&mut self, pid: u32) -> Result<(), CommandError> {
        let now = Instant::now();
        if now - self.last_look < Duration::from_millis(run::LOOK_MS) {
            return Ok(());
        }
        self.last_look = now;
        let stopped = shm_schemas::transport::process_stopped(pid);
        let stopped_for = self.stopped.look(now, !stopped);
        if stopped && stopped_for >= self.stall {
            return Err(TrainRunError::LearnerStopped {
                pid,
                stopped: stopped_for,
            }
            .into());
        }
        let quiet = self.quiet.look(now, std::mem::take(&mut self.spoke));
        if quiet >= self.timeout {
            return Err(TrainRunError::LearnerSilent { pid, quiet }.into());
        }
        Ok(())
    }
}

/// A bar over the decision budget, its message the latest update's figures.
pub fn show(bar: &ProgressBar, p: &MetricsRow) {
    bar.set_position(p.decisions);
    bar.set_message(format!(
        "v{} ep {} reward {:.1} fulfil {:.1}% pi {:.3} v {:.3} kl {:.4} clip {:.2} {:.0} dec/s",
        p.version,
        p.episodes,
        p.fleet_reward,
        p.fulfilment_pct,
        p.stats.policy_loss,
        p.stats.value_loss,
        p.stats.approx_kl,
        p.stats.clip_fraction,
        p.decisions_per_s,
    ));
}
