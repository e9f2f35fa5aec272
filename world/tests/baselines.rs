//! The reference policies on real episodes.

use shm_schemas::ObsBuffer;
use world::baselines::{Greedy, RandomPolicy};
use world::observation::{ObsScratch, layout_for};
use world::policy::decision_key;
use world::world::{Decision, World};
use world::{Config, Policy, evaluate};

/// Every observation of a few greedy-played episodes, with its checks.
fn for_each_observation(preset: &str, mut f: impl FnMut(&shm_schemas::ObsReader<'_>, &World)) {
    let cfg = Config::preset(preset).unwrap();
    let mut w = World::new(cfg.clone());
    let mut buf = ObsBuffer::new(layout_for(&cfg));
    let mut scratch = ObsScratch::default();
    let mut greedy = Greedy;
    for episode in 0..5 {
        w.reset(3, episode, 0);
        while let Some(d) = w.next_deciders() {
            let d = d.to_vec();
            let mut acts = Vec::new();
            for &v in &d {
                let mut wr = buf.writer();
                w.observe(v, &mut wr, &mut scratch);
                let r = buf.reader().expect("world blocks pass full validation");
                f(&r, &w);
                acts.push((v, Decision::Depot(greedy.act(&r, 0).depot)));
            }
            w.apply(&acts).unwrap();
        }
    }
}

#[test]
fn random_chooses_uniformly_among_unmasked_depots_only() {
    let mut random = RandomPolicy;
    let mut n = 0;
    for_each_observation("table1-row2", |r, _| {
        let mask = r.action_mask();
        let open = mask.iter().filter(|&&m| m == 1).count();
        let mut hits = vec![0u32; mask.len()];
        for k in 0..200u32 {
            let c = random.act(r, decision_key(1, 2, 3, k));
            assert_eq!(mask[c.depot as usize], 1, "a masked depot was chosen");
            assert!((c.log_prob - -(open as f32).ln()).abs() < 1e-6);
            hits[c.depot as usize] += 1;
        }
        for (d, &m) in mask.iter().enumerate() {
            if m == 1 {
                assert!(hits[d] > 0, "depot {d} never drawn among {open}");
            }
        }
        n += 1;
    });
    assert!(n > 100);
}

#[test]
fn greedy_takes_the_nearest_in_view_depot_it_can_serve() {
    let mut greedy = Greedy;
    for_each_observation("table1-row4", |r, w| {
        let v = r.header().vehicle as usize;
        let veh = &w.vehicles()[v];
        let here = w.nodes()[veh.node as usize];
        let choice = greedy.act(r, 0).depot as usize;
        let in_view = r.depot_in_view();
        let servable: Vec<usize> = (0..w.depots().len())
            .filter(|&d| {
                in_view[d] == 1 && w.depots()[d].queue.iter().any(|p| p.size <= veh.capacity)
            })
            .collect();
        let dist = |d: usize| here.dist(w.nodes()[d]);
        if servable.is_empty() {
            assert_eq!(
                in_view[choice], 0,
                "explores out of view when nothing in view fits"
            );
        } else {
            assert!(servable.contains(&choice));
            let best = servable
                .iter()
                .map(|&d| dist(d))
                .fold(f64::INFINITY, f64::min);
            assert!((dist(choice) - best).abs() < 1e-4);
        }
    });
}

#[test]
fn odla_outearns_the_posg_baselines() {
    let cfg = Config::preset("table1-row2").unwrap();
    let reward = |p: &str| evaluate(&cfg, p, 10, 11, |_| {}).unwrap().fleet_reward.mean;
    let (odla, greedy, random) = (reward("odla"), reward("greedy"), reward("random"));
    assert!(
        odla > greedy && greedy > random,
        "odla {odla}, greedy {greedy}, random {random}"
    );
}
