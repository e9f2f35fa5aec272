//! The `skyfleet` binary as a user runs it.

use std::process::Command;

fn skyfleet(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_skyfleet"))
        .args(args)
        .output()
        .expect("skyfleet runs")
}

fn eval_json(args: &[&str]) -> serde_json::Value {
    let out = skyfleet(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(
        text.trim().lines().count(),
        1,
        "exactly one JSON object: {text}"
    );
    serde_json::from_str(&text).expect("valid JSON")
}

#[test]
fn eval_json_has_every_metric() {
    let v = eval_json(&[
        "eval",
        "--preset",
        "table1-row1",
        "--policy",
        "greedy",
        "--episodes",
        "3",
        "--seed",
        "4",
        "--json",
    ]);
    assert_eq!(v["episodes"], 3);
    assert!(v["decisions"].as_u64().unwrap() > 0);
    assert!(v["decisions_per_s"].as_f64().unwrap() > 0.0);
    for key in ["requests", "fulfilment_pct", "fleet_reward"] {
        assert!(
            v[key]["mean"].is_number() && v[key]["std"].is_number(),
            "{key}"
        );
    }
    assert_eq!(v["reward_by_class"].as_array().unwrap().len(), 3);
    assert!(v["reward_by_class"][2]["mean"].is_number());
    let sizes: Vec<u64> = v["arrivals_by_size"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert_eq!(sizes.len(), 3);
    let fleet = v["fleet_reward"]["mean"].as_f64().unwrap();
    let by_class: f64 = (0..3)
        .map(|c| v["reward_by_class"][c]["mean"].as_f64().unwrap())
        .sum();
    assert!((fleet - by_class).abs() < 1e-6);
    assert!(v["dropped_requests"].is_u64());
    let pct = v["fulfilment_pct"]["mean"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&pct));
}

#[test]
fn same_seed_same_metrics_other_seed_other_metrics() {
    let strip = |mut v: serde_json::Value| {
        v.as_object_mut().unwrap().remove("decisions_per_s");
        v.as_object_mut().unwrap().remove("seed");
        v
    };
    let run = |seed: &str| {
        strip(eval_json(&[
            "eval",
            "--preset",
            "table1-row2",
            "--policy",
            "random",
            "--episodes",
            "4",
            "--seed",
            seed,
            "--json",
        ]))
    };
    let (a, b, c) = (run("9"), run("9"), run("10"));
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn every_policy_runs_and_the_table_prints() {
    for policy in ["random", "greedy", "odla"] {
        let out = skyfleet(&[
            "eval",
            "--preset",
            "train-oneshot",
            "--policy",
            policy,
            "--episodes",
            "2",
        ]);
        assert!(
            out.status.success(),
            "{policy}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8(out.stdout).unwrap();
        assert!(
            text.contains("fulfilment %") && text.contains("fleet reward"),
            "{text}"
        );
    }
}

#[test]
fn a_bad_config_names_the_field_and_range() {
    let dir = std::env::temp_dir().join(format!("skyfleet-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("bad.toml");
    std::fs::write(&file, "[observation]\nk_v = 0\n").unwrap();
    let out = skyfleet(&[
        "eval",
        "--config",
        file.to_str().unwrap(),
        "--episodes",
        "1",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("observation.k_v") && err.contains("1..=64"),
        "{err}"
    );
    let out = skyfleet(&["eval", "--preset", "table9", "--episodes", "1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown preset"));
    let out = skyfleet(&["eval", "--preset", "table1-row1", "--policy", "clever"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("invalid value 'clever'")
            && err.contains("hetgat-encdec-masked-dself")
            && err.contains("hetgat-encdec-masked-ego"),
        "the known policies are listed: {err}"
    );
    // A written-out preset is a valid config file.
    let out = skyfleet(&["show-config", "--preset", "table1-row6"]);
    std::fs::write(&file, &out.stdout).unwrap();
    let v = eval_json(&[
        "eval",
        "--config",
        file.to_str().unwrap(),
        "--episodes",
        "1",
        "--json",
    ]);
    assert_eq!(v["episodes"], 1);
    std::fs::remove_dir_all(&dir).ok();
}

/// env-daemon plays no world it was not named: no default preset, and an
/// unknown one is refused before any service exists.
#[test]
fn the_daemon_refuses_a_missing_or_unknown_world() {
    let daemon = std::path::Path::new(env!("CARGO_BIN_EXE_skyfleet")).with_file_name("env-daemon");
    let run = format!("c{}nw", std::process::id());
    let out = std::process::Command::new(&daemon)
        .args(["--run-id", &run])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("--preset") && err.contains("--config"),
        "{err}"
    );
    let out = std::process::Command::new(&daemon)
        .args(["--run-id", &run, "--preset", "table9"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown preset `table9`"), "{err}");
    // A batched run needs a thread a shard (one owning two would hang).
    let out = std::process::Command::new(&daemon)
        .args(["--run-id", &run, "--preset", "train-oneshot", "--batched"])
        .args(["--workers", "3", "--envs", "3", "--threads", "2"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--threads = 2 with --batched is out of range: allowed 3"),
        "{err}"
    );
    // The launcher checks the stall bound before it starts anything.
    let out = skyfleet(&[
        "rollout",
        "--preset",
        "table1-row1",
        "--stall-timeout-ms",
        "10",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--stall-timeout-ms = 10 is out of range: allowed 2000.."),
        "{err}"
    );
    // So does the training launcher, for its bounds on agents and the learner.
    for (flag, value, says) in [
        (
            "--stall-timeout-ms",
            "10",
            "--stall-timeout-ms = 10 is out of range: allowed 2000..",
        ),
        (
            "--learner-timeout-s",
            "0",
            "--learner-timeout-s = 0 is out of range: allowed 1..=86400",
        ),
    ] {
        let out = skyfleet(&["train", "--out", "/nonexistent/never-made", flag, value]);
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{err}");
    }
    // A refused start touches nothing of the run already in --out: its
    // checkpoints stay for a --resume, and each flag is named.
    let dir = std::env::temp_dir().join(format!("skyfleet-refuse-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("checkpoints/v00004")).unwrap();
    std::fs::write(dir.join("launch.json"), "{}").unwrap();
    std::fs::write(dir.join("train-config.toml"), "epochs = 3\n").unwrap();
    let d = dir.to_str().unwrap();
    for (args, says) in [
        (
            &["--envs", "70000"][..],
            "--envs = 70000 is out of range: allowed 1..=65536",
        ),
        (
            &["--workers", "0", "--envs", "2"][..],
            "--workers = 0 is out of range: allowed 1..=256",
        ),
        (
            &["--decisions", "0"][..],
            "--decisions = 0 is out of range: allowed 1..",
        ),
        // Another training config than the interrupted run's, before any
        // process starts.
        (
            &["--resume"][..],
            "--resume: --config differs from the interrupted run's",
        ),
    ] {
        let mut a = vec!["train", "--out", d];
        a.extend_from_slice(args);
        let out = skyfleet(&a);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(says), "{err}");
        assert!(dir.join("checkpoints/v00004").is_dir(), "{args:?}");
        assert_eq!(
            std::fs::read_to_string(dir.join("launch.json")).unwrap(),
            "{}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bench_reports_a_rate() {
    let out = skyfleet(&[
        "bench",
        "--preset",
        "train-oneshot",
        "--seconds",
        "0.2",
        "--json",
    ]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["decisions_per_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn snapshot_renders_the_world_as_svg() {
    let file = std::env::temp_dir().join(format!("skyfleet-snap-{}.svg", std::process::id()));
    let out = skyfleet(&[
        "snapshot",
        "--preset",
        "table1-row1",
        "--time",
        "60",
        "--out",
        file.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let svg = std::fs::read_to_string(&file).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("D4 [") && svg.contains("v5"),
        "{}",
        &svg[..200]
    );
    std::fs::remove_file(&file).ok();
    let out = skyfleet(&[
        "snapshot",
        "--preset",
        "train-oneshot",
        "--time",
        "5000",
        "--out",
        "/dev/null",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("ended at"));
}

#[test]
fn network_policies_with_weights_and_devices() {
    let dir = std::env::temp_dir().join(format!("skyfleet-nets-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("hetgat.bpk");
    let out = skyfleet(&[
        "init-weights",
        "--policy",
        "hetgat",
        "--init-seed",
        "7",
        "--out",
        file.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let base = [
        "eval",
        "--preset",
        "train-oneshot",
        "--episodes",
        "2",
        "--seed",
        "1",
        "--json",
    ];
    let with = |extra: &[&str]| {
        let mut a: Vec<&str> = base.to_vec();
        a.extend_from_slice(extra);
        let mut v = eval_json(&a);
        v.as_object_mut().unwrap().remove("decisions_per_s");
        v
    };
    // The saved initialisation plays exactly as the seed it came from.
    let from_file = with(&["--policy", "hetgat", "--weights", file.to_str().unwrap()]);
    assert_eq!(from_file, with(&["--policy", "hetgat", "--init-seed", "7"]));
    // And on the GPU path (a software Vulkan device where there is no GPU).
    let wgpu_args = [
        "--policy",
        "hetgat",
        "--weights",
        file.to_str().unwrap(),
        "--device",
        "wgpu",
    ];
    #[cfg(feature = "gpu")]
    assert_eq!(with(&wgpu_args)["episodes"], 2);
    // A build without the GPU backend names the command that builds it.
    #[cfg(not(feature = "gpu"))]
    {
        let mut a = base.to_vec();
        a.extend_from_slice(&wgpu_args);
        let out = skyfleet(&a);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains("--features gpu"), "{err}");
    }
    // Weights of another network, or no file at all, are refused clearly.
    let out = skyfleet(&[
        "eval",
        "--preset",
        "train-oneshot",
        "--policy",
        "hetgat-encdec",
        "--weights",
        file.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("hetgat.bpk") && err.contains("hetgat-encdec"),
        "{err}"
    );
    let out = skyfleet(&[
        "eval",
        "--preset",
        "train-oneshot",
        "--policy",
        "hetgcn",
        "--weights",
        "/nonexistent/w.bpk",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/w.bpk"));
    let out = skyfleet(&[
        "eval",
        "--preset",
        "train-oneshot",
        "--policy",
        "hetgcn",
        "--device",
        "tpu",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown device"));
    // `--actions mode`: the report says so, the play is another than the
    // sampled one, and a baseline (no distribution) refuses it.
    let hetgat = ["--policy", "hetgat", "--init-seed", "7"];
    let mode = with(&[&hetgat[..], &["--actions", "mode"][..]].concat());
    assert_eq!(mode["policy"], "hetgat (mode)");
    let sampled = with(&hetgat);
    assert_eq!(sampled["policy"], "hetgat");
    assert_ne!(mode["fleet_reward"], sampled["fleet_reward"]);
    let mut a = base.to_vec();
    a.extend_from_slice(&["--policy", "greedy", "--actions", "mode"]);
    let out = skyfleet(&a);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--actions mode") && err.contains("greedy"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// docs/protocol.md and the Python agent state the schema version and layout
/// hash the code has; the Python package's wire module is generated
/// (`skyfleet schema --python`, checked against the file by shm-schemas).
#[test]
fn the_protocol_doc_and_the_python_agent_name_the_layout_hash() {
    let hash = format!("{:#018x}", shm_schemas::LAYOUT_HASH);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let doc = std::fs::read_to_string(root.join("docs/protocol.md")).unwrap();
    assert!(
        doc.contains(&format!("layout hash is **`{hash}`**")),
        "docs/protocol.md should name {hash}"
    );
    assert!(doc.contains(&format!(
        "Schema version **{}**",
        shm_schemas::SCHEMA_VERSION
    )));
    for file in [
        "examples/python-agent/agent.py",
        shm_schemas::python::MODULE_PATH,
    ] {
        let text = std::fs::read_to_string(root.join(file)).unwrap();
        assert!(
            text.to_lowercase()
                .contains(&format!("layout_hash = {hash}")),
            "{file} should say {hash}"
        );
        assert!(
            text.contains(&format!("SCHEMA_VERSION = {}", shm_schemas::SCHEMA_VERSION)),
            "{file} should say schema version {}",
            shm_schemas::SCHEMA_VERSION
        );
    }
    let out = skyfleet(&["schema", "--python"]);
    assert!(out.status.success());
    assert_eq!(
        String::from_utf8(out.stdout).unwrap(),
        shm_schemas::python::module()
    );
}

/// The doc's decision-key test vectors are what the Rust agents draw, so an
/// agent in another language can check its port against them.
#[test]
fn the_protocol_docs_decision_key_vectors_hold() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let doc = std::fs::read_to_string(root.join("docs/protocol.md")).unwrap();
    let mut checked = 0;
    for line in doc.lines().filter(|l| l.contains("| `0x")) {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let args: Vec<u64> = cells[1].split(", ").map(|x| x.parse().unwrap()).collect();
        let key =
            u64::from_str_radix(cells[2].trim_matches('`').trim_start_matches("0x"), 16).unwrap();
        let u: f64 = cells[3].parse().unwrap();
        let k = world::decision_key(args[0], args[1], args[2] as u32, args[3] as u32);
        assert_eq!(k, key, "{line}");
        assert_eq!(world::keyed::uniform(k), u, "{line}");
        checked += 1;
    }
    assert_eq!(checked, 4, "the doc's four test vectors");
}

#[test]
fn curves_draws_several_runs_into_one_png_and_svg() {
    let dir = std::env::temp_dir().join(format!("skyfleet-curves-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for (name, slope) in [("a", 1.0), ("b", 2.0)] {
        let run = dir.join(name);
        std::fs::create_dir_all(&run).unwrap();
        let rows: String = (1..=20)
            .map(|u| {
                let row = learner::report::MetricsRow {
                    update: u,
                    decisions: u * 1200,
                    fleet_reward: slope * u as f64,
                    eval_fleet_reward: (u % 5 == 0).then_some(slope * u as f64 + 3.0),
                    ..Default::default()
                };
                serde_json::to_string(&row).unwrap() + "\n"
            })
            .collect();
        std::fs::write(run.join("metrics.jsonl"), rows).unwrap();
    }
    let runs = [
        format!("first={}", dir.join("a").display()),
        format!("second={}", dir.join("b").display()),
    ];
    let png = dir.join("curves.png");
    let out = skyfleet(&["curves", &runs[0], &runs[1], "--out", png.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    // IHDR: width and height, big-endian, after the chunk's length and type.
    assert_eq!(&bytes[12..16], b"IHDR");
    assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), 900);
    assert_eq!(u32::from_be_bytes(bytes[20..24].try_into().unwrap()), 560);
    assert!(bytes.len() > 10_000, "a drawn chart, not a blank one");

    let svg = dir.join("curves.svg");
    let out = skyfleet(&["curves", &runs[0], &runs[1], "--out", svg.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&svg).unwrap();
    for label in ["first (evaluation", "second (training", "decisions"] {
        assert!(text.contains(label), "{label} missing");
    }

    // A run without metrics is named.
    let missing = format!("third={}", dir.join("c").display());
    let out = skyfleet(&["curves", &missing, "--out", png.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("metrics.jsonl"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `reproduce --quick` end to end: Table I's six rows beside the paper's,
/// a plot a figure, the JSON of every point; a point's recorded command
/// gives that point again; a missing model is named.
#[test]
fn reproduce_quick_writes_the_report_and_every_figure() {
    let dir = std::env::temp_dir().join(format!("skyfleet-repro-{}", std::process::id()));
    let models = concat!(env!("CARGO_MANIFEST_DIR"), "/models");
    let out = skyfleet(&[
        "reproduce",
        "--quick",
        "--out",
        dir.to_str().unwrap(),
        "--models",
        models,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(report.contains("## Table I"), "{report}");
    for (row, paper_reward) in [
        (1, "372.8"),
        (2, "559.5"),
        (3, "695.8"),
        (4, "999.6"),
        (5, "963.9"),
        (6, "2099.6"),
    ] {
        let line = report
            .lines()
            .find(|l| l.starts_with(&format!("| {row} |")))
            .unwrap_or_else(|| panic!("Table I row {row}"));
        assert!(line.contains(&format!(" / {paper_reward} ±")), "{line}");
        assert_eq!(line.matches('|').count(), 14, "every column: {line}");
    }
    // Each figure's rows give their share of ODLA's fleet reward at their point.
    let odla_rows: Vec<&str> = report
        .lines()
        .filter(|l| l.contains(" | ODLA | "))
        .collect();
    assert!(!odla_rows.is_empty());
    for l in &odla_rows {
        let cells: Vec<&str> = l.split('|').map(str::trim).collect();
        assert!(cells[4] == "100.0" || cells[4] == "-", "{l}");
    }
    assert!(
        odla_rows.iter().any(|l| l.contains("| 100.0 |")),
        "{report}"
    );
    let figures: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("figures.json")).unwrap()).unwrap();
    let figures = figures.as_array().unwrap();
    let ids: Vec<&str> = figures.iter().map(|f| f["id"].as_str().unwrap()).collect();
    assert_eq!(
        ids,
        [
            "table1",
            "fig7-one-shot",
            "fig8-high-yield",
            "fig8-low-yield",
            "fig10-d10-kd5",
            "fig10-d15-kd8",
            "fig11-low-kd5",
            "fig11-low-kd8",
            "fig12-observability"
        ]
    );
    for f in &figures[1..] {
        let png = std::fs::read(dir.join(format!("{}.png", f["id"].as_str().unwrap()))).unwrap();
        assert!(png.starts_with(b"\x89PNG"), "{}", f["id"]);
        assert!(report.contains(&format!("]({}.png)", f["id"].as_str().unwrap())));
        let series: std::collections::BTreeSet<&str> = f["points"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["series"].as_str().unwrap())
            .collect();
        for s in [
            "Enc-Dec masked",
            "Enc-Dec",
            "HetGAT",
            "HetGCN",
            "Enc-Dec masked (SPEC)",
            "Enc-Dec (SPEC)",
            "Enc-Dec masked, stays",
            "Enc-Dec, stays",
            "random",
            "greedy",
            "ODLA",
        ] {
            assert!(series.contains(s), "{}: {s} missing", f["id"]);
        }
    }
    // A point's command gives it again: the one-shot HetGCN bar.
    let point = figures[1]["points"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["series"] == "HetGCN")
        .unwrap();
    let command = point["command"].as_str().unwrap();
    assert!(
        command.contains("hetgcn.bpk") && command.contains("--seed 9000001"),
        "{command}"
    );
    let args: Vec<&str> = command
        .split_whitespace()
        .skip(1)
        .chain(["--json"])
        .collect();
    let again = eval_json(&args);
    assert_eq!(
        again["fleet_reward"], point["report"]["fleet_reward"],
        "{command}"
    );
    assert_eq!(again["requests"], point["report"]["requests"], "{command}");

    let out = skyfleet(&[
        "reproduce",
        "--quick",
        "--out",
        dir.to_str().unwrap(),
        "--models",
        "/nonexistent",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("/nonexistent/hetgat-encdec-masked-ego.bpk"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// examples/reward-breakdown's per-episode means (`--json`), 12 episodes.
fn breakdown(args: &[&str]) -> serde_json::Value {
    let bin = std::path::Path::new(env!("CARGO_BIN_EXE_skyfleet"));
    let path = bin.parent().unwrap().join("examples/reward-breakdown");
    assert!(
        path.is_file(),
        "build the examples first: {} is missing",
        path.display()
    );
    let out = Command::new(path)
        .args(args)
        .args(["--episodes", "12", "--json"])
        .output()
        .expect("reward-breakdown runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

/// The probes docs/RESULTS.md reads its references from do what they say:
/// ODLA in the POSG action space stays where it can, in the masked one
/// never, and both fly their forced trips as far as they can, which costs
/// reward against ODLA; `--explore` changes only the trips made with
/// nothing in view (stay: waits instead; farthest: reach 1).
#[test]
fn reward_breakdown_probes_change_only_what_they_name() {
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    let odla = breakdown(&["--policy", "odla"]);
    let posg = breakdown(&["--policy", "odla-posg"]);
    let masked = breakdown(&["--policy", "odla-masked"]);
    assert!(
        f(&odla, "waits") > 1.0 && f(&masked, "waits") == 0.0,
        "{masked}"
    );
    assert!(f(&posg, "waits") > 1.0, "{posg}");
    assert!(
        f(&posg, "exploring") < f(&masked, "exploring"),
        "{posg} {masked}"
    );
    assert_eq!(f(&posg, "reach_for_nothing"), 1.0);
    assert!(f(&posg, "fleet_reward") < f(&odla, "fleet_reward"));
    assert!(f(&masked, "exploring_for_nothing") > 1.0, "{masked}");
    assert_eq!(f(&masked, "reach_for_nothing"), 1.0);
    assert!(f(&masked, "fleet_reward") < f(&odla, "fleet_reward"));
    assert_eq!(
        f(&masked, "deliveries"),
        f(&odla, "deliveries"),
        "{masked} {odla}"
    );

    let greedy = breakdown(&["--policy", "greedy"]);
    let far = breakdown(&["--policy", "greedy", "--explore", "farthest"]);
    let stay = breakdown(&["--policy", "greedy", "--explore", "stay"]);
    let oracle = breakdown(&["--policy", "greedy", "--explore", "oracle"]);
    // Greedy explores the nearest depot out of view; the probe the farthest.
    assert!(f(&greedy, "reach_for_nothing") < 0.9, "{greedy}");
    assert_eq!(f(&far, "reach_for_nothing"), 1.0);
    assert!(
        f(&greedy, "waits") < 2.0 && f(&stay, "waits") > 20.0,
        "{stay}"
    );
    assert!(
        f(&stay, "exploring") < f(&greedy, "exploring") / 2.0,
        "{stay}"
    );
    // --stay-share: none of the waits is greedy itself, half of them between.
    let none = breakdown(&[
        "--policy",
        "greedy",
        "--explore",
        "stay",
        "--stay-share",
        "0",
    ]);
    assert_eq!(none, greedy);
    let half = breakdown(&[
        "--policy",
        "greedy",
        "--explore",
        "stay",
        "--stay-share",
        "0.5",
    ]);
    assert!(
        f(&greedy, "waits") < f(&half, "waits") && f(&half, "waits") < f(&stay, "waits"),
        "{half}"
    );
    // A world file plays as the preset it was written from.
    let file = std::env::temp_dir().join(format!("skyfleet-breakdown-{}.toml", std::process::id()));
    let shown = Command::new(env!("CARGO_BIN_EXE_skyfleet"))
        .args(["show-config", "--preset", "train-oneshot"])
        .output()
        .unwrap();
    std::fs::write(&file, &shown.stdout).unwrap();
    assert_eq!(
        breakdown(&["--policy", "greedy", "--config", file.to_str().unwrap()]),
        greedy
    );
    std::fs::remove_file(&file).ok();
    // The oracle's empty trips out of view are almost all for nothing.
    let astray = |v: &serde_json::Value| f(v, "exploring") - f(v, "exploring_for_nothing");
    assert!(astray(&oracle) < astray(&far) / 4.0, "{oracle} {far}");
    let refused = Command::new(
        std::path::Path::new(env!("CARGO_BIN_EXE_skyfleet"))
            .parent()
            .unwrap()
            .join("examples/reward-breakdown"),
    )
    .args(["--policy", "odla", "--explore", "stay", "--episodes", "1"])
    .output()
    .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("POSG"));
    for (args, says) in [
        (
            &["--explore", "stay", "--stay-share", "1.5"][..],
            "out of range",
        ),
        (&["--stay-share", "0.5"][..], "--explore stay"),
    ] {
        let out = Command::new(
            std::path::Path::new(env!("CARGO_BIN_EXE_skyfleet"))
                .parent()
                .unwrap()
                .join("examples/reward-breakdown"),
        )
        .args(["--policy", "greedy", "--episodes", "1"])
        .args(args)
        .output()
        .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(says), "{err}");
    }
}

#[test]
fn a_weights_digest_tells_equal_networks_from_others() {
    let dir = std::env::temp_dir().join(format!("skyfleet-digest-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = |name: &str, seed: &str| {
        let f = dir.join(name);
        let out = skyfleet(&[
            "init-weights",
            "--policy",
            "hetgcn",
            "--init-seed",
            seed,
            "--out",
            f.to_str().unwrap(),
        ]);
        assert!(out.status.success());
        f
    };
    let (a, b, c) = (file("a.bpk", "7"), file("b.bpk", "7"), file("c.bpk", "8"));
    // The same network twice: other bytes (burn's random tensor ids).
    assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let paths = [&a, &b, &c].map(|p| p.to_str().unwrap().to_string());
    let mut args = vec!["weights-digest", "--policy", "hetgcn"];
    args.extend(paths.iter().map(String::as_str));
    let out = skyfleet(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let digests: Vec<String> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| l.split_whitespace().next().unwrap().to_string())
        .collect();
    assert_eq!(digests.len(), 3);
    assert_eq!(digests[0], digests[1]);
    assert_ne!(digests[0], digests[2]);
    // A damaged file is refused, not digested.
    let bytes = std::fs::read(&a).unwrap();
    std::fs::write(&a, &bytes[..bytes.len() / 2]).unwrap();
    let out = skyfleet(&["weights-digest", "--policy", "hetgcn", &paths[0]]);
    assert!(!out.status.success());
    std::fs::remove_dir_all(&dir).ok();
}
