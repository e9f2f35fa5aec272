//! Multi-process rollouts over iceoryx2: the real binaries, real shared memory.
//! Needs the workspace binaries built (`cargo build --workspace --all-targets`) and, for the
//! Python agent, `scripts/setup.sh` (the venv with the iceoryx2 wheel).

use serde_json::Value;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn skyfleet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skyfleet"))
}

fn run_id(tag: &str) -> String {
    format!("t{}{tag}", std::process::id())
}

fn json_of(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "skyfleet failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text.trim().lines().count(), 1, "one JSON object: {text}");
    serde_json::from_str(&text).expect("valid JSON")
}

/// The metrics that must match between processes and in-process play.
fn metrics(v: &Value) -> Value {
    let keys = [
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
    ];
    Value::Object(
        keys.iter()
            .map(|k| (k.to_string(), v[*k].clone()))
            .collect(),
    )
}

fn eval(preset: &str, policy: &str, episodes: u64, seed: u64) -> Value {
    let out = skyfleet()
        .args(["eval", "--preset", preset, "--policy", policy, "--json"])
        .args([
            "--episodes",
            &episodes.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .output()
        .unwrap();
    json_of(&out)
}

#[allow(clippy::too_many_arguments)] // rollout's flags, spelled out at each call
fn rollout(
    run: &str,
    preset: &str,
    policy: &str,
    workers: u32,
    envs: u32,
    episodes: u64,
    seed: u64,
    extra: &[&str],
) -> Output {
    skyfleet()
        .args([
            "rollout", "--preset", preset, "--policy", policy, "--json", "--run-id", run,
        ])
        .args([
            "--workers",
            &workers.to_string(),
            "--envs",
            &envs.to_string(),
        ])
        .args([
            "--episodes",
            &episodes.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .args(extra)
        .output()
        .unwrap()
}

/// Nothing of the run is left: no service, no process.
fn assert_clean(run: &str) {
    let left = shm_schemas::transport::services_of_run(run);
    assert!(
        left.is_empty(),
        "services of run {run} left behind: {left:?}"
    );
    assert!(
        pids_with(&format!("--run-id {run} ")).is_empty(),
        "processes of run {run} left behind"
    );
}

/// Pids whose command line contains `needle` (arguments joined by spaces).
fn pids_with(needle: &str) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(raw) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let line = String::from_utf8_lossy(&raw).replace('\0', " ");
        if line.contains(needle)
            && !line.contains("skyfleet rollout")
            && pid != std::process::id() as i32
        {
            out.push(pid);
        }
    }
    out
}

#[test]
fn one_and_three_workers_match_in_process_eval() {
    for policy in ["random", "greedy"] {
        let expected = metrics(&eval("table1-row2", policy, 6, 21));
        for (workers, envs) in [(1, 2), (3, 5)] {
            let run = run_id(&format!("m{policy}{workers}"));
            let got = json_of(&rollout(
                &run,
                "table1-row2",
                policy,
                workers,
                envs,
                6,
                21,
                &[],
            ));
            assert_eq!(metrics(&got), expected, "{policy}, W = {workers}");
            assert_eq!(got["workers"], workers);
            assert_eq!(got["rejected"]["missing"], 0);
            assert_clean(&run);
        }
    }
}

/// More agents than iceoryx2's default of 20 nodes a service: every
/// run-wide service (meta, heartbeat, hello, weights) admits them all.
#[test]
fn twenty_four_workers_match_in_process_eval() {
    let expected = metrics(&eval("train-oneshot", "greedy", 48, 8));
    let run = run_id("w24");
    let got = json_of(&rollout(
        &run,
        "train-oneshot",
        "greedy",
        24,
        24,
        48,
        8,
        &[],
    ));
    assert_eq!(metrics(&got), expected);
    assert_eq!(got["workers"], 24);
    assert_clean(&run);
}

/// A rollout over shared memory records the very episodes eval records
/// (decisions and outcomes; only the world slot that played each differs),
/// and a recorded episode is drawn as a frame with every element of the world.
#[test]
fn a_recorded_rollout_is_the_recorded_eval_and_renders() {
    let dir = std::env::temp_dir().join(format!("skyfleet-rec-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (ro, ev) = (dir.join("rollout.replay"), dir.join("eval.replay"));
    let run = run_id("rec");
    let got = json_of(&rollout(
        &run,
        "table1-row2",
        "greedy",
        2,
        3,
        5,
        8,
        &["--record", ro.to_str().unwrap()],
    ));
    assert_clean(&run);
    let out = skyfleet()
        .args([
            "eval",
            "--preset",
            "table1-row2",
            "--policy",
            "greedy",
            "--json",
        ])
        .args([
            "--episodes",
            "5",
            "--seed",
            "8",
            "--record",
            ev.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(metrics(&json_of(&out)), metrics(&got));
    let (ro, ev) = (
        world::replay::Replay::read(&ro).unwrap(),
        world::replay::Replay::read(&ev).unwrap(),
    );
    assert_eq!(
        (ro.seed, &ro.policy, &ro.config_toml),
        (ev.seed, &ev.policy, &ev.config_toml)
    );
    assert_eq!((ro.episodes.len(), ev.episodes.len()), (5, 5));
    assert!(
        ro.episodes.iter().any(|e| e.world_slot != 0),
        "several worlds played"
    );
    for (a, b) in ro.episodes.iter().zip(&ev.episodes) {
        assert_eq!(
            (a.episode, &a.steps, &a.stats),
            (b.episode, &b.steps, &b.stats)
        );
    }

    let svg = dir.join("frame.svg");
    let out = skyfleet()
        .args([
            "render",
            "--replay",
            dir.join("rollout.replay").to_str().unwrap(),
        ])
        .args([
            "--episode",
            "3",
            "--time",
            "300",
            "--json",
            "--out",
            svg.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let drawn = &json_of(&out)["drawn"];
    let text = std::fs::read_to_string(&svg).unwrap();
    let count = |needle: &str| text.matches(needle).count();
    let cfg = world::Config::preset("table1-row2").unwrap();
    let vehicles: u32 = cfg.world.fleet.iter().sum();
    assert_eq!(drawn["depots"], cfg.world.depots);
    assert_eq!(drawn["clients"], cfg.world.clients);
    assert_eq!(drawn["vehicles"], vehicles);
    // In the drawing: clients are the grey dots, depots the black squares,
    // vehicles the class-coloured triangles (one more a class: the legend),
    // queued payloads the class-coloured squares, legs the thick lines.
    assert_eq!(
        count(r##"r="4" opacity="1" fill="#969696""##) as u32,
        cfg.world.clients
    );
    assert_eq!(
        count(r##"fill="#000000" stroke="none"/>"##) as u32,
        cfg.world.depots
    );
    let classes = ["#1F77B4", "#FF7F0E", "#2CA02C"];
    let triangles: usize = classes
        .iter()
        .map(|c| count(&format!(r#"<polygon opacity="1" fill="{c}""#)))
        .sum();
    assert_eq!(triangles as u32, vehicles + 3);
    let queued: usize = classes
        .iter()
        .map(|c| count(&format!(r#"fill="{c}" stroke="none"/>"#)))
        .sum();
    assert_eq!(queued as u64, drawn["queued"].as_u64().unwrap());
    assert!(
        drawn["queued"].as_u64().unwrap() > 0,
        "table1-row2 queues payloads"
    );
    let legs: usize = classes
        .iter()
        .map(|c| count(&format!(r#"stroke="{c}" stroke-width="2" points"#)))
        .sum();
    assert_eq!(legs as u64, drawn["legs"].as_u64().unwrap());
    // The frame drawn is the first active timestep at or after t = 300.
    let at = ro
        .episode(3)
        .unwrap()
        .steps
        .iter()
        .map(|s| s.time)
        .find(|&t| t >= 300);
    let caption = format!("t = {}  ", at.unwrap());
    assert!(
        text.contains(&caption) && text.contains("fleet reward"),
        "{caption}"
    );

    // The whole episode, animated; and as frames.
    let gif = dir.join("episode.gif");
    let out = skyfleet()
        .args([
            "render",
            "--replay",
            dir.join("rollout.replay").to_str().unwrap(),
        ])
        .args([
            "--episode",
            "0",
            "--every",
            "40",
            "--json",
            "--out",
            gif.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let v = json_of(&out);
    let frames = v["frames"].as_u64().unwrap();
    assert!(frames >= 3, "{v}");
    let mut decoder = gif::DecodeOptions::new()
        .read_info(std::fs::File::open(&gif).unwrap())
        .unwrap();
    let mut images = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        images += 1;
    }
    assert_eq!(images, frames, "the GIF's frames");
    let seq = dir.join("frames");
    let out = skyfleet()
        .args([
            "render",
            "--replay",
            dir.join("rollout.replay").to_str().unwrap(),
        ])
        .args([
            "--episode",
            "0",
            "--every",
            "40",
            "--format",
            "svg",
            "--json",
        ])
        .args(["--frames", seq.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(json_of(&out)["frames"], frames);
    assert_eq!(std::fs::read_dir(&seq).unwrap().count() as u64, frames);

    // Refusals: a damaged replay, an episode it does not hold, a whole
    // episode asked of a single-frame format.
    let damaged = dir.join("damaged.replay");
    let mut bytes = std::fs::read(dir.join("rollout.replay")).unwrap();
    bytes[30] ^= 1;
    std::fs::write(&damaged, &bytes).unwrap();
    for (args, says) in [
        (
            vec!["--replay", damaged.to_str().unwrap(), "--time", "0"],
            "damaged",
        ),
        (
            vec![
                "--replay",
                dir.join("rollout.replay").to_str().unwrap(),
                "--episode",
                "9",
                "--time",
                "0",
            ],
            "no episode 9",
        ),
        (
            vec!["--replay", dir.join("rollout.replay").to_str().unwrap()],
            "needs --time",
        ),
    ] {
        let out = skyfleet()
            .arg("render")
            .args(&args)
            .args(["--out", dir.join("x.png").to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(says),
            "{args:?}: {err}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_python_agent_plays_whole_episodes_like_greedy() {
    let root = env!("CARGO_MANIFEST_DIR");
    let python = format!("{root}/.venv/bin/python");
    assert!(
        std::path::Path::new(&python).exists(),
        "run scripts/setup.sh first: {python} is missing"
    );
    let cmd = format!("{python} {root}/examples/python-agent/agent.py");
    let run = run_id("py");
    let got = json_of(&rollout(
        &run,
        "table1-row1",
        "greedy",
        2,
        3,
        4,
        8,
        &["--agent-cmd", &cmd],
    ));
    assert_eq!(metrics(&got), metrics(&eval("table1-row1", "greedy", 4, 8)));
    assert_clean(&run);
}

/// A cargo example's binary, built beside the workspace binaries.
fn example(name: &str) -> std::path::PathBuf {
    let bin = std::path::Path::new(env!("CARGO_BIN_EXE_skyfleet"));
    let path = bin.parent().unwrap().join("examples").join(name);
    assert!(
        path.is_file(),
        "build it first (cargo build --workspace --all-targets): {} is missing",
        path.display()
    );
    path
}

/// agent-worker's loop spoiled on purpose (tests/support/rogue_agent.rs)
/// playing greedy, as an `--agent-cmd`.
fn rogue_agent(flags: &str) -> String {
    format!(
        "{} --policy greedy {flags}",
        example("rogue-agent").display()
    )
}

/// examples/rust-agent, built as a cargo example beside the binaries.
#[test]
fn the_rust_example_agent_plays_exactly_like_random() {
    let agent = example("rust-agent");
    let run = run_id("rs");
    let got = json_of(&rollout(
        &run,
        "table1-row1",
        "random",
        2,
        3,
        4,
        8,
        &["--agent-cmd", agent.to_str().unwrap()],
    ));
    assert_eq!(metrics(&got), metrics(&eval("table1-row1", "random", 4, 8)));
    for kind in ["missing", "late", "malformed", "bad_depot"] {
        assert_eq!(got["rejected"][kind], 0, "{kind}: {got}");
    }
    assert_clean(&run);
}

#[test]
fn bad_actions_are_refused_counted_and_the_run_goes_on() {
    let cases = [
        ("unknown-world", "unknown_world", vec![]),
        ("unknown-vehicle", "unknown_vehicle", vec![]),
        ("bad-depot", "bad_depot", vec![]),
        ("duplicate", "duplicate", vec![]),
        ("silent", "missing", vec!["--action-timeout-ms", "100"]),
        (
            "late --delay-ms 120",
            "late",
            vec!["--action-timeout-ms", "50"],
        ),
    ];
    for (kind, counter, extra) in cases {
        let tag: String = kind
            .chars()
            .filter(char::is_ascii_lowercase)
            .take(12)
            .collect();
        let run = run_id(&format!("bad{tag}"));
        let agent = rogue_agent(&format!("--misbehave {kind}"));
        let mut args = vec!["--agent-cmd", agent.as_str()];
        args.extend(extra.iter().copied());
        let got = json_of(&rollout(&run, "train-oneshot", "greedy", 1, 2, 2, 3, &args));
        assert_eq!(got["episodes"], 2, "{kind}: the run finished");
        assert!(
            got["rejected"][counter].as_u64().unwrap() > 0,
            "{kind}: {}",
            got["rejected"]
        );
        assert_clean(&run);
    }
    // Rejections that fall back change the episodes, so the honest agent's
    // figures differ only where something was refused.
    let honest = metrics(&eval("train-oneshot", "greedy", 2, 3));
    let run = run_id("badok");
    let got = json_of(&rollout(
        &run,
        "train-oneshot",
        "greedy",
        1,
        2,
        2,
        3,
        &["--agent-cmd", &rogue_agent("--misbehave unknown-world")],
    ));
    assert_eq!(
        metrics(&got),
        honest,
        "a record for an unknown world changes nothing else"
    );
}

#[test]
fn a_killed_worker_stops_the_run_with_a_clear_error() {
    let run = run_id("kill");
    let child = skyfleet()
        .args([
            "rollout",
            "--preset",
            "table1-row6",
            "--policy",
            "random",
            "--json",
            "--run-id",
            &run,
        ])
        .args(["--workers", "2", "--envs", "4", "--episodes", "100000"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let after = Duration::from_millis(500);
    let (_, killed_at) = signal_in_play(&child, &run, 2, after, Target::Worker(1), libc::SIGKILL);
    let out = child.wait_with_output().unwrap();
    let took = killed_at.elapsed();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("shard 1") && (err.contains("signal 9") || err.contains("died")),
        "{err}"
    );
    assert!(
        took < Duration::from_secs(5),
        "noticed and stopped after {took:?}"
    );
    assert_clean(&run);
}

/// A second user's process can neither list a run's private directory, nor
/// open its shared-memory files (the machine-wide management segment
/// included), nor join its iceoryx2 or open its services; the run plays on
/// exactly as in-process play. Needs root (it creates the user).
#[test]
fn a_second_user_can_neither_read_nor_reach_nor_stall_a_run() {
    if shm_schemas::private::euid() != 0 {
        eprintln!("skipped: creating a second user needs root (CI runs as root)");
        return;
    }
    let user = "skyfleet-probe";
    let known = Command::new("id")
        .arg(user)
        .output()
        .unwrap()
        .status
        .success();
    if !known {
        let made = Command::new("useradd")
            .args([
                "--system",
                "--no-create-home",
                "--shell",
                "/usr/sbin/nologin",
                user,
            ])
            .status()
            .unwrap();
        assert!(made.success(), "useradd {user}");
    }
    // Where the second user can run it (the target dir may be under /root).
    let dir = std::env::temp_dir().join(format!("skyfleet-probe-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let probe = dir.join("probe");
    std::fs::copy(example("second-user-probe"), &probe).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::set_permissions(&probe, std::fs::Permissions::from_mode(0o755)).unwrap();

    let run = run_id("user2");
    let child = spawn_rollout(&run, "table1-row6", 2, 40, &[]);
    let t0 = Instant::now();
    while shm_schemas::transport::services_of_run(&run).len() < 4 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the run did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let private = shm_schemas::private::runtime_dir(0);
    let prefix = shm_schemas::private::prefix().unwrap();
    let out = Command::new("setpriv")
        .args(["--reuid", user, "--regid", user, "--clear-groups", "--"])
        .arg(&probe)
        .args([
            "--run-id",
            &run,
            "--dir",
            private.to_str().unwrap(),
            "--prefix",
            prefix,
        ])
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        seen["seen"].as_u64().unwrap() > 0,
        "the probe looked at the run's files: {seen}"
    );
    assert_eq!(seen["listed"], false, "{seen}");
    assert_eq!(seen["opened"], 0, "{seen}");
    assert_eq!(seen["joined"], false, "{seen}");
    assert_eq!(seen["reached"], 0, "{seen}");
    let got = json_of(&child.wait_with_output().unwrap());
    assert_eq!(
        metrics(&got),
        metrics(&eval("table1-row6", "greedy", 40, 5))
    );
    assert_eq!(got["rejected"]["bad_hello"], 0, "{}", got["rejected"]);
    assert_clean(&run);
    // A private directory another user made (to read or block our runs) is refused.
    let uid = String::from_utf8(
        Command::new("id")
            .args(["-u", user])
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    let planted = std::env::temp_dir().join(format!("skyfleet-planted-{}", std::process::id()));
    std::fs::create_dir_all(&planted).unwrap();
    std::os::unix::fs::chown(&planted, Some(uid.trim().parse().unwrap()), None).unwrap();
    let out = skyfleet()
        .args(["rollout", "--preset", "table1-row1", "--episodes", "1"])
        .env(shm_schemas::private::RUNTIME_DIR_ENV, &planted)
        .output()
        .unwrap();
    std::fs::remove_dir_all(&planted).ok();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("belongs to uid") && err.contains("SKYFLEET_RUNTIME_DIR"),
        "{err}"
    );
}

#[test]
fn two_concurrent_runs_do_not_cross_talk() {
    let (a, b) = (run_id("ca"), run_id("cb"));
    let spawn = |run: &str, seed: &str| {
        skyfleet()
            .args([
                "rollout",
                "--preset",
                "table1-row2",
                "--policy",
                "random",
                "--json",
                "--run-id",
                run,
            ])
            .args([
                "--workers",
                "2",
                "--envs",
                "3",
                "--episodes",
                "5",
                "--seed",
                seed,
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (ca, cb) = (spawn(&a, "1"), spawn(&b, "2"));
    let (oa, ob) = (
        ca.wait_with_output().unwrap(),
        cb.wait_with_output().unwrap(),
    );
    assert_eq!(
        metrics(&json_of(&oa)),
        metrics(&eval("table1-row2", "random", 5, 1))
    );
    assert_eq!(
        metrics(&json_of(&ob)),
        metrics(&eval("table1-row2", "random", 5, 2))
    );
    assert_clean(&a);
    assert_clean(&b);
}

#[test]
fn a_schema_mismatch_is_refused_on_both_sides() {
    // The agent claims another layout: the daemon refuses it.
    let run = run_id("hsa");
    let out = rollout(
        &run,
        "table1-row1",
        "greedy",
        1,
        1,
        1,
        0,
        &["--agent-cmd", &rogue_agent("--layout-hash 12345")],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("refused") && err.contains("layout hash mismatch"),
        "{err}"
    );
    assert_clean(&run);
    // A daemon announces another layout: the agent refuses to join. The
    // "daemon" is this test: a live node of the daemon's name publishing
    // the run's metadata with a foreign layout hash.
    let run = run_id("hsd");
    let out = {
        use shm_schemas::{run, transport};
        let cfg = world::Config::preset("table1-row1").unwrap();
        let plan = env_daemon::RunPlan::new(cfg, &run, 1, 1).unwrap();
        let meta = run::RunMeta {
            layout_hash: 12345,
            ..plan.meta()
        };
        let node = transport::node(&shm_schemas::run::daemon_node(&run)).unwrap();
        let service = transport::create_meta(&node, &run, 1).unwrap();
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(64 * 1024)
            .create()
            .unwrap();
        transport::send_bytes(&publisher, &serde_json::to_vec(&meta).unwrap()).unwrap();
        let agent =
            std::path::Path::new(env!("CARGO_BIN_EXE_skyfleet")).with_file_name("agent-worker");
        let mut child = Command::new(agent)
            .args(["--run-id", &run, "--shard", "0"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // As the daemon does: a new subscriber gets the history once the
        // publisher updates its connections.
        let t0 = Instant::now();
        while child.try_wait().unwrap().is_none() && t0.elapsed() < Duration::from_secs(60) {
            let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(
                &publisher,
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        child.wait_with_output().unwrap()
    };
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("refused to join") && err.contains("layout hash mismatch"),
        "{err}"
    );
    assert_clean(&run);
}

#[test]
fn ctrl_c_stops_every_process_and_leaves_nothing() {
    let run = run_id("int");
    let child = skyfleet()
        .args([
            "rollout",
            "--preset",
            "table1-row2",
            "--policy",
            "greedy",
            "--json",
            "--run-id",
            &run,
        ])
        .args(["--workers", "2", "--envs", "2", "--episodes", "100000"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let after = Duration::from_millis(300);
    signal_in_play(&child, &run, 2, after, Target::Launcher, libc::SIGINT);
    let out = child.wait_with_output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("interrupted"));
    assert_clean(&run);
}

#[test]
fn what_a_crashed_run_left_is_cleaned_when_the_next_run_starts() {
    let crashed = run_id("crash");
    let daemon = std::path::Path::new(env!("CARGO_BIN_EXE_skyfleet")).with_file_name("env-daemon");
    let mut child = Command::new(daemon)
        .args([
            "--run-id",
            &crashed,
            "--preset",
            "table1-row1",
            "--workers",
            "1",
            "--envs",
            "1",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // It waits for an agent that never comes; kill it while its services exist.
    let t0 = Instant::now();
    while shm_schemas::transport::services_of_run(&crashed).len() < 4 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the daemon never created its services"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !shm_schemas::transport::services_of_run(&crashed).is_empty(),
        "a crash leaves services behind"
    );
    assert_next_run_cleans("after", &[&crashed]);
}

#[test]
fn a_network_policy_plays_the_same_over_shared_memory() {
    let run = run_id("net");
    let got = json_of(&rollout(
        &run,
        "train-oneshot",
        "hetgat-encdec-masked",
        2,
        3,
        3,
        4,
        &["--init-seed", "3"],
    ));
    let out = skyfleet()
        .args([
            "eval",
            "--preset",
            "train-oneshot",
            "--policy",
            "hetgat-encdec-masked",
            "--json",
        ])
        .args(["--episodes", "3", "--seed", "4", "--init-seed", "3"])
        .output()
        .unwrap();
    assert_eq!(metrics(&got), metrics(&json_of(&out)));
    assert_eq!(got["policy"], "hetgat-encdec-masked");
    assert_clean(&run);
    // A network's mode over shared memory is eval's mode, and says so.
    let run = run_id("mode");
    let mode = ["--init-seed", "3", "--actions", "mode"];
    let got = json_of(&rollout(&run, "train-oneshot", "hetgat", 2, 3, 3, 4, &mode));
    let out = skyfleet()
        .args([
            "eval",
            "--preset",
            "train-oneshot",
            "--policy",
            "hetgat",
            "--json",
        ])
        .args(["--episodes", "3", "--seed", "4"])
        .args(mode)
        .output()
        .unwrap();
    let eval = json_of(&out);
    assert_eq!(metrics(&got), metrics(&eval));
    assert_eq!(got["policy"], "hetgat (mode)");
    assert_eq!(eval["policy"], "hetgat (mode)");
    assert_clean(&run);
}

/// Starts a rollout in the background; its stdout and stderr are piped.
fn spawn_rollout(
    run: &str,
    preset: &str,
    workers: u32,
    episodes: u64,
    extra: &[&str],
) -> std::process::Child {
    skyfleet()
        .args([
            "rollout", "--preset", preset, "--policy", "greedy", "--json",
        ])
        .args(["--run-id", run, "--workers", &workers.to_string()])
        .args([
            "--envs",
            &workers.to_string(),
            "--episodes",
            &episodes.to_string(),
        ])
        .args(["--seed", "5"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Kills every process whose command line holds `needle` when dropped: a
/// failing test leaves no run behind (a stopped one holds pipes open).
struct KillOnDrop(String);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        for pid in pids_with(&self.0) {
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
    }
}

/// Waits until the run's metadata is out (its hello subscriber exists by then).
fn await_meta(run: &str) -> iceoryx2::node::Node<shm_schemas::transport::Ipc> {
    let node = shm_schemas::transport::node(&format!("skyfleet/{run}/rogue")).unwrap();
    shm_schemas::transport::read_meta(&node, run, Duration::from_secs(20))
        .expect("the run's metadata");
    node
}

/// Waits until the agent of `shard` has made its ports (its hello follows
/// at once); returns the shard's actions service.
fn await_agent_ports(
    node: &iceoryx2::node::Node<shm_schemas::transport::Ipc>,
    run: &str,
    shard: u32,
) -> shm_schemas::transport::WordsService {
    use iceoryx2::service::port_factory::PortFactory as _;
    let name = shm_schemas::run::actions_service(run, shard);
    let actions = shm_schemas::transport::open_words(node, &name).unwrap();
    let t0 = Instant::now();
    while actions.dynamic_config().number_of_publishers() == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the agent of shard {shard} never opened its ports"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    actions
}

/// Who a fault is sent to.
#[derive(Clone, Copy, Debug)]
enum Target {
    Worker(u32),
    Daemon,
    Launcher,
}

/// Once every agent of the rollout `child` (run `run`) has made its ports
/// and `after` has passed, sends `sig` to `target`; returns its pid and when.
fn signal_in_play(
    child: &std::process::Child,
    run: &str,
    workers: u32,
    after: Duration,
    target: Target,
    sig: i32,
) -> (i32, Instant) {
    let node = await_meta(run);
    for shard in 0..workers {
        drop(await_agent_ports(&node, run, shard));
    }
    drop(node);
    std::thread::sleep(after);
    let first = |needle: String| *pids_with(&needle).first().expect("the process runs");
    let pid = match target {
        Target::Worker(shard) => first(format!("--run-id {run} --shard {shard}")),
        Target::Daemon => first(format!("env-daemon --run-id {run} ")),
        Target::Launcher => child.id() as i32,
    };
    let at = Instant::now();
    unsafe { libc::kill(pid, sig) };
    (pid, at)
}

/// The next run's start removes what the dead runs `runs` left: a short
/// run (`tag`), then nothing of any of them.
fn assert_next_run_cleans(tag: &str, runs: &[&str]) {
    let next = run_id(tag);
    json_of(&rollout(&next, "table1-row1", "random", 1, 1, 1, 0, &[]));
    for run in runs.iter().copied().chain([next.as_str()]) {
        assert_clean(run);
    }
}

#[test]
fn an_agent_that_reads_nothing_is_named_and_the_run_stops() {
    for (tag, timeout) in [("deaf", "50"), ("deafslow", "1000")] {
        let run = run_id(tag);
        let t0 = Instant::now();
        let out = spawn_rollout(
            &run,
            "train-oneshot",
            2,
            1000,
            &[
                "--action-timeout-ms",
                timeout,
                "--agent-cmd",
                &rogue_agent("--misbehave deaf"),
                "--stall-timeout-ms",
                "1500",
            ],
        )
        .wait_with_output()
        .unwrap();
        let took = t0.elapsed();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{tag}: a deaf agent fails the run");
        assert!(
            err.contains("the agent of shard") && err.contains("answered nothing"),
            "{tag}: the stuck agent is named: {err}"
        );
        // The stall bound (1.5 s, and the action timeout's four) plus start and stop.
        assert!(
            took < Duration::from_secs(30),
            "{tag}: stopped after {took:?}"
        );
        assert_clean(&run);
    }
}

#[test]
fn a_stopped_agent_is_named_and_the_run_stops() {
    let run = run_id("sigstop");
    let child = spawn_rollout(
        &run,
        "table1-row6",
        2,
        100_000,
        &["--action-timeout-ms", "100", "--stall-timeout-ms", "1000"],
    );
    let after = Duration::from_millis(500);
    let (pid, stopped_at) =
        signal_in_play(&child, &run, 2, after, Target::Worker(1), libc::SIGSTOP);
    let out = child.wait_with_output().unwrap();
    let took = stopped_at.elapsed();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains(&format!(
            "the agent of shard 1 (pid {pid}) is alive but has answered nothing"
        )),
        "{err}"
    );
    // 1 s of silence, the launcher's 3 s for the stopped agent to exit, then its kill.
    assert!(
        took < Duration::from_secs(15),
        "noticed and stopped after {took:?}"
    );
    assert_clean(&run);
}

#[test]
fn foreign_hellos_are_refused_counted_and_the_run_plays_on() {
    use shm_schemas::run::{Hello, hello_service};
    let run = run_id("rogue");
    let child = spawn_rollout(&run, "table1-row2", 1, 30, &[]);
    let node = await_meta(&run);
    let service = shm_schemas::transport::open_bytes(&node, &hello_service(&run)).unwrap();
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(4096)
        .create()
        .unwrap();
    let forged = |h: Hello| serde_json::to_vec(&h).unwrap();
    let honest_looking = Hello::new(&run, 0, "rogue");
    assert!(honest_looking.token.is_empty(), "the test knows no token");
    let rogue = [
        b"{not json".to_vec(),
        forged(honest_looking.clone()),
        forged(Hello {
            shard: 7,
            ..honest_looking.clone()
        }),
        forged(Hello {
            schema_version: 99,
            ..honest_looking
        }),
    ];
    for bytes in &rogue {
        shm_schemas::transport::send_bytes(&publisher, bytes).unwrap();
    }
    // Nobody but the daemon may read hellos (they carry the token).
    assert!(
        service.subscriber_builder().create().is_err(),
        "a second hello reader"
    );
    let got = json_of(&child.wait_with_output().unwrap());
    assert_eq!(
        got["rejected"]["bad_hello"],
        rogue.len() as u64,
        "{}",
        got["rejected"]
    );
    assert_eq!(
        metrics(&got),
        metrics(&eval("table1-row2", "greedy", 30, 5))
    );
    drop((publisher, service, node));
    assert_clean(&run);
}

#[test]
fn no_other_process_can_read_or_act_for_a_shard() {
    use shm_schemas::run::obs_service;
    let run = run_id("imp");
    let child = spawn_rollout(&run, "table1-row2", 1, 30, &[]);
    let node = await_meta(&run);
    // Once the agent holds its shard's one publisher, no other can be made.
    let actions = await_agent_ports(&node, &run, 0);
    assert!(
        actions.publisher_builder().create().is_err(),
        "a second actions publisher"
    );
    let obs = shm_schemas::transport::open_words(&node, &obs_service(&run, 0)).unwrap();
    assert!(
        obs.subscriber_builder().create().is_err(),
        "a second observation reader"
    );
    let got = json_of(&child.wait_with_output().unwrap());
    assert_eq!(
        metrics(&got),
        metrics(&eval("table1-row2", "greedy", 30, 5))
    );
    drop((actions, obs, node));
    assert_clean(&run);
}

#[test]
fn a_stopped_daemon_is_noticed_by_its_agents_and_the_launcher() {
    let run = run_id("daemonstop");
    let child = spawn_rollout(&run, "table1-row6", 2, 100_000, &[]);
    let after = Duration::from_millis(500);
    let (daemon, stopped_at) =
        signal_in_play(&child, &run, 2, after, Target::Daemon, libc::SIGSTOP);
    let out = child.wait_with_output().unwrap();
    let took = stopped_at.elapsed();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    // The launcher or an agent notices first: both read the heartbeat.
    assert!(
        err.contains(&format!(
            "env-daemon (pid {daemon}) is alive but has not beaten"
        )) || err.contains("the daemon is alive but has not beaten"),
        "the silent daemon is named: {err}"
    );
    // 5 s of silence, the launcher's 3 s grace, then SIGKILL.
    assert!(
        took < Duration::from_secs(15),
        "noticed and stopped after {took:?}"
    );
    assert_clean(&run);
}

#[test]
fn every_agent_leaves_a_daemon_that_stopped_beating() {
    // Each agent alone with its daemon (no launcher): none may wait for
    // ever. agent-worker and both example agents, side by side.
    let root = env!("CARGO_MANIFEST_DIR");
    let dir = std::path::Path::new(env!("CARGO_BIN_EXE_skyfleet"))
        .parent()
        .unwrap()
        .to_path_buf();
    let agents: [(&str, Vec<String>); 3] = [
        (
            "agent-worker",
            vec![
                dir.join("agent-worker").display().to_string(),
                "--policy".into(),
                "greedy".into(),
            ],
        ),
        (
            "rust-agent",
            vec![example("rust-agent").display().to_string()],
        ),
        (
            "python-agent",
            vec![
                format!("{root}/.venv/bin/python"),
                format!("{root}/examples/python-agent/agent.py"),
            ],
        ),
    ];
    let mut runs = Vec::new();
    for (name, cmd) in &agents {
        let run = run_id(&format!("leave{}", &name[..2]));
        let daemon = Command::new(dir.join("env-daemon"))
            .args(["--run-id", &run, "--preset", "table1-row6"])
            .args(["--workers", "1", "--envs", "1", "--episodes", "100000"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let guard = KillOnDrop(format!("--run-id {run} "));
        let node = await_meta(&run);
        let agent = Command::new(&cmd[0])
            .args(&cmd[1..])
            .args(["--run-id", &run, "--shard", "0"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // The agent has the metadata (its ports follow it), so it plays.
        drop(await_agent_ports(&node, &run, 0));
        runs.push((*name, run, daemon, agent, guard));
    }
    std::thread::sleep(Duration::from_millis(500));
    for (_, _, daemon, _, _) in &runs {
        unsafe { libc::kill(daemon.id() as i32, libc::SIGSTOP) };
    }
    let stopped_at = Instant::now();
    let mut played = Vec::new();
    for (name, run, mut daemon, mut agent, _guard) in runs {
        // An agent that would wait for ever is killed, and the test fails.
        while agent.try_wait().unwrap().is_none() && stopped_at.elapsed() < Duration::from_secs(15)
        {
            std::thread::sleep(Duration::from_millis(20));
        }
        let took = stopped_at.elapsed();
        let _ = agent.kill();
        let out = agent.wait_with_output().unwrap();
        unsafe { libc::kill(daemon.id() as i32, libc::SIGKILL) };
        daemon.wait().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name}: {err}");
        assert!(err.contains("has not beaten"), "{name}: {err}");
        assert!(took < Duration::from_secs(10), "{name} left after {took:?}");
        played.push(run);
    }
    // What the killed daemons left goes with the next run's start.
    let played: Vec<&str> = played.iter().map(String::as_str).collect();
    assert_next_run_cleans("afterstop", &played);
}

/// A seeded loop of faults (`SKYFLEET_CHAOS_RUNS` runs, 10 by default): each
/// run loses a worker or the daemon (SIGKILL or SIGSTOP) or the launcher
/// (SIGKILL) at a random moment of play. The survivors notice, the error
/// names what failed, no process is left, and the next run's start removes
/// whatever the dead left in shared memory.
#[test]
fn chaos_every_fault_is_noticed_named_and_leaves_nothing() {
    let runs: u64 = std::env::var("SKYFLEET_CHAOS_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut draw = move |n: u64| {
        // xorshift64*: the faults and moments are the same on every run.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        state.wrapping_mul(0x2545_F491_4F6C_DD1D) % n
    };
    let faults = [
        ("worker", libc::SIGKILL),
        ("worker", libc::SIGSTOP),
        ("daemon", libc::SIGKILL),
        ("daemon", libc::SIGSTOP),
        ("launcher", libc::SIGKILL),
    ];
    let mut survived = 0;
    let mut played = Vec::new();
    for i in 0..runs {
        let (role, sig) = faults[i as usize % faults.len()];
        let run = run_id(&format!("chaos{i}"));
        let mut child = spawn_rollout(
            &run,
            "table1-row6",
            2,
            100_000,
            &["--action-timeout-ms", "200", "--stall-timeout-ms", "1000"],
        );
        let _guard = KillOnDrop(format!("--run-id {run} "));
        let after = Duration::from_millis(200 + draw(1000));
        let shard = draw(2) as u32;
        let target = match role {
            "worker" => Target::Worker(shard),
            "daemon" => Target::Daemon,
            _ => Target::Launcher,
        };
        let (pid, at) = signal_in_play(&child, &run, 2, after, target, sig);
        let what = format!("run {i}: {role} (pid {pid}) got signal {sig}");
        if role == "launcher" {
            child.wait().unwrap();
            // The daemon and agents die with their launcher (SIGTERM from the kernel).
            while !pids_with(&format!("--run-id {run} ")).is_empty() {
                assert!(
                    at.elapsed() < Duration::from_secs(5),
                    "{what}: orphans live on"
                );
                std::thread::sleep(Duration::from_millis(20));
            }
        } else {
            // The survivors notice and stop: every process of the run but
            // the launcher gone within the bound (below); the launcher then
            // removes what the dead left in shared memory and exits.
            let bound = if sig == libc::SIGKILL { 2 } else { 12 };
            let stopped = loop {
                let left = pids_with(&format!("--run-id {run} ")).is_empty();
                if left || at.elapsed() > Duration::from_secs(bound + 10) {
                    break at.elapsed();
                }
                std::thread::sleep(Duration::from_millis(10));
            };
            let _ = child.stdout.take();
            let out = child.wait_with_output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{what}: the run failed");
            let named = match (role, sig) {
                ("worker", libc::SIGKILL) => err.contains(&format!("shard {shard}")),
                ("worker", _) => err.contains(&format!("the agent of shard {shard} (pid {pid})")),
                ("daemon", libc::SIGKILL) => err.contains("env-daemon stopped with signal 9"),
                _ => err.contains("has not beaten"),
            };
            assert!(named, "{what}: the error names it: {err}");
            // A death stops the run's processes within 2 s; a hang after
            // its bound (1 s stall or 5 s heartbeat), plus the launcher's
            // 3 s grace for a stopped process. The launcher's pass over
            // the dead (seconds on a loaded machine) comes after.
            let took = at.elapsed();
            assert!(
                stopped < Duration::from_secs(bound),
                "{what}: its processes stopped after {stopped:?}: {err}"
            );
            assert!(
                took < Duration::from_millis(bound * 1000 + shm_schemas::run::STOP_GRACE_MS),
                "{what}: the launcher ended after {took:?}: {err}"
            );
            eprintln!(
                "{what}: named, stopped in {:.2} s, the launcher gone in {:.2} s",
                stopped.as_secs_f64(),
                took.as_secs_f64()
            );
            assert!(
                pids_with(&format!("--run-id {run} ")).is_empty(),
                "{what}: a process is left"
            );
        }
        survived += 1;
        played.push(run);
    }
    // The next run's start removes what the dead left.
    let played: Vec<&str> = played.iter().map(String::as_str).collect();
    assert_next_run_cleans("chaosafter", &played);
    eprintln!("chaos: {runs} faults injected, {survived} noticed and cleaned up");
}

/// Resident memory (KiB), open descriptors and shared-memory mappings.
type Footprint = (u64, usize, usize);
/// A look at a run: its time, each process's footprint, its services.
type Look = (f64, Vec<(i32, Footprint)>, usize);

/// The footprint of process `pid`.
fn footprint(pid: i32) -> Option<Footprint> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count();
    let maps = std::fs::read_to_string(format!("/proc/{pid}/maps")).ok()?;
    let shm = maps.lines().filter(|l| l.contains("/dev/shm/")).count();
    Some((rss, fds, shm))
}

/// A bounded soak at full rate (`SKYFLEET_SOAK_S` seconds, 20 by default):
/// many worlds and workers; after a quarter of the time for warm-up, each
/// process's resident memory stays flat and its descriptors and
/// shared-memory mappings constant, and at the end the books balance.
#[test]
fn a_soak_at_full_rate_keeps_memory_descriptors_and_books_flat() {
    let secs: f64 = std::env::var("SKYFLEET_SOAK_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20.0);
    let (workers, envs) = (4u32, 32u32);
    // Calibrate: episodes a second on this machine, now.
    let t0 = Instant::now();
    let probe = json_of(&rollout(
        &run_id("soakprobe"),
        "table1-row2",
        "random",
        workers,
        envs,
        256,
        1,
        &[],
    ));
    let rate = 256.0 / t0.elapsed().as_secs_f64();
    eprintln!("soak probe: {rate:.1} episodes/s");
    let episodes = ((rate * secs) as u64).max(64);
    assert_eq!(probe["unbalanced_episodes"], 0);

    let run = run_id("soak");
    let child = skyfleet()
        .args([
            "rollout",
            "--preset",
            "table1-row2",
            "--policy",
            "random",
            "--json",
        ])
        .args([
            "--run-id",
            &run,
            "--workers",
            &workers.to_string(),
            "--envs",
            &envs.to_string(),
        ])
        .args(["--episodes", &episodes.to_string(), "--seed", "3"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let node = await_meta(&run);
    drop(await_agent_ports(&node, &run, workers - 1));
    drop(node);
    let started = Instant::now();
    let mut samples: Vec<Look> = Vec::new();
    loop {
        let pids = pids_with(&format!("--run-id {run} "));
        let seen: Vec<_> = pids
            .iter()
            .filter_map(|&p| footprint(p).map(|f| (p, f)))
            .collect();
        if seen.len() < workers as usize + 1 {
            break; // the run is ending
        }
        let services = shm_schemas::transport::services_of_run(&run).len();
        samples.push((started.elapsed().as_secs_f64(), seen, services));
        std::thread::sleep(Duration::from_millis(500));
    }
    let got = json_of(&child.wait_with_output().unwrap());
    let played = started.elapsed().as_secs_f64();
    assert!(
        samples.len() >= 8,
        "too short a soak to judge: {} samples",
        samples.len()
    );
    // Steady state only: a quarter for warm-up, and the last second left
    // out, where the run tears its services and processes down.
    samples.retain(|s| s.0 <= played - 1.0);
    let warm = samples.iter().position(|s| s.0 >= played / 4.0).unwrap();
    let (_, first, services) = &samples[warm];
    let after = &samples[warm..];
    let half = after.len() / 2;
    let mut growth_kib = 0i64;
    for (pid, (rss0, _, _)) in first {
        let of = |part: &[Look]| -> Vec<Footprint> {
            part.iter()
                .filter_map(|(_, seen, _)| seen.iter().find(|(p, _)| p == pid).map(|(_, f)| *f))
                .collect()
        };
        let (early, late) = (of(&after[..half]), of(&after[half..]));
        // A leak stays: the fewest descriptors and mappings held in the
        // soak's second half are those of its first (a look at the node
        // list opens a few for a moment).
        let least =
            |v: &[(u64, usize, usize)]| (v.iter().map(|f| f.1).min(), v.iter().map(|f| f.2).min());
        assert_eq!(
            least(&late),
            least(&early),
            "pid {pid}: descriptors or mappings changed"
        );
        for (rss, _, _) in early.iter().chain(&late) {
            growth_kib = growth_kib.max(*rss as i64 - *rss0 as i64);
            assert!(
                *rss <= rss0 + (rss0 / 20).max(2048),
                "pid {pid}: resident memory grew from {rss0} to {rss} KiB after warm-up"
            );
        }
    }
    for (_, _, now_services) in after {
        assert_eq!(now_services, services, "the run's services changed");
    }
    // The books: every observation became one decision; nothing refused; every episode balanced.
    assert_eq!(got["published"], got["decisions"], "{got}");
    assert_eq!(got["unbalanced_episodes"], 0);
    let refused: u64 = got["rejected"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(refused, 0, "{}", got["rejected"]);
    assert_eq!(got["episodes"], episodes);
    eprintln!(
        "soak: {played:.1} s, {episodes} episodes, {} decisions ({:.0}/s), {} processes, \
         largest resident growth after warm-up {growth_kib} KiB, descriptors and mappings constant",
        got["decisions"],
        got["decisions"].as_f64().unwrap() / played,
        workers + 1
    );
    assert_clean(&run);
}

/// What a daemon thread does at a run's end, in two processes: a stream
/// publisher sends its last samples (episode ends, say) and its process
/// ends cleanly (ports, service and node dropped) before the reader has
/// read them. A reader that was connected during the run (it had read
/// earlier samples, as every agent and the learner have) still reads every
/// one of them, in order, after the publisher's process is gone: iceoryx2
/// keeps a gone sender's undelivered data for a connected reader. An
/// episode end sent before STOP is not lost with its publisher.
#[test]
fn samples_sent_before_the_publisher_ended_are_all_read_after() {
    use shm_schemas::transport;
    const SENT: u64 = 40;
    let service = |run: &str| shm_schemas::run::outcomes_service(run, 0);
    if let Ok(run) = std::env::var("SKYFLEET_TEST_PUBLISHER_OF") {
        // The publishing process: half, then (once that was read) the rest and end.
        let go_on = std::path::PathBuf::from(std::env::var("SKYFLEET_TEST_GO_ON").unwrap());
        let node = transport::node(&shm_schemas::run::daemon_node(&run)).unwrap();
        let stream = transport::create_stream(&node, &service(&run), 64).unwrap();
        let on_full =
            |_: &iceoryx2::port::BackpressureInfo| iceoryx2::port::BackpressureAction::Retry;
        let publisher = transport::stream_publisher(&stream, 8, on_full).unwrap();
        use iceoryx2::service::port_factory::PortFactory as _;
        // A reader that never comes (the parent failed) ends this, too.
        let t0 = Instant::now();
        let wait = |what: &str| {
            assert!(t0.elapsed() < Duration::from_secs(20), "{what}");
            std::thread::sleep(Duration::from_millis(5));
        };
        while stream.dynamic_config().number_of_subscribers() == 0 {
            wait("no reader");
        }
        for i in 0..SENT {
            if i == SENT / 2 {
                while !go_on.exists() {
                    wait("the first half was not read");
                }
            }
            transport::send_words(&publisher, &[i, i * i]).unwrap();
        }
        return;
    }
    let run = run_id("endread");
    let go_on = std::env::temp_dir().join(format!("skyfleet-{run}-go-on"));
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "samples_sent_before_the_publisher_ended_are_all_read_after",
            "--exact",
        ])
        .env("SKYFLEET_TEST_PUBLISHER_OF", &run)
        .env("SKYFLEET_TEST_GO_ON", &go_on)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let node = transport::node(&format!("skyfleet/{run}/reader")).unwrap();
    let t0 = Instant::now();
    let stream = loop {
        if let Ok(s) = transport::open_words(&node, &service(&run)) {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "no stream");
        std::thread::sleep(Duration::from_millis(5));
    };
    let reader = stream.subscriber_builder().create().unwrap();
    let mut got = Vec::new();
    // During the run: the first half, read as it comes.
    while got.len() < SENT as usize / 2 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the first half did not come"
        );
        match reader.receive().unwrap() {
            Some(s) => got.push(s.payload().to_vec()),
            None => std::thread::sleep(Duration::from_millis(1)),
        }
    }
    std::fs::write(&go_on, b"").unwrap();
    assert!(child.wait().unwrap().success());
    // The publisher's process is gone; only now is the rest read.
    while let Some(s) = reader.receive().unwrap() {
        got.push(s.payload().to_vec());
    }
    std::fs::remove_file(&go_on).ok();
    let want: Vec<Vec<u64>> = (0..SENT).map(|i| vec![i, i * i]).collect();
    assert_eq!(got, want);
    drop(reader);
    drop(stream);
    assert_next_run_cleans("endreadafter", &[&run]);
}

/// The whole run stopped at once (Ctrl-Z: the launcher, the daemon and its
/// agents) for longer than any silence bound, then continued: nobody takes
/// the pause for a hang, and the run ends with eval's figures.
#[test]
fn a_run_paused_whole_goes_on_as_if_never_paused() {
    let run = run_id("paused");
    let episodes = 300;
    let child = spawn_rollout(
        &run,
        "table1-row2",
        2,
        episodes,
        // No action falls back for want of time during the pause.
        &[
            "--action-timeout-ms",
            "600000",
            "--stall-timeout-ms",
            "2400000",
        ],
    );
    let _guard = KillOnDrop(format!("--run-id {run} "));
    // In play (signal 0 is no signal), then every process of the run at once.
    signal_in_play(
        &child,
        &run,
        2,
        Duration::from_millis(300),
        Target::Launcher,
        0,
    );
    let mut all: Vec<i32> = pids_with(&format!("--run-id {run} "));
    all.push(child.id() as i32);
    all.sort();
    all.dedup();
    assert_eq!(all.len(), 4, "launcher, daemon, two agents: {all:?}");
    for &pid in &all {
        unsafe { libc::kill(pid, libc::SIGSTOP) };
    }
    // Past the daemon's heartbeat bound (5 s) and its threads' (5 s).
    std::thread::sleep(Duration::from_millis(6500));
    for &pid in &all {
        unsafe { libc::kill(pid, libc::SIGCONT) };
    }
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got = json_of(&out);
    assert_eq!(
        metrics(&got),
        metrics(&eval("table1-row2", "greedy", episodes, 5))
    );
    assert_clean(&run);
}
