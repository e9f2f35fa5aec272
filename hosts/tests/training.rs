//! Training over rollout hosts (`skyfleet train --listen`, `skyfleet
//! actor`), with network namespaces as the hosts (tests/common): the same
//! run whatever the hosts, faults noticed and named, a lost host's run
//! resumed. They need root (CI runs as root); elsewhere each says why it skips.

mod common;

use common::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const POLICY: &str = "hetgat-encdec-masked-ego";

/// Windows of 240 decisions over 4 worlds, a checkpoint after every one.
fn small_config(dir: &Path) -> PathBuf {
    let p = dir.join("train.toml");
    std::fs::write(
        &p,
        "batch_decisions = 240\nminibatch = 48\nepochs = 2\nlr_start = 1e-3\nlr_end = 1e-3\neval_every = 0\ncheckpoint_every = 1\n",
    )
    .unwrap();
    p
}

fn run_args(dir: &Path, out: &Path, decisions: u64) -> Vec<String> {
    [
        "train",
        "--preset",
        "train-oneshot",
        "--policy",
        POLICY,
        "--envs",
        "4",
        "--seed",
        "5",
        "--json",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([
        "--decisions".into(),
        decisions.to_string(),
        "--config".into(),
        small_config(dir).display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ])
    .collect()
}

/// The same run on this host alone, as `skyfleet train` plays it.
fn local_run(dir: &Path, out: &Path, decisions: u64) {
    let o = Command::new(bin_dir().join("skyfleet"))
        .args(run_args(dir, out, decisions))
        .args(["--workers", "2"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `skyfleet train --listen` in the listener's namespace.
fn train_listen(hosts: &Hosts, out: &Path, decisions: u64, extra: &[&str]) -> Proc {
    let mut args = run_args(&hosts.dir, out, decisions);
    args.extend([
        "--listen".into(),
        "tcp/0.0.0.0:7447".into(),
        "--secret-file".into(),
        hosts.secret().display().to_string(),
    ]);
    args.extend(extra.iter().map(|s| s.to_string()));
    let cmd = hosts.on(&hosts.listener_ns(), &bin_dir().join("skyfleet"), &args);
    let p = Proc::spawn(cmd, "learner's host");
    let t0 = Instant::now();
    while !hosts.secret().exists() {
        assert!(t0.elapsed() < Duration::from_secs(20), "no secret file");
        std::thread::sleep(Duration::from_millis(20));
    }
    p
}

fn rollout_host(hosts: &Hosts, i: usize, envs: u32, workers: u32) -> Proc {
    hosts.actor_as(
        "skyfleet",
        i,
        &hosts.secret(),
        &[
            "--envs",
            &envs.to_string(),
            "--workers",
            &workers.to_string(),
        ],
    )
}

/// host0 with worlds 0..2, then host1 with 2..4 (hosts take worlds in the
/// order they ask).
fn two_rollout_hosts(hosts: &Hosts, learner: &mut Proc) -> (Proc, Proc) {
    let a = rollout_host(hosts, 0, 2, 1);
    assert!(
        learner
            .wait_line(
                "rollout host host0 plays worlds 0..2",
                Duration::from_secs(60)
            )
            .is_some()
    );
    (a, rollout_host(hosts, 1, 2, 1))
}

/// A metrics row without what measures time.
fn untimed_rows(out: &Path) -> Vec<Value> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: Value = serde_json::from_str(l).unwrap();
            let o = v.as_object_mut().unwrap();
            o.retain(|k, _| !k.ends_with("_s") && k != "decisions_per_s");
            v
        })
        .collect()
}

/// The digest of a run's final weights' parameters (`skyfleet weights-digest`).
fn digest(out: &Path) -> String {
    let o = Command::new(bin_dir().join("skyfleet"))
        .args(["weights-digest", "--policy", POLICY])
        .arg(out.join("final.bpk"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout)
        .split_whitespace()
        .next()
        .unwrap()
        .to_string()
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Waits until the run in `out` has checkpointed version `v` (its learner's state).
fn await_checkpoint(out: &Path, v: u64) {
    let t0 = Instant::now();
    let file = out.join(format!("checkpoints/v{v:05}/learner.json"));
    while !file.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no checkpoint {v} in {}",
            out.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The first process in namespace `ns` whose command line holds `word`
/// and whose name is `comm`.
fn find_pid(hosts: &Hosts, ns: &str, comm: &str, word: &str) -> i32 {
    let t0 = Instant::now();
    loop {
        let found = hosts.pids(ns).into_iter().find(|p| {
            std::fs::read_to_string(format!("/proc/{p}/comm")).is_ok_and(|c| c.trim() == comm)
                && std::fs::read(format!("/proc/{p}/cmdline"))
                    .is_ok_and(|c| String::from_utf8_lossy(&c).contains(word))
        });
        if let Some(p) = found {
            return p;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "no {comm} in {ns}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Kills (SIGKILL) the first process in `ns` named `comm` whose command
/// line holds `word`; when.
fn kill_in(hosts: &Hosts, ns: &str, comm: &str, word: &str) -> Instant {
    let victim = find_pid(hosts, ns, comm, word);
    let killed = Instant::now();
    unsafe { libc::kill(victim, libc::SIGKILL) };
    killed
}

/// Waits for `p` to end, and for it to have failed; its stderr.
fn ends_failed(p: Proc) -> String {
    let (o, e) = p.finish(Duration::from_secs(10));
    assert!(!o.status.success(), "{e}");
    e
}

#[test]
fn training_over_two_hosts_equals_one_host_and_a_local_run() {
    need_hosts!();
    let hosts = Hosts::new(3);
    let local = hosts.dir.join("local");
    local_run(&hosts.dir, &local, 720);

    let two = hosts.dir.join("two");
    let mut learner = train_listen(&hosts, &two, 720, &[]);
    let a = rollout_host(&hosts, 0, 2, 1);
    assert!(
        learner
            .wait_line(
                "rollout host host0 plays worlds 0..2",
                Duration::from_secs(60)
            )
            .is_some()
    );
    // A stranger (another password) tries to join: refused in the handshake.
    let stranger = hosts.dir.join("stranger.secret");
    let run: Value = json(&hosts.secret());
    std::fs::write(
        &stranger,
        format!(
            r#"{{"run":"{}","password":"0123456789abcdef0123456789abcdef"}}"#,
            run["run"].as_str().unwrap()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&stranger, std::fs::Permissions::from_mode(0o600)).unwrap();
    let s = hosts.actor(1, &stranger, &["--connect-timeout-s", "3", "--envs", "2"]);
    let (o, e) = s.finish(Duration::from_secs(30));
    assert!(!o.status.success() && e.contains("no session with"), "{e}");
    let b = rollout_host(&hosts, 1, 2, 1);
    assert!(
        learner
            .wait_line(
                "rollout host host1 plays worlds 2..4",
                Duration::from_secs(60)
            )
            .is_some()
    );
    // A host that comes once the run has begun is refused, and counted.
    await_checkpoint(&two, 1);
    let late = rollout_host(&hosts, 2, 2, 1);
    let (o, e) = late.finish(Duration::from_secs(30));
    assert!(
        !o.status.success() && e.contains("every world of the run is hosted"),
        "{e}"
    );
    let (o, e) = learner.finish(Duration::from_secs(300));
    assert!(o.status.success(), "{e}");
    for (p, who) in [(a, "host0"), (b, "host1")] {
        let (o, e) = p.finish(Duration::from_secs(20));
        assert!(o.status.success(), "{who}: {e}");
    }
    let books = json(&two.join("hosts.json"));
    assert_eq!(books["hosts"]["host0"]["end_world"], 2, "{books}");
    assert_eq!(books["hosts"]["host1"]["first_world"], 2, "{books}");
    assert!(books["refused_sessions"].as_u64().unwrap() >= 1, "{books}");
    assert_eq!(books["refused_requests"], 1, "{books}");
    for h in ["host0", "host1"] {
        assert_eq!(books["hosts"][h]["state"], "done", "{books}");
    }

    let one = hosts.dir.join("one");
    let learner = train_listen(&hosts, &one, 720, &[]);
    let a = rollout_host(&hosts, 0, 4, 2);
    let (o, e) = learner.finish(Duration::from_secs(300));
    assert!(o.status.success(), "{e}");
    let (o, e) = a.finish(Duration::from_secs(20));
    assert!(o.status.success(), "{e}");

    let rows = untimed_rows(&local);
    assert_eq!(rows.len(), 3);
    assert_eq!(
        untimed_rows(&two),
        rows,
        "2 hosts of 2 worlds, 1 local host of 4"
    );
    assert_eq!(
        untimed_rows(&one),
        rows,
        "1 host of 4 worlds, 1 local host of 4"
    );
    assert_eq!(digest(&two), digest(&local));
    assert_eq!(digest(&one), digest(&local));
    let result = json(&two.join("result.json"));
    assert_eq!(result["not_received"], 0, "{result}");
}

#[test]
fn a_lost_rollout_host_stops_the_run_and_resume_goes_on_to_the_same_weights() {
    need_hosts!();
    let hosts = Hosts::new(2);
    let out = hosts.dir.join("run");
    let mut learner = train_listen(&hosts, &out, 1200, &[]);
    let (mut a, _b) = two_rollout_hosts(&hosts, &mut learner);
    await_checkpoint(&out, 2);
    // host1's bridge (its actor process) killed with SIGKILL.
    let killed = kill_in(&hosts, &hosts.host_ns(1), "skyfleet-hosts", "actor");
    assert_named_within_5_s(
        &mut learner,
        "rollout host host1 (worlds 2..4) is lost",
        killed,
    );
    assert_named_within_5_s(&mut a, "listener's host is lost", killed);
    let e = ends_failed(learner);
    // The launcher's own last word names the host too.
    assert!(
        e.lines()
            .last()
            .is_some_and(|l| l.starts_with("skyfleet: rollout host host1 (worlds 2..4) is lost")),
        "{e}"
    );
    ends_failed(a);
    for i in 0..2 {
        hosts.assert_empty(&hosts.host_ns(i));
    }
    assert_eq!(
        json(&out.join("hosts.json"))["hosts"]["host1"]["state"],
        "lost"
    );

    // Resumed on one host of 4 worlds: the uninterrupted run's weights.
    let learner = train_listen(&hosts, &out, 1200, &["--resume"]);
    let a = rollout_host(&hosts, 0, 4, 2);
    let (o, e) = learner.finish(Duration::from_secs(300));
    assert!(o.status.success(), "{e}");
    let (o, e) = a.finish(Duration::from_secs(20));
    assert!(o.status.success(), "{e}");
    let result = json(&out.join("result.json"));
    assert!(
        result["resumed_from_version"].as_u64().unwrap() >= 2,
        "{result}"
    );
    assert!(result["decisions_redone"].as_u64().is_some(), "{result}");
    let local = hosts.dir.join("local");
    local_run(&hosts.dir, &local, 1200);
    assert_eq!(untimed_rows(&out), untimed_rows(&local));
    assert_eq!(digest(&out), digest(&local));
}

#[test]
fn a_rollout_hosts_dead_daemon_is_named_and_the_run_stops() {
    need_hosts!();
    let hosts = Hosts::new(1);
    let out = hosts.dir.join("run");
    let mut learner = train_listen(&hosts, &out, 100_000, &[]);
    let mut a = rollout_host(&hosts, 0, 4, 2);
    await_checkpoint(&out, 1);
    let killed = kill_in(&hosts, &hosts.host_ns(0), "env-daemon", "world-range");
    assert_named_within_5_s(
        &mut learner,
        "rollout host host0 failed: this host's daemon stopped",
        killed,
    );
    assert_named_within_5_s(&mut a, "this host's daemon stopped", killed);
    ends_failed(learner);
    ends_failed(a);
    hosts.assert_empty(&hosts.host_ns(0));
    hosts.assert_empty(&hosts.listener_ns());
}

#[test]
fn a_cut_link_and_a_lost_learner_host_are_named_within_5_s() {
    need_hosts!();
    let hosts = Hosts::new(2);
    let out = hosts.dir.join("run");
    let mut learner = train_listen(&hosts, &out, 100_000, &[]);
    let (mut a, mut b) = two_rollout_hosts(&hosts, &mut learner);
    await_checkpoint(&out, 1);
    // host0's link cut: both sides name the other within the lease.
    let cut = Instant::now();
    sh(&format!(
        "ip -n {} link set {}a0 down",
        hosts.listener_ns(),
        hosts.tag
    ));
    assert_named_within_5_s(
        &mut learner,
        "rollout host host0 (worlds 0..2) is lost",
        cut,
    );
    assert_named_within_5_s(&mut a, "listener's host is lost", cut);
    // The learner's host then gone: host1 names it and stops.
    assert_named_within_5_s(&mut b, "listener's host is lost", cut);
    for p in [learner, a, b] {
        ends_failed(p);
    }
    for i in 0..2 {
        hosts.assert_empty(&hosts.host_ns(i));
    }

    // The learner's host killed (SIGKILL) in a fresh run: its hosts stop within 5 s.
    sh(&format!(
        "ip -n {} link set {}a0 up",
        hosts.listener_ns(),
        hosts.tag
    ));
    let out = hosts.dir.join("run2");
    let learner = train_listen(&hosts, &out, 100_000, &[]);
    let mut a = rollout_host(&hosts, 0, 4, 2);
    await_checkpoint(&out, 1);
    let killed = kill_in(&hosts, &hosts.listener_ns(), "skyfleet", "--listen");
    assert_named_within_5_s(&mut a, "listener's host is lost", killed);
    ends_failed(a);
    let _ = learner.finish(Duration::from_secs(10));
    hosts.assert_empty(&hosts.host_ns(0));
    hosts.assert_empty(&hosts.listener_ns());
}

#[test]
fn a_killed_learner_stops_the_run_and_its_hosts_within_5_s() {
    need_hosts!();
    let hosts = Hosts::new(1);
    let out = hosts.dir.join("run");
    let mut launcher = train_listen(&hosts, &out, 100_000, &[]);
    let mut a = rollout_host(&hosts, 0, 4, 2);
    await_checkpoint(&out, 1);
    // The learner process alone (SIGKILL): the learner's host names it and
    // ends the run; the rollout host sees the learner's host go.
    let killed = kill_in(&hosts, &hosts.listener_ns(), "learner", "--run-id");
    assert_named_within_5_s(&mut launcher, "the learner is gone", killed);
    assert_named_within_5_s(&mut a, "listener's host is lost", killed);
    let e = ends_failed(launcher);
    assert!(
        e.lines()
            .last()
            .is_some_and(|l| l.starts_with("skyfleet: the learner (pid")),
        "{e}"
    );
    ends_failed(a);
    hosts.assert_empty(&hosts.host_ns(0));
    hosts.assert_empty(&hosts.listener_ns());
}
