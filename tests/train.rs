//! `skyfleet train` end to end: env-daemon, agent-worker processes and the
//! learner over real shared memory, a small budget.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn skyfleet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skyfleet"))
}

fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("skyfleet-train-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small, fast schedule: batches of 240 decisions, a high learning rate.
fn small_config(dir: &Path) -> PathBuf {
    let p = dir.join("train.toml");
    std::fs::write(
        &p,
        "batch_decisions = 240\nminibatch = 48\nepochs = 3\nlr_start = 1e-3\nlr_end = 1e-3\neval_every = 4\neval_episodes = 10\ncheckpoint_every = 4\n",
    )
    .unwrap();
    p
}

fn eval_reward(args: &[&str]) -> f64 {
    let out = skyfleet()
        .args([
            "eval",
            "--preset",
            "train-oneshot",
            "--episodes",
            "30",
            "--seed",
            "4242",
            "--json",
        ])
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    v["fleet_reward"]["mean"].as_f64().unwrap()
}

#[test]
fn a_short_training_run_learns_and_accounts_for_every_sample() {
    let dir = scratch("learns");
    let cfg = small_config(&dir);
    let out_dir = dir.join("run");
    // An earlier run's outputs in --out are not taken for this run's; the
    // user's own files there stay.
    std::fs::create_dir_all(&out_dir).unwrap();
    for f in ["events.out.tfevents.1.earlier", "best.bpk", "mine.txt"] {
        std::fs::write(out_dir.join(f), "earlier").unwrap();
    }
    let out = skyfleet()
        .args([
            "train",
            "--preset",
            "train-oneshot",
            "--policy",
            "hetgat-encdec-masked-ego",
        ])
        .args([
            "--decisions",
            "4800",
            "--workers",
            "2",
            "--envs",
            "8",
            "--seed",
            "1",
            "--json",
        ])
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "train failed: {err}");
    let r: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert!(!out_dir.join("events.out.tfevents.1.earlier").exists());
    assert_ne!(std::fs::read(out_dir.join("best.bpk")).unwrap(), b"earlier");
    assert!(out_dir.join("mine.txt").exists());
    // Nothing lost, everything counted: published = used + dropped.
    let dropped = &r["dropped"];
    let reasons = [
        "no_action",
        "stale_version",
        "no_successor",
        "unreadable",
        "bad_depot",
    ];
    let dropped_total: u64 = reasons.iter().map(|k| dropped[*k].as_u64().unwrap()).sum();
    let published = r["published"].as_u64().unwrap();
    let used = r["used"].as_u64().unwrap();
    assert_eq!(r["not_received"], 0, "{r}");
    assert_eq!(published, used + dropped_total, "{r}");
    assert_eq!(dropped["no_action"], 0, "no fallback in an honest run: {r}");
    assert_eq!(
        dropped["bad_depot"], 0,
        "the project's workers name real depots: {r}"
    );
    assert_eq!(
        dropped["stale_version"], 0,
        "synchronous: every decision of update k is version k: {r}"
    );
    assert!(used >= 4800, "{r}");
    // Every file a user looks for.
    for f in [
        "metrics.csv",
        "metrics.jsonl",
        "curve.svg",
        "curve.png",
        "final.bpk",
        "best.bpk",
        "initial.bpk",
        "train-config.toml",
        "world.toml",
        "result.json",
    ] {
        assert!(out_dir.join(f).is_file(), "{f} missing");
    }
    let updates = r["updates"].as_u64().unwrap();
    let csv = std::fs::read_to_string(out_dir.join("metrics.csv")).unwrap();
    assert_eq!(
        csv.lines().count() as u64,
        updates + 1,
        "a header and a row per update"
    );
    assert!(
        std::fs::read_dir(out_dir.join("checkpoints"))
            .unwrap()
            .count()
            >= 2
    );
    // The learner's pass over each window (the log-probabilities it trains
    // on) agrees with the workers' to rounding: the same network, the
    // version that acted, not the one after the step.
    for line in std::fs::read_to_string(out_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
    {
        let row: Value = serde_json::from_str(line).unwrap();
        let gap = row["acting_log_prob_gap"].as_f64().unwrap();
        assert!(gap < 1e-4, "update {}: acting gap {gap}", row["update"]);
    }
    // TensorBoard's own reader sees a point per update.
    let seen = tensorboard(
        &out_dir,
        "s = a.Scalars('train/fleet_reward')\n\
         print(len(s), s[-1].step, len(a.Scalars('ppo/approx_kl')), len(a.Scalars('eval/fleet_reward')))",
    );
    assert_eq!(
        seen[0], updates,
        "one fleet-reward point per update: {seen:?}"
    );
    assert_eq!(
        seen[1], used,
        "the last point's step is the decisions trained on"
    );
    assert_eq!(seen[2], updates);
    assert!(seen[3] >= 2, "evaluations logged: {seen:?}");
    // Learned: the trained policy beats its own initialisation and random
    // on episode seeds it never trained on.
    let f = |p: &Path| p.to_str().unwrap().to_string();
    let net = "hetgat-encdec-masked-ego";
    let trained = eval_reward(&["--policy", net, "--weights", &f(&out_dir.join("final.bpk"))]);
    let initial = eval_reward(&[
        "--policy",
        net,
        "--weights",
        &f(&out_dir.join("initial.bpk")),
    ]);
    let random = eval_reward(&["--policy", "random"]);
    assert!(
        trained > initial + 5.0,
        "trained {trained} vs its initialisation {initial}"
    );
    assert!(
        trained > random + 20.0,
        "trained {trained} vs random {random}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Pids whose command line (arguments joined by spaces) contains `needle`.
fn pids_of(needle: &str) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        if let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>()
            && pid != std::process::id() as i32
            && cmdline(pid).contains(needle)
        {
            out.push(pid);
        }
    }
    out
}

/// The schedule of the resume and serial tests: HetGCN (the smallest
/// network), `decisions` in windows of 240, a checkpoint every 2 versions.
fn hetgcn_config(dir: &Path, decisions: u64) -> PathBuf {
    let cfg = dir.join("train.toml");
    std::fs::write(
        &cfg,
        format!(
            "batch_decisions = 240\nminibatch = 48\nepochs = 2\nlr_start = 1e-3\nlr_end = 1e-4\n\
             lr_decay_decisions = {decisions}\neval_every = 3\neval_episodes = 2\ncheckpoint_every = 2\n"
        ),
    )
    .unwrap();
    cfg
}

/// `skyfleet train` of that schedule on 4 worlds, seed 3, into `out`.
fn hetgcn_train(cfg: &Path, decisions: u64, out: &Path) -> Command {
    let mut c = skyfleet();
    c.args(["train", "--preset", "train-oneshot", "--policy", "hetgcn"])
        .args([
            "--decisions",
            &decisions.to_string(),
            "--envs",
            "4",
            "--seed",
            "3",
        ])
        .args(["--json", "--config"])
        .arg(cfg)
        .arg("--out")
        .arg(out);
    c
}

/// A HetGCN run's final weights (compared as numbers: a weights file
/// carries random tensor ids).
fn final_weights(d: &Path) -> Vec<f32> {
    let device = policy::device("cpu").unwrap();
    let net = policy::PolicyNet::new(policy::Architecture::HetGcn, &device);
    policy::weights::flatten(&policy::load_weights(net, &d.join("final.bpk")).unwrap())
}

/// A run's metrics rows, without what measures time.
fn untimed_rows(d: &Path) -> Vec<Value> {
    std::fs::read_to_string(d.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| untimed(&serde_json::from_str(l).unwrap()))
        .collect()
}

/// The fields of a metrics row that do not measure time.
fn untimed(row: &Value) -> Value {
    let mut row = row.clone();
    let o = row.as_object_mut().unwrap();
    o.retain(|k, _| !k.ends_with("_s") && !k.ends_with("per_s"));
    row
}

/// Numbers a Python snippet prints about the event files in `dir`, read by
/// TensorBoard's own reader (`a`, an EventAccumulator, already loaded).
fn tensorboard(dir: &Path, snippet: &str) -> Vec<u64> {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(
        python.is_file(),
        "run scripts/setup.sh first: {} is missing",
        python.display()
    );
    let read = Command::new(&python)
        .arg("-c")
        .arg(format!(
            "import sys\n\
             from tensorboard.backend.event_processing.event_accumulator import EventAccumulator\n\
             a = EventAccumulator(sys.argv[1]); a.Reload()\n{snippet}"
        ))
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        read.status.success(),
        "{}",
        String::from_utf8_lossy(&read.stderr)
    );
    String::from_utf8_lossy(&read.stdout)
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect()
}

/// A learner killed mid-run stops the run with its name; `--resume` goes on
/// from the last checkpoint and ends exactly where the uninterrupted run
/// ends (the same weights to the bit, the same metrics), with another
/// number of workers.
#[test]
fn a_killed_learner_stops_the_run_and_resume_ends_as_if_uninterrupted() {
    let dir = scratch("kill");
    let cfg = hetgcn_config(&dir, 1920);
    let train = |out_dir: &Path, workers: &str| {
        let mut c = hetgcn_train(&cfg, 1920, out_dir);
        c.args(["--workers", workers]);
        c
    };
    let whole = dir.join("whole");
    let out = train(&whole, "1").output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let out_dir = dir.join("run");
    let child = train(&out_dir, "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Once the first checkpoint is whole, kill the learner.
    let t0 = Instant::now();
    let checkpoint = out_dir.join("checkpoints/v00002/learner.json");
    while !checkpoint.is_file() {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no checkpoint within 120 s"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let pattern = format!("--out {}", out_dir.display());
    let pids: Vec<i32> = pids_of(&pattern)
        .into_iter()
        .filter(|&p| cmdline(p).contains("--run-id"))
        .collect();
    assert_eq!(pids.len(), 1, "one learner: {pids:?}");
    // This run's daemon and agent (found by the learner's run id).
    let run_id = cmdline(pids[0])
        .split(' ')
        .skip_while(|a| *a != "--run-id")
        .nth(1)
        .unwrap()
        .to_string();
    let others = pids_of(&format!("--run-id {run_id} "));
    assert!(others.len() >= 3, "daemon, agent and learner: {others:?}");
    unsafe { libc_kill(pids[0], 9) };
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("the learner") && err.contains("signal 9"),
        "{err}"
    );
    // No process of the run is left, and no shared memory of it.
    assert!(
        pids_of(&format!("--run-id {run_id} ")).is_empty(),
        "processes of the run are left"
    );
    let left = shm_schemas::transport::services_of_run(&run_id);
    assert!(
        left.is_empty(),
        "services of run {run_id} left behind: {left:?}"
    );

    // Another seed is not the same run.
    let refused = skyfleet()
        .args(["train", "--preset", "train-oneshot", "--policy", "hetgcn"])
        .args([
            "--decisions",
            "1920",
            "--envs",
            "4",
            "--seed",
            "4",
            "--resume",
        ])
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("--seed"), "{err}");

    // What the killed run had done after its last checkpoint, to be redone.
    let before: Vec<Value> = std::fs::read_to_string(out_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let out = train(&out_dir, "2").arg("--resume").output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    let from = r["resumed_from_version"].as_u64().unwrap();
    assert!(from >= 2 && from.is_multiple_of(2), "{r}");
    // It reports the decisions lost with the kill (played again), no more.
    let at = |u: u64| {
        before
            .iter()
            .find(|row| row["update"] == u)
            .map_or(0, |row| row["decisions"].as_u64().unwrap())
    };
    let reached = before
        .iter()
        .map(|row| row["decisions"].as_u64().unwrap())
        .max()
        .unwrap();
    assert_eq!(
        r["decisions_redone"].as_u64(),
        Some(reached - at(from)),
        "{r}"
    );
    let weights = final_weights;
    let (resumed, uninterrupted) = (weights(&out_dir), weights(&whole));
    let gap = resumed
        .iter()
        .zip(&uninterrupted)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        resumed == uninterrupted,
        "the resumed run's weights are the uninterrupted run's (largest gap {gap})"
    );
    let rows = untimed_rows;
    assert_eq!(rows(&out_dir), rows(&whole));
    let whole_r: Value =
        serde_json::from_str(&std::fs::read_to_string(whole.join("result.json")).unwrap()).unwrap();
    for k in [
        "published",
        "used",
        "dropped",
        "episodes",
        "best_eval_fleet_reward",
    ] {
        assert_eq!(r[k], whole_r[k], "{k}");
    }
    // TensorBoard sees one point per update, its steps increasing.
    let steps = tensorboard(
        &out_dir,
        "print(' '.join(str(s.step) for s in a.Scalars('train/fleet_reward')))",
    );
    assert_eq!(steps.len(), 8, "{steps:?}");
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "{steps:?}");

    // Resuming the finished run trains nothing more: the same weights,
    // the same rows, and the daemon stops at once.
    let again = train(&out_dir, "2").arg("--resume").output().unwrap();
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    let r2: Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(r2["updates"], r["updates"], "{r2}");
    assert_eq!(r2["decisions"], r["decisions"], "{r2}");
    assert!(weights(&out_dir) == uninterrupted, "one update more");
    assert_eq!(rows(&out_dir), rows(&whole));
    std::fs::remove_dir_all(&dir).ok();
}

fn cmdline(pid: i32) -> String {
    std::fs::read_to_string(format!("/proc/{pid}/cmdline"))
        .unwrap_or_default()
        .replace('\0', " ")
}

unsafe extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

/// The learner's update on burn-wgpu (a software Vulkan device where there
/// is no GPU): a tiny budget, the same accounting.
#[cfg(feature = "gpu")]
#[test]
fn on_the_gpu_the_learner_trains_a_tiny_budget() {
    let dir = scratch("gpu");
    let p = dir.join("train.toml");
    std::fs::write(
        &p,
        "batch_decisions = 96\nminibatch = 48\nepochs = 1\neval_every = 0\n",
    )
    .unwrap();
    let out_dir = dir.join("run");
    let out = skyfleet()
        .args(["train", "--preset", "train-oneshot", "--policy", "hetgat"])
        .args([
            "--decisions",
            "96",
            "--envs",
            "4",
            "--device",
            "wgpu",
            "--json",
        ])
        .arg("--config")
        .arg(&p)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["updates"], 1, "{r}");
    assert!(r["used"].as_u64().unwrap() >= 96, "{r}");
    assert!(out_dir.join("final.bpk").is_file());
    std::fs::remove_dir_all(&dir).ok();
}

/// A training run in `out` with a long budget and short bounds, for faults.
fn spawn_faulty_run(out: &Path, extra: &[&str]) -> std::process::Child {
    let cfg = out.with_extension("toml");
    std::fs::write(
        &cfg,
        "batch_decisions = 240\nminibatch = 48\nepochs = 2\neval_every = 0\ncheckpoint_every = 2\n",
    )
    .unwrap();
    skyfleet()
        .args(["train", "--preset", "train-oneshot", "--policy", "hetgcn"])
        .args(["--decisions", "1000000", "--envs", "4", "--workers", "2"])
        .args(["--json", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(out)
        .args(extra)
        .args(match extra.contains(&"--stall-timeout-ms") {
            true => &[][..],
            false => &["--stall-timeout-ms", "2000"][..],
        })
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The learner of the run in `out` once it is up, and its run id.
fn learner_of(out: &Path, launcher: &mut std::process::Child) -> (i32, String) {
    let t0 = Instant::now();
    loop {
        if let Some(status) = launcher.try_wait().unwrap() {
            panic!("the launcher ended ({status}) before its learner was up");
        }
        let found: Vec<i32> = pids_of(&format!("--out {}", out.display()))
            .into_iter()
            .filter(|&p| cmdline(p).contains("--run-id"))
            .collect();
        if let [pid] = found[..] {
            let run = cmdline(pid)
                .split(' ')
                .skip_while(|a| *a != "--run-id")
                .nth(1)
                .unwrap()
                .to_string();
            return (pid, run);
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "no learner up");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The launcher's output once it ends; one still running after `within`
/// (a fault nobody noticed) is killed, and its output shows it.
fn wait_or_kill(
    mut child: std::process::Child,
    run: &str,
    within: Duration,
) -> std::process::Output {
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() && t0.elapsed() < within {
        std::thread::sleep(Duration::from_millis(20));
    }
    if child.try_wait().unwrap().is_none() {
        // The run's processes hold the launcher's stderr open: they go too.
        let _ = child.kill();
        for pid in pids_of(&format!("--run-id {run} ")) {
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
    }
    child.wait_with_output().unwrap()
}

/// Waits (at most `within`) until no process of run `run` is left.
fn assert_none_left(run: &str, within: Duration, what: &str) {
    let t0 = Instant::now();
    while !pids_of(&format!("--run-id {run} ")).is_empty() {
        assert!(
            t0.elapsed() < within,
            "{what}: processes of the run are left"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Kills every process whose command line holds `needle` when dropped: a
/// failing test leaves no run behind (a stopped one holds pipes open).
struct KillOnDrop(String);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        for pid in pids_of(&self.0) {
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
    }
}

/// The launcher's stderr, line by line as it comes, each with when it came.
fn stderr_lines(child: &mut std::process::Child) -> std::sync::mpsc::Receiver<(Instant, String)> {
    use std::io::BufRead;
    let stderr = child.stderr.take().expect("stderr piped");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send((Instant::now(), line));
        }
    });
    rx
}

/// A seeded loop of faults during training, each at a random moment after
/// the first update: the learner, the daemon or a worker killed or
/// stopped, the launcher killed, and a stopped learner under a learner
/// timeout shorter than its stall bound. Each is noticed (a death within
/// 2 s: the first line on stderr) and named, the run stops with an error,
/// no process is left, and the next run's start removes what the dead
/// left in shared memory.
#[test]
fn chaos_in_training_every_fault_is_noticed_named_and_leaves_nothing() {
    let dir = scratch("chaos");
    let _guard = KillOnDrop(format!("--out {}", dir.display()));
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut draw = move |n: u64| {
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        state.wrapping_mul(0x9E37_79B9_7F4A_7C15) % n
    };
    let faults = [
        ("learner", libc::SIGKILL),
        ("learner", libc::SIGSTOP),
        ("daemon", libc::SIGKILL),
        ("daemon", libc::SIGSTOP),
        ("worker", libc::SIGKILL),
        ("worker", libc::SIGSTOP),
        ("launcher", libc::SIGKILL),
        ("learner timeout", libc::SIGSTOP),
    ];
    let mut runs = Vec::new();
    for (i, &(role, sig)) in faults.iter().enumerate() {
        let out = dir.join(format!("run{i}"));
        let extra: &[&str] = match role {
            "learner timeout" => &["--learner-timeout-s", "2", "--stall-timeout-ms", "20000"],
            _ => &[],
        };
        let mut child = spawn_faulty_run(&out, extra);
        let lines = stderr_lines(&mut child);
        let (learner, run) = learner_of(&out, &mut child);
        let _run_guard = KillOnDrop(format!("--run-id {run} "));
        runs.push(run.clone());
        let what = format!("run {i}: {role} signal {sig}");
        let shard = draw(2);
        // In play: the first update is done, then a random moment.
        let t0 = Instant::now();
        let metrics = out.join("metrics.jsonl");
        while std::fs::read_to_string(&metrics).map_or(true, |m| !m.contains('\n')) {
            assert!(t0.elapsed() < Duration::from_secs(60), "{what}: no update");
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_millis(draw(1000)));
        let pid = match role {
            "learner" | "learner timeout" => learner,
            "launcher" => child.id() as i32,
            "daemon" => pids_of(&format!("--run-id {run} "))
                .into_iter()
                .find(|&p| cmdline(p).contains("env-daemon"))
                .unwrap(),
            _ => pids_of(&format!("--run-id {run} --shard {shard} "))[0],
        };
        unsafe { libc::kill(pid, sig) };
        let at = Instant::now();
        if role == "launcher" {
            child.wait().unwrap();
            assert_none_left(&run, Duration::from_secs(5), &what);
            continue;
        }
        let status = wait_or_kill(child, &run, Duration::from_secs(30)).status;
        let took = at.elapsed();
        // Every line, once the run's last process has let go of the pipe.
        let mut said: Vec<(Instant, String)> = Vec::new();
        let until = Instant::now() + Duration::from_secs(5);
        while let Ok(line) = lines.recv_timeout(until.saturating_duration_since(Instant::now())) {
            said.push(line);
        }
        let err = said
            .iter()
            .map(|(_, l)| l.as_str())
            .collect::<Vec<_>>()
            .join("\n");
        assert_eq!(status.code(), Some(2), "{what}: {err}");
        let named = match (role, sig) {
            ("learner", libc::SIGKILL) => err.contains(&format!(
                "the learner (pid {learner}) stopped with signal 9"
            )),
            ("learner", _) => {
                err.contains(&format!("the learner (pid {learner}) has been stopped"))
            }
            ("daemon", libc::SIGKILL) => {
                err.contains("env-daemon (pid") && err.contains("signal 9")
            }
            ("daemon", _) => err.contains("has not beaten"),
            ("worker", libc::SIGKILL) => err.contains(&format!("shard {shard}")),
            ("worker", _) => err.contains(&format!("the agent of shard {shard}")),
            _ => err.contains(&format!(
                "the learner (pid {learner}) showed no sign of life for"
            )),
        };
        assert!(named, "{what}: the error names it: {err}");
        // A death is noticed at once; a hang after its bound (2 s stall,
        // 2 s learner timeout, 5 s heartbeat), then the launcher's grace.
        let noticed = said
            .iter()
            .find(|(t, _)| *t >= at)
            .map_or(took, |(t, _)| t.duration_since(at));
        if sig == libc::SIGKILL {
            assert!(
                noticed < Duration::from_secs(2),
                "{what}: noticed after {noticed:?}"
            );
        }
        assert!(took < Duration::from_secs(12), "{what}: took {took:?}");
        eprintln!(
            "{what}: noticed in {:.2} s, named, stopped and gone in {:.2} s",
            noticed.as_secs_f64(),
            took.as_secs_f64()
        );
        assert_none_left(&run, Duration::from_secs(1), &what);
    }
    // The next run's start removes whatever the dead left.
    let out = skyfleet()
        .args(["rollout", "--preset", "train-oneshot", "--policy", "random"])
        .args(["--episodes", "1", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for run in &runs {
        let left = shm_schemas::transport::services_of_run(run);
        assert!(left.is_empty(), "run {run} left {left:?}");
    }
    eprintln!(
        "chaos in training: {} faults injected, all noticed and cleaned up",
        faults.len()
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A daemon thread that stops showing life (here: its checkpoint write
/// blocks on a FIFO, as on a hung file system) is named by the daemon,
/// whose conductor would otherwise beat on behind it; the run stops.
#[test]
fn a_stuck_daemon_thread_is_named_and_the_run_stops() {
    let dir = scratch("stuck");
    let out = dir.join("run");
    let _guard = KillOnDrop(format!("--out {}", dir.display()));
    let mut child = spawn_faulty_run(&out, &[]);
    let (_, run) = learner_of(&out, &mut child);
    // The first checkpoint (version 2) is written as window 1 closes.
    let folder = out.join("checkpoints/v00002");
    std::fs::create_dir_all(&folder).unwrap();
    let fifo = std::ffi::CString::new(folder.join("world-0.json.tmp").to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o600) }, 0);
    let out = wait_or_kill(child, &run, Duration::from_secs(90));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("daemon thread 0 (shards 0, 1) has shown no life for")
            && err.contains("writing a world's checkpoint: stuck"),
        "{err}"
    );
    assert_none_left(&run, Duration::from_secs(1), "stuck thread");
    std::fs::remove_dir_all(&dir).ok();
}

/// `--serial` (world, policy and learner in one process) trains the run the
/// processes over shared memory train: the same metrics rows and final
/// weights; its checkpoints are whole (the worlds' states beside the
/// learner's), and a serial `--resume` of the finished run trains nothing more.
#[test]
fn a_serial_run_is_the_shared_memory_run() {
    let dir = scratch("serial");
    let cfg = hetgcn_config(&dir, 1440);
    let train = |out_dir: &Path, extra: &[&str]| {
        let out = hetgcn_train(&cfg, 1440, out_dir)
            .args(extra)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice::<Value>(&out.stdout).unwrap()
    };
    let (shm, serial) = (dir.join("shm"), dir.join("serial"));
    let r_shm = train(&shm, &["--workers", "2"]);
    let r_serial = train(&serial, &["--serial"]);
    // The acting gap compares the workers' batching with the learner's: a
    // rounding, measured apart, not a property of the run.
    let rows = |d: &Path| -> Vec<Value> {
        let mut rows = untimed_rows(d);
        for row in &mut rows {
            let gap = row["acting_log_prob_gap"].as_f64().unwrap();
            assert!(gap < 1e-4, "acting gap {gap}");
            row.as_object_mut().unwrap().remove("acting_log_prob_gap");
        }
        rows
    };
    assert_eq!(rows(&serial).len(), 6);
    assert_eq!(rows(&serial), rows(&shm));
    for k in [
        "published",
        "used",
        "dropped",
        "episodes",
        "boundary_observations",
        "best_eval_fleet_reward",
    ] {
        assert_eq!(r_serial[k], r_shm[k], "{k}");
    }
    let weights = final_weights;
    assert!(weights(&serial) == weights(&shm), "the same final weights");
    for w in 0..4 {
        let world = shm_schemas::training::checkpoint_world_file(&serial.join("checkpoints"), 4, w);
        assert!(world.is_file(), "{} is missing", world.display());
    }
    let again = train(&serial, &["--serial", "--resume"]);
    assert_eq!(again["updates"], r_serial["updates"], "{again}");
    assert!(weights(&serial) == weights(&shm), "one update more");
    std::fs::remove_dir_all(&dir).ok();
}

/// A command that must have succeeded, its stderr shown if not.
fn succeeded(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A command that must have failed, its stderr saying each of `words`.
fn failed_saying(out: &std::process::Output, words: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && words.iter().all(|w| err.contains(w)),
        "{err}"
    );
}

/// The flattened weights of a HetGCN weights file.
fn weights_of(path: &Path) -> Vec<f32> {
    let device = policy::device("cpu").unwrap();
    let net = policy::PolicyNet::new(policy::Architecture::HetGcn, &device);
    policy::weights::flatten(&policy::load_weights(net, path).unwrap())
}

#[test]
fn a_run_from_init_weights_starts_from_that_file() {
    let dir = scratch("init-weights");
    let cfg = hetgcn_config(&dir, 480);
    let init = |policy: &str, seed: &str, file: &Path| {
        let out = skyfleet()
            .args(["init-weights", "--policy", policy, "--init-seed", seed])
            .arg("--out")
            .arg(file)
            .output()
            .unwrap();
        succeeded(&out);
    };
    let (start, other_net) = (dir.join("start.bpk"), dir.join("hetgat.bpk"));
    init("hetgcn", "7", &start);
    init("hetgat", "7", &other_net);
    let train = |out_dir: &Path, extra: &[&str]| {
        hetgcn_train(&cfg, 480, out_dir)
            .args(extra)
            .output()
            .unwrap()
    };
    let (shm, serial) = (dir.join("shm"), dir.join("serial"));
    for (d, extra) in [
        (&shm, &["--workers", "2"][..]),
        (&serial, &["--serial"][..]),
    ] {
        let out = train(
            d,
            &[extra, &["--init-weights", start.to_str().unwrap()]].concat(),
        );
        succeeded(&out);
        assert!(
            weights_of(&d.join("initial.bpk")) == weights_of(&start),
            "initial.bpk is the file"
        );
    }
    assert!(
        final_weights(&shm) == final_weights(&serial),
        "the same run either way"
    );
    assert!(final_weights(&shm) != weights_of(&start), "it trained");
    // The file is `--init-seed 7`'s initialisation: so is that run.
    let seeded = dir.join("seeded");
    assert!(train(&seeded, &["--init-seed", "7"]).status.success());
    assert!(
        final_weights(&seeded) == final_weights(&shm),
        "seed 7's run"
    );

    // Refused before anything runs, naming the flag and the file: another
    // network's file; one in the --out that a fresh run clears; a seed too.
    let refused = dir.join("refused");
    let out = train(&refused, &["--init-weights", other_net.to_str().unwrap()]);
    failed_saying(&out, &["--init-weights", "hetgat.bpk"]);
    assert!(!refused.exists());
    let inside = shm.join("final.bpk");
    let before = weights_of(&inside);
    let out = train(&shm, &["--init-weights", inside.to_str().unwrap()]);
    failed_saying(&out, &["is a file of the run in --out"]);
    assert!(weights_of(&inside) == before, "the file is kept");
    // Another file in --out is not the run's: it stays, and serves.
    let mine = seeded.join("mine.bpk");
    std::fs::copy(&start, &mine).unwrap();
    succeeded(&train(&seeded, &["--init-weights", mine.to_str().unwrap()]));
    assert!(
        final_weights(&seeded) == final_weights(&shm),
        "from a file in --out"
    );
    let out = train(
        &refused,
        &[
            "--init-weights",
            start.to_str().unwrap(),
            "--init-seed",
            "1",
        ],
    );
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A resumed run names the same bytes (wherever they now are) or is refused.
    let out = train(&shm, &["--resume"]);
    failed_saying(&out, &["--init-weights"]);
    let moved = dir.join("moved.bpk");
    std::fs::rename(&start, &moved).unwrap();
    let out = train(
        &shm,
        &["--resume", "--init-weights", moved.to_str().unwrap()],
    );
    succeeded(&out);
    assert!(
        final_weights(&shm) == final_weights(&serial),
        "resumed at its end, unchanged"
    );
    std::fs::remove_dir_all(&dir).ok();
}
