//! Builds a deciding vehicle's heterogeneous interaction graph (HIG,
//! Algorithm 1) straight into an observation block of `shm-schemas`.

use crate::config::Config;
use crate::world::{NodeId, VehicleId, World};
use shm_schemas::{Edge, FLAG_MASK_FALLBACK, ObsCapacity, ObsLayout, ObsWriter, norm};

/// Capacities that fit every observation of worlds built from `cfg`.
pub fn capacity_for(cfg: &Config) -> ObsCapacity {
    let k_v = cfg.observation.k_v.min(cfg.n_vehicles());
    let k_d = cfg.observation.k_d.min(cfg.world.depots);
    ObsCapacity {
        vehicles: k_v as u16,
        depots: cfg.world.depots as u16,
        payloads: (k_d * cfg.world.p_max) as u16,
    }
}

pub fn layout_for(cfg: &Config) -> ObsLayout {
    ObsLayout::new(capacity_for(cfg))
}

/// Reusable scratch space for choosing V_v.
#[derive(Default)]
pub struct ObsScratch {
    others: Vec<(f64, VehicleId)>,
    in_view: Vec<VehicleId>,
    visible_depots: Vec<NodeId>,
}

impl World {
    /// Writes vehicle `v`'s observation at the current active timestep.
    /// `v` must be one of `deciders()`.
    pub fn observe(&mut self, v: VehicleId, writer: &mut ObsWriter<'_>, scratch: &mut ObsScratch) {
        let k_v = (self.config().observation.k_v as usize).min(self.vehicles().len());
        let k_d = (self.config().observation.k_d as usize).min(self.depots().len());
        let g = self.config().world.grid_size as f32;
        let ego = v as usize;
        let ego_node = self.vehicles()[ego].node;
        // D_v: the k_d depots nearest to the ego vehicle (it is at a node).
        scratch.visible_depots.clear();
        let nearest = self.depots_by_distance(ego_node);
        scratch.visible_depots.extend_from_slice(&nearest[..k_d]);

        // V_v: the ego vehicle first, then the k_v - 1 nearest others (ties by id).
        let positions = self.positions();
        let here = positions[ego];
        scratch.others.clear();
        for (i, p) in positions.iter().enumerate() {
            if i != ego {
                scratch.others.push((here.dist2(*p), i as VehicleId));
            }
        }
        let take = k_v - 1;
        let by =
            |a: &(f64, VehicleId), b: &(f64, VehicleId)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        if take > 0 && take < scratch.others.len() {
            scratch.others.select_nth_unstable_by(take - 1, by);
        }
        scratch.others.truncate(take);
        scratch.others.sort_unstable_by(by);
        scratch.in_view.clear();
        scratch.in_view.push(v);
        scratch
            .in_view
            .extend(scratch.others.iter().map(|&(_, i)| i));

        let vehicles = self.vehicles();
        let depots = self.depots();
        let nodes = self.nodes();
        let layout = *writer.layout();
        let need = capacity_for(self.config());
        assert!(
            layout.capacity.vehicles >= need.vehicles
                && layout.capacity.depots >= need.depots
                && layout.capacity.payloads >= need.payloads,
            "observation block {:?} is smaller than this world needs ({need:?})",
            layout.capacity
        );
        let (h, s) = writer.sections();
        let nv = scratch.in_view.len();
        let nd = depots.len();

        for (i, &u) in scratch.in_view.iter().enumerate() {
            let (a, b) = self.leg_ends(u as usize);
            s.vehicle_features[i] = [
                a.x as f32 / g,
                a.y as f32 / g,
                b.x as f32 / g,
                b.y as f32 / g,
                vehicles[u as usize].capacity as f32 / norm::CAPACITY,
            ];
            s.vehicle_ids[i] = u;
        }
        for (d, depot) in depots.iter().enumerate() {
            let p = nodes[d];
            s.depot_features[d] = [
                p.x as f32 / g,
                p.y as f32 / g,
                depot.lambda as f32 / norm::RATE,
                depot.alpha as f32 / norm::ALPHA,
            ];
            s.depot_in_view[d] = 0;
            s.action_mask[d] = 1;
        }

        // P_v and the rebalancing mask.
        let ego_cap = vehicles[ego].capacity;
        let mut np = 0usize;
        let mut n_assigned = 0usize;
        let mut any_unmasked = false;
        for &d in &scratch.visible_depots {
            let di = d as usize;
            s.depot_in_view[di] = 1;
            let mut carriable = false;
            for r in &depots[di].queue {
                let dest = nodes[r.destination as usize];
                s.payload_features[np] = [
                    r.payoff as f32 / norm::PAYOFF,
                    dest.x as f32 / g,
                    dest.y as f32 / g,
                    r.size as f32 / norm::CAPACITY,
                ];
                s.payload_ids[np] = r.id;
                s.has[np] = Edge {
                    src: np as u16,
                    dst: d,
                };
                s.depends[np] = Edge {
                    src: np as u16,
                    dst: np as u16,
                };
                for (i, &u) in scratch.in_view.iter().enumerate() {
                    if r.size <= vehicles[u as usize].capacity {
                        s.assigned_to[n_assigned] = Edge {
                            src: np as u16,
                            dst: i as u16,
                        };
                        n_assigned += 1;
                    }
                }
                carriable |= r.size <= ego_cap;
                np += 1;
            }
            s.action_mask[di] = carriable as u8;
            any_unmasked |= carriable;
        }
        let mut flags = 0;
        if !any_unmasked && scratch.visible_depots.len() == nd {
            // Every depot would be masked: none is.
            s.action_mask.iter_mut().for_each(|m| *m = 1);
            flags |= FLAG_MASK_FALLBACK;
        }

        // communicates: all ordered pairs of V_v, self loops included;
        // visits: every vehicle of V_v to every depot of D.
        all_pairs(s.communicates, nv, nv);
        all_pairs(s.visits, nv, nd);

        let veh = &vehicles[ego];
        ObsWriter::stamp_header(h, &layout);
        h.episode = self.episode();
        h.world = self.world_slot();
        h.vehicle = v;
        h.decision = veh.decisions;
        h.time = self.time();
        h.flags = flags;
        h.n_vehicles = nv as u16;
        h.n_depots = nd as u16;
        h.n_payloads = np as u16;
        h.n_visible_depots = scratch.visible_depots.len() as u16;
        h.n_communicates = (nv * nv) as u32;
        h.n_visits = (nv * nd) as u32;
        h.n_has = np as u32;
        h.n_assigned_to = n_assigned as u32;
        h.n_depends = np as u32;
        h.prev_reward = veh.last_reward as f32;
    }
}

/// Writes every (src, dst) of `0..n_src x 0..n_dst`, src-major.
fn all_pairs(out: &mut [Edge], n_src: usize, n_dst: usize) {
    for (e, slot) in out[..n_src * n_dst].iter_mut().enumerate() {
        *slot = Edge {
            src: (e / n_dst) as u16,
            dst: (e % n_dst) as u16,
        };
    }
}
