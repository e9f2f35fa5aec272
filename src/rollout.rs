//! `skyfleet rollout`: starts env-daemon and one agent per worker slot as
//! separate OS processes, shows progress, prints the metrics, and leaves no
//! process and no shared memory of the run behind (on success, on failure,
//! and on Ctrl-C).

use indicatif::ProgressBar;
use shm_schemas::{run, transport};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub(crate) static INTERRUPTED: AtomicBool = AtomicBool::new(false);

pub struct Rollout {
    /// `--preset NAME` or `--config FILE`, passed on to the daemon.
    pub world_args: Vec<String>,
    pub workers: u32,
    pub envs: u32,
    pub threads: u32,
    /// What each agent-worker plays (`--policy`).
    pub policy: String,
    /// How the report (and a recording) names what played: the policy,
    /// "NET (mode)" for a network's mode, "agent" for a plugged-in one.
    pub label: String,
    pub episodes: u64,
    pub seed: u64,
    pub agent_cmd: Option<String>,
    pub run_id: Option<String>,
    pub action_timeout_ms: u64,
    pub busy_poll: bool,
    /// Extra arguments for every agent-worker (test hooks).
    pub agent_args: Vec<String>,
    /// Extra arguments for the daemon (test hooks).
    pub daemon_args: Vec<String>,
}

/// What ends a rollout (or a training run's supervision) before its result.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error("{} not found (build the whole workspace: cargo build --workspace)", .0.display())]
    NoBinary(PathBuf),
    #[error("run id `{0}` must be 1 to 32 characters of [A-Za-z0-9_-]")]
    RunId(String),
    #[error(transparent)]
    Token(#[from] shm_schemas::run::TokenError),
    #[error("starting {who}: {source}")]
    Spawn { who: String, source: std::io::Error },
    #[error(transparent)]
    Transport(#[from] transport::TransportError),
    #[error("interrupted; the run was stopped")]
    Interrupted,
    /// An agent (or the learner) exited with a failure while the daemon lived.
    #[error("{who} (pid {pid}) stopped with {status}; the run was stopped")]
    ChildFailed {
        who: String,
        pid: u32,
        status: String,
    },
    #[error("env-daemon ended without a result")]
    NoResult,
    #[error("env-daemon stopped with {0}")]
    DaemonFailed(String),
    #[error("env-daemon's result line does not parse: {0}")]
    BadResult(#[from] serde_json::Error),
    #[error("env-daemon (pid {pid}) made no heartbeat in {secs} s: hung; the run was stopped")]
    NoHeartbeat { pid: u32, secs: u64 },
    #[error(
        "env-daemon (pid {pid}) is alive but has not beaten for {:.1} s (hung or stopped); the run was stopped",
        silent.as_secs_f64()
    )]
    DaemonSilent { pid: u32, silent: Duration },
}

/// Where env-daemon and agent-worker are: `SKYFLEET_BIN_DIR`, else beside this executable.
fn bin_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("SKYFLEET_BIN_DIR") {
        return PathBuf::from(d);
    }
    std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("."))
}

pub(crate) fn binary(name: &str) -> Result<PathBuf, RolloutError> {
    let p = bin_dir().join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(RolloutError::NoBinary(p))
    }
}

pub(crate) fn fresh_run_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("r{}x{nanos:x}", std::process::id())
}

/// A child that dies with the launcher: the kernel sends it SIGTERM when
/// the launcher dies (SIGKILL included), and the daemon and agents end their
/// run cleanly on SIGTERM. Spawn from the thread that lives as long as the
/// run (the kernel watches the forking thread).
pub(crate) fn dies_with_launcher(cmd: &mut Command) -> &mut Command {
    use std::os::unix::process::CommandExt;
    let launcher = std::process::id() as i32;
    // SAFETY: prctl, getppid and raise are async-signal-safe; nothing else
    // runs between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The launcher may have died before the prctl took hold.
            if libc::getppid() != launcher {
                libc::raise(libc::SIGTERM);
            }
            Ok(())
        })
    }
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on a pid we spawned and have not yet reaped.
    unsafe {
        libc::kill(child.id() as i32, sig);
    }
}

/// Asks every live child to stop (SIGINT), then kills what is left after 3 s.
pub(crate) fn stop_all(children: &mut [(String, Child)]) {
    for (_, c) in children.iter_mut() {
        if matches!(c.try_wait(), Ok(None)) {
            signal(c, libc::SIGINT);
        }
    }
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(run::STOP_GRACE_MS) {
        if children
            .iter_mut()
            .all(|(_, c)| !matches!(c.try_wait(), Ok(None)))
        {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    for (name, c) in children.iter_mut() {
        if matches!(c.try_wait(), Ok(None)) {
            eprintln!("skyfleet: {name} did not stop; killing it");
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The first of `children` that has exited with a failure: its name, pid
/// and status, described.
pub(crate) fn first_failed(children: &mut [(String, Child)]) -> Option<(String, u32, String)> {
    children
        .iter_mut()
        .find_map(|(name, child)| match child.try_wait() {
            Ok(Some(status)) if !status.success() => {
                Some((name.clone(), child.id(), describe(status)))
            }
            _ => None,
        })
}

pub(crate) fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "an unknown status".into(),
    }
}

/// The daemon's result line.
pub type DaemonResult = shm_schemas::result::RunResult<world::EvalReport>;

/// Plays the rollout; returns the daemon's result.
pub fn run(r: &Rollout, bar: &ProgressBar) -> Result<DaemonResult, RolloutError> {
    let run_id = r.run_id.clone().unwrap_or_else(fresh_run_id);
    if !shm_schemas::run::valid_run_id(&run_id) {
        return Err(RolloutError::RunId(run_id));
    }
    // This user's private iceoryx2 exists before any agent looks for it.
    transport::config()?;
    // Only the agents started here may greet the daemon (docs/protocol.md).
    let token = shm_schemas::run::fresh_run_token()?;
    let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
    let mut daemon_cmd = Command::new(binary("env-daemon")?);
    daemon_cmd
        .args(["--run-id", &run_id])
        .args(&r.world_args)
        .args([
            "--workers",
            &r.workers.to_string(),
            "--envs",
            &r.envs.to_string(),
        ])
        .args([
            "--threads",
            &r.threads.to_string(),
            "--episodes",
            &r.episodes.to_string(),
        ])
        .args(["--seed", &r.seed.to_string(), "--policy-name", &r.label])
        .args(["--action-timeout-ms", &r.action_timeout_ms.to_string()])
        .args(&r.daemon_args)
        .env(shm_schemas::run::RUN_TOKEN_ENV, &token)
        .stdout(Stdio::piped())
        .stdin(Stdio::null());
    if r.busy_poll {
        daemon_cmd.arg("--busy-poll");
    }
    let mut daemon = dies_with_launcher(&mut daemon_cmd)
        .spawn()
        .map_err(|source| RolloutError::Spawn {
            who: "env-daemon".into(),
            source,
        })?;
    let stdout = daemon.stdout.take().expect("piped");
    let (tx, rx) = mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut children: Vec<(String, Child)> = vec![("env-daemon".into(), daemon)];
    for shard in 0..r.workers {
        let mut cmd = match &r.agent_cmd {
            Some(line) => {
                let mut c = Command::new("sh");
                c.arg("-c")
                    .arg(format!("exec {line} --run-id {run_id} --shard {shard}"));
                c
            }
            None => {
                let mut c = Command::new(binary("agent-worker")?);
                c.args([
                    "--run-id",
                    &run_id,
                    "--shard",
                    &shard.to_string(),
                    "--policy",
                    &r.policy,
                ]);
                c.args(&r.agent_args);
                if r.busy_poll {
                    c.arg("--busy-poll");
                }
                c
            }
        };
        cmd.env("SKYFLEET_RUN_ID", &run_id)
            .env(shm_schemas::run::RUN_TOKEN_ENV, &token)
            .env("SKYFLEET_SHARD", shard.to_string())
            .env("SKYFLEET_POLICY", &r.policy);
        cmd.stdin(Stdio::null());
        match dies_with_launcher(&mut cmd).spawn() {
            Ok(c) => children.push((format!("agent of shard {shard}"), c)),
            Err(source) => {
                stop_all(&mut children);
                return Err(RolloutError::Spawn {
                    who: format!("the agent of shard {shard}"),
                    source,
                });
            }
        }
    }
    // The watch's node outlives the play: it removes what the dead left
    // once every child is stopped, as a node of its own would on creation
    // and drop (each a pass over every node: seconds on a loaded machine,
    // spent before the children hear their stop).
    let (outcome, watch) = match HeartbeatWatch::new(&run_id) {
        Ok(mut w) => (supervise(&mut children, &rx, reader, bar, &mut w), Some(w)),
        Err(e) => (Err(e), None),
    };
    end_run(&mut children, &run_id, watch.as_ref());
    outcome
}

/// The daemon's `result {json}` line, typed: a field renamed or missing on
/// either side is an error here, never a zero.
fn parse_result(json: &str) -> Result<DaemonResult, RolloutError> {
    Ok(serde_json::from_str(json)?)
}

/// Stops whatever of a run still lives and removes what a killed process
/// left in shared memory, through `watch`'s node where there is one.
pub(crate) fn end_run(
    children: &mut [(String, Child)],
    run_id: &str,
    watch: Option<&HeartbeatWatch>,
) {
    stop_all(children);
    match watch {
        Some(w) => {
            transport::cleanup_dead_nodes(&w.node);
        }
        None => {
            if let Ok(node) = transport::node(&format!("skyfleet/{run_id}/launcher")) {
                transport::cleanup_dead_nodes(&node);
            }
        }
    }
}

fn supervise(
    children: &mut [(String, Child)],
    rx: &mpsc::Receiver<String>,
    reader: std::thread::JoinHandle<()>,
    bar: &ProgressBar,
    watch: &mut HeartbeatWatch,
) -> Result<DaemonResult, RolloutError> {
    let mut result = None;
    let take = |line: String, result: &mut Option<DaemonResult>| -> Result<(), RolloutError> {
        if let Some(n) = line.strip_prefix("progress ") {
            bar.set_position(n.trim().parse().unwrap_or(0));
        } else if let Some(json) = line.strip_prefix("result ") {
            *result = Some(parse_result(json)?);
        }
        Ok(())
    };
    let mut reader = Some(reader);
    loop {
        while let Ok(line) = rx.try_recv() {
            take(line, &mut result)?;
        }
        if INTERRUPTED.load(Ordering::SeqCst) {
            return Err(RolloutError::Interrupted);
        }
        // The daemon first: once it has ended well, an agent's exit is no failure.
        let daemon_status = children[0].1.try_wait().ok().flatten();
        if daemon_status.is_none()
            && let Some((who, pid, status)) = first_failed(&mut children[1..])
        {
            return Err(RolloutError::ChildFailed { who, pid, status });
        }
        if daemon_status.is_none() {
            watch.check(children[0].1.id())?;
        }
        if let Some(status) = daemon_status {
            // Its stdout is closed: the reader ends after its last line.
            if let Some(r) = reader.take() {
                let _ = r.join();
            }
            while let Ok(line) = rx.try_recv() {
                take(line, &mut result)?;
            }
            return match (status.success(), result) {
                (true, Some(r)) => {
                    // Agents exit on the daemon's STOP; give them a moment.
                    let t0 = Instant::now();
                    while t0.elapsed() < Duration::from_millis(run::STOP_GRACE_MS)
                        && children[1..]
                            .iter_mut()
                            .any(|(_, c)| matches!(c.try_wait(), Ok(None)))
                    {
                        std::thread::sleep(Duration::from_millis(10));
                    }
                    Ok(r)
                }
                (true, None) => Err(RolloutError::NoResult),
                (false, _) => Err(RolloutError::DaemonFailed(describe(status))),
            };
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The launcher's look at a running daemon's heartbeat (the agents' own
/// watch is `transport::DaemonWatch`): a daemon that is
/// alive but silent (hung, or stopped with SIGSTOP) stops the run.
pub(crate) struct HeartbeatWatch {
    run_id: String,
    node: transport::IpcNode,
    heartbeat: Option<transport::Heartbeat>,
    since: Instant,
    last_look: Instant,
}

impl HeartbeatWatch {
    pub(crate) fn new(run_id: &str) -> Result<HeartbeatWatch, RolloutError> {
        Ok(HeartbeatWatch {
            run_id: run_id.to_string(),
            node: transport::node(&format!("skyfleet/{run_id}/launcher"))?,
            heartbeat: None,
            since: Instant::now(),
            last_look: Instant::now(),
        })
    }

    /// Looks (every `LOOK_MS`) at the heartbeat of the daemon `pid`.
    pub(crate) fn check(&mut self, pid: u32) -> Result<(), RolloutError> {
        if self.last_look.elapsed() < Duration::from_millis(shm_schemas::run::LOOK_MS) {
            return Ok(());
        }
        self.last_look = Instant::now();
        if self.heartbeat.is_none() {
            // It exists once the daemon has made its services; until then
            // the daemon's own exit (or the hello timeout) speaks.
            self.heartbeat = transport::Heartbeat::open(&self.node, &self.run_id).ok();
            if self.heartbeat.is_none()
                && self.since.elapsed()
                    > Duration::from_millis(shm_schemas::run::HELLO_TIMEOUT_MS * 2)
            {
                return Err(RolloutError::NoHeartbeat {
                    pid,
                    secs: shm_schemas::run::HELLO_TIMEOUT_MS * 2 / 1000,
                });
            }
        }
        if let Some(quiet) = self.heartbeat.as_mut().and_then(|h| h.silent()) {
            return Err(RolloutError::DaemonSilent { pid, silent: quiet });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line() -> serde_json::Value {
        let report = world::ReportBuilder::default().finish("greedy", 1, 0.5);
        let r = DaemonResult {
            report,
            rejected: Default::default(),
            shards: 1,
            worlds: 2,
            threads: 1,
            round_trips: 7,
            published: 0,
            unbalanced_episodes: 0,
            seconds: 0.5,
        };
        serde_json::to_value(&r).unwrap()
    }

    #[test]
    fn the_result_line_parses_and_a_renamed_field_is_an_error() {
        let good = line();
        let r = parse_result(&good.to_string()).unwrap();
        assert_eq!((r.round_trips, r.worlds), (7, 2));
        // A renamed field, on either level, no longer reads as zero.
        let mut renamed = good.clone();
        let trips = renamed
            .as_object_mut()
            .unwrap()
            .remove("round_trips")
            .unwrap();
        renamed["round_trip"] = trips;
        let err = parse_result(&renamed.to_string()).unwrap_err().to_string();
        assert!(err.contains("round_trip"), "{err}");
        let mut inner = good.clone();
        let v = inner["report"]
            .as_object_mut()
            .unwrap()
            .remove("fleet_reward")
            .unwrap();
        inner["report"]["fleet_rewards"] = v;
        assert!(parse_result(&inner.to_string()).is_err());
        assert!(parse_result("{not json").is_err());
    }
}
