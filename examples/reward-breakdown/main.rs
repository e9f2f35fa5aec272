//! Where a policy's fleet reward goes: its deliveries (payoff less the
//! approach cost) and its empty decisions, split by what the deciding
//! vehicle could see. The same episodes as `skyfleet eval --seed S`.
//!
//! cargo run --release --example reward-breakdown -- --preset train-oneshot \
//!     --policy hetgat-encdec-masked-ego --weights models/hetgat-encdec-masked-ego.bpk

use clap::Parser;
use policy::{ActionRule, PolicyName};
use shm_schemas::ObsBuffer;
use world::Config;
use world::eval::Runner;
use world::observation::{ObsScratch, layout_for};

#[derive(Parser)]
struct Args {
    #[arg(long, default_value = "train-oneshot")]
    preset: String,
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
}

/// Per-episode sums.
#[derive(Default)]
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
    /// network's choice, or the mask's fallback).
    empty_chosen: f64,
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
    /// the farthest out-of-view depot's (1: as far as it could go).
    reach_for_nothing: f64,
}

/// What a decider saw before anyone moved.
struct Seen {
    node: u16,
    in_view: Vec<u8>,
    mask: Vec<u8>,
    one_in_view: bool,
    anywhere: bool,
    dist: Vec<f64>,
}

fn main() -> Result<(), String> {
    let a = Args::parse();
    let cfg = Config::preset(&a.preset).map_err(|e| e.to_string())?;
    let name = PolicyName::from_name(&a.policy).ok_or(format!("unknown policy {}", a.policy))?;
    let mut controller = name.controller(a.weights.as_deref(), "cpu", 0, a.actions)?;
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
            // What each decider sees before anyone moves.
            let seen: Vec<Seen> = deciders
                .iter()
                .map(|&v| {
                    let mut w = buf.writer();
                    runner.world.observe(v, &mut w, &mut scratch);
                    let o = buf.reader_trusted().expect("the world writes valid blocks");
                    let in_view = o.depot_in_view().to_vec();
                    let mask = o.action_mask().to_vec();
                    let one_in_view = (0..in_view.len()).any(|d| in_view[d] == 1 && mask[d] == 1);
                    let vehicle = &runner.world.vehicles()[v as usize];
                    let anywhere = runner
                        .world
                        .depots()
                        .iter()
                        .any(|d| d.queue.iter().any(|r| r.size <= vehicle.capacity));
                    let at = runner.world.nodes()[vehicle.node as usize];
                    // Depots are the first nodes (their ids index both).
                    let dist = (0..in_view.len())
                        .map(|d| at.dist(runner.world.nodes()[d]))
                        .collect();
                    Seen {
                        node: vehicle.node,
                        in_view,
                        mask,
                        one_in_view,
                        anywhere,
                        dist,
                    }
                })
                .collect();
            runner.decide(&mut controller);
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
                    if seen.mask[depot] == 1 {
                        b.empty_taken += 1.0;
                    } else {
                        b.empty_chosen += 1.0;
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
    let n = a.episodes.max(1) as f64;
    println!(
        "{} on {}, {} episodes from seed {}, per episode:",
        a.policy, a.preset, a.episodes, a.seed
    );
    println!("  fleet reward            {:.1}", b.fleet_reward / n);
    println!(
        "  deliveries              {:.2} (payoff {:.1}, approach cost {:.1})",
        b.deliveries / n,
        b.payoff / n,
        b.approach_cost / n
    );
    println!("  waits                   {:.2}", b.waits / n);
    println!(
        "  empty trips in view     {:.2} its request taken in the same dt, {:.2} to a depot with nothing for it",
        b.empty_taken / n,
        b.empty_chosen / n
    );
    println!(
        "  out of view, passing one in view  {:.2}",
        b.empty_passing_one_in_view / n
    );
    println!(
        "  exploring (nothing in view)       {:.2}: {:.2} with nothing for it anywhere, {:.2} arrived before the end (paid)",
        b.exploring / n,
        b.exploring_for_nothing / n,
        b.exploring_paid / n
    );
    println!(
        "  empty-trip penalties paid (arrived before the end)  {:.2}",
        b.penalties_paid / n
    );
    println!(
        "  trips for nothing went   {:.2} of the way to the farthest depot out of view",
        b.reach_for_nothing / b.exploring_for_nothing.max(1.0)
    );
    Ok(())
}
