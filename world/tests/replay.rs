//! Replay files: what eval records plays again exactly; another format, a
//! damaged file or a replay the world no longer follows is refused.

use proptest::prelude::*;
use world::replay::{FORMAT, Replay, ReplayError};
use world::world::Decision;
use world::{Config, Controller, evaluate_recording};

fn recorded(preset: &str, policy: &str, episodes: u64) -> (Replay, Vec<f64>) {
    let cfg = Config::preset(preset).unwrap();
    let mut replay = Replay::new(&cfg, 31, policy);
    let mut controller = Controller::baseline(policy).unwrap();
    evaluate_recording(
        &cfg,
        &mut controller,
        policy,
        episodes,
        31,
        Some(&mut replay),
        |_| {},
    );
    let rewards = replay
        .episodes
        .iter()
        .map(|e| e.stats.fleet_reward)
        .collect();
    (replay, rewards)
}

#[test]
fn a_recorded_evaluation_round_trips_and_plays_again_exactly() {
    for (preset, policy) in [("train-oneshot", "greedy"), ("table1-row2", "odla")] {
        let (replay, _) = recorded(preset, policy, 3);
        assert_eq!(replay.episodes.len(), 3);
        let cfg = Config::preset(preset).unwrap();
        let report = world::evaluate(&cfg, policy, 3, 31, |_| {}).unwrap();
        let again = Replay::from_bytes(&replay.to_bytes()).unwrap();
        assert_eq!(again, replay);
        let mut replayed = Vec::new();
        for e in &again.episodes {
            let mut frames = 0;
            let stats = again
                .play(e.episode, |_| {
                    frames += 1;
                    Ok(())
                })
                .unwrap();
            assert_eq!(frames, e.steps.len() + 1, "a frame a step, and the end");
            replayed.push(stats.fleet_reward);
        }
        let mean = replayed.iter().sum::<f64>() / 3.0;
        assert!(
            (mean - report.fleet_reward.mean).abs() < 1e-9,
            "{preset} {policy}: replayed {mean}, evaluated {}",
            report.fleet_reward.mean
        );
    }
}

#[test]
fn another_format_a_damaged_file_or_another_kind_is_refused() {
    let (replay, _) = recorded("train-oneshot", "random", 1);
    let good = replay.to_bytes();

    let mut other = good.clone();
    other[16..20].copy_from_slice(&(FORMAT + 1).to_le_bytes());
    let e = Replay::from_bytes(&other).unwrap_err();
    assert!(
        matches!(e, ReplayError::OtherFormat { found } if found == FORMAT + 1),
        "{e}"
    );
    assert!(e.to_string().contains("format 2"), "{e}");

    let mut flipped = good.clone();
    flipped[40] ^= 0x10;
    let e = Replay::from_bytes(&flipped).unwrap_err();
    assert!(e.to_string().contains("checksum"), "{e}");

    let e = Replay::from_bytes(&good[..good.len() - 5]).unwrap_err();
    assert!(matches!(e, ReplayError::Damaged(_)), "{e}");

    for not in [&b""[..], b"{\"episodes\": []}", &good[1..]] {
        let e = Replay::from_bytes(not).unwrap_err();
        assert!(matches!(e, ReplayError::NotAReplay), "{e}");
    }

    let dir = std::env::temp_dir().join(format!("skyfleet-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("one.replay");
    replay.write(&path).unwrap();
    assert_eq!(Replay::read(&path).unwrap(), replay);
    std::fs::write(&path, &flipped).unwrap();
    let e = Replay::read(&path).unwrap_err();
    assert!(matches!(e, ReplayError::In { .. }), "{e:?}");
    let e = e.to_string();
    assert!(e.contains("one.replay") && e.contains("damaged"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_replay_the_world_does_not_follow_is_refused_not_played() {
    let (mut replay, _) = recorded("train-oneshot", "greedy", 1);
    let episode = replay.episodes[0].episode;
    // Another outcome recorded than the decisions give.
    let mut lied = replay.clone();
    lied.episodes[0].stats.fleet_reward += 1.0;
    let e = lied.play(episode, |_| Ok(())).unwrap_err();
    assert!(matches!(e, ReplayError::Diverged { .. }), "{e:?}");
    let e = e.to_string();
    assert!(
        e.contains("does not play again") && e.contains("fleet_reward"),
        "{e}"
    );
    // A decision changed: the episode takes another course.
    let step = replay.episodes[0]
        .steps
        .iter_mut()
        .find(|s| !s.decisions.is_empty())
        .unwrap();
    let n_depots = Config::preset("train-oneshot").unwrap().world.depots as u16;
    step.decisions[0].1 = match step.decisions[0].1 {
        Decision::Depot(d) => Decision::Depot((d + 1) % n_depots),
        other => other,
    };
    let e = replay.play(episode, |_| Ok(())).unwrap_err().to_string();
    assert!(e.contains("does not play again"), "{e}");
    let e = replay.play(99, |_| Ok(())).unwrap_err();
    assert!(matches!(e, ReplayError::NoSuchEpisode(99, _)), "{e:?}");
    assert!(e.to_string().contains("no episode 99"), "{e}");
}

/// A replay written by format 1 (regenerate with SKYFLEET_WRITE_GOLDEN=1
/// only with a new FORMAT): this build must still read it and play it to
/// the recorded outcome, so a change to the encoding is caught here.
#[test]
fn a_format_1_file_still_reads_and_plays() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/format1.replay");
    if std::env::var_os("SKYFLEET_WRITE_GOLDEN").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        recorded("table1-row1", "odla", 2).0.write(&path).unwrap();
    }
    let replay = Replay::read(&path).unwrap();
    assert_eq!(replay.episodes.len(), 2);
    assert_eq!(replay.policy, "odla");
    for e in &replay.episodes {
        replay.play(e.episode, |_| Ok(())).unwrap();
    }
    assert_eq!(replay, recorded("table1-row1", "odla", 2).0);
}

static ONE: std::sync::LazyLock<Vec<u8>> =
    std::sync::LazyLock::new(|| recorded("train-oneshot", "random", 1).0.to_bytes());

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
    /// Any one damaged byte, or a cut anywhere, is refused, never a panic
    /// and never taken as a replay.
    #[test]
    fn any_damage_is_refused(at in 0usize..10_000, bits in 1u8..=255, cut in 0usize..10_000) {
        let good = &*ONE;
        let mut bad = good.clone();
        let i = at % bad.len();
        bad[i] ^= bits;
        prop_assert!(Replay::from_bytes(&bad).is_err());
        let cut = cut % good.len();
        prop_assert!(Replay::from_bytes(&good[..cut]).is_err());
    }
}
