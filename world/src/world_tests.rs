//! One test for each rule of SPEC's world and decisions, on hand-built scenes.

use super::*;
use crate::config::{Config, Mode};
use crate::observation::{ObsScratch, layout_for};
use shm_schemas::{Edge, FLAG_MASK_FALLBACK, ObsBuffer};

fn cfg(depots: u32, clients: u32, fleet: [u32; 3], mode: Mode) -> Config {
    let mut c = Config::default();
    c.world.depots = depots;
    c.world.clients = clients;
    c.world.fleet = fleet;
    c.episode.mode = mode;
    c.episode.horizon = if mode == Mode::OneShot { 100 } else { 400 };
    c.observation.k_d = c.observation.k_d.min(depots);
    c.validate().unwrap();
    c
}

/// A world with chosen node positions, no random arrivals, every vehicle at `starts`.
fn scene(c: Config, nodes: &[(f64, f64)], starts: &[NodeId]) -> World {
    let mut w = World::new(c);
    w.reset(1, 0, 0);
    for (i, &(x, y)) in nodes.iter().enumerate() {
        w.nodes[i] = Pos { x, y };
    }
    for d in &mut w.depots {
        d.lambda = 0.0;
        d.queue.clear();
    }
    for (v, &n) in starts.iter().enumerate() {
        w.vehicles[v].node = n;
    }
    w.nearest_ready.iter_mut().for_each(|r| *r = false);
    w
}

fn push(w: &mut World, depot: NodeId, destination: NodeId, size: u8) -> u32 {
    let l = w.nodes[depot as usize].dist(w.nodes[destination as usize]);
    let id = w.next_request_id;
    w.next_request_id += 1;
    w.stats.requests += 1;
    let payoff = payoff(&w.cfg, l, size);
    w.depots[depot as usize].queue.push_back(Request {
        id,
        depot,
        destination,
        size,
        payoff,
        arrived_at: 0,
    });
    id
}

fn decide(w: &mut World, decisions: &[(VehicleId, Decision)]) {
    let d = w.next_deciders().expect("someone decides").to_vec();
    for (v, _) in decisions {
        assert!(
            d.contains(v),
            "vehicle {v} should decide at t = {}",
            w.time()
        );
    }
    w.apply(decisions).unwrap();
}

#[test]
fn travel_time_rounds_up_to_whole_dt() {
    assert_eq!(travel_time(0.0, 0.7), 0);
    assert_eq!(travel_time(0.7, 0.7), 1);
    assert_eq!(travel_time(0.71, 0.7), 2);
    assert_eq!(travel_time(1.4, 0.7), 2);
    assert_eq!(travel_time(7.0, 0.7), 10);
    assert_eq!(travel_time(7.01, 0.7), 11);
}

#[test]
fn valid_trip_pays_payoff_minus_approach_on_arrival_at_destination() {
    let c = cfg(2, 1, [0, 0, 1], Mode::OnDemand);
    let mut w = scene(c.clone(), &[(0.5, 0.5), (3.5, 4.5), (10.5, 4.5)], &[0]);
    push(&mut w, 1, 2, 2);
    decide(&mut w, &[(0, Decision::Depot(1))]);
    // approach 0->1: dist 5 -> 8 dt; delivery 1->2: dist 7 -> 10 dt.
    let v = &w.vehicles[0];
    assert_eq!(v.available_at, 18);
    assert_eq!(v.node, 2);
    let expected = payoff(&c, 7.0, 2) - 0.2 * 5.0;
    assert!((payoff(&c, 7.0, 2) - (-0.0167 * 49.0 + 7.0 + 4.0)).abs() < 1e-12);
    assert_eq!(w.in_flight(), 1);
    assert_eq!(w.stats.fleet_reward, 0.0, "paid only on arrival");
    let d = w.next_deciders().unwrap().to_vec();
    assert_eq!((w.time(), d), (18, vec![0]));
    assert!((w.stats.fleet_reward - expected).abs() < 1e-12);
    assert!((w.vehicles[0].last_reward - expected).abs() < 1e-12);
    assert_eq!(w.stats.delivered, 1);
    assert_eq!(w.in_flight(), 0);
    assert!((w.stats.reward_by_class[2] - expected).abs() < 1e-12);
}

#[test]
fn no_payload_at_own_depot_pays_zero_and_waits_one_dt() {
    let c = cfg(2, 1, [1, 0, 0], Mode::OnDemand);
    let mut w = scene(c, &[(0.5, 0.5), (3.5, 4.5), (10.5, 4.5)], &[0]);
    decide(&mut w, &[(0, Decision::Depot(0))]);
    let d = w.next_deciders().unwrap().to_vec();
    assert_eq!((w.time(), d), (1, vec![0]));
    assert_eq!(w.stats.fleet_reward, 0.0);
    assert_eq!(w.vehicles[0].node, 0);
    assert_eq!(w.stats.decisions, 1);
}

#[test]
fn no_payload_elsewhere_flies_there_and_pays_the_penalty_on_arrival() {
    let c = cfg(2, 1, [1, 0, 0], Mode::OnDemand);
    let mut w = scene(c, &[(0.5, 0.5), (3.5, 4.5), (10.5, 4.5)], &[0]);
    // A payload too big for the vehicle does not count as suitable.
    push(&mut w, 1, 2, 3);
    decide(&mut w, &[(0, Decision::Depot(1))]);
    assert_eq!(w.stats.fleet_reward, 0.0);
    let d = w.next_deciders().unwrap().to_vec();
    assert_eq!((w.time(), d), (8, vec![0]));
    assert_eq!(w.stats.fleet_reward, -5.0);
    assert_eq!(w.vehicles[0].node, 1);
    assert_eq!(w.depots[1].queue.len(), 1, "the big payload stays queued");
}

#[test]
fn psi_takes_the_first_fitting_request_in_fifo_order() {
    let c = cfg(1, 1, [0, 2, 0], Mode::OnDemand);
    let mut w = scene(c, &[(0.5, 0.5), (5.5, 0.5)], &[0, 0]);
    let big = push(&mut w, 0, 1, 3);
    let small_a = push(&mut w, 0, 1, 1);
    let mid = push(&mut w, 0, 1, 2);
    let small_b = push(&mut w, 0, 1, 1);
    w.next_deciders().unwrap();
    w.apply(&[(0, Decision::Depot(0)), (1, Decision::Depot(0))])
        .unwrap();
    let mut taken: Vec<u32> = w
        .vehicles
        .iter()
        .map(|v| v.pending.unwrap().delivers.unwrap().id)
        .collect();
    taken.sort();
    // Two capacity-2 vehicles skip the size-3 request and take the next two in order.
    assert_eq!(taken, vec![small_a, mid]);
    let left: Vec<u32> = w.depots[0].queue.iter().map(|r| r.id).collect();
    assert_eq!(left, vec![big, small_b]);
}

#[test]
fn same_dt_decisions_apply_in_a_seeded_order() {
    // Two vehicles race for one payload: who wins depends only on the seed.
    let winners: Vec<Vec<VehicleId>> = (0..2)
        .map(|_| {
            (0..40u64)
                .map(|seed| {
                    let c = cfg(1, 1, [1, 1, 0], Mode::OnDemand);
                    let mut w = World::new(c);
                    w.reset(seed, 0, 0);
                    for d in &mut w.depots {
                        d.lambda = 0.0;
                        d.queue.clear();
                    }
                    w.vehicles.iter_mut().for_each(|v| v.node = 0);
                    push(&mut w, 0, 1, 1);
                    w.next_deciders().unwrap();
                    w.apply(&[(1, Decision::Depot(0)), (0, Decision::Depot(0))])
                        .unwrap();
                    w.vehicles
                        .iter()
                        .position(|v| v.pending.unwrap().delivers.is_some())
                        .unwrap() as VehicleId
                })
                .collect()
        })
        .collect();
    assert_eq!(winners[0], winners[1]);
    assert!(
        winners[0].contains(&0) && winners[0].contains(&1),
        "both orders occur: {:?}",
        winners[0]
    );
}

#[test]
fn queue_holds_at_most_p_max_and_counts_the_dropped() {
    let mut c = cfg(1, 1, [1, 0, 0], Mode::OnDemand);
    c.world.p_max = 3;
    let mut w = World::new(c);
    w.reset(5, 0, 0);
    w.depots[0].lambda = 1.0; // 50 expected per draw
    w.arrivals(0);
    assert_eq!(w.depots[0].queue.len(), 3);
    assert_eq!(w.stats.requests, 3);
    assert!(w.stats.dropped > 20, "dropped {}", w.stats.dropped);
    assert_eq!(
        w.stats.drawn_by_size.iter().sum::<u64>(),
        3 + w.stats.dropped
    );
}

#[test]
fn arrivals_come_only_at_epochs_and_not_at_the_horizon() {
    let mut c = cfg(1, 1, [1, 0, 0], Mode::OnDemand);
    c.episode.horizon = 100;
    let w = World::new(c.clone());
    let times: Vec<u32> = (0..=100).filter(|&t| w.is_arrival_time(t)).collect();
    assert_eq!(times, vec![0, 50]);
    c.episode.mode = Mode::OneShot;
    let w = World::new(c);
    assert_eq!((0..=100).filter(|&t| w.is_arrival_time(t)).count(), 1);
}

#[test]
fn destination_is_the_node_whose_distance_is_nearest_to_the_trip_length() {
    let c = cfg(2, 2, [1, 0, 0], Mode::OnDemand);
    let w = scene(c, &[(0.5, 0.5), (4.5, 0.5), (0.5, 10.5), (6.5, 0.5)], &[0]);
    assert_eq!(w.destination(0, 0.0), 1); // distance 4 is nearest to 0
    assert_eq!(w.destination(0, 5.0), 1); // |4-5| = 1 = |6-5|: the lower id
    assert_eq!(w.destination(0, 5.1), 3);
    assert_eq!(w.destination(0, 100.0), 2);
    assert_eq!(
        w.destination(1, 0.0),
        3,
        "the source depot itself is never a destination"
    );
}

#[test]
fn nodes_fill_quadrants_round_robin_on_distinct_cells() {
    let c = cfg(15, 24, [2, 2, 2], Mode::OnDemand);
    let mut w = World::new(c);
    for seed in 0..20 {
        w.reset(seed, 0, 0);
        let mut cells = std::collections::HashSet::new();
        for (i, p) in w.nodes.iter().enumerate() {
            let q = i % 4;
            assert_eq!(p.x >= 12.0, q % 2 == 1, "node {i} at {p:?}");
            assert_eq!(p.y >= 12.0, q >= 2, "node {i} at {p:?}");
            assert!(p.x > 0.0 && p.x < 24.0 && p.y > 0.0 && p.y < 24.0);
            assert!(
                cells.insert((p.x as i64, p.y as i64)),
                "two nodes on one cell"
            );
        }
    }
}

#[test]
fn depot_rates_come_from_the_yield_set_times_the_multiplier() {
    let mut c = cfg(10, 12, [2, 2, 2], Mode::OnDemand);
    c.world.rate_multiplier = 2.0;
    let mut w = World::new(c);
    let mut seen = std::collections::BTreeSet::new();
    for seed in 0..30 {
        w.reset(seed, 0, 0);
        for d in &w.depots {
            seen.insert((d.lambda * 1e6).round() as i64);
            assert!((0.8..=3.2).contains(&d.alpha));
        }
    }
    assert_eq!(
        seen.into_iter().collect::<Vec<_>>(),
        vec![20_000, 50_000, 100_000]
    );
}

#[test]
fn on_demand_vehicle_stops_deciding_after_t_decisions() {
    let mut c = cfg(1, 1, [1, 0, 0], Mode::OnDemand);
    c.episode.max_decisions = 3;
    let mut w = scene(c, &[(0.5, 0.5), (5.5, 0.5)], &[0]);
    let mut n = 0;
    while w.next_deciders().is_some() {
        w.apply(&[(0, Decision::Depot(0))]).unwrap();
        n += 1;
    }
    assert_eq!(n, 3);
    assert_eq!(w.vehicles[0].decisions, 3);
    assert!(w.is_done());
}

#[test]
fn one_shot_ends_when_all_are_delivered_else_at_the_horizon() {
    let c = cfg(1, 1, [1, 0, 0], Mode::OneShot);
    let mut w = scene(c.clone(), &[(0.5, 0.5), (5.5, 0.5)], &[0]);
    push(&mut w, 0, 1, 1);
    decide(&mut w, &[(0, Decision::Depot(0))]);
    assert!(w.next_deciders().is_none());
    assert_eq!(w.stats.end_time, 8); // 5 cells at 0.7 per dt
    assert_eq!(w.stats.delivered, 1);
    // A request nobody can carry keeps the episode going to the horizon,
    // and the vehicle's decisions are not limited by T.
    let mut w = scene(c, &[(0.5, 0.5), (5.5, 0.5)], &[0]);
    push(&mut w, 0, 1, 3);
    let mut n = 0;
    while w.next_deciders().is_some() {
        w.apply(&[(0, Decision::Depot(0))]).unwrap();
        n += 1;
    }
    assert_eq!(n, 100);
    assert_eq!(w.stats.end_time, 100);
}

#[test]
fn a_trip_in_flight_at_the_horizon_earns_nothing() {
    let mut c = cfg(1, 1, [1, 0, 0], Mode::OnDemand);
    c.episode.horizon = 10;
    let mut w = scene(c.clone(), &[(0.5, 0.5), (10.5, 0.5)], &[0]);
    push(&mut w, 0, 1, 1); // 10 cells: 15 dt
    decide(&mut w, &[(0, Decision::Depot(0))]);
    assert!(w.next_deciders().is_none());
    assert_eq!((w.stats.delivered, w.stats.fleet_reward), (0, 0.0));
    assert_eq!(w.in_flight(), 1);
    // One that lands exactly at the horizon is paid.
    c.episode.horizon = 15;
    let mut w = scene(c, &[(0.5, 0.5), (10.5, 0.5)], &[0]);
    push(&mut w, 0, 1, 1);
    decide(&mut w, &[(0, Decision::Depot(0))]);
    assert!(w.next_deciders().is_none());
    assert_eq!(w.stats.delivered, 1);
}

#[test]
fn same_seed_same_episode_different_seed_different_episode() {
    let c = Config::preset("table1-row2").unwrap();
    let run = |seed: u64| {
        let mut w = World::new(c.clone());
        w.reset(seed, 3, 0);
        let mut trace = Vec::new();
        while let Some(d) = w.next_deciders() {
            let d = d.to_vec();
            let t = w.time();
            let acts: Vec<_> = d
                .iter()
                .map(|&v| (v, Decision::Depot(((v + t) % 10) as NodeId)))
                .collect();
            trace.push((t, d));
            w.apply(&acts).unwrap();
        }
        (trace, w.stats.clone(), w.nodes.clone())
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7).1, run(8).1);
}

#[test]
fn unassigned_vehicles_wait_for_the_next_event_without_spending_a_decision() {
    let c = cfg(1, 1, [1, 1, 0], Mode::OnDemand);
    let mut w = scene(c, &[(0.5, 0.5), (5.5, 0.5)], &[0, 0]);
    push(&mut w, 0, 1, 1);
    w.next_deciders().unwrap();
    let r = w.depots[0].queue[0].id;
    w.apply(&[
        (
            0,
            Decision::Take {
                depot: 0,
                request: r,
            },
        ),
        (1, Decision::Wait),
    ])
    .unwrap();
    assert_eq!(w.vehicles[1].decisions, 0);
    let d = w.next_deciders().unwrap().to_vec();
    // The next event is vehicle 0's delivery at t = 8: both are offered then.
    assert_eq!((w.time(), d), (8, vec![0, 1]));
}

#[test]
fn impossible_decisions_are_refused() {
    let c = cfg(1, 1, [1, 0, 0], Mode::OnDemand);
    let mut w = scene(c, &[(0.5, 0.5), (5.5, 0.5)], &[0]);
    let big = push(&mut w, 0, 1, 3);
    w.next_deciders().unwrap();
    assert!(matches!(
        w.apply(&[(3, Decision::Depot(0))]),
        Err(DecisionError::NotDeciding(3))
    ));
    assert!(matches!(
        w.apply(&[(0, Decision::Depot(4))]),
        Err(DecisionError::NoSuchDepot { .. })
    ));
    assert!(matches!(
        w.apply(&[(
            0,
            Decision::Take {
                depot: 0,
                request: big
            }
        )]),
        Err(DecisionError::OverCapacity { .. })
    ));
    assert!(matches!(
        w.apply(&[(0, Decision::Depot(0)), (0, Decision::Depot(0))]),
        Err(DecisionError::Duplicate(0))
    ));
    assert_eq!(w.stats.decisions, 0, "a refused batch changes nothing");
}

// --- the observation (Algorithm 1) and the rebalancing mask -------------

fn observe(w: &mut World, v: VehicleId) -> ObsBuffer {
    let mut b = ObsBuffer::new(layout_for(w.config()));
    let mut s = ObsScratch::default();
    let mut wr = b.writer();
    w.observe(v, &mut wr, &mut s);
    b
}

#[test]
fn hig_nodes_and_the_five_relations() {
    let mut c = cfg(4, 1, [1, 1, 2], Mode::OnDemand);
    c.observation.k_v = 3;
    c.observation.k_d = 2;
    // Depots 0..3, client 4; vehicles 0,1 at depot 0, 2 at depot 1, 3 far away at depot 3.
    let nodes = [
        (0.5, 0.5),
        (2.5, 0.5),
        (20.5, 0.5),
        (20.5, 20.5),
        (10.5, 10.5),
    ];
    let mut w = scene(c, &nodes, &[0, 0, 1, 3]);
    push(&mut w, 0, 4, 1);
    push(&mut w, 0, 4, 3);
    push(&mut w, 1, 4, 2);
    push(&mut w, 2, 4, 1); // not in view of vehicle 0
    w.next_deciders().unwrap();
    let b = observe(&mut w, 1);
    let r = b.reader().unwrap();
    let h = r.header();
    assert_eq!((h.vehicle, h.decision, h.time), (1, 0, 0));
    // V_v: ego first, then nearest others by (distance, id).
    assert_eq!(r.vehicle_ids(), &[1, 0, 2]);
    assert_eq!(r.depot_features().len(), 4, "every depot is a node");
    assert_eq!(r.depot_in_view(), &[1, 1, 0, 0]);
    // P_v: requests of D_v (nearest depot first, FIFO within).
    assert_eq!(r.payload_ids(), &[0, 1, 2]);
    let nv = 3u16;
    let all_pairs: Vec<Edge> = (0..nv)
        .flat_map(|i| (0..nv).map(move |j| Edge { src: i, dst: j }))
        .collect();
    assert_eq!(r.communicates(), &all_pairs[..]);
    let visits: Vec<Edge> = (0..nv)
        .flat_map(|i| (0..4).map(move |d| Edge { src: i, dst: d }))
        .collect();
    assert_eq!(r.visits(), &visits[..]);
    assert_eq!(
        r.has(),
        &[
            Edge { src: 0, dst: 0 },
            Edge { src: 1, dst: 0 },
            Edge { src: 2, dst: 1 }
        ]
    );
    assert_eq!(r.depends(), &[0, 1, 2].map(|p| Edge { src: p, dst: p }));
    // assigned_to p -> v when Cap(p) <= Cap(v); V_v = [v1 cap 2, v0 cap 1, v2 cap 3].
    let expect =
        [(0, 0), (0, 1), (0, 2), (1, 2), (2, 0), (2, 2)].map(|(p, v)| Edge { src: p, dst: v });
    assert_eq!(r.assigned_to(), &expect);
    // Features, normalised as protocol.md says.
    let f = r.payload_features()[2];
    let l = 8.0f64.hypot(10.0);
    assert!((f[0] - (payoff(w.config(), l, 2) / 20.0) as f32).abs() < 1e-6);
    assert_eq!([f[1], f[2], f[3]], [10.5 / 24.0, 10.5 / 24.0, 2.0 / 3.0]);
    assert_eq!(
        r.vehicle_features()[0],
        [0.5 / 24.0, 0.5 / 24.0, 0.5 / 24.0, 0.5 / 24.0, 2.0 / 3.0]
    );
    // Mask: in view with a carriable payload (depots 0, 1), out of view never masked.
    assert_eq!(r.action_mask(), &[1, 1, 1, 1]);
    // Vehicle 0 (capacity 1) cannot carry depot 1's size-2 payload: masked.
    let b = observe(&mut w, 0);
    assert_eq!(b.reader().unwrap().action_mask(), &[1, 0, 1, 1]);
}

#[test]
fn vehicles_in_flight_show_their_current_leg() {
    let c = cfg(2, 1, [1, 1, 0], Mode::OnDemand);
    let mut w = scene(c, &[(0.5, 0.5), (7.5, 0.5), (7.5, 14.5)], &[0, 1]);
    push(&mut w, 1, 2, 1);
    w.next_deciders().unwrap();
    // Vehicle 1 takes the payload at its own depot; vehicle 0 waits at its depot.
    w.apply(&[(1, Decision::Depot(1)), (0, Decision::Depot(0))])
        .unwrap();
    w.next_deciders().unwrap(); // t = 1: vehicle 0 decides again
    let b = observe(&mut w, 0);
    let r = b.reader().unwrap();
    assert_eq!(r.vehicle_ids(), &[0, 1]);
    let g = 24.0;
    assert_eq!(
        r.vehicle_features()[1],
        [7.5 / g, 0.5 / g, 7.5 / g, 14.5 / g, 2.0 / 3.0]
    );
    assert_eq!(
        w.positions()[1],
        Pos {
            x: 7.5,
            y: 0.5 + 0.7
        }
    );
}

#[test]
fn all_masked_means_none_masked() {
    let mut c = cfg(2, 1, [1, 0, 0], Mode::OnDemand);
    c.observation.k_d = 2;
    let mut w = scene(c.clone(), &[(0.5, 0.5), (4.5, 0.5), (9.5, 9.5)], &[0]);
    push(&mut w, 1, 2, 3);
    w.next_deciders().unwrap();
    let b = observe(&mut w, 0);
    let r = b.reader().unwrap();
    assert_eq!(r.action_mask(), &[1, 1]);
    assert_eq!(r.header().flags & FLAG_MASK_FALLBACK, FLAG_MASK_FALLBACK);
    // With one depot out of view, the in-view empty one is masked, the other is not.
    c.observation.k_d = 1;
    let mut w = scene(c, &[(0.5, 0.5), (4.5, 0.5), (9.5, 9.5)], &[0]);
    w.next_deciders().unwrap();
    let b = observe(&mut w, 0);
    let r = b.reader().unwrap();
    assert_eq!(r.action_mask(), &[0, 1]);
    assert_eq!(r.header().flags, 0);
}

#[test]
fn the_previous_reward_comes_with_the_next_observation() {
    let c = cfg(2, 1, [1, 0, 0], Mode::OnDemand);
    let mut w = scene(c, &[(0.5, 0.5), (4.5, 0.5), (9.5, 9.5)], &[0]);
    decide(&mut w, &[(0, Decision::Depot(1))]);
    w.next_deciders().unwrap();
    let b = observe(&mut w, 0);
    let h = *b.reader().unwrap().header();
    assert_eq!((h.prev_reward, h.decision, h.time), (-5.0, 1, 6));
}

#[test]
fn a_restored_snapshot_plays_on_as_the_world_it_was_taken_from() {
    let c = Config::preset("table1-row2").unwrap();
    let acts = |d: &[VehicleId], t: u32| -> Vec<(VehicleId, Decision)> {
        d.iter()
            .map(|&v| (v, Decision::Depot(((v * 7 + t) % 10) as NodeId)))
            .collect()
    };
    // Plays on to the end, recording every observation and the stats.
    let finish = |w: &mut World| {
        let mut trace = Vec::new();
        while let Some(d) = w.next_deciders() {
            let d = d.to_vec();
            let t = w.time();
            for &v in &d {
                trace.push(observe(w, v).bytes().to_vec());
            }
            w.apply(&acts(&d, t)).unwrap();
        }
        (trace, w.stats.clone())
    };
    let mut w = World::new(c.clone());
    w.reset(5, 2, 1);
    for _ in 0..40 {
        let d = w.next_deciders().unwrap().to_vec();
        let t = w.time();
        w.apply(&acts(&d, t)).unwrap();
    }
    // Taken at an active timestep, its deciders known, as a training window ends.
    w.next_deciders().unwrap();
    let text = serde_json::to_string(&w.snapshot()).unwrap();
    let snap: WorldSnapshot = serde_json::from_str(&text).unwrap();
    assert_eq!(snap, w.snapshot(), "JSON keeps every bit");
    let mut restored = World::restore(c.clone(), snap.clone()).unwrap();
    assert_eq!(restored.deciders(), w.deciders());
    assert_eq!(finish(&mut restored), finish(&mut w));

    let mut small = c.clone();
    small.world.depots -= 1;
    let err = World::restore(small, snap).err().unwrap();
    assert!(
        matches!(
            err,
            RestoreError::Sizes {
                what: "depots" | "nodes",
                ..
            }
        ),
        "{err}"
    );
}

/// Plays `w` on with a fixed rule for at most `steps` active timesteps.
fn play_on(w: &mut World, steps: usize) {
    for _ in 0..steps {
        let Some(d) = w.next_deciders() else { return };
        let (d, t) = (d.to_vec(), w.time());
        let n = w.depots().len() as u32;
        let acts: Vec<_> = d
            .iter()
            .map(|&v| (v, Decision::Depot(((v * 7 + t) % n) as NodeId)))
            .collect();
        w.apply(&acts).unwrap();
    }
}

/// Every kind of decision a run can make, by turns: a POSG depot, a
/// planner's take of a queued request, a planner's wait, and none at all
/// (the decider waits for the next event).
fn mixed_decisions(w: &World) -> Vec<(VehicleId, Decision)> {
    let t = w.time();
    let n = w.depots().len() as u32;
    let mut taken = Vec::new();
    let mut out = Vec::new();
    for &v in w.deciders() {
        let cap = w.vehicles()[v as usize].capacity;
        match (v + t) % 4 {
            0 => out.push((v, Decision::Depot(((v * 7 + t) % n) as NodeId))),
            1 => {
                let fits = w.depots().iter().enumerate().find_map(|(d, dep)| {
                    dep.queue
                        .iter()
                        .find(|r| r.size <= cap && !taken.contains(&r.id))
                        .map(|r| (d as NodeId, r.id))
                });
                match fits {
                    Some((depot, request)) => {
                        taken.push(request);
                        out.push((v, Decision::Take { depot, request }));
                    }
                    None => out.push((v, Decision::Depot((v % n) as NodeId))),
                }
            }
            2 => out.push((v, Decision::Wait)),
            _ => {}
        }
    }
    out
}

#[test]
fn every_state_of_play_keeps_the_invariants_a_restore_checks() {
    // And a world whose vehicles reach T decisions well before the horizon.
    let mut few = Config::preset("table1-row2").unwrap();
    few.episode.max_decisions = 3;
    let worlds = ["train-oneshot", "table1-row2", "table1-row6"]
        .map(|p| (p, Config::preset(p).unwrap()))
        .into_iter()
        .chain([("table1-row2, T = 3", few)]);
    for (name, c) in worlds {
        let mut w = World::new(c.clone());
        w.check_state().unwrap();
        for episode in 0..4 {
            w.reset(11, episode, 0);
            while w.next_deciders().is_some() {
                w.check_state().unwrap_or_else(|e| panic!("{name}: {e}"));
                // Episodes 0 and 2: POSG depots only; 1 and 3: every kind.
                let decisions = if episode % 2 == 0 {
                    let (t, n) = (w.time(), w.depots().len() as u32);
                    w.deciders()
                        .iter()
                        .map(|&v| (v, Decision::Depot(((v * 7 + t) % n) as NodeId)))
                        .collect()
                } else {
                    mixed_decisions(&w)
                };
                w.apply(&decisions).unwrap();
                w.check_state().unwrap_or_else(|e| panic!("{name}: {e}"));
            }
            w.check_state().unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
}

/// Every numeric or boolean leaf of a real mid-episode state, changed to
/// each of a few values and sealed as a valid file would be: the restore
/// refuses it, or the world it gives plays on without a panic and its
/// books still balance. A change to a count the books tie (the stats but
/// empty decisions, requests in flight, the next request id) is always
/// refused.
#[test]
fn a_crafted_state_is_refused_or_plays_on_with_balanced_books() {
    use serde_json::Value;
    fn leaves(v: &Value, path: String, out: &mut Vec<String>) {
        match v {
            Value::Number(_) | Value::Bool(_) => out.push(path),
            Value::Array(a) => (0..a.len()).for_each(|i| leaves(&a[i], format!("{path}/{i}"), out)),
            Value::Object(o) => o
                .iter()
                .for_each(|(k, x)| leaves(x, format!("{path}/{k}"), out)),
            _ => {}
        }
    }
    let (mut refused, mut played) = (0, 0);
    for (preset, steps) in [("table1-row2", 40), ("train-oneshot", 6)] {
        let c = Config::preset(preset).unwrap();
        let mut w = World::new(c.clone());
        w.reset(5, 2, 1);
        play_on(&mut w, steps);
        w.next_deciders().unwrap();
        let good = serde_json::to_value(w.snapshot()).unwrap();
        let mut paths = Vec::new();
        leaves(&good, String::new(), &mut paths);
        for path in &paths {
            let x = &good.pointer(path).unwrap();
            let tries: Vec<Value> = match x {
                Value::Bool(b) => vec![Value::Bool(!b)],
                _ => {
                    let f = x.as_f64().unwrap();
                    [f + 1.0, f - 1.0, 0.0, 4294967295.0, 1e300, f * 2.0 + 0.5]
                        .into_iter()
                        .filter(|&y| y != f)
                        .map(|y| {
                            if y.fract() == 0.0 && (0.0..1e19).contains(&y) {
                                Value::from(y as u64)
                            } else {
                                Value::from(y)
                            }
                        })
                        .collect()
                }
            };
            let tied = (path.starts_with("/stats") && !path.contains("empty_decisions"))
                || path == "/in_flight"
                || path == "/next_request_id";
            for y in tries {
                let mut bad = good.clone();
                *bad.pointer_mut(path).unwrap() = y.clone();
                let Ok(snap) = serde_json::from_value::<WorldSnapshot>(bad) else {
                    refused += 1;
                    continue;
                };
                match World::restore(c.clone(), snap) {
                    Err(e) => {
                        assert!(
                            matches!(e, RestoreError::NotAState(_) | RestoreError::UnknownIndex),
                            "{e}"
                        );
                        refused += 1;
                    }
                    Ok(mut r) => {
                        assert!(!tied, "{preset} {path} = {y}: taken");
                        let outcome =
                            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                                play_on(&mut r, 400);
                                r.check_state()
                            }));
                        match outcome {
                            Ok(Ok(())) => played += 1,
                            Ok(Err(e)) => panic!("{preset} {path} = {y}: books after play: {e}"),
                            Err(_) => panic!("{preset} {path} = {y}: play panicked"),
                        }
                    }
                }
            }
        }
    }
    eprintln!("crafted states: {refused} refused, {played} taken and played on");
    assert!(
        refused > 1000 && played > 100,
        "{refused} refused, {played} played"
    );
}
