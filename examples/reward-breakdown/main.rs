//! Where a policy's fleet reward goes: its deliveries (payoff less the
//! approach cost) and its empty decisions, split by what the deciding
//! vehicle could see. The same episodes as `skyfleet eval --seed S`.
//!
//! cargo run --release --example reward-breakdown -- --preset train-oneshot \
//!     --policy hetgat-encdec-masked-ego --weights models/hetgat-encdec-masked-ego.bpk
//!
//! Two kinds of probe measure what a policy could reach (docs/RESULTS.md):
//! - `--policy odla-posg` and `odla-masked`, references, not policies: ODLA
//!   (full state), except that a vehicle it leaves unassigned must choose a
//!   depot as a POSG vehicle must (ODLA's Wait is free anywhere; SPEC's
//!   free wait is staying at one's own depot with nothing there for one).
//!   `odla-posg` stays where it can and otherwise flies to the farthest
//!   depot with nothing for it (the latest arrival, the likeliest to come
//!   after a one-shot episode's end). `odla-masked` cannot stay: with
//!   nothing for it in view, its whole view is masked, its own depot too,
//!   so it flies to the farthest depot out of view. What each costs ODLA is
//!   what the POSG action space, and then the mask, cost a fleet that knew
//!   every queue (for these rules: no cheaper rule is claimed).
//! - `--explore RULE` keeps a POSG policy's choices except where nothing in
//!   view is for the vehicle (the mask leaves it only depots out of view),
//!   and there chooses by RULE instead.

use clap::{Parser, ValueEnum};
use policy::{ActionRule, PolicyName};
use serde::Serialize;
use shm_schemas::ObsBuffer;
use world::eval::Runner;
use world::observation::{ObsScratch, layout_for};
use world::{Config, Controller, Decision, World};

/// What a probed vehicle with nothing for it in view does instead.
#[derive(Clone, Copy, PartialEq, clap::ValueEnum)]
enum Explore {
    /// The farthest depot out of view.
    Farthest,
    /// The out-of-view depot with the highest rate (ties: the farthest).
    Rate,
    /// The out-of-view depot farthest from every other vehicle's leg end
    /// (the least likely to have been emptied); ties: the farthest from it.
    /// It reads every vehicle's leg from the world, V_v's and the rest.
    Lonely,
    /// Stay at its own depot: the unmasked action space's free wait (at a
    /// client, where there is none, the farthest depot out of view).
    Stay,
    /// A reference no POSG policy can play: the out-of-view depot whose
    /// request for it pays it most, read from the world's queues (another
    /// decider of the same dt may take it first); else the farthest.
    Oracle,
}

#[derive(Parser)]
struct Args {
    #[arg(long, default_value = "train-oneshot")]
    preset: String,
    /// A world file (as `skyfleet eval --config`), instead of the preset.
    #[arg(long, conflicts_with = "preset")]
    config: Option<std::path::PathBuf>,
    /// A policy `skyfleet eval` knows, `odla-posg` or `odla-masked`.
    #[arg(long, default_value = "greedy")]
    policy: String,
    #[arg(long)]
    weights: Option<std::path::PathBuf>,
    #[arg(long, default_value_t = 200)]
    episodes: u64,
    #[arg(long, default_value_t = 9_000_001)]
    seed: u64,
    #[arg(long, value_enum, default_value_t = ActionRule::Sample)]
    actions: ActionRule,
    /// Override a POSG policy's choice where nothing in view is for it.
    #[arg(long, value_enum)]
    explore: Option<Explore>,
    /// A coordination probe, not a policy: of the vehicles of one dt that
    /// chose the same depot, those its queue cannot serve (counted nearest
    /// first, its requests in FIFO order) stay at their own depot (the free
    /// wait) instead of flying there for the -5; the world still applies
    /// the rest in its seeded order. It reads the dt's other decisions, which no
    /// vehicle's observation holds: what avoiding same-dt collisions is worth.
    #[arg(long)]
    yield_nearer: bool,
    /// With `--explore stay`: stay only this share of the times (drawn
    /// from the episode's index, the vehicle and its decision count, not
    /// from --seed), else the policy's own choice. A stay spends one of
    /// the vehicle's T decisions.
    #[arg(long, default_value_t = 1.0)]
    stay_share: f64,
    /// Print the per-episode means as one JSON object.
    #[arg(long)]
    json: bool,
}

/// Sums over the episodes (per-episode means when printed).
#[derive(Default, Serialize)]
struct Breakdown {
    fleet_reward: f64,
    deliveries: f64,
    payoff: f64,
    approach_cost: f64,
    /// Stayed at its own depot with nothing for it there (or a planner's Wait).
    waits: f64,
    /// An empty trip to a depot in view the mask allowed: another vehicle
    /// took its request in the same dt.
    empty_taken: f64,
    /// An empty trip to a depot in view with nothing for it (an unmasked
    /// network's choice).
    empty_chosen: f64,
    /// ... of which the mask's fallback opened (every depot in view, none
    /// with anything for it: only on worlds where k_d shows every depot).
    fallback_trips: f64,
    /// An empty trip out of view while a depot in view had a request for it.
    empty_passing_one_in_view: f64,
    /// An empty trip out of view with nothing for it in view.
    exploring: f64,
    /// ... of which nothing for it was queued anywhere.
    exploring_for_nothing: f64,
    /// ... of which arrived before the episode ended (the penalty paid).
    exploring_paid: f64,
    /// Every empty trip whose penalty was paid (arrived before the end).
    penalties_paid: f64,
    /// Summed over the trips for nothing: the chosen depot's distance over
    /// the farthest out-of-view depot's (1: as far as it could go); a mean
    /// over those trips when printed.
    reach_for_nothing: f64,
    /// `odla-posg`/`odla-masked`: unassigned vehicles with no depot they
    /// may choose free of others' requests, left to wait (in the
    /// reference's favour).
    left_waiting: f64,
}

/// What a decider saw before anyone moved.
struct Seen {
    node: u16,
    in_view: Vec<u8>,
    /// The observation's mask (what a masked policy may choose).
    mask: Vec<u8>,
    /// 1 where a request the vehicle can carry waits (the mask without its fallback).
    carriable: Vec<u8>,
    one_in_view: bool,
    /// The mask's fallback opened every depot.
    fallback: bool,
    anywhere: bool,
    /// From the vehicle to each depot.
    dist: Vec<f64>,
}

impl Seen {
    fn new(world: &mut World, v: u32, buf: &mut ObsBuffer, scratch: &mut ObsScratch) -> Seen {
        let mut w = buf.writer();
        world.observe(v, &mut w, scratch);
        let o = buf.reader_trusted().expect("the world writes valid blocks");
        let in_view = o.depot_in_view().to_vec();
        let mask = o.action_mask().to_vec();
        // The mask's fallback opens every depot where all would be masked:
        // what the vehicle could carry is the mask it replaced.
        let fallback = o.header().flags & shm_schemas::FLAG_MASK_FALLBACK != 0;
        let carriable = if fallback {
            vec![0; in_view.len()]
        } else {
            mask.clone()
        };
        let one_in_view = (0..in_view.len()).any(|d| in_view[d] == 1 && carriable[d] == 1);
        let vehicle = &world.vehicles()[v as usize];
        let anywhere = world
            .depots()
            .iter()
            .any(|d| d.queue.iter().any(|r| r.size <= vehicle.capacity));
        let at = world.nodes()[vehicle.node as usize];
        // Depots are the first nodes (their ids index both).
        let dist = (0..in_view.len())
            .map(|d| at.dist(world.nodes()[d]))
            .collect();
        Seen {
            node: vehicle.node,
            in_view,
            mask,
            carriable,
            one_in_view,
            fallback,
            anywhere,
            dist,
        }
    }

    /// The depot `keep` allows that is largest by `key`, ties to the lower id.
    fn best_by(
        &self,
        keep: impl Fn(usize) -> bool,
        key: impl Fn(usize) -> (f64, f64),
    ) -> Option<u16> {
        (0..self.dist.len())
            .filter(|&d| keep(d))
            .max_by(|&x, &y| key(x).partial_cmp(&key(y)).unwrap().then(y.cmp(&x)))
            .map(|d| d as u16)
    }

    /// The depot out of view that is largest by `key`, ties to the lower id.
    fn out_of_view_by(&self, key: impl Fn(usize) -> (f64, f64)) -> Option<u16> {
        self.best_by(|d| self.in_view[d] == 0, key)
    }

    /// What `odla-posg` (or, `masked`, `odla-masked`) has vehicle `v` do
    /// where ODLA leaves it unassigned (see the head of this file). A depot
    /// that holds something for it would hand it a request ODLA gave
    /// another, so only the depots with nothing for it are chosen.
    fn instead_of_waiting(&self, world: &World, v: u32, masked: bool) -> Option<u16> {
        let cap = world.vehicles()[v as usize].capacity;
        let free = |d: usize| world.depots()[d].queue.iter().all(|r| r.size > cap);
        let at_depot = (self.node as usize) < self.dist.len();
        if !masked && at_depot && free(self.node as usize) {
            return Some(self.node);
        }
        let allowed = |d: usize| free(d) && (!masked || self.mask[d] == 1);
        self.best_by(allowed, |d| (self.dist[d], 0.0))
    }

    /// `rule`'s depot for vehicle `v`, where nothing in view is for it.
    fn explore(&self, rule: Explore, world: &World, v: u32) -> Option<u16> {
        let farthest = || self.out_of_view_by(|d| (self.dist[d], 0.0));
        match rule {
            Explore::Farthest => farthest(),
            Explore::Rate => self.out_of_view_by(|d| (world.depots()[d].lambda, self.dist[d])),
            Explore::Lonely => {
                let nodes = world.nodes();
                let others: Vec<_> = (0..world.vehicles().len())
                    .filter(|&u| u != v as usize)
                    .map(|u| world.leg_ends(u).1)
                    .collect();
                let lonely = |d: usize| {
                    others
                        .iter()
                        .map(|p| p.dist(nodes[d]))
                        .fold(f64::INFINITY, f64::min)
                };
                self.out_of_view_by(|d| (lonely(d), self.dist[d]))
            }
            Explore::Stay if (self.node as usize) < self.dist.len() => Some(self.node),
            Explore::Stay => farthest(),
            Explore::Oracle => {
                let cap = world.vehicles()[v as usize].capacity;
                let pays = |d: usize| {
                    let r = world.depots()[d].queue.iter().find(|r| r.size <= cap)?;
                    Some(world.assignment_reward(v as usize, r))
                };
                let paying = |d: usize| self.in_view[d] == 0 && pays(d).is_some();
                self.best_by(paying, |d| (pays(d).unwrap_or(0.0), 0.0))
                    .or_else(farthest)
            }
        }
    }
}

/// A uniform draw in [0, 1) fixed by the episode, vehicle and decision.
fn share_draw(episode: u64, v: u32, n: u32) -> f64 {
    let mut x = episode
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(((v as u64) << 32) | n as u64);
    x ^= x >> 33;
    x = x.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    x ^= x >> 33;
    (x >> 11) as f64 / (1u64 << 53) as f64
}

/// Errors as sentences (their Display), as the other binaries print them.
fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reward-breakdown: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let a = Args::parse();
    if !(0.0..=1.0).contains(&a.stay_share) {
        return Err(format!(
            "--stay-share {} is out of range: allowed 0..=1",
            a.stay_share
        )
        .into());
    }
    if a.stay_share < 1.0 && !matches!(a.explore, Some(Explore::Stay)) {
        return Err("--stay-share shares out --explore stay's waits; name it too".into());
    }
    let cfg = match &a.config {
        Some(path) => Config::from_file(path)?,
        None => Config::preset(&a.preset)?,
    };
    let odla_as = match a.policy.as_str() {
        "odla-posg" => Some(false),
        "odla-masked" => Some(true),
        _ => None,
    };
    let name = if odla_as.is_some() {
        PolicyName::Odla
    } else {
        PolicyName::from_name(&a.policy).ok_or(format!("unknown policy {}", a.policy))?
    };
    let mut controller = name.controller(a.weights.as_deref(), "cpu", 0, a.actions)?;
    if a.explore.is_some() && !matches!(controller, Controller::Posg(_)) {
        return Err("--explore probes a POSG policy, not a planner".into());
    }
    let mut runner = Runner::new(&cfg, a.seed);
    let mut buf = ObsBuffer::new(layout_for(&cfg));
    let mut scratch = ObsScratch::default();
    let mut b = Breakdown::default();
    for episode in 0..a.episodes {
        runner.world.reset(a.seed, episode, 0);
        let mut exploring_until = Vec::new();
        let mut paid_at = Vec::new();
        while runner.world.next_deciders().is_some() {
            let deciders = runner.world.deciders().to_vec();
            let seen: Vec<Seen> = deciders
                .iter()
                .map(|&v| Seen::new(&mut runner.world, v, &mut buf, &mut scratch))
                .collect();
            let left_waiting = &mut b.left_waiting;
            let yield_nearer = a.yield_nearer;
            runner.decide_with(&mut controller, |world, decisions| {
                for ((v, decision), seen) in decisions.iter_mut().zip(&seen) {
                    let instead = match (odla_as, a.explore, *decision) {
                        (Some(masked), _, Decision::Wait) => {
                            let choice = seen.instead_of_waiting(world, *v, masked);
                            *left_waiting += choice.is_none() as u8 as f64;
                            choice
                        }
                        (None, Some(rule), Decision::Depot(_)) if !seen.one_in_view => {
                            let n = world.vehicles()[*v as usize].decisions;
                            let skip = matches!(rule, Explore::Stay)
                                && share_draw(episode, *v, n) >= a.stay_share;
                            if skip {
                                None
                            } else {
                                seen.explore(rule, world, *v)
                            }
                        }
                        _ => None,
                    };
                    if let Some(depot) = instead {
                        *decision = Decision::Depot(depot);
                    }
                }
                if yield_nearer {
                    yield_to_nearer(world, decisions);
                }
            });
            for (&v, seen) in deciders.iter().zip(&seen) {
                let vehicle = &runner.world.vehicles()[v as usize];
                let Some(pending) = &vehicle.pending else {
                    b.waits += 1.0; // a planner's Wait
                    continue;
                };
                if let Some(req) = &pending.delivers {
                    b.deliveries += 1.0;
                    b.payoff += req.payoff;
                    b.approach_cost += req.payoff - pending.reward;
                    continue;
                }
                let depot = vehicle.node as usize;
                if vehicle.node == seen.node {
                    b.waits += 1.0;
                    continue;
                }
                paid_at.push(pending.at);
                if seen.in_view[depot] == 1 {
                    if seen.carriable[depot] == 1 {
                        b.empty_taken += 1.0;
                    } else {
                        b.empty_chosen += 1.0;
                        b.fallback_trips += seen.fallback as u8 as f64;
                    }
                } else if seen.one_in_view {
                    b.empty_passing_one_in_view += 1.0;
                } else {
                    b.exploring += 1.0;
                    exploring_until.push(pending.at);
                    if !seen.anywhere {
                        b.exploring_for_nothing += 1.0;
                        let farthest = (0..seen.dist.len())
                            .filter(|&d| seen.in_view[d] == 0)
                            .map(|d| seen.dist[d])
                            .fold(0.0, f64::max);
                        b.reach_for_nothing += seen.dist[depot] / farthest;
                    }
                }
            }
        }
        let end = runner.world.stats().end_time;
        let paid = |ats: &mut Vec<u32>| {
            let n = ats.iter().filter(|&&at| at <= end).count() as f64;
            ats.clear();
            n
        };
        b.exploring_paid += paid(&mut exploring_until);
        b.penalties_paid += paid(&mut paid_at);
        b.fleet_reward += runner.world.stats().fleet_reward;
    }
    print(&a, per_episode(b, a.episodes));
    Ok(())
}

/// `--yield-nearer`: of a dt's vehicles that chose one depot, those its
/// queue cannot serve (served nearest first) stay where they are, if at a depot.
fn yield_to_nearer(world: &World, decisions: &mut [(u32, Decision)]) {
    let nodes = world.nodes();
    let nd = world.depots().len();
    for d in 0..nd {
        let mut choosing: Vec<usize> = (0..decisions.len())
            .filter(|&i| decisions[i].1 == Decision::Depot(d as u16))
            .collect();
        if choosing.len() < 2 {
            continue;
        }
        let at = |i: usize| nodes[world.vehicles()[decisions[i].0 as usize].node as usize];
        choosing.sort_by(|&x, &y| at(x).dist(nodes[d]).total_cmp(&at(y).dist(nodes[d])));
        let mut queue: Vec<u8> = world.depots()[d].queue.iter().map(|r| r.size).collect();
        for i in choosing {
            let v = &world.vehicles()[decisions[i].0 as usize];
            match queue.iter().position(|&size| size <= v.capacity) {
                Some(k) => {
                    queue.remove(k);
                }
                None if (v.node as usize) < nd => decisions[i].1 = Decision::Depot(v.node),
                None => {}
            }
        }
    }
}

/// Every sum over the episodes as a mean per episode (reach: per trip).
fn per_episode(mut b: Breakdown, episodes: u64) -> Breakdown {
    let n = episodes.max(1) as f64;
    b.reach_for_nothing /= b.exploring_for_nothing.max(1.0);
    // Exhaustive: a new field has to be placed here.
    let Breakdown {
        fleet_reward: r,
        deliveries: dl,
        payoff: py,
        approach_cost: ac,
        waits: w,
        empty_taken: et,
        empty_chosen: ec,
        fallback_trips: ft,
        empty_passing_one_in_view: ep,
        exploring: ex,
        exploring_for_nothing: en,
        exploring_paid: xp,
        penalties_paid: pp,
        reach_for_nothing: _,
        left_waiting: lw,
    } = &mut b;
    for sum in [r, dl, py, ac, w, et, ec, ft, ep, ex, en, xp, pp, lw] {
        *sum /= n;
    }
    b
}

fn print(a: &Args, b: Breakdown) {
    if a.json {
        println!("{}", serde_json::to_string(&b).expect("numbers serialise"));
        return;
    }
    let probe = match a.explore {
        Some(rule) => format!(
            " (--explore {})",
            rule.to_possible_value().unwrap().get_name()
        ),
        None => String::new(),
    };
    let world = match &a.config {
        Some(path) => path.display().to_string(),
        None => a.preset.clone(),
    };
    println!(
        "{}{probe} on {world}, {} episodes from seed {}, per episode:",
        a.policy, a.episodes, a.seed
    );
    println!("  fleet reward            {:.1}", b.fleet_reward);
    println!(
        "  deliveries              {:.2} (payoff {:.1}, approach cost {:.1})",
        b.deliveries, b.payoff, b.approach_cost
    );
    println!("  waits                   {:.2}", b.waits);
    println!(
        "  empty trips in view     {:.2} its request taken in the same dt, {:.2} to a depot with nothing for it",
        b.empty_taken, b.empty_chosen
    );
    println!(
        "    ... of which the mask's fallback opened (nothing for it at any depot in view)  {:.2}",
        b.fallback_trips
    );
    println!(
        "  out of view, passing one in view  {:.2}",
        b.empty_passing_one_in_view
    );
    println!(
        "  exploring (nothing in view)       {:.2}: {:.2} with nothing for it anywhere, {:.2} arrived before the end (paid)",
        b.exploring, b.exploring_for_nothing, b.exploring_paid
    );
    println!(
        "  empty-trip penalties paid (arrived before the end)  {:.2}",
        b.penalties_paid
    );
    println!(
        "  trips for nothing went   {:.2} of the way to the farthest depot out of view",
        b.reach_for_nothing
    );
    if a.policy.starts_with("odla-") {
        println!(
            "  left waiting (no depot it may choose free of others' requests)  {:.2}",
            b.left_waiting
        );
    }
}
