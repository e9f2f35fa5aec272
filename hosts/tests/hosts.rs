//! Runs across hosts, with Linux network namespaces as the hosts: each
//! joined to the listener's by a veth pair, each process in its own mount
//! namespace with a private tmpfs on /dev/shm and /tmp, so no shared memory
//! passes between hosts and Zenoh is the only way across. They need root
//! (CI runs as root); elsewhere each test says why it skips.

mod common;

use common::*;
use serde_json::Value;
use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// `skyfleet eval`'s report for the same run, in the root namespace.
fn eval(args: &[&str]) -> Value {
    let out = Command::new(bin_dir().join("skyfleet"))
        .arg("eval")
        .args(args)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The evaluation fields of `v` (clocks left out).
fn metrics(v: &Value) -> Value {
    let keys = [
        "policy",
        "episodes",
        "decisions",
        "requests",
        "fulfilment_pct",
        "fleet_reward",
        "reward_by_class",
        "arrivals_by_size",
        "arrivals_drawn_by_size",
        "dropped_requests",
        "delivered",
        "seed",
    ];
    Value::Object(
        keys.iter()
            .map(|k| (k.to_string(), v.get(*k).cloned().unwrap_or(Value::Null)))
            .collect(),
    )
}

fn report_of(out: &Output, err: &str) -> Value {
    assert!(out.status.success(), "the listener failed: {err}");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {err}"))
}

const RUN: [&str; 8] = [
    "--preset",
    "table1-row2",
    "--policy",
    "random",
    "--episodes",
    "24",
    "--seed",
    "7",
];

#[test]
fn a_rollout_over_two_hosts_equals_eval() {
    need_hosts!();
    let hosts = Hosts::new(2);
    // As a user types it: the launcher hands over to skyfleet-hosts.
    let listener = hosts.listen_as("skyfleet", &[&RUN[..], &["--part", "4"]].concat());
    let a = hosts.actor_as("skyfleet", 0, &hosts.secret(), &["--envs", "2"]);
    let b = hosts.actor(1, &hosts.secret(), &["--envs", "3", "--workers", "2"]);
    let (out, err) = listener.finish(Duration::from_secs(120));
    let got = report_of(&out, &err);
    for (p, who) in [(a, "host0"), (b, "host1")] {
        let (o, e) = p.finish(Duration::from_secs(20));
        assert!(o.status.success(), "{who}: {e}");
    }
    assert_eq!(metrics(&got), metrics(&eval(&RUN)));
    let books = &got["hosts"];
    let played: u64 = ["host0", "host1"]
        .iter()
        .map(|h| books[h]["episodes"].as_u64().unwrap_or(0))
        .sum();
    assert_eq!(played, 24, "{books}");
    assert_eq!(got["reissued_episodes"], 0);
    assert_eq!(got["refused_requests"], 0);
    assert_eq!(got["refused_sessions"], 0);
    assert!(got["bytes_received"].as_u64().unwrap() > 0);
    eprintln!(
        "{} decisions, {} bytes received: {:.3} a decision",
        got["decisions"], got["bytes_received"], got["bytes_per_decision"]
    );
}

#[test]
fn a_network_policy_plays_across_hosts_with_the_listeners_weights() {
    need_hosts!();
    let weights = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/hetgat-encdec-masked-ego.bpk")
        .canonicalize()
        .unwrap();
    let w = weights.display().to_string();
    let run = [
        "--preset",
        "table1-row1",
        "--policy",
        "hetgat-encdec-masked-ego",
        "--weights",
        &w,
        "--episodes",
        "4",
        "--seed",
        "3",
    ];
    let hosts = Hosts::new(1);
    let listener = hosts.listen(&[&run[..], &["--part", "2"]].concat());
    let a = hosts.actor(0, &hosts.secret(), &["--envs", "2"]);
    let (out, err) = listener.finish(Duration::from_secs(300));
    let got = report_of(&out, &err);
    let (o, e) = a.finish(Duration::from_secs(20));
    assert!(o.status.success(), "{e}");
    assert_eq!(metrics(&got), metrics(&eval(&run)));
}

#[test]
fn a_killed_host_is_named_and_its_part_played_by_another() {
    need_hosts!();
    let hosts = Hosts::new(2);
    let mut listener = hosts.listen(&[&RUN[..], &["--part", "2"]].concat());
    let a = hosts.actor(0, &hosts.secret(), &["--envs", "2"]);
    let b = hosts.actor(1, &hosts.secret(), &["--envs", "2"]);
    // host0 in play: its bridge (the actor process) killed with SIGKILL.
    assert!(
        listener
            .wait_line("(host0 played", Duration::from_secs(60))
            .is_some()
    );
    let host0_pids = |hosts: &Hosts| {
        let out = Command::new("ip")
            .args(["netns", "pids", &hosts.host_ns(0)])
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| l.trim().parse::<i32>().ok())
            .collect::<Vec<_>>()
    };
    let victim = host0_pids(&hosts)
        .into_iter()
        .find(|p| {
            std::fs::read(format!("/proc/{p}/cmdline"))
                .map(|c| String::from_utf8_lossy(&c).contains("actor"))
                .unwrap_or(false)
                && std::fs::read_to_string(format!("/proc/{p}/comm"))
                    .map(|c| c.trim() == "skyfleet-hosts")
                    .unwrap_or(false)
        })
        .expect("host0's actor runs");
    let killed = Instant::now();
    unsafe { libc::kill(victim, libc::SIGKILL) };
    let noticed = listener
        .wait_line("actor host host0 lost", Duration::from_secs(10))
        .expect("the listener names the lost host");
    assert!(
        noticed.duration_since(killed) < Duration::from_secs(5),
        "noticed after {:?}",
        noticed.duration_since(killed)
    );
    // Nothing of host0's run is left: its rollout died with its actor.
    let t0 = Instant::now();
    while !host0_pids(&hosts).is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "host0 left {:?}",
            host0_pids(&hosts)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let (out, err) = listener.finish(Duration::from_secs(120));
    let got = report_of(&out, &err);
    let _ = a.finish(Duration::from_secs(5));
    let (o, e) = b.finish(Duration::from_secs(20));
    assert!(o.status.success(), "{e}");
    assert_eq!(metrics(&got), metrics(&eval(&RUN)));
    assert!(got["reissued_episodes"].as_u64().unwrap() > 0, "{got}");
    assert!(
        got["hosts"]["host0"]["state"]
            .as_str()
            .unwrap()
            .starts_with("lost"),
        "{got}"
    );
}

#[test]
fn a_host_whose_daemon_dies_hands_its_part_back() {
    need_hosts!();
    let hosts = Hosts::new(2);
    let mut listener = hosts.listen(&[&RUN[..], &["--part", "2"]].concat());
    let a = hosts.actor(0, &hosts.secret(), &["--envs", "2"]);
    assert!(
        listener
            .wait_line("(host0 played", Duration::from_secs(60))
            .is_some()
    );
    // host0's own daemon killed mid-part: its rollout fails, host0 says so.
    let daemon = {
        let t0 = Instant::now();
        loop {
            let out = Command::new("ip")
                .args(["netns", "pids", &hosts.host_ns(0)])
                .output()
                .unwrap();
            let found = String::from_utf8_lossy(&out.stdout)
                .lines()
                .filter_map(|l| l.trim().parse::<i32>().ok())
                .find(|p| {
                    std::fs::read_to_string(format!("/proc/{p}/comm"))
                        .map(|c| c.trim() == "env-daemon")
                        .unwrap_or(false)
                });
            if let Some(p) = found {
                break p;
            }
            assert!(t0.elapsed() < Duration::from_secs(30), "no daemon on host0");
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    unsafe { libc::kill(daemon, libc::SIGKILL) };
    assert!(
        listener
            .wait_line("actor host host0 failed part", Duration::from_secs(10))
            .is_some()
    );
    let (o, e) = a.finish(Duration::from_secs(10));
    assert!(!o.status.success(), "{e}");
    // A host that joins late plays the rest.
    let b = hosts.actor(1, &hosts.secret(), &["--envs", "2"]);
    let (out, err) = listener.finish(Duration::from_secs(120));
    let got = report_of(&out, &err);
    let (o, e) = b.finish(Duration::from_secs(20));
    assert!(o.status.success(), "{e}");
    assert_eq!(metrics(&got), metrics(&eval(&RUN)));
    assert!(
        got["hosts"]["host0"]["state"]
            .as_str()
            .unwrap()
            .starts_with("failed"),
        "{got}"
    );
}

#[test]
fn a_cut_link_is_noticed_on_both_sides_within_5_s() {
    need_hosts!();
    let hosts = Hosts::new(2);
    let mut listener = hosts.listen(&[&RUN[..], &["--part", "2"]].concat());
    let mut a = hosts.actor(0, &hosts.secret(), &["--envs", "2"]);
    let b = hosts.actor(1, &hosts.secret(), &["--envs", "2"]);
    assert!(
        listener
            .wait_line("(host0 played", Duration::from_secs(60))
            .is_some()
    );
    let cut = Instant::now();
    sh(&format!(
        "ip -n {} link set {}a0 down",
        hosts.listener_ns(),
        hosts.tag
    ));
    let noticed = listener
        .wait_line("actor host host0 lost", Duration::from_secs(10))
        .expect("the listener names the cut host");
    assert!(noticed.duration_since(cut) < Duration::from_secs(5));
    let stopped = a
        .wait_line("listener's host is lost", Duration::from_secs(10))
        .expect("host0 names the lost listener");
    assert!(stopped.duration_since(cut) < Duration::from_secs(5));
    let (o, _) = a.finish(Duration::from_secs(5));
    assert!(!o.status.success());
    let (out, err) = listener.finish(Duration::from_secs(120));
    let got = report_of(&out, &err);
    let (o, e) = b.finish(Duration::from_secs(20));
    assert!(o.status.success(), "{e}");
    assert_eq!(metrics(&got), metrics(&eval(&RUN)));
}

#[test]
fn every_host_stops_within_5_s_of_the_listeners_loss() {
    need_hosts!();
    let hosts = Hosts::new(1);
    let mut listener = hosts.listen(&[&RUN[..], &["--part", "2"]].concat());
    let mut a = hosts.actor(0, &hosts.secret(), &["--envs", "2"]);
    assert!(
        listener
            .wait_line("(host0 played", Duration::from_secs(60))
            .is_some()
    );
    let killed = Instant::now();
    listener.child.kill().unwrap();
    let named = a
        .wait_line("listener's host is lost", Duration::from_secs(10))
        .expect("host0 names the lost listener");
    assert!(named.duration_since(killed) < Duration::from_secs(5));
    let (o, _) = a.finish(Duration::from_secs(5));
    assert!(!o.status.success());
    let _ = listener.finish(Duration::from_secs(5));
    let out = Command::new("ip")
        .args(["netns", "pids", &hosts.host_ns(0)])
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&out.stdout).trim().is_empty(),
        "host0 left processes"
    );
}

#[test]
fn a_stranger_without_the_secret_is_refused_and_the_result_unchanged() {
    need_hosts!();
    let hosts = Hosts::new(2);
    let listener = hosts.listen(&[&RUN[..], &["--part", "4"]].concat());
    let secret: Value =
        serde_json::from_str(&std::fs::read_to_string(hosts.secret()).unwrap()).unwrap();
    // One stranger guessed the run's key expressions (its id), one did not;
    // neither has the password.
    let mut strangers = Vec::new();
    for (i, run) in [secret["run"].as_str().unwrap(), "hguessed"]
        .iter()
        .enumerate()
    {
        let path = hosts.dir.join(format!("stranger{i}.secret"));
        std::fs::write(
            &path,
            format!(r#"{{"run":"{run}","password":"0123456789abcdef0123456789abcdef"}}"#),
        )
        .unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        strangers.push(path);
    }
    let stranger = hosts.actor(1, &strangers[0], &["--connect-timeout-s", "3"]);
    let (o, e) = stranger.finish(Duration::from_secs(30));
    assert!(!o.status.success(), "{e}");
    assert!(e.contains("no session with"), "{e}");
    let guessed = hosts.actor(1, &strangers[1], &["--connect-timeout-s", "3"]);
    let (o, e) = guessed.finish(Duration::from_secs(30));
    assert!(!o.status.success(), "{e}");
    let a = hosts.actor(0, &hosts.secret(), &["--envs", "2"]);
    let (out, err) = listener.finish(Duration::from_secs(120));
    let got = report_of(&out, &err);
    let (o, e) = a.finish(Duration::from_secs(20));
    assert!(o.status.success(), "{e}");
    assert_eq!(metrics(&got), metrics(&eval(&RUN)));
    assert_eq!(got["hosts"].as_object().unwrap().len(), 1, "{got}");
    // Each stranger's tries were refused in the handshake, and counted.
    assert!(got["refused_sessions"].as_u64().unwrap() >= 2, "{got}");
}

#[test]
fn a_stranger_cannot_hand_a_shard_to_an_agent_host() {
    need_hosts!();
    let hosts = Hosts::new(1);
    let serving = hosts.agent_host(&["--runs", "1"]);
    let mut secret: Value =
        serde_json::from_str(&std::fs::read_to_string(hosts.secret()).unwrap()).unwrap();
    secret["password"] = "0123456789abcdef0123456789abcdef".into();
    let wrong = hosts.dir.join("stranger.secret");
    std::fs::write(&wrong, secret.to_string()).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&wrong, std::fs::Permissions::from_mode(0o600)).unwrap();
    let mut args: Vec<String> = ["rollout", "--json"].map(String::from).to_vec();
    args.extend(REMOTE_RUN.iter().map(|s| s.to_string()));
    args.extend([
        "--remote-agent".into(),
        format!("tcp/{}:7448", hosts.listener_ip[0]),
        "--secret-file".into(),
        wrong.display().to_string(),
    ]);
    let cmd = hosts.on(&hosts.host_ns(0), &bin_dir().join("skyfleet"), &args);
    let (o, e) = Proc::spawn(cmd, "stranger").finish(Duration::from_secs(60));
    assert!(!o.status.success(), "{e}");
    assert!(e.contains("no session with"), "{e}");
    // The run's own host is served as before.
    let (out, err) = hosts
        .remote_rollout(&REMOTE_RUN)
        .finish(Duration::from_secs(120));
    assert_eq!(report_of(&out, &err)["episodes"], 12);
    let (o, e) = serving.finish(Duration::from_secs(20));
    assert!(o.status.success(), "{e}");
    let refused: u64 = e
        .rsplit_once("shards refused, ")
        .and_then(|(_, r)| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count: {e}"));
    assert!(refused >= 1, "{e}");
    assert!(e.contains("1 runs served, 0 shards refused"), "{e}");
}

impl Hosts {
    /// An agent host in the listener's namespace, serving with agent-worker
    /// playing random.
    fn agent_host(&self, extra: &[&str]) -> Proc {
        let worker = bin_dir().join("agent-worker").display().to_string();
        self.agent_host_with(extra, &[worker, "--policy".into(), "random".into()])
    }

    /// An agent host in the listener's namespace, serving with `agent`.
    fn agent_host_with(&self, extra: &[&str], agent: &[String]) -> Proc {
        let mut args: Vec<String> = vec![
            "agent-host".into(),
            "--listen".into(),
            "tcp/0.0.0.0:7448".into(),
            "--secret-file".into(),
            self.secret().display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        args.push("--".into());
        args.extend(agent.iter().cloned());
        let cmd = self.on(&self.listener_ns(), &bin_dir().join("skyfleet"), &args);
        let p = Proc::spawn(cmd, "agent host");
        let t0 = Instant::now();
        while !self.secret().exists() {
            assert!(t0.elapsed() < Duration::from_secs(20), "no secret file");
            std::thread::sleep(Duration::from_millis(20));
        }
        p
    }

    /// A rollout on host 0 whose shards' agents play on the agent host.
    fn remote_rollout(&self, run: &[&str]) -> Proc {
        let mut args: Vec<String> = vec!["rollout".into(), "--json".into()];
        args.extend(run.iter().map(|s| s.to_string()));
        args.extend([
            "--remote-agent".into(),
            format!("tcp/{}:7448", self.listener_ip[0]),
            "--secret-file".into(),
            self.secret().display().to_string(),
        ]);
        let cmd = self.on(&self.host_ns(0), &bin_dir().join("skyfleet"), &args);
        Proc::spawn(cmd, "daemon's host")
    }
}

const REMOTE_RUN: [&str; 12] = [
    "--preset",
    "table1-row2",
    "--policy",
    "random",
    "--episodes",
    "12",
    "--seed",
    "7",
    "--workers",
    "2",
    "--envs",
    "4",
];

/// The metrics of a rollout report, but the policy's name (a plugged-in
/// agent reports as `agent`).
fn played(v: &Value) -> Value {
    let mut m = metrics(v);
    m.as_object_mut().unwrap().remove("policy");
    m
}

#[test]
fn a_remote_agent_plays_as_the_local_agent() {
    need_hosts!();
    let hosts = Hosts::new(1);
    let agents = hosts.agent_host(&["--runs", "1"]);
    let (out, err) = hosts
        .remote_rollout(&REMOTE_RUN)
        .finish(Duration::from_secs(120));
    let got = report_of(&out, &err);
    let (o, e) = agents.finish(Duration::from_secs(20));
    assert!(o.status.success(), "the agent host: {e}");
    assert!(e.contains("1 runs served, 0 shards refused"), "{e}");
    assert_eq!(got["policy"], "agent");
    assert_eq!(got["published"], got["decisions"]);
    let rejected = got["rejected"].as_object().unwrap();
    assert!(rejected.values().all(|v| v == 0), "{got}");
    // The same run with its agents on this host.
    let local = Command::new(bin_dir().join("skyfleet"))
        .arg("rollout")
        .args(REMOTE_RUN)
        .arg("--json")
        .output()
        .unwrap();
    assert!(local.status.success());
    let local: Value = serde_json::from_slice(&local.stdout).unwrap();
    assert_eq!(played(&got), played(&local));
    // What crossed: every observation out, every answer back.
    for shard in 0..2 {
        assert!(
            err.contains(&format!("export-shard {shard}: ")) && err.contains("observations in"),
            "{err}"
        );
    }
}

/// The example agents, Rust's and Python's, each on the agent host: each
/// run's report is its local run's (the policy each plays: random, greedy).
#[test]
fn the_example_agents_play_from_another_host_as_at_home() {
    need_hosts!();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let root = root.canonicalize().unwrap();
    let python = root.join(".venv/bin/python");
    assert!(
        python.exists(),
        "run scripts/setup.sh first: {} is missing",
        python.display()
    );
    let rust_agent = bin_dir().join("examples/rust-agent");
    assert!(
        rust_agent.is_file(),
        "build the root workspace's examples first (cargo build --workspace --all-targets)"
    );
    let agents = [
        ("random", vec![rust_agent.display().to_string()]),
        (
            "greedy",
            vec![
                python.display().to_string(),
                root.join("examples/python-agent/agent.py")
                    .display()
                    .to_string(),
            ],
        ),
    ];
    for (policy, agent) in agents {
        let hosts = Hosts::new(1);
        let serving = hosts.agent_host_with(&["--runs", "1"], &agent);
        let run = [
            "--preset",
            "table1-row1",
            "--policy",
            policy,
            "--episodes",
            "4",
            "--seed",
            "8",
            "--workers",
            "2",
            "--envs",
            "3",
        ];
        let (out, err) = hosts.remote_rollout(&run).finish(Duration::from_secs(120));
        let got = report_of(&out, &err);
        let (o, e) = serving.finish(Duration::from_secs(20));
        assert!(o.status.success(), "the agent host: {e}");
        let local = Command::new(bin_dir().join("skyfleet"))
            .arg("rollout")
            .args(run)
            .arg("--json")
            .output()
            .unwrap();
        assert!(local.status.success());
        let local: Value = serde_json::from_slice(&local.stdout).unwrap();
        assert_eq!(played(&got), played(&local), "{policy}: {agent:?}");
        let rejected = got["rejected"].as_object().unwrap();
        assert!(rejected.values().all(|v| v == 0), "{got}");
    }
}

/// An agent host (with `extra` flags) and a long remote rollout on host 0,
/// once the rollout is in play.
fn remote_in_play(hosts: &Hosts, extra: &[&str]) -> (Proc, Proc) {
    let agents = hosts.agent_host(extra);
    let long = [&REMOTE_RUN[..4], &["--episodes", "100000"]].concat();
    let mut run = hosts.remote_rollout(&long);
    assert!(
        run.wait_line("its agent is", Duration::from_secs(60))
            .is_some()
    );
    std::thread::sleep(Duration::from_millis(500));
    (agents, run)
}

#[test]
fn a_killed_agent_host_stops_the_run_naming_the_shard() {
    need_hosts!();
    let hosts = Hosts::new(1);
    let (agents, mut run) = remote_in_play(&hosts, &[]);
    let killed = Instant::now();
    // `ip netns exec`, unshare, sh and skyfleet each exec the next: the
    // child is the agent host's skyfleet-hosts itself.
    unsafe { libc::kill(agents.child.id() as i32, libc::SIGKILL) };
    assert_named_within_5_s(&mut run, "on the agent host is gone", killed);
    let (out, err) = run.finish(Duration::from_secs(10));
    assert!(!out.status.success(), "the run stops: {err}");
    assert!(err.contains("agent of shard"), "{err}");
    assert!(killed.elapsed() < Duration::from_secs(10));
    let _ = agents.finish(Duration::from_secs(5));
    // Nothing left on either host: the agents died with their host.
    hosts.assert_empty(&hosts.listener_ns());
    hosts.assert_empty(&hosts.host_ns(0));
}

#[test]
fn an_agent_host_outlives_a_lost_daemon_host_and_serves_the_next_run() {
    need_hosts!();
    let hosts = Hosts::new(1);
    let (mut agents, run) = remote_in_play(&hosts, &["--runs", "2"]);
    // The daemon's host lost: its launcher killed (its daemon and the
    // shard's export die with it).
    let killed = Instant::now();
    unsafe { libc::kill(run.child.id() as i32, libc::SIGKILL) };
    assert_named_within_5_s(&mut agents, "the daemon's side is lost", killed);
    let _ = run.finish(Duration::from_secs(5));
    hosts.assert_empty(&hosts.host_ns(0));
    // Its agent stopped; the host serves the next run, which plays whole.
    assert!(
        agents
            .wait_line("ended; 0 bad hellos", Duration::from_secs(10))
            .is_some()
    );
    let (out, err) = hosts
        .remote_rollout(&REMOTE_RUN)
        .finish(Duration::from_secs(120));
    let got = report_of(&out, &err);
    assert_eq!(got["episodes"], 12);
    let (o, e) = agents.finish(Duration::from_secs(20));
    assert!(o.status.success(), "{e}");
}

#[test]
fn a_stopped_remote_agent_stops_the_run_naming_the_shard() {
    need_hosts!();
    let hosts = Hosts::new(1);
    let (agents, mut run) = remote_in_play(&hosts, &[]);
    // The agent on the agent host stopped (SIGSTOP): it reads nothing more.
    let agent = hosts
        .pids(&hosts.listener_ns())
        .into_iter()
        .find(|p| {
            std::fs::read_to_string(format!("/proc/{p}/comm"))
                .map(|c| c.trim() == "agent-worker")
                .unwrap_or(false)
        })
        .expect("the agent runs");
    unsafe { libc::kill(agent, libc::SIGSTOP) };
    let stopped = Instant::now();
    // Its buffer fills; after the stall bound the agent host ends the
    // shard, and the daemon's side names it.
    let named = run
        .wait_line("on the agent host is gone", Duration::from_secs(40))
        .expect("the daemon's side names the stopped agent");
    let bound = Duration::from_millis(shm_schemas::run::STALL_TIMEOUT_MS) + Duration::from_secs(15);
    assert!(
        named.duration_since(stopped) < bound,
        "{:?}",
        named.duration_since(stopped)
    );
    let (out, err) = run.finish(Duration::from_secs(10));
    assert!(!out.status.success(), "the run stops: {err}");
    hosts.assert_empty(&hosts.host_ns(0));
    // The agent host lives on: its stopped agent was killed.
    let t0 = Instant::now();
    while std::path::Path::new(&format!("/proc/{agent}/comm")).exists()
        && std::fs::read_to_string(format!("/proc/{agent}/stat"))
            .map(|s| !s.contains(") Z"))
            .unwrap_or(false)
    {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the stopped agent lives on"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(agents);
}
