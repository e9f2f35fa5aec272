//! One world of a thread: its slot (the world, its episode, its state
//! between the daemon and the agent) and how it steps to its next active
//! timestep, whatever the mode.

use super::*;

/// An observation sent and not yet answered.
pub(super) struct Outstanding {
    pub(super) vehicle: VehicleId,
    pub(super) decision: u32,
    pub(super) answer: Option<NodeId>,
}

/// Where a world stands between the daemon and its agent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum SlotState {
    /// Fresh, or its decisions were just applied: it steps to its next
    /// active timestep.
    Ready,
    /// Its deciders are known, their observations not yet sent.
    Unsent,
    /// Training: its share of window `w` is reached and its boundary
    /// observations sent; its deciders wait for the next window.
    Held(u64),
    /// Its deciders' observations are out; their answers are awaited.
    Awaiting,
    /// No episode is left for it.
    Done,
}

impl SlotState {
    /// Deciders known, observations not yet sent (held or not).
    pub(super) fn unsent(self) -> bool {
        matches!(self, SlotState::Unsent | SlotState::Held(_))
    }
}

pub(super) struct Slot {
    pub(super) id: u32,
    pub(super) world: World,
    /// The episode being played, if any.
    pub(super) episode: Option<u64>,
    pub(super) outstanding: Vec<Outstanding>,
    pub(super) answered: usize,
    pub(super) sent_at: Instant,
    pub(super) state: SlotState,
    /// Training: episodes this world has started.
    pub(super) played: u64,
    /// Training: (window, decisions this world published in it).
    pub(super) in_window: (u64, u64),
    /// Set when the run records a replay.
    pub(super) recorder: Option<Recorder>,
}

/// A world's slot: fresh, or as a resumed run's checkpoint left it (at an
/// active timestep, its deciders' observations not yet sent).
pub(super) fn new_slot(plan: &RunPlan, id: u32) -> Result<Slot, DaemonError> {
    let mut slot = Slot {
        id,
        world: World::new(plan.config.clone()),
        episode: None,
        outstanding: Vec::new(),
        answered: 0,
        sent_at: Instant::now(),
        state: SlotState::Ready,
        played: 0,
        in_window: (crate::NO_WINDOW, 0),
        recorder: plan.record.as_ref().map(|_| Recorder::default()),
    };
    let Some(state) = plan.resume.as_ref().and_then(|r| r.worlds.get(&id)) else {
        return Ok(slot);
    };
    slot.world = state
        .restore(&plan.config)
        .map_err(|source| DaemonError::WorldState { world: id, source })?;
    slot.episode = state.episode;
    slot.played = state.played;
    if state.episode.is_some() {
        slot.outstanding = slot
            .world
            .deciders()
            .iter()
            .map(|&vehicle| Outstanding {
                vehicle,
                decision: 0,
                answer: None,
            })
            .collect();
        slot.state = SlotState::Unsent;
    }
    Ok(slot)
}

/// The fallback for a missing or refused action: the vehicle's nearest
/// depot (its own, when it is at one: it waits a dt).
pub(super) fn fallback(world: &mut World, vehicle: VehicleId) -> NodeId {
    let node = world.vehicles()[vehicle as usize].node;
    world.depots_by_distance(node)[0]
}

/// Advances one world to its next active timestep, finishing episodes (and
/// starting the next) on the way. Returns whether deciders wait there; false
/// once no episode is left.
pub(super) fn advance(
    plan: &RunPlan,
    shared: &SharedRun,
    slot: &mut Slot,
    outcomes: Option<&WordsPublisher>,
    result: &mut ThreadResult,
) -> Result<bool, DaemonError> {
    loop {
        if slot.episode.is_none() {
            let end = episodes_end(plan);
            let Some(next) = shared.episodes().start(series_next(plan, slot), end) else {
                return Ok(false);
            };
            slot.played += 1;
            slot.world.reset(plan.seed, next, slot.id);
            slot.episode = Some(next);
            if let Some(r) = &mut slot.recorder {
                r.start(next, slot.id);
            }
        }
        match slot.world.next_deciders() {
            Some(deciders) => {
                // The outstanding list doubles as the deciders' list: no copy a timestep.
                slot.outstanding.clear();
                slot.outstanding
                    .extend(deciders.iter().map(|&vehicle| Outstanding {
                        vehicle,
                        decision: 0,
                        answer: None,
                    }));
                return Ok(true);
            }
            None => {
                let episode = slot.episode.take().expect("an episode was playing");
                if let Some(o) = outcomes {
                    send_episode_end(&slot.world, episode, slot.id, o)?;
                    shared.window_episodes.fetch_add(1, Ordering::SeqCst);
                }
                if slot.world.check_state().is_err() {
                    result.unbalanced += 1;
                }
                let then = series_next(plan, slot).filter(|&e| e < episodes_end(plan));
                shared
                    .episodes()
                    .end(episode, slot.world.stats().clone(), then);
                if let Some(r) = &mut slot.recorder {
                    r.finish(slot.world.stats());
                    result.records.append(&mut r.done);
                }
                shared.episodes_done.fetch_add(1, Ordering::SeqCst);
            }
        }
    }
}

/// Training and batched runs give each world a fixed series of episodes
/// (first + w, first + w + N, ...), so what a world plays, and a window's
/// contents, do not depend on how its threads are timed: the world's next
/// one. Rollouts hand the next episode to whichever world asks.
pub(super) fn series_next(plan: &RunPlan, slot: &Slot) -> Option<u64> {
    plan.mode.keyed_series().then(|| {
        crate::window::series_episode(plan.first_episode, plan.worlds, slot.id, slot.played)
    })
}

/// One past the run's last episode.
pub(super) fn episodes_end(plan: &RunPlan) -> u64 {
    plan.first_episode.saturating_add(plan.episodes)
}

/// Every vehicle's close of an episode, one sample.
pub(super) fn send_episode_end(
    world: &World,
    episode: u64,
    slot: u32,
    outcomes: &WordsPublisher,
) -> Result<(), DaemonError> {
    let records = crate::window::episode_ends(world, episode, slot);
    Ok(transport::send_words(
        outcomes,
        bytemuck::cast_slice(&records),
    )?)
}
