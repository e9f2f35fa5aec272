//! The AAM world: depots, clients, the heterogeneous fleet, payload requests,
//! active timesteps and the taxi-fare rewards (SPEC "The world", "A decision").
//!
//! Time advances dt by dt, but the world jumps straight to the next dt at
//! which anything happens (an arrival draw, a vehicle becoming available), so
//! idle dt cost nothing. At each active timestep it yields the vehicles that
//! must decide; their decisions are applied together, in a seeded order.

use crate::config::{Config, Mode};
use crate::keyed::{self, Stream};
use rand::RngExt;
use rand_distr::{Distribution, Normal, Poisson, StandardNormal};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// A point of the service area, in cells.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pos {
    pub x: f64,
    pub y: f64,
}

impl Pos {
    pub fn dist(self, o: Pos) -> f64 {
        // Not hypot: coordinates are small, and hypot's overflow care is slow.
        self.dist2(o).sqrt()
    }
    pub fn dist2(self, o: Pos) -> f64 {
        let (dx, dy) = (self.x - o.x, self.y - o.y);
        dx * dx + dy * dy
    }
    fn lerp(self, o: Pos, f: f64) -> Pos {
        Pos {
            x: self.x + (o.x - self.x) * f,
            y: self.y + (o.y - self.y) * f,
        }
    }
}

/// Index of a node: depots are `0..n_depots`, clients follow.
pub type NodeId = u16;
pub type VehicleId = u32;

/// One payload request.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Request {
    /// Sequential within the episode, in arrival order.
    pub id: u32,
    pub depot: NodeId,
    pub destination: NodeId,
    /// Cap(p), 1..=3.
    pub size: u8,
    /// Payoff(p) = q1 l^2 + q2 l + q3 Cap(p), l the depot-destination distance.
    pub payoff: f64,
    pub arrived_at: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Depot {
    /// Effective Poisson rate per dt (the rate multiplier applied).
    pub lambda: f64,
    /// Expected payload size alpha_d.
    pub alpha: f64,
    /// FIFO queue, at most p_max long.
    pub queue: VecDeque<Request>,
}

/// One straight flight: from, to, departure dt, arrival dt.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Leg {
    pub from: Pos,
    pub to: Pos,
    pub start: u32,
    pub end: u32,
}

/// What a vehicle's last decision will pay, and when.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pending {
    pub reward: f64,
    pub at: u32,
    pub delivers: Option<Request>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Vehicle {
    /// Capacity class Cap(v), 1..=3.
    pub capacity: u8,
    /// The node it is at, or will be at when it is next available.
    pub node: NodeId,
    pub available_at: u32,
    /// Decisions taken this episode.
    pub decisions: u32,
    /// Up to two legs of the current trip (approach, then delivery).
    pub legs: [Leg; 2],
    pub n_legs: u8,
    pub pending: Option<Pending>,
    /// Reward of the previous decision, once realised (sent with the next observation).
    pub last_reward: f64,
    /// Total reward realised this episode.
    pub reward: f64,
    /// Set by `Decision::Wait`: available, but idle until the next event.
    pub waiting: bool,
}

impl Vehicle {
    /// The leg in flight at `t`, if any.
    pub fn leg_at(&self, t: u32) -> Option<&Leg> {
        self.legs[..self.n_legs as usize]
            .iter()
            .find(|l| t >= l.start && t < l.end)
    }
}

/// What a vehicle does at an active timestep.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Decision {
    /// A POSG action: go to this depot; Psi assigns the first suitable request.
    Depot(NodeId),
    /// A centralised planner's assignment of one specific queued request.
    Take { depot: NodeId, request: u32 },
    /// A centralised planner leaves the vehicle unassigned: it spends no
    /// decision and is offered again at the next event.
    Wait,
}

/// Counts of one episode, for the evaluation metrics.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// Requests that entered a queue (SPEC's "payload requests").
    pub requests: u64,
    /// Requests drawn while their queue was full.
    pub dropped: u64,
    /// Entered requests by size 1, 2, 3.
    pub arrivals_by_size: [u64; 3],
    /// Every drawn request (entered or dropped) by size: the policy-free split.
    pub drawn_by_size: [u64; 3],
    pub delivered: u64,
    pub fleet_reward: f64,
    /// Summed reward of the vehicles of capacity class 1, 2, 3.
    pub reward_by_class: [f64; 3],
    pub decisions: u64,
    /// Decisions that found no suitable payload (wait or empty trip).
    pub empty_decisions: u64,
    pub end_time: u32,
}

/// One ended episode as an episode log holds it (a JSON line each): what
/// a host that played part of a run sends back, folded with the rest in
/// episode order ([`crate::ReportBuilder`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeLine {
    pub episode: u64,
    pub stats: EpisodeStats,
}

impl EpisodeStats {
    /// delivered / requests in percent; an episode without requests fulfils all of them.
    pub fn fulfilment_pct(&self) -> f64 {
        if self.requests == 0 {
            100.0
        } else {
            100.0 * self.delivered as f64 / self.requests as f64
        }
    }
}

/// Bad decisions the world refuses (a planner or agent asked for the impossible).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecisionError {
    #[error("vehicle {0} is not deciding at this timestep")]
    NotDeciding(VehicleId),
    #[error("depot {depot} does not exist (the world has {n_depots})")]
    NoSuchDepot { depot: u32, n_depots: u32 },
    #[error("request {request} is not queued at depot {depot}")]
    NoSuchRequest { depot: u32, request: u32 },
    #[error("request {request} of size {size} exceeds vehicle {vehicle}'s capacity {capacity}")]
    OverCapacity {
        vehicle: VehicleId,
        request: u32,
        size: u8,
        capacity: u8,
    },
    #[error("vehicle {0} got two decisions at one timestep")]
    Duplicate(VehicleId),
}

/// Payoff(p) for a trip of length `l` carrying a payload of `size`.
pub fn payoff(cfg: &Config, l: f64, size: u8) -> f64 {
    let r = &cfg.reward;
    r.q1 * l * l + r.q2 * l + r.q3 * size as f64
}

/// Whole dt needed to fly `dist` cells (rounded up; a hair of slack absorbs
/// floating error on exact multiples of the speed).
pub fn travel_time(dist: f64, speed: f64) -> u32 {
    (dist / speed - 1e-9).ceil().max(0.0) as u32
}

/// The probability of each class of expected payload size; with a size noise
/// of 0.1 around alpha_d = class +- 0.2 this gives the paper's arrival split.
pub const ALPHA_CLASS_WEIGHTS: [f64; 3] = [0.498, 0.356, 0.146];
pub const ALPHA_SPREAD: f64 = 0.2;

/// Everything of a [`World`] that an episode changes: what
/// Why a snapshot cannot be restored.
#[derive(Debug, thiserror::Error)]
pub enum RestoreError {
    #[error("the snapshot holds {got} {what}, the world's config {want}")]
    Sizes {
        what: &'static str,
        got: usize,
        want: usize,
    },
    #[error("the snapshot names a vehicle or node the world does not have")]
    UnknownIndex,
    #[error("the snapshot is not a state of play: {0}")]
    NotAState(#[source] StateError),
}

/// An invariant of play a state breaks ([`World::check_state`]), in words.
#[derive(Debug, thiserror::Error)]
#[error("{why}")]
pub struct StateError {
    pub why: String,
}

/// [`World::snapshot`] takes and [`World::restore`] puts back (the caches
/// are rebuilt from it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldSnapshot {
    pub episode: u64,
    pub episode_seed: u64,
    pub world_slot: u32,
    pub nodes: Vec<Pos>,
    pub depots: Vec<Depot>,
    pub vehicles: Vec<Vehicle>,
    pub t: u32,
    pub events_done_at: Option<u32>,
    pub done: bool,
    pub next_request_id: u32,
    pub in_flight: u64,
    pub stats: EpisodeStats,
    pub deciders: Vec<VehicleId>,
    pub positions: Vec<Pos>,
}

pub struct World {
    cfg: Config,
    episode: u64,
    episode_seed: u64,
    world_slot: u32,
    nodes: Vec<Pos>,
    depots: Vec<Depot>,
    vehicles: Vec<Vehicle>,
    t: u32,
    events_done_at: Option<u32>,
    done: bool,
    next_request_id: u32,
    in_flight: u64,
    stats: EpisodeStats,
    deciders: Vec<VehicleId>,
    /// Vehicle positions at the current active timestep.
    positions: Vec<Pos>,
    /// Per node, the depots sorted by (distance, id); filled lazily.
    nearest_depots: Vec<NodeId>,
    nearest_ready: Vec<bool>,
    order_scratch: Vec<(VehicleId, Decision)>,
    seen_scratch: Vec<bool>,
}

impl World {
    /// A world for `cfg` (already validated), ready for `reset`.
    pub fn new(cfg: Config) -> World {
        let n_vehicles = cfg.n_vehicles() as usize;
        let n_depots = cfg.world.depots as usize;
        let n_nodes = n_depots + cfg.world.clients as usize;
        let mut vehicles = Vec::with_capacity(n_vehicles);
        for (class, &count) in cfg.world.fleet.iter().enumerate() {
            for _ in 0..count {
                vehicles.push(Vehicle {
                    capacity: class as u8 + 1,
                    node: 0,
                    available_at: 0,
                    decisions: 0,
                    legs: [Leg::default(); 2],
                    n_legs: 0,
                    pending: None,
                    last_reward: 0.0,
                    reward: 0.0,
                    waiting: false,
                });
            }
        }
        let p_max = cfg.world.p_max as usize;
        World {
            episode: 0,
            episode_seed: 0,
            world_slot: 0,
            nodes: vec![Pos::default(); n_nodes],
            depots: (0..n_depots)
                .map(|_| Depot {
                    lambda: 0.0,
                    alpha: 1.0,
                    queue: VecDeque::with_capacity(p_max),
                })
                .collect(),
            vehicles,
            t: 0,
            events_done_at: None,
            done: true,
            next_request_id: 0,
            in_flight: 0,
            stats: EpisodeStats::default(),
            deciders: Vec::with_capacity(n_vehicles),
            positions: vec![Pos::default(); n_vehicles],
            nearest_depots: vec![0; n_nodes * n_depots],
            nearest_ready: vec![false; n_nodes],
            order_scratch: Vec::with_capacity(n_vehicles),
            seen_scratch: vec![false; n_vehicles],
            cfg,
        }
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }
    pub fn time(&self) -> u32 {
        self.t
    }
    pub fn episode(&self) -> u64 {
        self.episode
    }
    pub fn episode_seed(&self) -> u64 {
        self.episode_seed
    }
    pub fn world_slot(&self) -> u32 {
        self.world_slot
    }
    pub fn nodes(&self) -> &[Pos] {
        &self.nodes
    }
    pub fn depots(&self) -> &[Depot] {
        &self.depots
    }
    pub fn vehicles(&self) -> &[Vehicle] {
        &self.vehicles
    }
    pub fn stats(&self) -> &EpisodeStats {
        &self.stats
    }
    pub fn is_done(&self) -> bool {
        self.done
    }
    /// Requests waiting in queues now.
    pub fn queued(&self) -> u64 {
        self.depots.iter().map(|d| d.queue.len() as u64).sum()
    }
    /// Requests assigned to a vehicle and not yet delivered.
    pub fn in_flight(&self) -> u64 {
        self.in_flight
    }
    /// Positions of every vehicle at the current active timestep.
    pub fn positions(&self) -> &[Pos] {
        &self.positions
    }

    /// The whole state of the episode in play, for a training checkpoint.
    pub fn snapshot(&self) -> WorldSnapshot {
        WorldSnapshot {
            episode: self.episode,
            episode_seed: self.episode_seed,
            world_slot: self.world_slot,
            nodes: self.nodes.clone(),
            depots: self.depots.clone(),
            vehicles: self.vehicles.clone(),
            t: self.t,
            events_done_at: self.events_done_at,
            done: self.done,
            next_request_id: self.next_request_id,
            in_flight: self.in_flight,
            stats: self.stats.clone(),
            deciders: self.deciders.clone(),
            positions: self.positions.clone(),
        }
    }

    /// A world for `cfg` in the state `snap` was taken in; it plays on
    /// exactly as the world it was taken from would have. Refused when the
    /// snapshot's sizes are not `cfg`'s.
    pub fn restore(cfg: Config, snap: WorldSnapshot) -> Result<World, RestoreError> {
        let mut w = World::new(cfg);
        let sizes = |what: &'static str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(RestoreError::Sizes { what, got, want })
            }
        };
        sizes("nodes", snap.nodes.len(), w.nodes.len())?;
        sizes("depots", snap.depots.len(), w.depots.len())?;
        sizes("vehicles", snap.vehicles.len(), w.vehicles.len())?;
        sizes("positions", snap.positions.len(), w.positions.len())?;
        let (n_nodes, n_vehicles) = (w.nodes.len(), w.vehicles.len());
        if snap.deciders.iter().any(|&v| v as usize >= n_vehicles)
            || snap.vehicles.iter().any(|v| v.node as usize >= n_nodes)
        {
            return Err(RestoreError::UnknownIndex);
        }
        w.episode = snap.episode;
        w.episode_seed = snap.episode_seed;
        w.world_slot = snap.world_slot;
        w.nodes = snap.nodes;
        w.depots = snap.depots;
        w.vehicles = snap.vehicles;
        w.t = snap.t;
        w.events_done_at = snap.events_done_at;
        w.done = snap.done;
        w.next_request_id = snap.next_request_id;
        w.in_flight = snap.in_flight;
        w.stats = snap.stats;
        w.deciders = snap.deciders;
        w.positions = snap.positions;
        w.check_state().map_err(RestoreError::NotAState)?;
        Ok(w)
    }

    /// Every invariant of play a restored state must keep, so that a file
    /// with a valid checksum and an impossible state (crafted, or written by
    /// a buggy build) is refused rather than played, and nothing a world
    /// does later (an index, a subtraction, a Poisson draw) can fail on it.
    /// The daemon also asks it of every ended episode (its books balance).
    pub fn check_state(&self) -> Result<(), StateError> {
        let cfg = &self.cfg;
        let n_nodes = self.nodes.len();
        let (t, horizon) = (self.t, cfg.episode.horizon);
        let fail = |why: String| Err::<(), StateError>(StateError { why });
        let finite = |p: Pos| p.x.is_finite() && p.y.is_finite();
        if t > horizon {
            return fail(format!("time {t} is past the horizon {horizon}"));
        }
        if self.events_done_at.is_some_and(|e| e > t) {
            return fail("events were processed after the present".into());
        }
        let g = cfg.world.grid_size as f64;
        if let Some(n) = self
            .nodes
            .iter()
            .position(|&p| !finite(p) || p.x < 0.0 || p.y < 0.0 || p.x > g || p.y > g)
        {
            return fail(format!("node {n} lies outside the {g} x {g} area"));
        }
        let top_rate = cfg.world.yield_.rates().into_iter().fold(0.0, f64::max);
        let most_lambda = top_rate * cfg.world.rate_multiplier;
        let mut queued = 0u64;
        for (d, depot) in self.depots.iter().enumerate() {
            if !(0.0..=most_lambda).contains(&depot.lambda) {
                return fail(format!("depot {d}'s arrival rate {}", depot.lambda));
            }
            let alpha = 1.0 - ALPHA_SPREAD..=3.0 + ALPHA_SPREAD;
            if !alpha.contains(&depot.alpha) {
                return fail(format!("depot {d}'s expected size {}", depot.alpha));
            }
            if depot.queue.len() > cfg.world.p_max as usize {
                return fail(format!("depot {d} queues more than p_max requests"));
            }
            let mut last_id = None;
            for r in &depot.queue {
                if r.depot as usize != d || last_id.is_some_and(|l| r.id <= l) {
                    return fail(format!(
                        "request {} is out of place in depot {d}'s queue",
                        r.id
                    ));
                }
                last_id = Some(r.id);
                self.check_request(r, t)?;
            }
            queued += depot.queue.len() as u64;
        }
        let mut classes = Vec::with_capacity(self.vehicles.len());
        for (class, &count) in cfg.world.fleet.iter().enumerate() {
            classes.extend(std::iter::repeat_n(class as u8 + 1, count as usize));
        }
        let (mut carrying, mut decisions) = (0u64, 0u64);
        let (mut reward, mut by_class) = (0.0, [0.0; 3]);
        for (v, veh) in self.vehicles.iter().enumerate() {
            let bad = |what: &str| fail(format!("vehicle {v}'s {what}"));
            if veh.capacity != classes[v] {
                return bad("capacity class is not the fleet's");
            }
            if veh.node as usize >= n_nodes || veh.n_legs > 2 {
                return bad("node or legs");
            }
            let legs = &veh.legs[..veh.n_legs as usize];
            if legs
                .iter()
                .any(|l| !finite(l.from) || !finite(l.to) || l.start > l.end)
            {
                return bad("legs");
            }
            if cfg.episode.mode == Mode::OnDemand && veh.decisions > cfg.episode.max_decisions {
                return bad("decisions exceed T");
            }
            if !veh.reward.is_finite() || !veh.last_reward.is_finite() {
                return bad("reward");
            }
            if let Some(p) = veh.pending {
                let due = p.at > t || (p.at == t && self.events_done_at != Some(t));
                if !p.reward.is_finite() || p.at != veh.available_at || !due {
                    return bad("pending reward");
                }
                if let Some(r) = p.delivers {
                    if r.size > veh.capacity || r.destination != veh.node {
                        return bad("payload");
                    }
                    self.check_request(&r, t)?;
                    carrying += 1;
                }
            }
            decisions += veh.decisions as u64;
            reward += veh.reward;
            by_class[veh.capacity as usize - 1] += veh.reward;
        }
        let s = &self.stats;
        if self.in_flight != carrying {
            return fail(format!(
                "{} requests in flight, {carrying} carried",
                self.in_flight
            ));
        }
        // The books: every entered request is queued, carried or delivered.
        let drawn: u64 = s.drawn_by_size.iter().sum();
        let entered: u64 = s.arrivals_by_size.iter().sum();
        if s.requests != entered
            || drawn != s.requests + s.dropped
            || (0..3).any(|i| s.arrivals_by_size[i] > s.drawn_by_size[i])
            || s.requests != s.delivered + queued + carrying
            || s.requests != self.next_request_id as u64
        {
            return fail("its counts of requests do not balance".into());
        }
        let end = if self.done { t } else { 0 };
        if s.decisions != decisions || s.empty_decisions > s.decisions || s.end_time != end {
            return fail("its counts of decisions do not balance".into());
        }
        // The same rewards summed in two orders: apart by rounding only,
        // which grows with the number of terms (a total near zero after
        // large partial sums included).
        let terms = 1.0 + s.decisions as f64;
        let near =
            |a: f64, b: f64| (a - b).abs() <= 1e-9 * terms * (1.0 + a.abs().max(b.abs())) + 1e-6;
        if !near(s.fleet_reward, reward) || (0..3).any(|c| !near(s.reward_by_class[c], by_class[c]))
        {
            return fail("the fleet reward is not the sum of the vehicles' rewards".into());
        }
        let mut seen = vec![false; self.vehicles.len()];
        for &v in &self.deciders {
            if std::mem::replace(&mut seen[v as usize], true) {
                return fail(format!("vehicle {v} decides twice"));
            }
        }
        if (self.done && !self.deciders.is_empty()) || !self.positions.iter().all(|&p| finite(p)) {
            return fail("its deciders or positions".into());
        }
        Ok(())
    }

    /// A request as the world draws it: its own depot, another node, a size,
    /// its payoff for that trip, an arrival in the past.
    fn check_request(&self, r: &Request, t: u32) -> Result<(), StateError> {
        let (d, dest) = (r.depot as usize, r.destination as usize);
        let ok = d < self.depots.len()
            && dest < self.nodes.len()
            && dest != d
            && (1..=3).contains(&r.size)
            && r.arrived_at <= t
            && r.id < self.next_request_id
            && r.payoff == payoff(&self.cfg, self.nodes[d].dist(self.nodes[dest]), r.size);
        if ok {
            Ok(())
        } else {
            Err(StateError {
                why: format!("request {} is not one the world could have drawn", r.id),
            })
        }
    }

    /// Starts episode `episode` of a run seeded `seed`, played in `world_slot`.
    pub fn reset(&mut self, seed: u64, episode: u64, world_slot: u32) {
        let es = keyed::episode_seed(seed, episode);
        self.episode = episode;
        self.episode_seed = es;
        self.world_slot = world_slot;
        self.t = 0;
        self.events_done_at = None;
        self.done = false;
        self.next_request_id = 0;
        self.in_flight = 0;
        self.stats = EpisodeStats::default();
        self.place_nodes(es);
        self.nearest_ready.iter_mut().for_each(|r| *r = false);
        let rates = self.cfg.world.yield_.rates();
        let mult = self.cfg.world.rate_multiplier;
        for (d, depot) in self.depots.iter_mut().enumerate() {
            let mut rng = keyed::rng(es, Stream::DepotRates, d as u64, 0);
            depot.lambda = rates[rng.random_range(0..3usize)] * mult;
            let u: f64 = rng.random();
            let class = if u < ALPHA_CLASS_WEIGHTS[0] {
                1.0
            } else if u < ALPHA_CLASS_WEIGHTS[0] + ALPHA_CLASS_WEIGHTS[1] {
                2.0
            } else {
                3.0
            };
            depot.alpha = class + rng.random_range(-ALPHA_SPREAD..ALPHA_SPREAD);
            depot.queue.clear();
        }
        let n_depots = self.depots.len();
        for (v, vehicle) in self.vehicles.iter_mut().enumerate() {
            let mut rng = keyed::rng(es, Stream::FleetStart, v as u64, 0);
            vehicle.node = rng.random_range(0..n_depots) as NodeId;
            vehicle.available_at = 0;
            vehicle.decisions = 0;
            vehicle.n_legs = 0;
            vehicle.pending = None;
            vehicle.last_reward = 0.0;
            vehicle.reward = 0.0;
            vehicle.waiting = false;
        }
    }

    /// Round-robin over the quadrants, a uniform free cell inside each; nodes
    /// sit at cell centres.
    fn place_nodes(&mut self, es: u64) {
        let g = self.cfg.world.grid_size;
        let h = g / 2;
        let mut rng = keyed::rng(es, Stream::Placement, 0, 0);
        let mut taken: Vec<(u32, u32)> = Vec::with_capacity(self.nodes.len());
        for i in 0..self.nodes.len() {
            let q = (i % 4) as u32;
            let (x0, x1) = if q.is_multiple_of(2) { (0, h) } else { (h, g) };
            let (y0, y1) = if q < 2 { (0, h) } else { (h, g) };
            let cell = loop {
                let c = (rng.random_range(x0..x1), rng.random_range(y0..y1));
                if !taken.contains(&c) {
                    break c;
                }
            };
            taken.push(cell);
            self.nodes[i] = Pos {
                x: cell.0 as f64 + 0.5,
                y: cell.1 as f64 + 0.5,
            };
        }
    }

    fn is_arrival_time(&self, t: u32) -> bool {
        match self.cfg.episode.mode {
            Mode::OneShot => t == 0,
            Mode::OnDemand => {
                t < self.cfg.episode.horizon && t.is_multiple_of(self.cfg.world.arrival_interval)
            }
        }
    }

    fn next_arrival_after(&self, t: u32) -> Option<u32> {
        match self.cfg.episode.mode {
            Mode::OneShot => None,
            Mode::OnDemand => {
                let i = self.cfg.world.arrival_interval;
                let next = (t / i + 1) * i;
                (next < self.cfg.episode.horizon).then_some(next)
            }
        }
    }

    /// Poisson(lambda_d * interval) requests per depot, in depot order.
    fn arrivals(&mut self, t: u32) {
        let epoch = (t / self.cfg.world.arrival_interval) as u64;
        let interval = self.cfg.world.arrival_interval as f64;
        let p_max = self.cfg.world.p_max as usize;
        let size_sd = self.cfg.world.size_sd;
        let trip_sd = self.cfg.world.trip_length_sd;
        for d in 0..self.depots.len() {
            let mean = self.depots[d].lambda * interval;
            if mean <= 0.0 {
                continue;
            }
            let mut rng = keyed::rng(self.episode_seed, Stream::Arrivals, d as u64, epoch);
            let n = Poisson::new(mean)
                .expect("a positive finite mean")
                .sample(&mut rng) as u64;
            let alpha = self.depots[d].alpha;
            for _ in 0..n {
                let size_draw = if size_sd > 0.0 {
                    Normal::new(alpha, size_sd)
                        .expect("sd >= 0")
                        .sample(&mut rng)
                } else {
                    alpha
                };
                let size = size_draw.round().clamp(1.0, 3.0) as u8;
                let z: f64 = StandardNormal.sample(&mut rng);
                let trip_len = trip_sd * z.abs();
                self.stats.drawn_by_size[size as usize - 1] += 1;
                if self.depots[d].queue.len() >= p_max {
                    self.stats.dropped += 1;
                    continue;
                }
                let destination = self.destination(d as NodeId, trip_len);
                let l = self.nodes[d].dist(self.nodes[destination as usize]);
                let request = Request {
                    id: self.next_request_id,
                    depot: d as NodeId,
                    destination,
                    size,
                    payoff: payoff(&self.cfg, l, size),
                    arrived_at: t,
                };
                self.next_request_id += 1;
                self.stats.requests += 1;
                self.stats.arrivals_by_size[size as usize - 1] += 1;
                self.depots[d].queue.push_back(request);
            }
        }
    }

    /// The node of (D u C) \ {d} whose distance from d is nearest to `trip_len` (ties by id).
    fn destination(&self, d: NodeId, trip_len: f64) -> NodeId {
        let from = self.nodes[d as usize];
        let mut best = (f64::INFINITY, 0 as NodeId);
        for (n, &p) in self.nodes.iter().enumerate() {
            if n == d as usize {
                continue;
            }
            let gap = (from.dist(p) - trip_len).abs();
            if gap < best.0 {
                best = (gap, n as NodeId);
            }
        }
        best.1
    }

    /// Depots sorted by (distance from `node`, id).
    pub fn depots_by_distance(&mut self, node: NodeId) -> &[NodeId] {
        let nd = self.depots.len();
        let n = node as usize;
        if !self.nearest_ready[n] {
            let from = self.nodes[n];
            let nodes = &self.nodes;
            let row = &mut self.nearest_depots[n * nd..(n + 1) * nd];
            for (i, r) in row.iter_mut().enumerate() {
                *r = i as NodeId;
            }
            row.sort_by(|&a, &b| {
                from.dist2(nodes[a as usize])
                    .total_cmp(&from.dist2(nodes[b as usize]))
                    .then(a.cmp(&b))
            });
            self.nearest_ready[n] = true;
        }
        &self.nearest_depots[n * nd..(n + 1) * nd]
    }

    fn position_at(&self, v: usize, t: u32) -> Pos {
        let veh = &self.vehicles[v];
        match veh.leg_at(t) {
            Some(l) => {
                let len = l.from.dist(l.to);
                let f = if len > 0.0 {
                    ((t - l.start) as f64 * self.cfg.world.speed / len).min(1.0)
                } else {
                    1.0
                };
                l.from.lerp(l.to, f)
            }
            None => self.nodes[veh.node as usize],
        }
    }

    /// The two ends of vehicle `v`'s current leg (both its position when idle).
    pub fn leg_ends(&self, v: usize) -> (Pos, Pos) {
        let veh = &self.vehicles[v];
        match veh.leg_at(self.t) {
            Some(l) => (l.from, l.to),
            None => {
                let p = self.nodes[veh.node as usize];
                (p, p)
            }
        }
    }

    fn can_decide(&self, v: &Vehicle) -> bool {
        !v.waiting
            && (self.cfg.episode.mode == Mode::OneShot
                || v.decisions < self.cfg.episode.max_decisions)
    }

    /// Realise the rewards of trips ending at `t`, then draw arrivals due at `t`.
    fn process_events(&mut self, t: u32) {
        for v in 0..self.vehicles.len() {
            let Some(p) = self.vehicles[v].pending else {
                continue;
            };
            if p.at != t {
                continue;
            }
            let veh = &mut self.vehicles[v];
            veh.pending = None;
            veh.last_reward = p.reward;
            veh.reward += p.reward;
            self.stats.fleet_reward += p.reward;
            self.stats.reward_by_class[veh.capacity as usize - 1] += p.reward;
            if p.delivers.is_some() {
                self.in_flight -= 1;
                self.stats.delivered += 1;
            }
        }
        if self.is_arrival_time(t) {
            self.arrivals(t);
        }
    }

    fn next_event_time(&self) -> Option<u32> {
        let t = self.t;
        let horizon = self.cfg.episode.horizon;
        let mut next = self.next_arrival_after(t);
        for v in &self.vehicles {
            let relevant = v.pending.is_some() || (self.can_decide(v) && v.available_at < horizon);
            if relevant && v.available_at > t {
                next = Some(next.map_or(v.available_at, |n| n.min(v.available_at)));
            }
        }
        next.filter(|&n| n <= horizon)
    }

    fn finish(&mut self) {
        self.done = true;
        self.stats.end_time = self.t;
        self.deciders.clear();
    }

    /// Advances to the next active timestep and returns the vehicles that
    /// must decide there (by id), or `None` once the episode is over.
    pub fn next_deciders(&mut self) -> Option<&[VehicleId]> {
        let horizon = self.cfg.episode.horizon;
        loop {
            if self.done {
                return None;
            }
            if self.events_done_at != Some(self.t) {
                self.process_events(self.t);
                self.events_done_at = Some(self.t);
            }
            if self.cfg.episode.mode == Mode::OneShot && self.queued() == 0 && self.in_flight == 0 {
                self.finish();
                return None;
            }
            if self.t < horizon {
                self.deciders.clear();
                for (i, v) in self.vehicles.iter().enumerate() {
                    if v.available_at <= self.t && self.can_decide(v) {
                        self.deciders.push(i as VehicleId);
                    }
                }
                if !self.deciders.is_empty() {
                    for v in 0..self.vehicles.len() {
                        self.positions[v] = self.position_at(v, self.t);
                    }
                    return Some(&self.deciders);
                }
            }
            match self.next_event_time() {
                Some(next) => {
                    self.t = next;
                    self.vehicles.iter_mut().for_each(|v| v.waiting = false);
                }
                None => {
                    self.finish();
                    return None;
                }
            }
        }
    }

    /// The vehicles deciding at the current active timestep.
    pub fn deciders(&self) -> &[VehicleId] {
        &self.deciders
    }

    /// Applies one decision for every decider, in a seeded random order.
    /// A decider left without a decision waits for the next event (spending
    /// no decision), as a centralised planner's unassigned vehicle does.
    pub fn apply(&mut self, decisions: &[(VehicleId, Decision)]) -> Result<(), DecisionError> {
        self.seen_scratch.iter_mut().for_each(|s| *s = false);
        for &(v, d) in decisions {
            let vi = v as usize;
            if vi >= self.vehicles.len() || !self.deciders.contains(&v) {
                return Err(DecisionError::NotDeciding(v));
            }
            if self.seen_scratch[vi] {
                return Err(DecisionError::Duplicate(v));
            }
            self.seen_scratch[vi] = true;
            let n_depots = self.depots.len() as u32;
            let check = |depot: NodeId| {
                if (depot as u32) < n_depots {
                    Ok(())
                } else {
                    Err(DecisionError::NoSuchDepot {
                        depot: depot as u32,
                        n_depots,
                    })
                }
            };
            match d {
                Decision::Depot(depot) => check(depot)?,
                Decision::Take { depot, request } => {
                    check(depot)?;
                    let r = self.depots[depot as usize]
                        .queue
                        .iter()
                        .find(|r| r.id == request)
                        .ok_or(DecisionError::NoSuchRequest {
                            depot: depot as u32,
                            request,
                        })?;
                    let cap = self.vehicles[vi].capacity;
                    if r.size > cap {
                        return Err(DecisionError::OverCapacity {
                            vehicle: v,
                            request,
                            size: r.size,
                            capacity: cap,
                        });
                    }
                }
                Decision::Wait => {}
            }
        }
        // Seeded order: sort by vehicle id, then a keyed Fisher-Yates shuffle.
        let mut order = std::mem::take(&mut self.order_scratch);
        order.clear();
        order.extend_from_slice(decisions);
        order.sort_unstable_by_key(|&(v, _)| v);
        let mut rng = keyed::rng(self.episode_seed, Stream::DecisionOrder, self.t as u64, 0);
        for i in (1..order.len()).rev() {
            let j = rng.random_range(0..=i);
            order.swap(i, j);
        }
        for &(v, d) in &order {
            self.apply_one(v as usize, d);
        }
        for i in 0..self.deciders.len() {
            let v = self.deciders[i] as usize;
            if !self.seen_scratch[v] {
                self.vehicles[v].waiting = true;
            }
        }
        self.order_scratch = order;
        Ok(())
    }

    fn apply_one(&mut self, v: usize, decision: Decision) {
        let t = self.t;
        let (depot, request_id) = match decision {
            Decision::Wait => {
                self.vehicles[v].waiting = true;
                return;
            }
            Decision::Depot(d) => (d, None),
            Decision::Take { depot, request } => (depot, Some(request)),
        };
        let speed = self.cfg.world.speed;
        let cap = self.vehicles[v].capacity;
        let queue = &mut self.depots[depot as usize].queue;
        // Psi: the first queued request that fits (or the one a planner named).
        let slot = match request_id {
            None => queue.iter().position(|r| r.size <= cap),
            Some(id) => queue.iter().position(|r| r.id == id),
        };
        let from = self.nodes[self.vehicles[v].node as usize];
        let at_depot = self.nodes[depot as usize];
        let approach = from.dist(at_depot);
        let tau1 = travel_time(approach, speed);
        self.stats.decisions += 1;
        let veh = &mut self.vehicles[v];
        veh.decisions += 1;
        veh.last_reward = 0.0;
        match slot.and_then(|s| queue.remove(s)) {
            Some(req) => {
                let dest = self.nodes[req.destination as usize];
                let tau2 = travel_time(at_depot.dist(dest), speed);
                veh.legs[0] = Leg {
                    from,
                    to: at_depot,
                    start: t,
                    end: t + tau1,
                };
                veh.legs[1] = Leg {
                    from: at_depot,
                    to: dest,
                    start: t + tau1,
                    end: t + tau1 + tau2,
                };
                veh.n_legs = 2;
                veh.node = req.destination;
                veh.available_at = t + tau1 + tau2;
                let reward = req.payoff - self.cfg.reward.q4 * approach;
                veh.pending = Some(Pending {
                    reward,
                    at: veh.available_at,
                    delivers: Some(req),
                });
                self.in_flight += 1;
            }
            None if veh.node == depot => {
                self.stats.empty_decisions += 1;
                veh.n_legs = 0;
                veh.available_at = t + 1;
                veh.pending = Some(Pending {
                    reward: 0.0,
                    at: t + 1,
                    delivers: None,
                });
            }
            None => {
                self.stats.empty_decisions += 1;
                veh.legs[0] = Leg {
                    from,
                    to: at_depot,
                    start: t,
                    end: t + tau1,
                };
                veh.n_legs = 1;
                veh.node = depot;
                veh.available_at = t + tau1;
                let reward = self.cfg.reward.empty_trip_penalty;
                veh.pending = Some(Pending {
                    reward,
                    at: t + tau1,
                    delivers: None,
                });
            }
        }
    }

    /// The reward a vehicle at its node would earn by taking `request`.
    pub fn assignment_reward(&self, v: usize, request: &Request) -> f64 {
        let from = self.nodes[self.vehicles[v].node as usize];
        request.payoff - self.cfg.reward.q4 * from.dist(self.nodes[request.depot as usize])
    }

    /// What vehicle `v`'s last decision earns: realised and not yet
    /// delivered with an observation, or still in flight and to be paid
    /// within the horizon (0 for a trip that ends after it).
    pub fn reward_to_come(&self, v: usize) -> f64 {
        let veh = &self.vehicles[v];
        match veh.pending {
            Some(p) if p.at <= self.cfg.episode.horizon => p.reward,
            Some(_) => 0.0,
            None => veh.last_reward,
        }
    }

    /// Rewards realised by each vehicle's last decision after the episode
    /// ended (to close its last transition; 0 where none was realised).
    pub fn final_rewards(&self) -> impl Iterator<Item = f64> + '_ {
        self.vehicles.iter().map(|v| {
            if v.pending.is_some() {
                0.0
            } else {
                v.last_reward
            }
        })
    }
}

#[cfg(test)]
#[path = "world_tests.rs"]
mod tests;
