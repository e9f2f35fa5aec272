//! A training run's worlds stepped in the caller's process, with the
//! caller's policy: `skyfleet train --serial` (Sample Factory's serial
//! mode). No shared memory, no threads, no other process; each window holds
//! exactly what the daemon's would (the rules of [`crate::window`]): the
//! same decisions, boundary observations and episode ends, so the learner
//! trains the same run.

use crate::checkpoint::{self, CheckpointPlan, Resumed, WorldState};
use crate::window;
use shm_schemas::training::{EpisodeEnd, WindowEnd};
use shm_schemas::{ActionRecord, ObsHeader, ObsLayout, ObsReader};
use world::observation::ObsScratch;
use world::world::{Decision, NodeId, VehicleId};
use world::{ActionChoice, World, decision_key};

/// Why the serial worlds cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum SerialError {
    /// An observation block could not be written or read back.
    #[error("world {world}: an observation: {source}")]
    Observation {
        world: u32,
        #[source]
        source: shm_schemas::SchemaError,
    },
    /// A world refused the decisions it was given.
    #[error("world {world}: {source}")]
    Decisions {
        world: u32,
        #[source]
        source: world::world::DecisionError,
    },
    /// A checkpoint holds no state for a world of the run.
    #[error("world {world}: the checkpoint has no state for this world")]
    NoState { world: u32 },
    /// A checkpoint's world could not be restored.
    #[error("world {world}: the checkpoint: {source}")]
    Restore {
        world: u32,
        #[source]
        source: world::RestoreError,
    },
    /// Writing the worlds' states beside the learner's checkpoint.
    #[error(transparent)]
    Checkpoint(#[from] crate::DaemonError),
}

/// What one window brought, as the daemon would have sent it.
#[derive(Default)]
pub struct WindowParts {
    /// Observation blocks answered in the window (u64 words: 8-aligned).
    pub observations: Vec<Vec<u64>>,
    pub actions: Vec<ActionRecord>,
    /// Every vehicle's observation where its world held.
    pub boundary: Vec<Vec<u64>>,
    pub ends: Vec<EpisodeEnd>,
    pub end: WindowEnd,
}

struct SerialWorld {
    id: u32,
    world: World,
    episode: Option<u64>,
    played: u64,
    /// Deciders waiting at the world's active timestep (held from the last
    /// window, or just reached); empty: the world must advance.
    deciders: Vec<VehicleId>,
}

/// The worlds of a training run.
pub struct SerialWorlds {
    layout: ObsLayout,
    seed: u64,
    batch: u64,
    worlds: Vec<SerialWorld>,
    scratch: ObsScratch,
    choices: Vec<ActionChoice>,
    checkpoints: Option<CheckpointPlan>,
}

impl SerialWorlds {
    /// `worlds` worlds of `config`, episodes seeded by `seed`, windows of
    /// `batch` decisions (as `env-daemon --seed S --envs N --train-batch B`).
    pub fn new(config: &world::Config, seed: u64, worlds: u32, batch: u64) -> SerialWorlds {
        SerialWorlds {
            layout: world::observation::layout_for(config),
            seed,
            batch,
            worlds: (0..worlds)
                .map(|id| SerialWorld {
                    id,
                    world: World::new(config.clone()),
                    episode: None,
                    played: 0,
                    deciders: Vec::new(),
                })
                .collect(),
            scratch: ObsScratch::default(),
            choices: Vec::new(),
            checkpoints: None,
        }
    }

    /// Writes every world's state where the daemon would (`--checkpoint-dir`,
    /// `--checkpoint-every`): a serial run's checkpoints resume as the
    /// daemon's do, in either mode.
    pub fn with_checkpoints(mut self, plan: CheckpointPlan) -> SerialWorlds {
        self.checkpoints = Some(plan);
        self
    }

    /// Every world as a checkpoint left it (at an active timestep, its
    /// deciders not yet answered).
    pub fn resume(&mut self, config: &world::Config, from: &Resumed) -> Result<(), SerialError> {
        for w in &mut self.worlds {
            let state = from
                .worlds
                .get(&w.id)
                .ok_or(SerialError::NoState { world: w.id })?;
            w.world = state
                .restore(config)
                .map_err(|source| SerialError::Restore {
                    world: w.id,
                    source,
                })?;
            w.episode = state.episode;
            w.played = state.played;
            w.deciders.clear();
            if state.episode.is_some() {
                w.deciders.extend_from_slice(w.world.deciders());
            }
        }
        Ok(())
    }

    /// Window `version`, its decisions chosen by `policy` (that version).
    /// The worlds go in rounds, one active timestep each, their deciders
    /// in one batch (as an agent-worker takes whatever is pending): the
    /// windows do not depend on it, each world's play being its own.
    pub fn play_window(
        &mut self,
        version: u64,
        policy: &mut dyn world::Policy,
    ) -> Result<WindowParts, SerialError> {
        let mut parts = WindowParts::default();
        let quota = window::quota(self.batch, self.worlds.len() as u32);
        let n_worlds = self.worlds.len() as u32;
        let mut sent = vec![0u64; self.worlds.len()];
        let mut held = vec![false; self.worlds.len()];
        while held.iter().any(|h| !h) {
            // This round's deciders: (world, blocks from, blocks to).
            let mut round = Vec::new();
            for (i, w) in self.worlds.iter_mut().enumerate() {
                if held[i] {
                    continue;
                }
                if w.deciders.is_empty() {
                    w.advance(n_worlds, self.seed, &mut parts);
                }
                if sent[i] >= quota {
                    // Held: its deciders wait for the next window.
                    held[i] = true;
                    w.boundary(&self.layout, version, &mut self.scratch, &mut parts)?;
                    continue;
                }
                sent[i] += w.deciders.len() as u64;
                let from = parts.observations.len();
                for v in std::mem::take(&mut w.deciders) {
                    let block = observe(&self.layout, w, v, &mut self.scratch, |h| {
                        h.policy_version = version as u32
                    })?;
                    parts.observations.push(block);
                }
                round.push((i, from, parts.observations.len()));
            }
            let Some(&(_, first, _)) = round.first() else {
                continue;
            };
            self.decide(first, version, policy, &mut parts);
            for (i, from, to) in round {
                let decisions: Vec<(VehicleId, Decision)> = parts.actions[from..to]
                    .iter()
                    .map(|a| (a.vehicle as VehicleId, Decision::Depot(a.depot as NodeId)))
                    .collect();
                let w = &mut self.worlds[i];
                w.world
                    .apply(&decisions)
                    .map_err(|source| SerialError::Decisions {
                        world: w.id,
                        source,
                    })?;
            }
        }
        parts.end.version = version;
        parts.end.decisions = parts.observations.len() as u64;
        parts.end.boundary = parts.boundary.len() as u64;
        self.save_states(version)?;
        Ok(parts)
    }

    /// `policy`'s choices for the observations from `first` on, as action
    /// records in the same order.
    fn decide(
        &mut self,
        first: usize,
        version: u64,
        policy: &mut dyn world::Policy,
        parts: &mut WindowParts,
    ) {
        let readers: Vec<ObsReader<'_>> = parts.observations[first..]
            .iter()
            .map(|b| {
                ObsReader::new_trusted(bytemuck::cast_slice(b))
                    .expect("a block this stepper wrote reads back")
            })
            .collect();
        let draws: Vec<u64> = readers
            .iter()
            .map(|r| {
                let h = r.header();
                decision_key(self.seed, h.episode, h.vehicle, h.decision)
            })
            .collect();
        policy.act_batch(&readers, &draws, &mut self.choices);
        for (r, c) in readers.iter().zip(&self.choices) {
            let (depot, version) = (c.depot as u32, version as u32);
            parts.actions.push(ActionRecord::chosen(
                r.header(),
                depot,
                c.log_prob,
                c.value,
                version,
            ));
        }
    }
}

impl SerialWorlds {
    /// The learner's checkpoint of version `window + 1` pairs with the
    /// worlds as this window closes.
    fn save_states(&self, window: u64) -> Result<(), SerialError> {
        let Some((c, version)) = self
            .checkpoints
            .as_ref()
            .and_then(|c| Some((c, c.due_after(window)?)))
        else {
            return Ok(());
        };
        for w in &self.worlds {
            let state = WorldState::of(w.id, w.episode, w.played, &w.world);
            checkpoint::save(&c.dir, version, &state)?;
        }
        Ok(())
    }
}

impl SerialWorld {
    /// On to the next active timestep, closing episodes (and starting the
    /// next of the world's series) on the way.
    fn advance(&mut self, worlds: u32, seed: u64, parts: &mut WindowParts) {
        loop {
            if self.episode.is_none() {
                let next = window::series_episode(0, worlds, self.id, self.played);
                self.played += 1;
                self.world.reset(seed, next, self.id);
                self.episode = Some(next);
            }
            if let Some(d) = self.world.next_deciders() {
                self.deciders.extend_from_slice(d);
                return;
            }
            let episode = self.episode.take().expect("an episode was playing");
            parts
                .ends
                .extend(window::episode_ends(&self.world, episode, self.id));
            parts.end.episodes += 1;
        }
    }

    /// Every vehicle's observation where the world holds at a window's close.
    fn boundary(
        &mut self,
        layout: &ObsLayout,
        version: u64,
        scratch: &mut ObsScratch,
        parts: &mut WindowParts,
    ) -> Result<(), SerialError> {
        for v in 0..self.world.vehicles().len() {
            let to_come = self.world.reward_to_come(v);
            let block = observe(layout, self, v as VehicleId, scratch, |h| {
                window::stamp_boundary(h, to_come, version)
            })?;
            parts.boundary.push(block);
        }
        Ok(())
    }
}

/// Vehicle `v`'s observation as a block of its own, its header then stamped.
fn observe(
    layout: &ObsLayout,
    w: &mut SerialWorld,
    v: VehicleId,
    scratch: &mut ObsScratch,
    stamp: impl FnOnce(&mut ObsHeader),
) -> Result<Vec<u64>, SerialError> {
    let mut block = vec![0u64; layout.words()];
    let bytes = bytemuck::cast_slice_mut(&mut block);
    window::write_observation(layout, &mut w.world, v, bytes, scratch, stamp).map_err(
        |source| SerialError::Observation {
            world: w.id,
            source,
        },
    )?;
    Ok(block)
}
