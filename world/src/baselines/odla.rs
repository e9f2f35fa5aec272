//! ODLA: at every active timestep, every available vehicle against every
//! queued request of every depot, cost -(Payoff(p) - q4 |x_v - x_d|),
//! forbidden where Cap(p) > Cap(v), solved as one rectangular linear
//! assignment. It sees the full state: the social-optimum reference, not a
//! POSG policy. Vehicles it leaves unassigned wait and spend no decision.

use super::assignment;
use crate::world::{Decision, NodeId, VehicleId, World};

#[derive(Default)]
pub struct Odla {
    cost: Vec<f64>,
    requests: Vec<(NodeId, u32)>,
}

impl Odla {
    pub fn plan(&mut self, world: &World, out: &mut Vec<(VehicleId, Decision)>) {
        out.clear();
        self.requests.clear();
        for (d, depot) in world.depots().iter().enumerate() {
            self.requests
                .extend(depot.queue.iter().map(|r| (d as NodeId, r.id)));
        }
        let deciders = world.deciders();
        let cols = self.requests.len();
        self.cost.clear();
        for &v in deciders {
            let cap = world.vehicles()[v as usize].capacity;
            for depot in world.depots() {
                for r in &depot.queue {
                    self.cost.push(if r.size > cap {
                        f64::INFINITY
                    } else {
                        -world.assignment_reward(v as usize, r)
                    });
                }
            }
        }
        let assigned = assignment::solve(deciders.len(), cols, &self.cost);
        for (i, &v) in deciders.iter().enumerate() {
            out.push((
                v,
                match assigned[i] {
                    Some(c) => {
                        let (depot, request) = self.requests[c];
                        Decision::Take { depot, request }
                    }
                    None => Decision::Wait,
                },
            ));
        }
    }
}
