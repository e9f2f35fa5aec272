//! Invariants of the world over random configs and random decisions.

use proptest::prelude::*;
use rand::{RngExt, SeedableRng};
use world::config::{Config, Mode};
use world::world::{Decision, NodeId, World, payoff};

fn configs() -> impl Strategy<Value = Config> {
    (
        1u32..8,
        0u32..8,
        (0u32..4, 0u32..4, 0u32..4),
        prop_oneof![Just(Mode::OnDemand), Just(Mode::OneShot)],
        1u32..8,
        1u32..5,
        1u32..7,
        0.2f64..3.0,
        20u32..200,
    )
        .prop_map(
            |(depots, clients, fleet, mode, k_v, k_d, p_max, mult, horizon)| {
                let mut c = Config::default();
                c.world.depots = depots;
                c.world.clients = clients.max(if depots == 1 { 1 } else { 0 });
                c.world.fleet = [
                    fleet.0,
                    fleet.1,
                    fleet.2.max((fleet.0 + fleet.1 == 0) as u32),
                ];
                c.world.p_max = p_max;
                c.world.rate_multiplier = mult;
                c.episode.mode = mode;
                c.episode.horizon = horizon;
                c.episode.max_decisions = 7;
                c.observation.k_v = k_v;
                c.observation.k_d = k_d.min(depots);
                c.validate().expect("generated configs are valid");
                c
            },
        )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]
    #[test]
    fn conservation_payoffs_and_capacity(cfg in configs(), seed in 0u64..1000) {
        let mut w = World::new(cfg.clone());
        w.reset(seed, 0, 0);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let n_depots = cfg.world.depots as usize;
        let check = |w: &World| -> Result<(), TestCaseError> {
            let s = w.stats();
            prop_assert_eq!(s.requests, w.queued() + w.in_flight() + s.delivered);
            for d in w.depots() {
                prop_assert!(d.queue.len() <= cfg.world.p_max as usize);
            }
            let by_vehicle: f64 = w.vehicles().iter().map(|v| v.reward).sum();
            prop_assert!((by_vehicle - s.fleet_reward).abs() < 1e-6);
            prop_assert!((s.reward_by_class.iter().sum::<f64>() - s.fleet_reward).abs() < 1e-6);
            Ok(())
        };
        check(&w)?;
        while let Some(deciders) = w.next_deciders() {
            let deciders = deciders.to_vec();
            check(&w)?;
            prop_assert!(w.time() < cfg.episode.horizon);
            let before: Vec<NodeId> = w.vehicles().iter().map(|v| v.node).collect();
            let acts: Vec<_> = deciders
                .iter()
                .map(|&v| (v, Decision::Depot(rng.random_range(0..n_depots) as NodeId)))
                .collect();
            w.apply(&acts).unwrap();
            check(&w)?;
            for &v in &deciders {
                let veh = &w.vehicles()[v as usize];
                prop_assert!(veh.available_at > w.time());
                if cfg.episode.mode == Mode::OnDemand {
                    prop_assert!(veh.decisions <= cfg.episode.max_decisions);
                }
                let Some(p) = veh.pending else { continue };
                if let Some(r) = p.delivers {
                    prop_assert!(r.size <= veh.capacity, "capacity violated");
                    let nodes = w.nodes();
                    let l = nodes[r.depot as usize].dist(nodes[r.destination as usize]);
                    prop_assert!((r.payoff - payoff(&cfg, l, r.size)).abs() < 1e-9);
                    let approach = nodes[before[v as usize] as usize].dist(nodes[r.depot as usize]);
                    prop_assert!((p.reward - (r.payoff - cfg.reward.q4 * approach)).abs() < 1e-9);
                }
            }
        }
        check(&w)?;
        let s = w.stats();
        prop_assert!(s.end_time <= cfg.episode.horizon);
        prop_assert_eq!(s.arrivals_by_size.iter().sum::<u64>(), s.requests);
        prop_assert_eq!(s.drawn_by_size.iter().sum::<u64>(), s.requests + s.dropped);
    }
}
