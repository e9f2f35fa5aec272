//! The learner's parts against hand computations: the PPO loss terms, the
//! masked entropy, advantage normalisation, the window's join, and a probe
//! that PPO learns a rewarding choice.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use learner::TrainConfig;
use learner::buffer::{Block, WindowData, reader};
use learner::gae::{SequenceEnd, gae};
use learner::loss::{Coefficients, Part, one_hot, ppo_loss, vector};
use learner::ppo::{Ppo, normalize_advantages};
use policy::{Architecture, GraphBatch, PolicyNet};
use shm_schemas::training::EpisodeEnd;
use shm_schemas::{ActionRecord, ObsBuffer, ObsHeader};
use world::observation::{ObsScratch, layout_for};
use world::{Config, Decision, World};

/// Observation blocks of a few train-oneshot episodes (nearest-id depots played).
fn blocks(n: usize) -> Vec<Block> {
    let cfg = Config::preset("train-oneshot").unwrap();
    let mut w = World::new(cfg.clone());
    let mut scratch = ObsScratch::default();
    let mut out = Vec::new();
    let mut episode = 0;
    while out.len() < n {
        w.reset(3, episode, 0);
        episode += 1;
        while let Some(d) = w.next_deciders() {
            let d = d.to_vec();
            for &v in &d {
                let mut b = ObsBuffer::new(layout_for(&cfg));
                w.observe(v, &mut b.writer(), &mut scratch);
                out.push(bytemuck::cast_slice::<u8, u64>(b.bytes()).to_vec());
            }
            let t = w.time();
            let acts: Vec<_> = d
                .iter()
                .map(|&v| (v, Decision::Depot(((v + t) % cfg.world.depots) as u16)))
                .collect();
            w.apply(&acts).unwrap();
        }
    }
    out.truncate(n);
    out
}

fn seeded_net(arch: Architecture, device: &burn::tensor::Device, seed: u64) -> PolicyNet {
    PolicyNet::seeded(arch, device, seed)
}

fn header_mut(b: &mut Block) -> &mut ObsHeader {
    bytemuck::from_bytes_mut(
        &mut bytemuck::cast_slice_mut::<u64, u8>(b)[..std::mem::size_of::<ObsHeader>()],
    )
}

fn rows(t: Tensor<2>) -> Vec<Vec<f32>> {
    let [_, n] = t.dims();
    t.into_data()
        .try_to_vec::<f32>()
        .unwrap()
        .chunks(n)
        .map(|c| c.to_vec())
        .collect()
}

#[test]
fn the_ppo_loss_is_the_hand_computed_one_with_entropy_over_unmasked_depots() {
    let device = policy::device("cpu").unwrap().autodiff();
    let net = seeded_net(Architecture::EncDecMasked, &device, 11);
    let bs = blocks(8);
    let readers: Vec<_> = bs.iter().map(reader).collect();
    let batch = GraphBatch::from_observations(&readers, &device);
    let out = net.forward(&batch);
    let lp = rows(out.log_probs);
    let values = out.value.into_data().try_to_vec::<f32>().unwrap();
    // Some observations do mask depots: the entropy must leave them out.
    let masked_rows = lp.iter().filter(|r| r.iter().any(|&x| x < -1e8)).count();
    assert!(masked_rows > 0, "the probe needs masked depots");
    let chosen: Vec<u32> = lp
        .iter()
        .map(|r| (0..r.len()).max_by(|&a, &b| r[a].total_cmp(&r[b])).unwrap() as u32)
        .collect();
    // Old log-probabilities off by these, so some ratios leave [0.9, 1.1].
    let shifts = [0.3f32, -0.3, 0.05, -0.02, 0.5, -0.5, 0.0, 0.08];
    let adv = [1.0f32, -1.0, 2.0, -2.0, 0.5, 1.5, -0.7, 0.2];
    let target = [0.5f32, -0.5, 1.0, 0.0, 2.0, -1.0, 0.3, 0.1];
    let old: Vec<f32> = (0..8)
        .map(|i| lp[i][chosen[i] as usize] + shifts[i])
        .collect();
    let c = Coefficients {
        clip: 0.1,
        value: 5e-3,
        entropy: 1e-2,
        clip_value_loss: false,
    };
    let part = Part {
        chosen: one_hot(&chosen, lp[0].len(), &device),
        old_log_prob: vector(old.clone(), &device),
        advantage: vector(adv.to_vec(), &device),
        target: vector(target.to_vec(), &device),
        old_value: vector(values.clone(), &device),
        batch,
        scale: 1.0 / 8.0,
    };
    let (loss, terms) = ppo_loss(&net, &part, c);
    // By hand.
    let (mut pg, mut ent, mut vl, mut clipped) = (0.0f64, 0.0f64, 0.0f64, 0);
    for i in 0..8 {
        let r = ((lp[i][chosen[i] as usize] - old[i]) as f64).exp();
        let a = adv[i] as f64;
        pg += (-a * r).max(-a * r.clamp(0.9, 1.1));
        clipped += ((r - 1.0).abs() > 0.1) as usize;
        ent -= lp[i]
            .iter()
            .filter(|&&l| l > -1e8)
            .map(|&l| (l as f64).exp() * l as f64)
            .sum::<f64>();
        vl += 0.5 * ((values[i] - target[i]) as f64).powi(2);
    }
    let expected = (pg - 1e-2 * ent + 5e-3 * vl) / 8.0;
    let got = loss.clone().into_scalar::<f32>() as f64;
    assert!(
        (got - expected).abs() < 1e-5,
        "loss {got} vs hand {expected}"
    );
    assert!((terms.policy_loss - pg).abs() < 1e-5 && (terms.entropy - ent).abs() < 1e-4);
    assert!((terms.value_loss - vl).abs() < 1e-5);
    assert_eq!(terms.clipped, clipped);
    assert!(
        (2..=6).contains(&clipped),
        "the probe should clip some, not all: {clipped}"
    );
    // Masked depots give finite gradients everywhere (no 0 * -inf).
    let grads = GradientsParams::from_grads(loss.backward(), &net);
    struct Finite<'a>(&'a GradientsParams, usize);
    impl ModuleVisitor for Finite<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(g) = self.0.get::<D>(p.id) {
                let v = g.into_data().try_to_vec::<f32>().unwrap();
                assert!(v.iter().all(|x| x.is_finite()), "a non-finite gradient");
                self.1 += 1;
            }
        }
    }
    let mut f = Finite(&grads, 0);
    net.visit(&mut f);
    assert!(f.1 > 10, "gradients reached {} parameters", f.1);
    // The global-norm clip scales every gradient to the bound, and leaves a
    // gradient within it alone.
    let mut grads = grads;
    let before = policy::train::clip_global_norm(&net, &mut grads, f32::MAX);
    assert!(before > 0.0);
    let bound = before / 4.0;
    assert_eq!(
        policy::train::clip_global_norm(&net, &mut grads, bound),
        before
    );
    let after = policy::train::clip_global_norm(&net, &mut grads, f32::MAX);
    // torch's clip_grad_norm_: scaled by bound / (norm + 1e-6).
    let expected = before * bound / (before + 1e-6);
    assert!(
        (after - expected).abs() < 1e-4 * expected,
        "{after} vs {expected} (bound {bound})"
    );
}

#[test]
fn the_clipped_value_loss_takes_the_larger_error() {
    let device = policy::device("cpu").unwrap().autodiff();
    let net = seeded_net(Architecture::HetGcn, &device, 2);
    let bs = blocks(3);
    let readers: Vec<_> = bs.iter().map(reader).collect();
    let batch = GraphBatch::from_observations(&readers, &device);
    let out = net.forward(&batch);
    let lp = rows(out.log_probs);
    let v = out.value.into_data().try_to_vec::<f32>().unwrap();
    let chosen = vec![0u32; 3];
    let old_v: Vec<f32> = v.iter().map(|x| x + 0.5).collect();
    let target = vec![0.0f32; 3];
    let part = Part {
        chosen: one_hot(&chosen, lp[0].len(), &device),
        old_log_prob: vector((0..3).map(|i| lp[i][0]).collect(), &device),
        advantage: vector(vec![0.0; 3], &device),
        target: vector(target.clone(), &device),
        old_value: vector(old_v.clone(), &device),
        batch,
        scale: 1.0,
    };
    let c = Coefficients {
        clip: 0.1,
        value: 1.0,
        entropy: 0.0,
        clip_value_loss: true,
    };
    let (_, terms) = ppo_loss(&net, &part, c);
    let hand: f64 = (0..3)
        .map(|i| {
            let clipped = old_v[i] + (v[i] - old_v[i]).clamp(-0.1, 0.1);
            0.5 * ((v[i] - target[i]).powi(2)).max((clipped - target[i]).powi(2)) as f64
        })
        .sum();
    assert!(
        (terms.value_loss - hand).abs() < 1e-5,
        "{} vs {hand}",
        terms.value_loss
    );
}

#[test]
fn advantages_are_normalised_per_minibatch_as_by_hand() {
    let mut a = [1.0f32, 2.0, 3.0];
    normalize_advantages(&mut a);
    // mean 2, unbiased std 1.
    for (x, y) in a.iter().zip([-1.0, 0.0, 1.0]) {
        assert!((x - y).abs() < 1e-6, "{a:?}");
    }
    let mut one = [5.0f32];
    normalize_advantages(&mut one);
    assert_eq!(one, [5.0]);
}

fn record(e: u64, v: u32, d: u32, value: f32, version: u32) -> ActionRecord {
    ActionRecord {
        episode: e,
        vehicle: v,
        decision: d,
        depot: 1,
        log_prob: -1.0,
        value,
        policy_version: version,
        ..ActionRecord::default()
    }
}

#[test]
fn a_window_joins_rewards_successors_boundaries_and_episode_ends() {
    let template = blocks(1).remove(0);
    let block = |e: u64, v: u32, d: u32, prev_reward: f32| {
        let mut b = template.clone();
        let h = header_mut(&mut b);
        (h.episode, h.vehicle, h.decision, h.prev_reward) = (e, v, d, prev_reward);
        b
    };
    let mut w = WindowData::default();
    // Vehicle 0: decisions 4, 5, 6, then its episode ends (the last earned 7).
    for (d, r) in [(4, 99.0), (5, 1.0), (6, 2.0)] {
        w.obs.insert((0, 0, d), block(0, 0, d, r));
        w.actions.insert((0, 0, d), record(0, 0, d, -7.0, 3));
    }
    w.ends.insert(
        (0, 0),
        EpisodeEnd {
            episode: 0,
            vehicle: 0,
            decisions: 7,
            final_reward: 7.0,
            requests: 4,
            delivered: 3,
            fleet_reward: 20.0,
            n_vehicles: 6,
            ..EpisodeEnd::default()
        },
    );
    // Vehicle 1: decisions 0, 1, cut by the boundary (decision 2 pending, earns 5).
    for d in 0..2 {
        w.obs.insert((0, 1, d), block(0, 1, d, 0.0));
        w.actions.insert((0, 1, d), record(0, 1, d, -7.0, 3));
    }
    w.boundary.insert((0, 1), block(0, 1, 2, 5.0));
    // Vehicle 2: its only decision got the fallback (no record).
    w.obs.insert((0, 2, 0), block(0, 2, 0, 0.0));
    // Vehicle 3: decision 0 from another version, decision 1 nothing follows.
    w.obs.insert((0, 3, 0), block(0, 3, 0, 0.0));
    w.actions.insert((0, 3, 0), record(0, 3, 0, 0.0, 2));
    w.obs.insert((0, 3, 1), block(0, 3, 1, 0.0));
    w.actions.insert((0, 3, 1), record(0, 3, 1, 0.0, 3));
    // Vehicle 4: a record naming a depot its world lacks (the daemon played
    // the fallback instead).
    w.obs.insert((0, 4, 0), block(0, 4, 0, 0.0));
    w.actions.insert(
        (0, 4, 0),
        ActionRecord {
            depot: 999,
            ..record(0, 4, 0, 0.0, 3)
        },
    );
    // Vehicle 5: decisions 0 and 1 (the first earned 3), nothing after.
    for (d, r) in [(0, 0.0), (1, 3.0)] {
        w.obs.insert((0, 5, d), block(0, 5, d, r));
        w.actions.insert((0, 5, d), record(0, 5, d, -7.0, 3));
    }
    // The learner's own pass: log pi = -d / 4 for the chosen depot (records
    // say -1), values 0.5 + v / 2 (records say -7), and 10 for the boundary.
    let mut asked = Vec::new();
    let batch = w.assemble(3, 0.9, 0.8, None, |b, depots| {
        asked = depots.to_vec();
        b.iter()
            .zip(depots)
            .map(|(b, depot)| {
                let h = reader(b).header();
                match depot {
                    Some(d) => {
                        assert_eq!(*d, 1, "the recorded depot");
                        (-(h.decision as f32) / 4.0, 0.5 + h.vehicle as f32 / 2.0)
                    }
                    None => (0.0, 10.0),
                }
            })
            .collect()
    });
    // Every decision of the runs (the last of vehicles 3 and 5 too: their
    // values bootstrap), then the boundary, which has no chosen depot.
    assert_eq!(
        asked,
        [Some(1); 8].into_iter().chain([None]).collect::<Vec<_>>()
    );
    assert_eq!(batch.dropped.no_action, 1);
    assert_eq!(batch.dropped.stale_version, 1);
    assert_eq!(batch.dropped.no_successor, 2);
    assert_eq!(batch.dropped.bad_depot, 1);
    assert_eq!(batch.samples.len(), 6);
    // Vehicle 5's decision 0 bootstraps from decision 1's computed value:
    // A = 3 + 0.9 * 3 - 3 = 2.7.
    let v5 = batch.samples.iter().find(|s| s.key.1 == 5).unwrap();
    assert!((v5.advantage - 2.7).abs() < 1e-6, "{}", v5.advantage);
    for s in &batch.samples {
        assert_eq!(
            s.log_prob,
            -(s.key.2 as f32) / 4.0,
            "the learner's, not the record's"
        );
        assert_eq!(s.value, 0.5 + s.key.1 as f32 / 2.0);
    }
    // |-1 - (-0/4)| for vehicle 1's decision 0 is the largest gap.
    assert_eq!(batch.acting_log_prob_gap, 1.0);
    assert_eq!(batch.episodes.len(), 1);
    let by = |v: u32| {
        batch
            .samples
            .iter()
            .filter(|s| s.key.1 == v)
            .collect::<Vec<_>>()
    };
    // Vehicle 0's first prev_reward (99) paid the previous window: ignored.
    let v0: Vec<f32> = by(0).iter().map(|s| s.reward).collect();
    assert_eq!(v0, [1.0, 2.0, 7.0]);
    let (adv, ret) = gae(&[1.0, 2.0, 7.0], &[0.5; 3], SequenceEnd::Done, 0.9, 0.8);
    for (s, (a, r)) in by(0).iter().zip(adv.iter().zip(&ret)) {
        assert!((s.advantage - a).abs() < 1e-6 && (s.ret - r).abs() < 1e-6);
    }
    let v1: Vec<f32> = by(1).iter().map(|s| s.reward).collect();
    assert_eq!(v1, [0.0, 5.0]);
    let (adv, _) = gae(
        &[0.0, 5.0],
        &[1.0; 2],
        SequenceEnd::Bootstrap(10.0),
        0.9,
        0.8,
    );
    assert!(
        (by(1)[1].advantage - adv[1]).abs() < 1e-6 && (by(1)[0].advantage - adv[0]).abs() < 1e-6
    );
    // Hand: A_1 = 5 + 0.9*10 - 1 = 13.
    assert!((adv[1] - 13.0).abs() < 1e-5);
}

/// One window of the probe: each block's action sampled from the network,
/// a reward of 1 for depot 0 and 0 otherwise.
fn probe_samples(ppo: &Ppo, bs: &[Block], round: u64) -> Vec<learner::buffer::Sample> {
    let readers: Vec<_> = bs.iter().map(reader).collect();
    let (net, device) = ppo.inference();
    let outs = policy::forward_observations(&net, &readers, &device);
    let mut samples = Vec::new();
    for (i, (row, value)) in outs.iter().flat_map(|o| o.rows()).enumerate() {
        let probs: Vec<f32> = row.iter().map(|l| l.exp()).collect();
        let u = world::keyed::uniform(world::keyed::key(&[round, i as u64]));
        let depot = policy::sample(&probs, u);
        let reward = (depot == 0) as u32 as f32;
        samples.push(learner::buffer::Sample {
            key: (round, i as u32, 0),
            block: bs[i].clone(),
            depot: depot as u32,
            log_prob: row[depot],
            value,
            reward,
            advantage: reward - value,
            ret: reward,
        });
    }
    samples
}

/// A probe: a reward for choosing depot 0 and none otherwise. A short PPO
/// training makes the policy choose it almost always.
#[test]
fn ppo_learns_to_choose_the_paying_depot() {
    let config = TrainConfig {
        epochs: 4,
        minibatch: 32,
        lr_start: 5e-3,
        lr_end: 5e-3,
        clip: 0.2,
        value_norm: false,
        entropy_coef: Some(0.0),
        ..TrainConfig::default()
    };
    let device = policy::device("cpu").unwrap();
    let mut ppo = Ppo::new(Architecture::EncDecSelf, &device, config, 4, 4);
    let bs = blocks(64);
    let prob0 = |ppo: &Ppo| {
        let readers: Vec<_> = bs.iter().map(reader).collect();
        let (net, device) = ppo.inference();
        let outs = policy::forward_observations(&net, &readers, &device);
        let p: Vec<f32> = outs
            .iter()
            .flat_map(|o| o.rows().map(|(r, _)| r[0].exp()).collect::<Vec<_>>())
            .collect();
        p.iter().sum::<f32>() / p.len() as f32
    };
    let before = prob0(&ppo);
    for round in 0..16u64 {
        let samples = probe_samples(&ppo, &bs, round);
        policy::in_small_pool(|| ppo.update(&samples));
    }
    let after = prob0(&ppo);
    eprintln!("probe: depot 0 probability {before} -> {after}");
    assert!(before < 0.3, "depot 0 starts as one of ten: {before}");
    assert!(
        after > 0.85,
        "after training depot 0 has probability {after} (was {before})"
    );
}

/// A checkpoint restores the trainer exactly: weights, Adam's moments (keyed
/// by parameter id, which the weights record carries), the schedule's clock.
#[test]
fn a_checkpoint_restores_the_trainer_bit_for_bit() {
    let config = TrainConfig {
        epochs: 2,
        minibatch: 16,
        lr_start: 3e-3,
        lr_end: 1e-3,
        lr_decay_decisions: 200,
        value_norm: true,
        ..TrainConfig::default()
    };
    let device = policy::device("cpu").unwrap();
    let new = |init: u64| Ppo::new(Architecture::EncDecSelf, &device, config.clone(), init, 4);
    let bs = blocks(32);
    let mut a = new(4);
    for round in 0..2 {
        let samples = probe_samples(&a, &bs, round);
        policy::in_small_pool(|| a.update(&samples));
    }
    let dir = std::env::temp_dir().join(format!("skyfleet-ckpt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let progress = serde_json::json!({"updates": 2});
    learner::checkpoint::save(&dir, &a, progress.clone()).unwrap();
    assert_eq!(learner::checkpoint::latest(&dir), Some(2));

    // Another initialisation, then the checkpoint.
    let mut b = new(99);
    assert_ne!(
        policy::weights::flatten(&a.net),
        policy::weights::flatten(&b.net)
    );
    assert_eq!(
        learner::checkpoint::restore(&dir, 2, &mut b).unwrap(),
        progress
    );
    assert_eq!((b.version, b.decisions), (a.version, a.decisions));
    assert_eq!(b.value_norm, a.value_norm);
    // The next update is the same to the bit: with Adam's moments lost it
    // would not be.
    let samples = probe_samples(&a, &bs, 2);
    let sa = policy::in_small_pool(|| a.update(&samples));
    let sb = policy::in_small_pool(|| b.update(&samples));
    assert_eq!(sa.learning_rate, sb.learning_rate);
    assert_eq!(
        policy::weights::flatten(&a.net),
        policy::weights::flatten(&b.net)
    );

    // Another network's checkpoint is refused.
    let mut c = Ppo::new(Architecture::HetGat, &device, config.clone(), 0, 0);
    let err = learner::checkpoint::restore(&dir, 2, &mut c)
        .unwrap_err()
        .to_string();
    assert!(err.contains("hetgat-encdec-dself"), "{err}");

    // A damaged weights or optimizer file is refused before any of it loads.
    let folder = learner::checkpoint::folder(&dir, 2);
    for file in ["weights.bpk", "optim.bpk"] {
        let path = folder.join(file);
        let good = std::fs::read(&path).unwrap();
        let mut bad = good.clone();
        let middle = bad.len() / 2;
        bad[middle] ^= 0x04;
        std::fs::write(&path, &bad).unwrap();
        let mut d = new(7);
        let before = policy::weights::flatten(&d.net);
        let err = learner::checkpoint::restore(&dir, 2, &mut d)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("damaged") && err.contains(file),
            "{file}: {err}"
        );
        assert_eq!(
            policy::weights::flatten(&d.net),
            before,
            "{file}: nothing loaded"
        );
        std::fs::write(&path, &good).unwrap();
    }
    std::fs::remove_dir_all(&dir).ok();
}
