//! In-process evaluation: play episodes with a policy and summarise them in
//! SPEC's metrics (mean +- std over episodes).

use crate::baselines::{Baseline, Greedy, Odla, RandomPolicy};
use crate::config::Config;
use crate::observation::{ObsScratch, layout_for};
use crate::policy::{ActionChoice, Policy, decision_key};
use crate::replay::{Recorder, Replay};
use crate::world::{Decision, EpisodeStats, VehicleId, World};
use serde::{Deserialize, Serialize};
use shm_schemas::{ObsBuffer, ObsReader};

/// Who decides: a POSG policy from observations, or the centralised ODLA.
pub enum Controller {
    Posg(Box<dyn Policy>),
    Odla(Odla),
}

/// A name that is no reference policy.
#[derive(Debug, thiserror::Error)]
#[error("unknown policy `{name}`; known: {}", Baseline::ALL.map(Baseline::name).join(", "))]
pub struct UnknownBaseline {
    pub name: String,
}

impl Controller {
    /// A reference policy by its name.
    pub fn baseline(name: &str) -> Result<Controller, UnknownBaseline> {
        match Baseline::from_name(name) {
            Some(b) => Ok(Controller::of(b)),
            None => Err(UnknownBaseline { name: name.into() }),
        }
    }

    pub fn of(baseline: Baseline) -> Controller {
        match baseline {
            Baseline::Random => Controller::Posg(Box::new(RandomPolicy)),
            Baseline::Greedy => Controller::Posg(Box::new(Greedy)),
            Baseline::Odla => Controller::Odla(Odla::default()),
        }
    }
}

/// Plays episodes in one world, reusing every buffer between them.
pub struct Runner {
    pub world: World,
    seed: u64,
    buffers: Vec<ObsBuffer>,
    scratch: ObsScratch,
    choices: Vec<ActionChoice>,
    draws: Vec<u64>,
    decisions: Vec<(VehicleId, Decision)>,
    deciders: Vec<VehicleId>,
    /// Set to record every episode [`Runner::play`] plays.
    pub recorder: Option<Recorder>,
}

impl Runner {
    pub fn new(cfg: &Config, seed: u64) -> Runner {
        Runner {
            world: World::new(cfg.clone()),
            seed,
            buffers: Vec::new(),
            scratch: ObsScratch::default(),
            choices: Vec::new(),
            draws: Vec::new(),
            decisions: Vec::new(),
            deciders: Vec::new(),
            recorder: None,
        }
    }

    /// Plays episode `episode` (its seed derives from the run seed and this
    /// index alone) to the end.
    pub fn play(&mut self, controller: &mut Controller, episode: u64) -> EpisodeStats {
        self.world.reset(self.seed, episode, 0);
        if let Some(r) = &mut self.recorder {
            r.start(episode, 0);
        }
        while self.world.next_deciders().is_some() {
            self.decide(controller);
        }
        if let Some(r) = &mut self.recorder {
            r.finish(self.world.stats());
        }
        self.world.stats().clone()
    }

    /// Decides for every vehicle deciding at the current active timestep
    /// (after `world.next_deciders()` returned them) and applies it.
    pub fn decide(&mut self, controller: &mut Controller) {
        self.decide_with(controller, |_, _| {});
    }

    /// As [`Runner::decide`], with `amend` shown the world and the decisions
    /// (one a decider, in `world.deciders()` order) before they apply: a
    /// probe's hook (examples/reward-breakdown), never a policy's.
    pub fn decide_with(
        &mut self,
        controller: &mut Controller,
        amend: impl FnOnce(&World, &mut [(VehicleId, Decision)]),
    ) {
        let episode = self.world.episode();
        let mut deciders = std::mem::take(&mut self.deciders);
        deciders.clear();
        deciders.extend_from_slice(self.world.deciders());
        self.decisions.clear();
        match controller {
            Controller::Odla(odla) => odla.plan(&self.world, &mut self.decisions),
            Controller::Posg(policy) => {
                let layout = layout_for(self.world.config());
                while self.buffers.len() < deciders.len() {
                    self.buffers.push(ObsBuffer::new(layout));
                }
                self.draws.clear();
                for (i, &v) in deciders.iter().enumerate() {
                    let mut w = self.buffers[i].writer();
                    self.world.observe(v, &mut w, &mut self.scratch);
                    let decision = self.world.vehicles()[v as usize].decisions;
                    self.draws
                        .push(decision_key(self.seed, episode, v, decision));
                }
                let readers: Vec<ObsReader<'_>> = self.buffers[..deciders.len()]
                    .iter()
                    .map(|b| b.reader_trusted().expect("the world writes valid blocks"))
                    .collect();
                policy.act_batch(&readers, &self.draws, &mut self.choices);
                self.decisions.extend(
                    deciders
                        .iter()
                        .zip(&self.choices)
                        .map(|(&v, c)| (v, Decision::Depot(c.depot))),
                );
            }
        }
        amend(&self.world, &mut self.decisions);
        let time = self.world.time();
        self.world
            .apply(&self.decisions)
            .expect("baseline decisions are valid");
        if let Some(r) = &mut self.recorder {
            r.step(time, &self.decisions);
        }
        self.deciders = deciders;
    }

    /// Starts episode `episode` and plays it up to the first active timestep
    /// at or after `time`, without deciding there; false if it ended first.
    pub fn play_until(&mut self, controller: &mut Controller, episode: u64, time: u32) -> bool {
        self.world.reset(self.seed, episode, 0);
        while self.world.next_deciders().is_some() {
            if self.world.time() >= time {
                return true;
            }
            self.decide(controller);
        }
        false
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeanStd {
    pub mean: f64,
    /// Population standard deviation (numpy's default, ddof = 0).
    pub std: f64,
}

impl std::fmt::Display for MeanStd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.1} +- {:.1}", self.mean, self.std)
    }
}

/// SPEC's evaluation metrics over a set of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalReport {
    pub policy: String,
    pub episodes: u64,
    pub decisions: u64,
    pub decisions_per_s: f64,
    pub requests: MeanStd,
    pub fulfilment_pct: MeanStd,
    pub fleet_reward: MeanStd,
    pub reward_by_class: [MeanStd; 3],
    pub arrivals_by_size: [u64; 3],
    /// Every drawn request by size, dropped ones included (policy-free).
    pub arrivals_drawn_by_size: [u64; 3],
    pub dropped_requests: u64,
    pub delivered: u64,
    pub seed: u64,
}

/// Welford's running mean and variance (population), fed in episode order.
#[derive(Clone, Copy, Debug, Default)]
struct Running {
    n: u64,
    mean: f64,
    m2: f64,
}

impl Running {
    fn add(&mut self, x: f64) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x - self.mean);
    }
    fn get(&self) -> MeanStd {
        if self.n == 0 {
            return MeanStd::default();
        }
        MeanStd {
            mean: self.mean,
            std: (self.m2 / self.n as f64).max(0.0).sqrt(),
        }
    }
}

/// An [`EvalReport`] built one episode at a time, holding no episode: a run
/// of any length takes the same memory. Fed in episode order, it gives the
/// same figures whoever played the episodes.
#[derive(Clone, Debug, Default)]
pub struct ReportBuilder {
    episodes: u64,
    decisions: u64,
    arrivals_by_size: [u64; 3],
    drawn_by_size: [u64; 3],
    dropped: u64,
    delivered: u64,
    requests: Running,
    fulfilment: Running,
    fleet_reward: Running,
    by_class: [Running; 3],
}

impl ReportBuilder {
    pub fn add(&mut self, s: &EpisodeStats) {
        self.episodes += 1;
        self.decisions += s.decisions;
        for i in 0..3 {
            self.arrivals_by_size[i] += s.arrivals_by_size[i];
            self.drawn_by_size[i] += s.drawn_by_size[i];
            self.by_class[i].add(s.reward_by_class[i]);
        }
        self.dropped += s.dropped;
        self.delivered += s.delivered;
        self.requests.add(s.requests as f64);
        self.fulfilment.add(s.fulfilment_pct());
        self.fleet_reward.add(s.fleet_reward);
    }

    pub fn finish(&self, policy: &str, seed: u64, seconds: f64) -> EvalReport {
        EvalReport {
            policy: policy.to_string(),
            episodes: self.episodes,
            decisions: self.decisions,
            decisions_per_s: if seconds > 0.0 {
                self.decisions as f64 / seconds
            } else {
                0.0
            },
            requests: self.requests.get(),
            fulfilment_pct: self.fulfilment.get(),
            fleet_reward: self.fleet_reward.get(),
            reward_by_class: self.by_class.map(|r| r.get()),
            arrivals_by_size: self.arrivals_by_size,
            arrivals_drawn_by_size: self.drawn_by_size,
            dropped_requests: self.dropped,
            delivered: self.delivered,
            seed,
        }
    }
}

impl EvalReport {
    /// Percent of entered requests of each size.
    pub fn arrival_split_pct(&self) -> [f64; 3] {
        let total: u64 = self.arrivals_by_size.iter().sum();
        self.arrivals_by_size.map(|n| {
            if total == 0 {
                0.0
            } else {
                100.0 * n as f64 / total as f64
            }
        })
    }
}

impl std::fmt::Display for EvalReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let split = self.arrival_split_pct();
        writeln!(f, "policy            {}", self.policy)?;
        writeln!(f, "episodes          {}", self.episodes)?;
        writeln!(
            f,
            "decisions         {} ({:.0}/s)",
            self.decisions, self.decisions_per_s
        )?;
        writeln!(f, "payload requests  {}", self.requests)?;
        writeln!(f, "fulfilment %      {}", self.fulfilment_pct)?;
        writeln!(f, "fleet reward      {}", self.fleet_reward)?;
        for (c, r) in self.reward_by_class.iter().enumerate() {
            writeln!(f, "reward V{}         {}", c + 1, r)?;
        }
        writeln!(
            f,
            "arrivals by size  {} / {} / {}  ({:.1} / {:.1} / {:.1} %)",
            self.arrivals_by_size[0],
            self.arrivals_by_size[1],
            self.arrivals_by_size[2],
            split[0],
            split[1],
            split[2]
        )?;
        write!(f, "dropped requests  {}", self.dropped_requests)
    }
}

/// Plays episodes `0..episodes` in-process with a built-in baseline.
pub fn evaluate(
    cfg: &Config,
    policy: &str,
    episodes: u64,
    seed: u64,
    progress: impl FnMut(u64),
) -> Result<EvalReport, UnknownBaseline> {
    let mut controller = Controller::baseline(policy)?;
    Ok(evaluate_with(
        cfg,
        &mut controller,
        policy,
        episodes,
        seed,
        progress,
    ))
}

/// Plays episodes `0..episodes` in-process; `progress` is called after each.
pub fn evaluate_with(
    cfg: &Config,
    controller: &mut Controller,
    name: &str,
    episodes: u64,
    seed: u64,
    progress: impl FnMut(u64),
) -> EvalReport {
    evaluate_recording(cfg, controller, name, episodes, seed, None, progress)
}

/// As [`evaluate_with`], appending each episode's record to `replay`.
pub fn evaluate_recording(
    cfg: &Config,
    controller: &mut Controller,
    name: &str,
    episodes: u64,
    seed: u64,
    replay: Option<&mut Replay>,
    mut progress: impl FnMut(u64),
) -> EvalReport {
    let mut runner = Runner::new(cfg, seed);
    runner.recorder = replay.is_some().then(Recorder::default);
    let start = std::time::Instant::now();
    let mut report = ReportBuilder::default();
    for e in 0..episodes {
        report.add(&runner.play(controller, e));
        progress(e + 1);
    }
    if let (Some(replay), Some(r)) = (replay, runner.recorder.take()) {
        replay.episodes.extend(r.done);
    }
    report.finish(name, seed, start.elapsed().as_secs_f64())
}
