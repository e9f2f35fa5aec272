//! The decision buffer: one window's observation blocks, action records,
//! boundary observations and episode ends, joined per (episode, vehicle)
//! into sequences with rewards, advantages and returns.

use crate::gae::{SequenceEnd, ValueNorm, gae};
use shm_schemas::training::{EpisodeEnd, WindowEnd};
use shm_schemas::{ActionRecord, ObsReader};
use std::collections::{BTreeMap, HashMap};

/// (episode, vehicle, decision)
pub type DecisionKey = (u64, u32, u32);

/// An observation block copied out of its sample (u64 words keep it 8-aligned).
pub type Block = Vec<u64>;

pub fn reader(block: &Block) -> ObsReader<'_> {
    ObsReader::new_trusted(bytemuck::cast_slice(block)).expect("a block checked when it was copied")
}

/// What one window brought.
#[derive(Default)]
pub struct WindowData {
    pub obs: HashMap<DecisionKey, Block>,
    pub actions: HashMap<DecisionKey, ActionRecord>,
    pub boundary: HashMap<(u64, u32), Block>,
    pub ends: HashMap<(u64, u32), EpisodeEnd>,
    pub end: Option<WindowEnd>,
    /// Observations received twice, unreadable, or action records for no observation.
    pub refused: u64,
}

/// A vehicle's consecutive usable decisions in a window.
struct Run {
    keys: Vec<DecisionKey>,
    /// The successor's reward for the last decision, and what follows it.
    tail: Option<(f32, Tail)>,
}

enum Tail {
    Done,
    /// The value of the last decision, dropped off the run.
    Value(f32),
    /// Value of this block, to compute.
    Compute(usize),
}

impl WindowData {
    /// An observation block answered in the window (a second copy of one
    /// decision, or an unreadable block, is refused and counted).
    pub fn add_observation(&mut self, words: &[u64]) {
        match ObsReader::new(bytemuck::cast_slice(words)) {
            Ok(o) => {
                let h = o.header();
                if self
                    .obs
                    .insert((h.episode, h.vehicle, h.decision), words.to_vec())
                    .is_some()
                {
                    self.refused += 1;
                }
            }
            Err(_) => self.refused += 1,
        }
    }

    /// An action record; the first answer to a decision stands, as in the daemon.
    pub fn add_action(&mut self, a: &ActionRecord) {
        self.actions
            .entry((a.episode, a.vehicle, a.decision))
            .or_insert(*a);
    }

    /// A vehicle's boundary observation.
    pub fn add_boundary(&mut self, words: &[u64]) {
        match ObsReader::new(bytemuck::cast_slice(words)) {
            Ok(o) => {
                let h = o.header();
                self.boundary.insert((h.episode, h.vehicle), words.to_vec());
            }
            Err(_) => self.refused += 1,
        }
    }

    /// A vehicle's close of an episode.
    pub fn add_end(&mut self, e: &EpisodeEnd) {
        self.ends.insert((e.episode, e.vehicle), *e);
    }
}

/// One decision ready for the update.
pub struct Sample {
    pub key: DecisionKey,
    pub block: Block,
    pub depot: u32,
    /// log pi(depot) under the acting version, as the learner computes it.
    pub log_prob: f32,
    /// The acting version's critic output, as the learner computes it
    /// (normalised when value normalisation is on).
    pub value: f32,
    pub reward: f32,
    pub advantage: f32,
    /// The value target, in reward units.
    pub ret: f32,
}

/// Why published decisions were not trained on (each counted).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Dropped {
    /// The daemon played the fallback: no action record came (timeout or refusal).
    pub no_action: u64,
    /// The record names another policy version than the window's.
    pub stale_version: u64,
    /// Nothing tells what the decision earned (no later observation, boundary or episode end).
    pub no_successor: u64,
    /// Blocks that did not read as observations.
    pub unreadable: u64,
    /// The record names a depot its world does not have: the daemon refused
    /// it and played the fallback, so the record is not what was played.
    #[serde(default)]
    pub bad_depot: u64,
}

impl Dropped {
    pub fn total(&self) -> u64 {
        self.no_action + self.stale_version + self.no_successor + self.unreadable + self.bad_depot
    }
    pub fn add(&mut self, o: &Dropped) {
        self.no_action += o.no_action;
        self.stale_version += o.stale_version;
        self.no_successor += o.no_successor;
        self.unreadable += o.unreadable;
        self.bad_depot += o.bad_depot;
    }
}

/// An episode that ended in the window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeSummary {
    pub episode: u64,
    pub fleet_reward: f32,
    pub requests: u32,
    pub delivered: u32,
}

/// A window made ready: its samples, and what could not be used.
pub struct Batch {
    pub samples: Vec<Sample>,
    pub dropped: Dropped,
    pub episodes: Vec<EpisodeSummary>,
    /// max |log pi_worker - log pi_learner| over the window's decisions (a
    /// NaN record counts as infinite): rounding only (a worker pads its
    /// batches as they come), or a worker that runs another network.
    pub acting_log_prob_gap: f64,
}

/// What the learner computes for one block: the log-probability of the
/// depot asked for (0 where none is) and the critic's output.
pub type Evaluated = (f32, f32);

impl WindowData {
    /// The episodes that ended in the window, in index order.
    pub fn episodes(&self) -> Vec<EpisodeSummary> {
        let mut by: BTreeMap<u64, EpisodeSummary> = BTreeMap::new();
        for e in self.ends.values() {
            by.entry(e.episode).or_insert(EpisodeSummary {
                episode: e.episode,
                fleet_reward: e.fleet_reward,
                requests: e.requests,
                delivered: e.delivered,
            });
        }
        by.into_values().collect()
    }

    /// Joins the window into samples. `evaluate` runs the acting version
    /// (the learner's network before the update) on blocks in order, each
    /// with the depot chosen there if any: every log-probability and value
    /// the update uses comes from it, not from the action records. So the
    /// update depends only on what was observed, chosen and earned, never
    /// on how a worker happened to batch its graphs (padding moves float
    /// sums in the last bit), and one command trains one model.
    pub fn assemble(
        mut self,
        version: u64,
        gamma: f32,
        lambda: f32,
        norm: Option<&ValueNorm>,
        evaluate: impl FnOnce(&[&Block], &[Option<u32>]) -> Vec<Evaluated>,
    ) -> Batch {
        let mut dropped = Dropped::default();
        let episodes = self.episodes();
        let (runs, to_value) = self.runs(version, &mut dropped);
        // One pass over every decision of the runs, then the successors, in
        // the runs' order (episode, vehicle, decision): the same window
        // gives the same passes.
        let run_keys: Vec<DecisionKey> = runs.iter().flat_map(|r| r.keys.iter().copied()).collect();
        let mut refs: Vec<&Block> = run_keys.iter().map(|k| &self.obs[k]).collect();
        let mut chosen: Vec<Option<u32>> = run_keys
            .iter()
            .map(|k| Some(self.actions[k].depot))
            .collect();
        refs.extend(to_value.iter());
        chosen.extend(to_value.iter().map(|_| None));
        let evaluated = if refs.is_empty() {
            Vec::new()
        } else {
            evaluate(&refs, &chosen)
        };
        assert_eq!(evaluated.len(), refs.len(), "one evaluation a block");
        let acting: HashMap<DecisionKey, Evaluated> = run_keys
            .iter()
            .copied()
            .zip(evaluated.iter().copied())
            .collect();
        let computed: Vec<f32> = evaluated[run_keys.len()..].iter().map(|e| e.1).collect();
        let acting_log_prob_gap = acting
            .iter()
            .map(|(k, e)| (self.actions[k].log_prob - e.0).abs() as f64)
            .map(|g| if g.is_nan() { f64::INFINITY } else { g })
            .fold(0.0, f64::max);
        let real = |x: f32| norm.map_or(x, |n| n.denormalize(x));
        let mut samples = Vec::new();
        for run in runs {
            self.samples_of(
                run,
                &acting,
                &computed,
                real,
                (gamma, lambda),
                &mut dropped,
                &mut samples,
            );
        }
        Batch {
            samples,
            dropped,
            episodes,
            acting_log_prob_gap,
        }
    }

    /// Each vehicle's usable decisions as runs of consecutive ones, each
    /// with what follows its last; and the successors' blocks whose value
    /// is still to compute.
    fn runs(&self, version: u64, dropped: &mut Dropped) -> (Vec<Run>, Vec<Block>) {
        let mut by_vehicle: BTreeMap<(u64, u32), Vec<u32>> = BTreeMap::new();
        for &(e, v, d) in self.obs.keys() {
            by_vehicle.entry((e, v)).or_default().push(d);
        }
        let mut to_value: Vec<Block> = Vec::new();
        let mut runs = Vec::new();
        for ((e, v), mut ds) in by_vehicle {
            ds.sort_unstable();
            let mut current: Vec<DecisionKey> = Vec::new();
            for (i, &d) in ds.iter().enumerate() {
                let key = (e, v, d);
                let usable = self.usable(key, version, dropped);
                if usable {
                    current.push(key);
                }
                let next_in_window = ds.get(i + 1) == Some(&(d + 1));
                if (!usable || !next_in_window) && !current.is_empty() {
                    let last = current.last().unwrap().2;
                    let tail = if !usable {
                        // This decision is the run's successor, its value unknown.
                        Some(self.successor(&self.obs[&key], &mut to_value))
                    } else if let Some(end) =
                        self.ends.get(&(e, v)).filter(|x| x.decisions == last + 1)
                    {
                        Some((end.final_reward, Tail::Done))
                    } else {
                        self.boundary
                            .get(&(e, v))
                            .filter(|b| reader(b).header().decision == last + 1)
                            .map(|b| self.successor(b, &mut to_value))
                    };
                    runs.push(Run {
                        keys: std::mem::take(&mut current),
                        tail,
                    });
                }
            }
        }
        (runs, to_value)
    }

    /// Whether the decision can be trained on (each reason against counted).
    fn usable(&self, key: DecisionKey, version: u64, dropped: &mut Dropped) -> bool {
        match self.actions.get(&key) {
            None => dropped.no_action += 1,
            Some(a) if a.policy_version as u64 != version => dropped.stale_version += 1,
            Some(a) if a.depot >= reader(&self.obs[&key]).header().n_depots as u32 => {
                dropped.bad_depot += 1
            }
            Some(_) => return true,
        }
        false
    }

    /// A run's successor block: its reward for the run's last decision, and
    /// its value to compute.
    fn successor(&self, block: &Block, to_value: &mut Vec<Block>) -> (f32, Tail) {
        let reward = reader(block).header().prev_reward;
        to_value.push(block.clone());
        (reward, Tail::Compute(to_value.len() - 1))
    }

    /// A run's samples with their rewards, advantages and returns.
    #[allow(clippy::too_many_arguments)]
    fn samples_of(
        &mut self,
        mut run: Run,
        acting: &HashMap<DecisionKey, Evaluated>,
        computed: &[f32],
        real: impl Fn(f32) -> f32,
        (gamma, lambda): (f32, f32),
        dropped: &mut Dropped,
        samples: &mut Vec<Sample>,
    ) {
        let (last_reward, tail) = match run.tail.take() {
            Some(t) => t,
            None => {
                // Nothing says what the last decision earned: it goes, and
                // the rest bootstrap from its value.
                let k = run.keys.pop().expect("runs are not empty");
                dropped.no_successor += 1;
                if run.keys.is_empty() {
                    return;
                }
                let v = acting[&k].1;
                let r = reader(&self.obs[&k]).header().prev_reward;
                (r, Tail::Value(v))
            }
        };
        let end = match tail {
            Tail::Done => SequenceEnd::Done,
            Tail::Value(v) => SequenceEnd::Bootstrap(real(v)),
            Tail::Compute(i) => SequenceEnd::Bootstrap(real(computed[i])),
        };
        // Decision i's reward is the prev_reward of decision i + 1.
        let n = run.keys.len();
        let mut rewards = Vec::with_capacity(n);
        for i in 1..n {
            rewards.push(reader(&self.obs[&run.keys[i]]).header().prev_reward);
        }
        rewards.push(last_reward);
        let values: Vec<f32> = run.keys.iter().map(|k| real(acting[k].1)).collect();
        let (adv, ret) = gae(&rewards, &values, end, gamma, lambda);
        for (i, key) in run.keys.iter().enumerate() {
            let (log_prob, value) = acting[key];
            samples.push(Sample {
                key: *key,
                block: self.obs.remove(key).expect("every run key has its block"),
                depot: self.actions[key].depot,
                log_prob,
                value,
                reward: rewards[i],
                advantage: adv[i],
                ret: ret[i],
            });
        }
    }
}
