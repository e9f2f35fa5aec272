//! Greedy: the nearest depot in view with a payload the vehicle can carry,
//! else the nearest depot out of view (exploring), else the nearest depot.
//! Distances are compared squared, in f64 on the observation's f32
//! normalised coordinates (each widened first), ties by depot id: any
//! language with IEEE doubles makes exactly the same choices.

use crate::policy::{ActionChoice, Policy};
use shm_schemas::{ObsReader, norm};

#[derive(Default)]
pub struct Greedy;

/// Capacity or size back from its normalised feature.
pub fn class_of(feature: f32) -> u8 {
    (feature * norm::CAPACITY).round() as u8
}

impl Policy for Greedy {
    fn name(&self) -> &'static str {
        super::Baseline::Greedy.name()
    }

    fn act(&mut self, obs: &ObsReader<'_>, _draw: u64) -> ActionChoice {
        let ego = obs.vehicle_features()[0];
        let (x, y) = (ego[2] as f64, ego[3] as f64);
        let cap = class_of(ego[4]);
        let depots = obs.depot_features();
        let in_view = obs.depot_in_view();
        let payloads = obs.payload_features();
        let mut carriable = vec![false; depots.len()];
        for e in obs.has() {
            if class_of(payloads[e.src as usize][3]) <= cap {
                carriable[e.dst as usize] = true;
            }
        }
        let dist2 = |d: usize| {
            let (dx, dy) = (depots[d][0] as f64 - x, depots[d][1] as f64 - y);
            dx * dx + dy * dy
        };
        let nearest = |keep: &dyn Fn(usize) -> bool| {
            (0..depots.len())
                .filter(|&d| keep(d))
                .min_by(|&a, &b| dist2(a).total_cmp(&dist2(b)).then(a.cmp(&b)))
        };
        let depot = nearest(&|d| carriable[d])
            .or_else(|| nearest(&|d| in_view[d] == 0))
            .or_else(|| nearest(&|_| true))
            .expect("a world has at least one depot");
        ActionChoice {
            depot: depot as u16,
            log_prob: 0.0,
            value: 0.0,
        }
    }
}
