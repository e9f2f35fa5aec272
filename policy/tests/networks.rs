//! The networks on real observations: shapes, probabilities, the mask,
//! equivariance, padding, gradients, and CPU/wgpu agreement.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use policy::{ActionRule, Architecture, BatchOutput, GraphBatch, NetPolicy, PolicyNet};
use shm_schemas::{Edge, ObsBuffer, ObsReader};
use world::Config;
use world::observation::{ObsScratch, layout_for};
use world::world::{Decision, World};

/// Observation blocks from a few greedy-free steps of real episodes.
fn observations(preset: &str, n: usize, configure: impl Fn(&mut Config)) -> Vec<ObsBuffer> {
    observations_at(preset, n, configure)
        .into_iter()
        .map(|(b, _, _)| b)
        .collect()
}

/// As [`observations`], each with the depot its decider stands at (read
/// from the world, not the observation), if it stands at one, and whether
/// no depot in its view queues a request it can carry (the queues read
/// from the world).
fn observations_at(
    preset: &str,
    n: usize,
    configure: impl Fn(&mut Config),
) -> Vec<(ObsBuffer, Option<usize>, bool)> {
    let mut cfg = Config::preset(preset).unwrap();
    configure(&mut cfg);
    cfg.validate().unwrap();
    let mut w = World::new(cfg.clone());
    let mut scratch = ObsScratch::default();
    let mut out = Vec::new();
    let mut episode = 0;
    while out.len() < n {
        w.reset(5, episode, 0);
        episode += 1;
        while let Some(d) = w.next_deciders() {
            let d = d.to_vec();
            for &v in &d {
                let mut b = ObsBuffer::new(layout_for(&cfg));
                let mut wr = b.writer();
                w.observe(v, &mut wr, &mut scratch);
                // Depots are the first nodes: a node id below their count is one.
                let node = w.vehicles()[v as usize].node as usize;
                let cap = w.vehicles()[v as usize].capacity;
                let in_view = b.reader().unwrap().depot_in_view().to_vec();
                let nothing = w
                    .depots()
                    .iter()
                    .zip(in_view)
                    .all(|(d, seen)| seen == 0 || d.queue.iter().all(|r| r.size > cap));
                let at = (node < cfg.world.depots as usize).then_some(node);
                out.push((b, at, nothing));
            }
            play_on(&mut w, &d);
            if out.len() >= n {
                break;
            }
        }
    }
    out.truncate(n);
    out
}

/// Sends each decider to a depot that varies with it and the time (no
/// policy: the observations are what matters).
fn play_on(w: &mut World, deciders: &[u32]) {
    let (t, depots) = (w.time(), w.config().world.depots);
    let acts: Vec<_> = deciders
        .iter()
        .map(|&v| (v, Decision::Depot(((v + t) % depots) as u16)))
        .collect();
    w.apply(&acts).unwrap();
}

fn readers(bufs: &[ObsBuffer]) -> Vec<ObsReader<'_>> {
    bufs.iter().map(|b| b.reader().unwrap()).collect()
}

fn probs_of(net: &PolicyNet, obs: &[ObsReader<'_>], dev: &Device) -> (Vec<f32>, Vec<f32>, usize) {
    let batch = GraphBatch::from_observations(obs, dev);
    let nd = batch.nodes[1];
    let out = net.forward(&batch);
    let lp: Vec<f32> = out.log_probs.into_data().try_to_vec::<f32>().unwrap();
    let v: Vec<f32> = out.value.into_data().try_to_vec::<f32>().unwrap();
    (lp.iter().map(|l| l.exp()).collect(), v, nd)
}

/// SPEC's four networks: equivariant over every node (the `-dself` and
/// `-ego` ones tell the ego, node 0, apart and read the payloads' order).
fn spec_archs() -> [Architecture; 4] {
    [
        Architecture::EncDec,
        Architecture::EncDecMasked,
        Architecture::HetGat,
        Architecture::HetGcn,
    ]
}

/// `ActionRule::Mode` plays the most probable depot (the first of equals,
/// never a masked one) and records its log-probability, whatever the draw;
/// sampling from the same network leaves the mode.
#[test]
fn the_mode_rule_plays_the_most_probable_depot() {
    use world::Policy;
    let dev = Device::flex();
    let bufs = observations("table1-row2", 40, |_| {});
    let obs = readers(&bufs);
    for arch in Architecture::ALL {
        let seeded = || NetPolicy::new(arch, None, dev.clone(), 3).unwrap();
        let mut by_mode = seeded().deciding_by(ActionRule::Mode);
        let mut by_draw = seeded();
        let out = policy::forward_observations(&by_mode.net, &obs, &dev);
        let rows: Vec<(&[f32], f32)> = out.iter().flat_map(BatchOutput::rows).collect();
        let draws: Vec<u64> = (0..obs.len() as u64).map(|i| i * 7919).collect();
        let (mut modes, mut drawn, mut again) = (Vec::new(), Vec::new(), Vec::new());
        by_mode.act_batch(&obs, &draws, &mut modes);
        by_draw.act_batch(&obs, &draws, &mut drawn);
        let other: Vec<u64> = draws.iter().map(|d| d ^ 0xdead_beef).collect();
        by_mode.act_batch(&obs, &other, &mut again);
        let mut left_the_mode = 0;
        for ((row, _), ((m, d), a)) in rows.iter().zip(modes.iter().zip(&drawn).zip(&again)) {
            let best = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let first = row.iter().position(|&l| l == best).unwrap();
            assert_eq!(m.depot as usize, first, "{arch:?}");
            assert_eq!(m.log_prob, best);
            assert!(best.is_finite());
            assert_eq!(a.depot, m.depot, "another draw, the same mode");
            assert!(row[d.depot as usize].is_finite(), "a masked depot drawn");
            left_the_mode += usize::from(d.depot != m.depot);
        }
        assert!(left_the_mode > 0, "{arch:?}: sampling never left the mode");
    }
}

#[test]
fn probabilities_sum_to_one_and_masked_depots_get_exactly_zero() {
    let dev = Device::flex();
    let bufs = observations("table1-row2", 40, |_| {});
    let obs = readers(&bufs);
    for arch in Architecture::ALL {
        let net = PolicyNet::new(arch, &dev);
        let (p, v, nd) = probs_of(&net, &obs, &dev);
        assert_eq!(p.len(), obs.len() * nd);
        assert_eq!(v.len(), obs.len());
        let mut saw_mask = false;
        for (b, o) in obs.iter().enumerate() {
            let row = &p[b * nd..(b + 1) * nd];
            let sum: f32 = row.iter().sum();
            assert!((sum - 1.0).abs() < 1e-5, "{arch:?}: sums to {sum}");
            for (d, &m) in o.action_mask().iter().enumerate() {
                if arch.masked() && m == 0 {
                    saw_mask = true;
                    assert_eq!(row[d], 0.0, "{arch:?}: masked depot {d} has {}", row[d]);
                }
            }
        }
        assert!(!arch.masked() || saw_mask, "the sample holds masked depots");
    }
}

/// A copy of `o` with its vehicle, depot and payload nodes permuted
/// (`perm[t][old] = new`), edges remapped accordingly.
fn permuted(o: &ObsReader<'_>, perm: [&[usize]; 3]) -> ObsBuffer {
    let layout = *o.layout();
    let mut b = ObsBuffer::new(layout);
    let mut w = b.writer();
    let (h, s) = w.sections();
    *h = *o.header();
    for (i, f) in o.vehicle_features().iter().enumerate() {
        s.vehicle_features[perm[0][i]] = *f;
        s.vehicle_ids[perm[0][i]] = o.vehicle_ids()[i];
    }
    for (i, f) in o.depot_features().iter().enumerate() {
        s.depot_features[perm[1][i]] = *f;
        s.depot_in_view[perm[1][i]] = o.depot_in_view()[i];
        s.action_mask[perm[1][i]] = o.action_mask()[i];
    }
    for (i, f) in o.payload_features().iter().enumerate() {
        s.payload_features[perm[2][i]] = *f;
        s.payload_ids[perm[2][i]] = o.payload_ids()[i];
    }
    let map = |edges: &[Edge], out: &mut [Edge], ps: &[usize], pd: &[usize]| {
        for (k, e) in edges.iter().enumerate() {
            out[k] = Edge {
                src: ps[e.src as usize] as u16,
                dst: pd[e.dst as usize] as u16,
            };
        }
    };
    map(o.communicates(), s.communicates, perm[0], perm[0]);
    map(o.visits(), s.visits, perm[0], perm[1]);
    map(o.has(), s.has, perm[2], perm[1]);
    map(o.assigned_to(), s.assigned_to, perm[2], perm[0]);
    map(o.depends(), s.depends, perm[2], perm[2]);
    b
}

fn reversal(n: usize) -> Vec<usize> {
    (0..n).rev().collect()
}

fn rotation(n: usize) -> Vec<usize> {
    (0..n).map(|i| (i + 1) % n.max(1)).collect()
}

#[test]
fn permutation_equivariance() {
    let dev = Device::flex();
    let bufs = observations("table1-row2", 12, |_| {});
    for arch in spec_archs() {
        let net = PolicyNet::new(arch, &dev);
        for buf in &bufs {
            let o = buf.reader().unwrap();
            let h = o.header();
            let (nv, nd, np) = (
                h.n_vehicles as usize,
                h.n_depots as usize,
                h.n_payloads as usize,
            );
            let ident_d: Vec<usize> = (0..nd).collect();
            let (base, base_v, _) = probs_of(&net, &[o], &dev);
            // Vehicles and payloads shuffled: the same distribution.
            let shuffled = permuted(&o, [&reversal(nv), &ident_d, &rotation(np)]);
            let (p, v, _) = probs_of(&net, &[shuffled.reader().unwrap()], &dev);
            for d in 0..nd {
                assert!(
                    (p[d] - base[d]).abs() < 1e-5,
                    "{arch:?}: depot {d}: {} vs {}",
                    p[d],
                    base[d]
                );
            }
            assert!((v[0] - base_v[0]).abs() < 1e-4);
            // Depots permuted: the distribution is permuted the same way.
            let perm_d = rotation(nd);
            let moved = permuted(
                &o,
                [
                    &(0..nv).collect::<Vec<_>>(),
                    &perm_d,
                    &(0..np).collect::<Vec<_>>(),
                ],
            );
            let (p, _, _) = probs_of(&net, &[moved.reader().unwrap()], &dev);
            for d in 0..nd {
                assert!(
                    (p[perm_d[d]] - base[d]).abs() < 1e-5,
                    "{arch:?}: depot {d} moved"
                );
            }
        }
    }
}

#[test]
fn one_network_runs_on_other_fleets_depots_and_views() {
    let dev = Device::flex();
    let net = PolicyNet::new(Architecture::EncDecMasked, &dev);
    let small = observations("train-oneshot", 5, |_| {});
    let big = observations("table1-row6", 5, |c| c.observation.k_d = 8);
    assert_eq!(big[0].reader().unwrap().header().n_depots, 15);
    for bufs in [&small, &big] {
        let obs = readers(bufs);
        let (p, _, nd) = probs_of(&net, &obs, &dev);
        for b in 0..obs.len() {
            assert!((p[b * nd..(b + 1) * nd].iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }
}

#[test]
fn padding_never_leaks() {
    let dev = Device::flex();
    let small = observations("table1-row1", 3, |_| {});
    let big = observations("table1-row6", 3, |c| c.observation.k_d = 8);
    for arch in Architecture::ALL {
        let net = PolicyNet::new(arch, &dev);
        let alone = readers(&small[..1]);
        let (p1, v1, nd1) = probs_of(&net, &alone, &dev);
        let mut mixed = readers(&big);
        mixed.insert(1, small[0].reader().unwrap());
        let (p2, v2, nd2) = probs_of(&net, &mixed, &dev);
        assert!(nd2 > nd1);
        for d in 0..nd1 {
            assert!((p1[d] - p2[nd2 + d]).abs() < 1e-5, "{arch:?}: depot {d}");
        }
        for d in nd1..nd2 {
            assert_eq!(
                p2[nd2 + d],
                0.0,
                "{arch:?}: a padding depot got probability"
            );
        }
        assert!(
            (v1[0] - v2[1]).abs() < 1e-4,
            "{arch:?}: value {} vs {}",
            v1[0],
            v2[1]
        );
    }
}

/// Names every float parameter with its module path and whether it got a gradient.
struct GradCheck<'a> {
    path: Vec<String>,
    grads: &'a burn::tensor::Gradients,
    missing: Vec<String>,
    seen: usize,
}

impl ModuleVisitor for GradCheck<'_> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.seen += 1;
        let g = param.val().grad(self.grads);
        let nonzero = g
            .map(|g| g.abs().sum().into_scalar::<f32>() > 0.0)
            .unwrap_or(false);
        if !nonzero {
            self.missing.push(self.path.join("."));
        }
    }
}

/// Parameters that get no gradient, by SPEC's consequences:
/// - the val node's input is zeros: its first projection, and the
///   destination half of the attention of every relation into val (it
///   multiplies that zero projection);
/// - a softmax over one incoming edge is 1: the attention of g -> val and of
///   depends, and the payload type's destination projection, which only
///   feeds the logits of depends (its one incoming relation);
/// - HetGCN has no attention, and depots are never a source in the encoder:
///   depot embeddings before the last layer feed nothing, so the visits and
///   has projections of the first two layers learn nothing;
/// - the `-dself` and `-ego` relations have one incoming edge a node (its
///   self loop, the ego into each depot): no attention to learn.
fn expected_without_gradient(arch: Architecture, path: &str) -> bool {
    let one_edge_added = arch.self_relations()
        && ([
            ".relations.5.att_",
            ".relations.6.att_",
            ".relations.7.att_",
        ]
        .iter()
        .any(|r| path.starts_with("encoder.") && path.contains(r))
            || (path.starts_with("decoder.") && path.contains(".relations.4.att_")));
    let gcn_dead = arch == Architecture::HetGcn
        && [
            "encoder.0.relations.1.",
            "encoder.0.relations.2.",
            "encoder.1.relations.1.",
            "encoder.1.relations.2.",
        ]
        .iter()
        .any(|p| path.starts_with(p));
    gcn_dead
        || one_edge_added
        || path.starts_with("decoder.0.project_dst.2.")
        || path.starts_with("decoder.0.relations.2.att_dst")
        || (path.starts_with("decoder.") && path.contains(".relations.0.att_"))
        || (path.starts_with("encoder.") && path.contains(".relations.4.att_"))
        || (path.starts_with("encoder.") && path.contains(".project_dst.2."))
}

#[test]
fn every_parameter_learns_except_the_ones_spec_names() {
    let dev = Device::flex().autodiff();
    let bufs = observations("table1-row2", 16, |_| {});
    let obs = readers(&bufs);
    for arch in Architecture::ALL {
        let net = PolicyNet::new(arch, &dev);
        let batch = GraphBatch::from_observations(&obs, &dev);
        let out = net.forward(&batch);
        // A loss that weighs every depot's probability differently, and the value.
        let [b, nd] = batch.action_mask.dims();
        let weights: Vec<f32> = (0..b * nd)
            .map(|i| ((i % nd) as f32 + 1.0) / nd as f32)
            .collect();
        let weights = Tensor::<2>::from_data(burn::tensor::TensorData::new(weights, [b, nd]), &dev);
        let loss = (out.log_probs.exp() * weights).sum() + out.value.powf_scalar(2.0).sum();
        let grads = loss.backward();
        let mut check = GradCheck {
            path: Vec::new(),
            grads: &grads,
            missing: Vec::new(),
            seen: 0,
        };
        net.visit(&mut check);
        assert!(
            check.seen > 20,
            "{arch:?}: visited {} parameters",
            check.seen
        );
        let unexpected: Vec<&String> = check
            .missing
            .iter()
            .filter(|p| !expected_without_gradient(arch, p))
            .collect();
        assert!(
            unexpected.is_empty(),
            "{arch:?}: no gradient for {unexpected:?}"
        );
    }
}

#[test]
fn weights_round_trip_and_a_foreign_file_is_refused() {
    let dev = Device::flex();
    let dir = std::env::temp_dir().join(format!("skyfleet-weights-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("encdec.bpk");
    let a = NetPolicy::new(Architecture::EncDecMasked, None, dev.clone(), 1).unwrap();
    policy::save_weights(&a.net, &file).unwrap();
    let b = NetPolicy::new(Architecture::EncDecMasked, Some(&file), dev.clone(), 2).unwrap();
    let bufs = observations("train-oneshot", 6, |_| {});
    let obs = readers(&bufs);
    assert_eq!(
        probs_of(&a.net, &obs, &dev).0,
        probs_of(&b.net, &obs, &dev).0
    );
    assert_eq!(
        probs_of(&a.net, &obs, &dev).1,
        probs_of(&b.net, &obs, &dev).1
    );
    // Another seed is another initialisation (the critic shows it plainly).
    let c = NetPolicy::new(Architecture::EncDecMasked, None, dev.clone(), 2).unwrap();
    assert_ne!(
        probs_of(&a.net, &obs, &dev).1,
        probs_of(&c.net, &obs, &dev).1,
        "seeds differ"
    );
    let err = NetPolicy::new(Architecture::HetGcn, Some(&file), dev.clone(), 1)
        .err()
        .expect("refused")
        .to_string();
    assert!(
        err.contains("encdec.bpk") && err.contains("hetgcn"),
        "{err}"
    );
    std::fs::write(dir.join("junk.bpk"), b"not weights").unwrap();
    let err = NetPolicy::new(Architecture::EncDec, Some(&dir.join("junk.bpk")), dev, 1)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("junk.bpk"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

mod damaged_weights {
    use super::*;
    use proptest::prelude::*;

    /// A file name no other test thread uses.
    fn scratch(tag: &str) -> std::path::PathBuf {
        static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        std::env::temp_dir().join(format!("skyfleet-{tag}-{}-{n}.bpk", std::process::id()))
    }

    /// A HetGCN's sealed weights file, its bytes and its parameters.
    fn sealed() -> (Vec<u8>, Vec<f32>) {
        let dev = Device::flex();
        let net = NetPolicy::new(Architecture::HetGcn, None, dev, 4)
            .unwrap()
            .net;
        let file = scratch("seal");
        policy::save_weights(&net, &file).unwrap();
        let bytes = std::fs::read(&file).unwrap();
        std::fs::remove_file(&file).ok();
        (bytes, policy::weights::flatten(&net))
    }

    fn load(bytes: &[u8]) -> Result<Vec<f32>, String> {
        let file = scratch("damaged");
        std::fs::write(&file, bytes).unwrap();
        let net = PolicyNet::new(Architecture::HetGcn, &Device::flex());
        let got = policy::load_weights(net, &file).map(|n| policy::weights::flatten(&n));
        std::fs::remove_file(&file).ok();
        got.map_err(|e| e.to_string())
    }

    #[test]
    fn a_damaged_sealed_file_is_never_resealed() {
        let (bytes, _) = sealed();
        let mut bad = bytes.clone();
        bad[100] ^= 1;
        let file = scratch("reseal");
        std::fs::write(&file, &bad).unwrap();
        let net = PolicyNet::new(Architecture::HetGcn, &Device::flex());
        let err = policy::seal_legacy_weights(net, &file)
            .unwrap_err()
            .to_string();
        assert!(err.contains("damaged"), "{err}");
        assert_eq!(
            std::fs::read(&file).unwrap(),
            bad,
            "the file is left as it was"
        );
        std::fs::remove_file(&file).ok();
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        // A weights file cut short, with a flipped bit or bytes appended is
        // refused with the reason; an intact one loads exactly.
        #[test]
        fn a_damaged_weights_file_is_refused_never_loaded_half_way(
            cut in any::<prop::sample::Index>(),
            flip in any::<prop::sample::Index>(),
            bit in 0u8..8,
            junk in proptest::collection::vec(any::<u8>(), 1..64),
        ) {
            let (bytes, params) = sealed();
            prop_assert_eq!(load(&bytes).unwrap(), params);
            let e = load(&bytes[..cut.index(bytes.len())]).unwrap_err();
            prop_assert!(e.contains("trailer") || e.contains("damaged"), "{}", e);
            let mut flipped = bytes.clone();
            flipped[flip.index(bytes.len())] ^= 1 << bit;
            let e = load(&flipped).unwrap_err();
            prop_assert!(e.contains("trailer") || e.contains("damaged") || e.contains("format"), "{}", e);
            let mut longer = bytes.clone();
            longer.extend(&junk);
            prop_assert!(load(&longer).is_err());
        }

        // A file that carries a valid seal over garbage (written on purpose)
        // reaches burn's decoder: it is refused, never a panic.
        #[test]
        fn garbage_under_a_valid_seal_is_refused(
            garbage in proptest::collection::vec(any::<u8>(), 0..4096),
            from_real in any::<bool>(),
            at in any::<prop::sample::Index>(),
        ) {
            let mut record = garbage.clone();
            if from_real {
                // A real record with a stretch overwritten.
                let (bytes, _) = sealed();
                let mut real = bytes[..bytes.len() - policy::record_file::TRAILER].to_vec();
                let start = at.index(real.len());
                for (i, b) in garbage.iter().enumerate() {
                    if let Some(x) = real.get_mut(start + i) {
                        *x = *b;
                    }
                }
                record = real;
            }
            let _ = load(&policy::record_file::seal(&record));
        }
    }
}

#[cfg(feature = "gpu")]
#[test]
fn cpu_and_wgpu_agree() {
    let cpu = policy::device("cpu").unwrap();
    let gpu = policy::device("wgpu").unwrap();
    let bufs = observations("table1-row2", 24, |_| {});
    let obs = readers(&bufs);
    for arch in Architecture::ALL {
        let net = PolicyNet::new(arch, &cpu);
        let record = net.clone().into_record();
        let on_gpu = PolicyNet::new(arch, &gpu).load_record(record);
        let (pc, vc, _) = probs_of(&net, &obs, &cpu);
        let (pg, vg, _) = probs_of(&on_gpu, &obs, &gpu);
        for (i, (a, b)) in pc.iter().zip(&pg).enumerate() {
            assert!(
                (a - b).abs() < 1e-4,
                "{arch:?}: probability {i}: cpu {a} vs wgpu {b}"
            );
        }
        for (a, b) in vc.iter().zip(&vg) {
            assert!((a - b).abs() < 1e-4, "{arch:?}: value cpu {a} vs wgpu {b}");
        }
    }
}

/// Sets every parameter to a fixed pattern, so the network's function does
/// not depend on the random initialisation (nor on other tests sharing it).
struct FixedWeights(u32);

impl burn::module::ModuleMapper for FixedWeights {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let t = param.val();
        let shape = t.shape();
        let dev = t.device();
        let scale = 1.5 / (shape[0] as f32).sqrt();
        let vals: Vec<f32> = (0..shape.num_elements())
            .map(|_| {
                self.0 += 1;
                (self.0 as f32 * 0.754_877_7).sin() * scale
            })
            .collect();
        let fixed = Tensor::from_data(burn::tensor::TensorData::new(vals, shape), &dev);
        param.map(|_| {
            if dev.is_autodiff() {
                fixed.require_grad()
            } else {
                fixed
            }
        })
    }
}

/// The outputs of each network with fixed weights on fixed observations,
/// recorded in `golden/outputs.txt` (regenerate with SKYFLEET_WRITE_GOLDEN=1
/// only when the network's function is meant to change): a faster
/// implementation must compute the same function.
#[test]
fn outputs_match_the_recorded_ones() {
    let dev = Device::flex();
    let bufs = observations("table1-row2", 32, |_| {});
    let obs = readers(&bufs);
    let mut lines = Vec::new();
    for arch in Architecture::ALL {
        let net = PolicyNet::new(arch, &dev).map(&mut FixedWeights(0));
        let (p, v, _) = probs_of(&net, &obs, &dev);
        lines.extend(p.iter().chain(&v).map(|x| format!("{} {x}", arch.name())));
    }
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/outputs.txt");
    if std::env::var_os("SKYFLEET_WRITE_GOLDEN").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
    }
    let recorded = std::fs::read_to_string(&path).unwrap();
    let recorded: Vec<&str> = recorded.lines().collect();
    assert_eq!(recorded.len(), lines.len(), "number of outputs");
    for (i, (now, then)) in lines.iter().zip(&recorded).enumerate() {
        let (arch, now) = now.split_once(' ').unwrap();
        let (arch_then, then) = then.split_once(' ').unwrap();
        assert_eq!(arch, arch_then);
        let (now, then): (f32, f32) = (now.parse().unwrap(), then.parse().unwrap());
        assert!(
            (now - then).abs() <= 1e-5 * (1.0 + then.abs()),
            "{arch}: output {i} is {now}, recorded {then}"
        );
    }
}

/// `stay` plays `base`'s network (the same weights and value) except on
/// the graphs where `wait_at` names a depot: there all its probability is
/// on it. Returns how many graphs waited and how many chose as `base`.
fn assert_stays_only_where(
    base: Architecture,
    stay: Architecture,
    obs: &[ObsReader<'_>],
    wait_at: &[Option<usize>],
) -> (usize, usize) {
    let dev = Device::flex();
    let base = PolicyNet::new(base, &dev).map(&mut FixedWeights(0));
    let stay = PolicyNet::new(stay, &dev).map(&mut FixedWeights(0));
    let (p_base, v_base, nd) = probs_of(&base, obs, &dev);
    let (p_stay, v_stay, _) = probs_of(&stay, obs, &dev);
    assert_eq!(v_base, v_stay, "the value is the same network's");
    let (mut waits, mut chose) = (0, 0);
    for (b, at) in wait_at.iter().enumerate() {
        let (pb, ps) = (&p_base[b * nd..][..nd], &p_stay[b * nd..][..nd]);
        match at {
            Some(d) => {
                waits += 1;
                assert_eq!(ps[*d], 1.0, "graph {b}: {ps:?}");
            }
            None => {
                chose += 1;
                assert_eq!(pb, ps, "graph {b}");
            }
        }
    }
    (waits, chose)
}

/// `-stay` is `-masked-ego` (same weights) except where the mask fell
/// back with the vehicle at a depot: there all its probability is on
/// staying (SPEC's free wait), and only there.
#[test]
fn the_stay_variant_waits_only_where_the_mask_fell_back() {
    // Row 1: 5 depots and k_d = 5, so a vehicle with nothing it can carry
    // anywhere sees every depot and the mask falls back.
    let (bufs, at): (Vec<ObsBuffer>, Vec<Option<usize>>) =
        observations_at("table1-row1", 400, |_| {})
            .into_iter()
            .map(|(b, at, _)| (b, at))
            .unzip();
    let obs = readers(&bufs);
    let wait_at: Vec<Option<usize>> = obs
        .iter()
        .zip(at)
        .map(|(o, at)| at.filter(|_| o.header().flags & shm_schemas::FLAG_MASK_FALLBACK != 0))
        .collect();
    let (waits, _) = assert_stays_only_where(
        Architecture::EncDecMaskedEgo,
        Architecture::EncDecMaskedEgoStay,
        &obs,
        &wait_at,
    );
    assert!(
        waits >= 5,
        "only {waits} fallbacks at a depot in {} observations",
        obs.len()
    );
}

/// `-ego-stay` is `-ego` (same weights, no mask) except where nothing in
/// view is for the vehicle and it stands at a depot: there all its
/// probability is on staying, and only there.
#[test]
fn the_unmasked_stay_variant_waits_only_where_nothing_in_view_is_for_it() {
    // Fig. 10's crowded fleet: many deciders with nothing in view.
    let mut bufs = Vec::new();
    let mut wait_at = Vec::new();
    for (b, at, nothing) in observations_at("table1-row2", 400, |c| c.world.fleet = [5, 5, 5]) {
        bufs.push(b);
        wait_at.push(at.filter(|_| nothing));
    }
    let obs = readers(&bufs);
    let (waits, chose) = assert_stays_only_where(
        Architecture::EncDecEgo,
        Architecture::EncDecEgoStay,
        &obs,
        &wait_at,
    );
    assert!(
        waits >= 20 && chose >= 20,
        "{waits} waits and {chose} choices in {} observations",
        obs.len()
    );
}

/// A large batch split into parts (each padded on its own, run on all
/// cores) gives what one padded batch gives.
#[test]
fn a_split_batch_equals_one_batch() {
    let dev = Device::flex();
    let bufs = observations("table1-row2", 300, |_| {});
    let obs = readers(&bufs);
    for arch in [Architecture::EncDecMasked, Architecture::HetGat] {
        let net = PolicyNet::new(arch, &dev).map(&mut FixedWeights(0));
        let parts = policy::forward_observations(&net, &obs, &dev);
        assert!(parts.len() > 1, "split into {} parts", parts.len());
        let (whole, values, nd) = probs_of(&net, &obs, &dev);
        let rows: Vec<(&[f32], f32)> = parts.iter().flat_map(|p| p.rows()).collect();
        assert_eq!(rows.len(), obs.len());
        for (b, (row, value)) in rows.iter().enumerate() {
            assert!((value - values[b]).abs() < 1e-4, "{arch:?}: value {b}");
            for (d, lp) in row.iter().enumerate() {
                let p = whole[b * nd + d];
                assert!((lp.exp() - p).abs() < 1e-5, "{arch:?}: graph {b} depot {d}");
            }
        }
    }
}

/// The largest difference between two gradients, over every parameter.
struct GradDiff<'a> {
    a: &'a burn::optim::GradientsParams,
    b: &'a burn::optim::GradientsParams,
    worst: f32,
    compared: usize,
}

impl ModuleVisitor for GradDiff<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let (Some(a), Some(b)) = (self.a.get::<D>(param.id), self.b.get::<D>(param.id)) {
            let scale = 1.0 + a.clone().abs().max().into_scalar::<f32>();
            let d = (a - b).abs().max().into_scalar::<f32>() / scale;
            self.worst = self.worst.max(d);
            self.compared += 1;
        }
    }
}

/// A minibatch's gradient from its parts on all cores equals its gradient
/// from one pass.
#[test]
fn gradients_from_parts_equal_the_whole_minibatch() {
    let dev = Device::flex().autodiff();
    let bufs = observations("table1-row2", 48, |_| {});
    let obs = readers(&bufs);
    let net = PolicyNet::new(Architecture::EncDecMasked, &dev).map(&mut FixedWeights(0));
    let loss = |net: &PolicyNet, batch: &GraphBatch| {
        let out = net.forward(batch);
        (out.log_probs.clone().exp() * out.log_probs).sum() + out.value.powf_scalar(2.0).sum()
    };
    let whole = GraphBatch::from_observations(&obs, &dev);
    let one = burn::optim::GradientsParams::from_grads(loss(&net, &whole).backward(), &net);
    let parts: Vec<GraphBatch> = obs
        .chunks(16)
        .map(|p| GraphBatch::from_observations(p, &dev))
        .collect();
    let summed = policy::train::minibatch_gradients(&net, &parts, loss);
    let mut diff = GradDiff {
        a: &one,
        b: &summed,
        worst: 0.0,
        compared: 0,
    };
    net.visit(&mut diff);
    assert!(diff.compared > 20, "compared {} parameters", diff.compared);
    assert_eq!(
        one.len(),
        summed.len(),
        "the same parameters have gradients"
    );
    assert!(
        diff.worst < 1e-4,
        "largest relative difference {}",
        diff.worst
    );
}

/// On the CPU each layer runs as fused operations with a hand-written
/// backward pass over host edge lists; the dense edges run the layer
/// composed of burn operations (the GPU's form), differentiated by burn.
/// Both must give the same outputs and the same gradient for every
/// parameter, for every network.
#[test]
fn the_fused_cpu_layers_match_the_composed_ones() {
    use policy::batch::EdgeForm;
    let dev = Device::flex().autodiff();
    let bufs = observations("table1-row2", 40, |_| {});
    let obs = readers(&bufs);
    for arch in Architecture::ALL {
        let net = PolicyNet::new(arch, &dev).map(&mut FixedWeights(7));
        let mut outputs = Vec::new();
        let mut grads = Vec::new();
        for form in [EdgeForm::Host, EdgeForm::Dense] {
            let batch = GraphBatch::with_edge_form(&obs, &dev, form);
            let out = net.forward(&batch);
            let [b, nd] = batch.action_mask.dims();
            let weights: Vec<f32> = (0..b * nd)
                .map(|i| ((i * 7 % 11) as f32 - 5.0) / 5.0)
                .collect();
            let weights =
                Tensor::<2>::from_data(burn::tensor::TensorData::new(weights, [b, nd]), &dev);
            let loss = (out.log_probs.clone().exp() * weights).sum()
                + out.value.clone().powf_scalar(2.0).sum();
            let mut flat: Vec<f32> = out.log_probs.exp().into_data().try_to_vec().unwrap();
            flat.extend(out.value.into_data().try_to_vec::<f32>().unwrap());
            outputs.push(flat);
            grads.push(burn::optim::GradientsParams::from_grads(
                loss.backward(),
                &net,
            ));
        }
        // f32 sums in another order: the `-dself` and `-ego` networks' longer
        // graphs and scaled cosine score leave a little more rounding.
        let (out_tol, grad_tol) = if arch.self_relations() {
            (5e-5, 3e-4)
        } else {
            (1e-5, 1e-4)
        };
        for (i, (a, b)) in outputs[0].iter().zip(&outputs[1]).enumerate() {
            assert!(
                (a - b).abs() < out_tol,
                "{arch:?}: output {i}: fused {a}, composed {b}"
            );
        }
        let mut diff = GradDiff {
            a: &grads[0],
            b: &grads[1],
            worst: 0.0,
            compared: 0,
        };
        net.visit(&mut diff);
        assert_eq!(
            grads[0].len(),
            grads[1].len(),
            "{arch:?}: the same parameters have gradients"
        );
        assert!(
            diff.compared > 15,
            "{arch:?}: compared {} parameters",
            diff.compared
        );
        assert!(
            diff.worst < grad_tol,
            "{arch:?}: largest relative gradient difference {}",
            diff.worst
        );
    }
}

/// The fused CPU kernels have a vector path for one and eight heads and a
/// general one for the rest: a layer with other head counts (and widths
/// that are not whole vectors) gives the composed layer's outputs and
/// gradients, for its parameters and its inputs.
#[test]
fn fused_layers_of_any_head_count_match_the_composed_ones() {
    use policy::batch::{EdgeForm, RELATIONS, SELF_LOOPS};
    use policy::layer::HetLayer;
    let dev = Device::flex().autodiff();
    let bufs = observations("table1-row2", 12, |_| {});
    let obs = readers(&bufs);
    for (heads, width) in [(2, 16), (3, 12), (4, 20), (16, 32), (2, 6)] {
        let layer = HetLayer::new(
            &[5, 4, 4],
            &[width; 3],
            heads,
            &RELATIONS,
            &SELF_LOOPS,
            true,
            &dev,
        )
        .map(&mut FixedWeights(3));
        let mut outputs = Vec::new();
        let mut grads = Vec::new();
        let mut input_grads: Vec<Vec<f32>> = Vec::new();
        for form in [EdgeForm::Host, EdgeForm::Dense] {
            let batch = GraphBatch::with_edge_form(&obs, &dev, form);
            let inputs: Vec<Tensor<3>> = batch
                .features
                .iter()
                .map(|f| f.clone().require_grad())
                .collect();
            let out = layer.forward(&inputs, &batch.edges);
            let mut loss = Tensor::<1>::zeros([1], &dev);
            let mut flat = Vec::new();
            for (t, o) in out.iter().enumerate() {
                let n = o.shape().num_elements();
                let w: Vec<f32> = (0..n).map(|i| ((i * 5 + t) % 7) as f32 - 3.0).collect();
                let w = Tensor::<3>::from_data(burn::tensor::TensorData::new(w, o.shape()), &dev);
                loss = loss + (o.clone() * w).sum();
                flat.extend(o.clone().into_data().try_to_vec::<f32>().unwrap());
            }
            outputs.push(flat);
            let g = loss.backward();
            input_grads.push(
                inputs
                    .iter()
                    .flat_map(|x| x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap())
                    .collect(),
            );
            grads.push(burn::optim::GradientsParams::from_grads(g, &layer));
        }
        for (i, (a, b)) in outputs[0].iter().zip(&outputs[1]).enumerate() {
            assert!(
                (a - b).abs() < 1e-5,
                "{heads} heads: output {i}: fused {a}, composed {b}"
            );
        }
        for (i, (a, b)) in input_grads[0].iter().zip(&input_grads[1]).enumerate() {
            assert!(
                (a - b).abs() < 1e-4 * (1.0 + b.abs()),
                "{heads} heads: input gradient {i}: {a} vs {b}"
            );
        }
        let mut diff = GradDiff {
            a: &grads[0],
            b: &grads[1],
            worst: 0.0,
            compared: 0,
        };
        layer.visit(&mut diff);
        assert!(
            diff.compared >= 15,
            "{heads} heads: compared {} parameters",
            diff.compared
        );
        assert!(
            diff.worst < 1e-4,
            "{heads} heads: largest relative gradient difference {}",
            diff.worst
        );
    }
}

/// The policy's Adam (one host pass per parameter on the CPU) takes the
/// steps burn's Adam takes.
#[test]
fn the_host_adam_steps_as_burns_adam() {
    use burn::optim::{AdamConfig, GradientsParams};
    let dev = Device::flex().autodiff();
    let bufs = observations("table1-row2", 16, |_| {});
    let obs = readers(&bufs);
    let batch = GraphBatch::from_observations(&obs, &dev);
    let start = PolicyNet::new(Architecture::EncDecMasked, &dev).map(&mut FixedWeights(11));
    let loss = |net: &PolicyNet| {
        let out = net.forward(&batch);
        (out.log_probs.clone().exp() * out.log_probs).sum() + out.value.powf_scalar(2.0).sum()
    };
    let settings = policy::optim::AdamSettings::default();
    let mut ours = policy::optim::adam(settings);
    let mut burns = settings.burn_config().init();
    assert_eq!(
        settings.burn_config().to_string(),
        AdamConfig::new().to_string()
    );
    let (mut a, mut b) = (start.clone(), start);
    for _ in 0..3 {
        let ga = GradientsParams::from_grads(loss(&a).backward(), &a);
        a = ours.step(1e-3, a, ga);
        let gb = GradientsParams::from_grads(loss(&b).backward(), &b);
        b = burns.step(1e-3, b, gb);
    }
    struct Params(Vec<Vec<f32>>);
    impl ModuleVisitor for Params {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.val().into_data().try_to_vec().unwrap());
        }
    }
    let (mut pa, mut pb) = (Params(Vec::new()), Params(Vec::new()));
    a.visit(&mut pa);
    b.visit(&mut pb);
    assert_eq!(pa.0.len(), pb.0.len());
    for (k, (x, y)) in pa.0.iter().zip(&pb.0).enumerate() {
        for (i, (x, y)) in x.iter().zip(y).enumerate() {
            assert!(
                (x - y).abs() <= 1e-6 * (1.0 + y.abs()),
                "parameter {k}[{i}]: ours {x}, burn's {y}"
            );
        }
    }
}

/// Counts parameters whose values burn has not drawn yet.
struct Undrawn(usize);

impl ModuleVisitor for Undrawn {
    fn visit_float<const N: usize>(&mut self, param: &Param<Tensor<N>>) {
        self.0 += !param.is_initialized() as usize;
    }
}

/// A new network has drawn every initial value: left to its first forward
/// (parts on several threads, other draws in between), the order of the
/// draws, and so the weights, would not follow from the seed alone.
#[test]
fn a_new_network_has_drawn_all_its_weights() {
    let dev = Device::flex();
    for arch in Architecture::ALL {
        let mut undrawn = Undrawn(0);
        PolicyNet::new(arch, &dev).visit(&mut undrawn);
        assert_eq!(undrawn.0, 0, "{}: parameters left to draw", arch.name());
    }
}

/// The `-ego` networks' inputs say what the world would do: for every depot
/// in view, the payload flagged as the ego's is the request the world
/// assigns when the ego chooses that depot; offsets and distances are the
/// ego's. Each dt's deciders share one padded batch, as in a worker.
#[test]
fn ego_inputs_name_the_request_the_world_would_assign() {
    let cfg = Config::preset("table1-row2").unwrap();
    let mut w = World::new(cfg.clone());
    let mut scratch = ObsScratch::default();
    let dev = Device::flex();
    let widths = policy::batch::EGO_WIDTHS;
    let near = |a: f32, b: f32| (a - b).abs() < 1e-6;
    let (mut checked, mut without, mut shared) = (0, 0, 0);
    for episode in 0..3 {
        w.reset(11, episode, 0);
        while let Some(d) = w.next_deciders() {
            let deciders = d.to_vec();
            let bufs: Vec<ObsBuffer> = deciders
                .iter()
                .map(|&v| {
                    let mut buf = ObsBuffer::new(layout_for(&cfg));
                    let mut wr = buf.writer();
                    w.observe(v, &mut wr, &mut scratch);
                    buf
                })
                .collect();
            let obs = readers(&bufs);
            shared += (obs.len() > 1) as usize;
            let batch = GraphBatch::from_observations(&obs, &dev);
            let rows = |t: usize| -> Vec<f32> {
                batch.ego_features.as_ref().unwrap()[t]
                    .clone()
                    .into_data()
                    .try_to_vec()
                    .unwrap()
            };
            let [ev, ed, ep] = [rows(0), rows(1), rows(2)];
            let [nv, nd, np] = batch.nodes;
            for (b, (o, &v)) in obs.iter().zip(&deciders).enumerate() {
                let ego = o.vehicle_features()[0];
                let dist = |x: f32, y: f32| ((x - ego[2]).powi(2) + (y - ego[3]).powi(2)).sqrt();
                for (i, f) in o.vehicle_features().iter().enumerate() {
                    let row = &ev[(b * nv + i) * widths[0]..][..widths[0]];
                    let want = [f[0] - ego[2], f[1] - ego[3], f[2] - ego[2], f[3] - ego[3]];
                    assert!(
                        row[..4].iter().zip(want).all(|(&a, b)| near(a, b)),
                        "vehicle {i}: {row:?}"
                    );
                    assert!(near(row[4], dist(f[2], f[3])));
                }
                let depot_rows = &ed[b * nd * widths[1]..][..nd * widths[1]];
                for (d, f) in o.depot_features().iter().enumerate() {
                    let row = &depot_rows[d * widths[1]..][..widths[1]];
                    assert!(near(row[0], f[0] - ego[2]) && near(row[1], f[1] - ego[3]));
                    assert!(near(row[2], dist(f[0], f[1])));
                    assert_eq!(row[3], o.depot_in_view()[d] as f32);
                }
                let payload_rows = &ep[b * np * widths[2]..][..np * widths[2]];
                for e in o.has() {
                    let (p, f) = (
                        &payload_rows[e.src as usize * widths[2]..][..widths[2]],
                        o.payload_features()[e.src as usize],
                    );
                    let depot = o.depot_features()[e.dst as usize];
                    let trip = ((f[1] - depot[0]).powi(2) + (f[2] - depot[1]).powi(2)).sqrt();
                    assert!(near(p[0], dist(depot[0], depot[1])) && near(p[1], trip));
                    assert_eq!(p[2], (f[3] <= ego[4]) as u8 as f32, "the ego can carry it");
                }
                for d in 0..o.depot_features().len() {
                    if o.depot_in_view()[d] == 0 {
                        continue;
                    }
                    let flagged: Vec<usize> = o
                        .has()
                        .iter()
                        .filter(|e| {
                            e.dst as usize == d
                                && payload_rows[e.src as usize * widths[2] + 3] == 1.0
                        })
                        .map(|e| e.src as usize)
                        .collect();
                    // What the world does when the ego chooses d alone.
                    let mut after = World::restore(cfg.clone(), w.snapshot()).unwrap();
                    after.apply(&[(v, Decision::Depot(d as u16))]).unwrap();
                    match &after.vehicles()[v as usize]
                        .pending
                        .as_ref()
                        .unwrap()
                        .delivers
                    {
                        Some(req) => {
                            assert_eq!(flagged.len(), 1, "one request is the ego's at depot {d}");
                            assert_eq!(o.payload_ids()[flagged[0]], req.id);
                            // Its place: the depot's requests written before it.
                            let before = o
                                .has()
                                .iter()
                                .filter(|e| e.dst as usize == d && (e.src as usize) < flagged[0])
                                .count();
                            assert_eq!(
                                payload_rows[flagged[0] * widths[2] + 4],
                                before as f32 / 5.0
                            );
                            checked += 1;
                        }
                        None => {
                            assert!(flagged.is_empty(), "depot {d} has nothing for the ego");
                            without += 1;
                        }
                    }
                }
            }
            play_on(&mut w, &deciders);
        }
    }
    assert!(
        checked > 100 && without > 100 && shared > 10,
        "{checked} with a request, {without} without, {shared} shared batches"
    );
}

/// A batch built for one network holds only the inputs it reads (the ego
/// rows only for the `-ego` networks) and gives exactly the outputs of the
/// batch that holds every input.
#[test]
fn a_batch_for_a_network_holds_what_it_reads_and_gives_the_same_outputs() {
    let dev = Device::flex();
    let bufs = observations("table1-row2", 24, |_| {});
    let obs = readers(&bufs);
    let full = GraphBatch::from_observations(&obs, &dev);
    for arch in Architecture::ALL {
        let net = PolicyNet::new(arch, &dev).map(&mut FixedWeights(5));
        let lean = GraphBatch::for_network(arch, &obs, &dev);
        assert_eq!(
            lean.ego_features.is_some(),
            arch.ego_inputs(),
            "{}",
            arch.name()
        );
        let host = |b: &GraphBatch| {
            let out = net.forward(b);
            let lp: Vec<f32> = out.log_probs.into_data().try_to_vec().unwrap();
            let v: Vec<f32> = out.value.into_data().try_to_vec().unwrap();
            (lp, v)
        };
        assert!(host(&lean) == host(&full), "{}", arch.name());
    }
}
