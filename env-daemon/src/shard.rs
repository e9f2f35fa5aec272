//! One daemon thread: the worlds of its shards, their observation streams
//! out and action streams in. A world waits only for its own vehicles'
//! actions; whichever world is answered first moves on first.

use crate::DaemonError;
use crate::backpressure::Readers;
use crate::checkpoint::{self, WorldState};
use crate::{Activity, Refusal, Rejections, RunPlan, SharedRun};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use shm_schemas::run::{self, ACTION_WORDS, EVENT_OBS_READY, EVENT_STOP};
use shm_schemas::training::EPISODE_END_WORDS;
use shm_schemas::transport::{
    self, EventListener, EventNotifier, ShardSizes, WordsPublisher, WordsService, WordsSubscriber,
};
use shm_schemas::{ActionRecord, ObsHeader, ObsLayout, ObsWriter};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use world::World;
use world::observation::ObsScratch;
use world::replay::{EpisodeRecord, Recorder};
use world::world::{Decision, NodeId, VehicleId};

/// An observation sent and not yet answered.
struct Outstanding {
    vehicle: VehicleId,
    decision: u32,
    answer: Option<NodeId>,
}

/// Where a world stands between the daemon and its agent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum SlotState {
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
    fn unsent(self) -> bool {
        matches!(self, SlotState::Unsent | SlotState::Held(_))
    }
}

struct Slot {
    id: u32,
    world: World,
    /// The episode being played, if any.
    episode: Option<u64>,
    outstanding: Vec<Outstanding>,
    answered: usize,
    sent_at: Instant,
    state: SlotState,
    /// Training: episodes this world has started.
    played: u64,
    /// Training: (window, decisions this world published in it).
    in_window: (u64, u64),
    /// Set when the run records a replay.
    recorder: Option<Recorder>,
}

/// Training only: a shard's boundary stream to the learner.
struct TrainingPorts {
    boundary: WordsPublisher,
}

struct ShardPorts {
    shard: u32,
    obs: WordsPublisher,
    training: Option<TrainingPorts>,
    /// Training and batched runs: every ended episode, a record a vehicle.
    outcomes: Option<WordsPublisher>,
    obs_ready: EventNotifier,
    actions: WordsSubscriber,
    slots: Vec<Slot>,
    /// Who reads this shard's streams, and what their full buffers cost.
    readers: Readers,
    /// Since when the agent has been silent while observations of its
    /// shard were outstanding: its last action batch, or the send that
    /// ended a time with nothing outstanding.
    quiet_since: Instant,
    /// An observation fell back for want of an answer, and no batch has
    /// come since: the agent's silence goes on counting across the resend.
    owes: bool,
    /// Observations its full buffer could not take since `quiet_since`: the
    /// agent is not reading (a slow one reads, so its buffer never fills).
    unread: u64,
    /// The streams the daemon publishes (obs, then boundary and outcomes
    /// when present); declared last, so they outlive the ports above.
    streams: Vec<WordsService>,
}

impl ShardPorts {
    /// Whether any of the shard's worlds waits for an answer.
    fn awaits_answers(&self) -> bool {
        self.slots
            .iter()
            .any(|s| s.state == SlotState::Awaiting && !s.outstanding.is_empty())
    }

    /// Learns who reads the shard's streams.
    fn learn_readers(&self) {
        for s in &self.streams {
            self.readers.learn(s);
        }
    }
}

/// A failed send of `shard`'s, in words: the reader that held it, if one did.
fn explain(readers: &Readers, streams: &[WordsService], shard: u32, e: DaemonError) -> DaemonError {
    let streams: Vec<&WordsService> = streams.iter().collect();
    match readers.stalled(&streams) {
        Some(why) => DaemonError::ReaderStalled { shard, why },
        None => e,
    }
}

/// What a thread hands back: finished episodes, and what it refused.
#[derive(Default)]
pub struct ThreadResult {
    pub rejections: Rejections,
    /// Observation batches answered (one per world per active timestep).
    pub round_trips: u64,
    /// Observations sent to the agent.
    pub published: u64,
    /// Episodes whose books did not balance at their end.
    pub unbalanced: u64,
    /// Recorded episodes (a run with a replay file).
    pub records: Vec<EpisodeRecord>,
}

/// Opens this thread's shards (services first, so agents can open them once
/// the metadata is out), waits for the go, then plays until every episode is
/// done or the run is aborted.
pub fn run_thread(
    plan: &RunPlan,
    shared: &SharedRun,
    thread: usize,
    shards: Vec<u32>,
) -> Result<ThreadResult, DaemonError> {
    let alive = |what: Activity| shared.pulses.beat(thread, what);
    alive(Activity::Playing);
    let node = transport::node(&run::daemon_node(&plan.run_id))?;
    let mut ports = Vec::new();
    // Kept apart from `ports`: the waitset borrows them while ports change.
    let mut listeners: Vec<EventListener> = Vec::new();
    // The services must outlive the ports made from them.
    let mut services = Vec::new();
    for &shard in &shards {
        alive(Activity::Playing);
        let (p, listener, kept) = open_shard(plan, shared, &node, thread, shard)?;
        ports.push(p);
        listeners.push(listener);
        services.push(kept);
    }
    // Fixed series: each world's episode in play (its next, or the resumed
    // one) is known before any world plays, so none is folded out of order.
    for slot in ports.iter().flat_map(|p| &p.slots) {
        if let Some(e) = slot.episode.or(series_next(plan, slot)) {
            shared.episodes().start(Some(e), episodes_end(plan));
        }
    }
    shared.services_ready.fetch_add(1, Ordering::SeqCst);
    while !shared.go.load(Ordering::SeqCst) {
        if shared.aborted() {
            return Ok(ThreadResult::default());
        }
        alive(Activity::Playing);
        std::thread::sleep(Duration::from_millis(2));
    }
    // A batched agent (subscribed before its hello, so before the go) is
    // sent one empty `outcomes` sample first: a reader maps a stream's
    // memory at its first sample, and one whose first end came just before
    // the daemon exited could no longer map it and lost that end.
    if plan.batched {
        for p in &ports {
            if let Some(o) = &p.outcomes {
                transport::send_words(o, &[])?;
            }
        }
    }
    let result = play(plan, shared, &alive, &mut ports, &listeners)?;
    // STOP at once (a batched agent waits for it), but the ports stay until
    // every thread is done: a sample is not lost with its publisher before
    // the agent has read it.
    for p in &ports {
        shared.shard_stopped(p.shard);
        let _ = p
            .obs_ready
            .notify_with_custom_event_id(EventId::new(EVENT_STOP));
    }
    shared.threads_done.fetch_add(1, Ordering::SeqCst);
    while shared.threads_done.load(Ordering::SeqCst) < shared.threads.load(Ordering::SeqCst)
        && !shared.aborted()
    {
        alive(Activity::Playing);
        std::thread::sleep(Duration::from_millis(2));
    }
    drop(services);
    Ok(result)
}

/// What a shard's ports are made from, kept while they live.
type ShardServices = (
    WordsService,
    transport::EventService,
    transport::EventService,
);

/// One shard's services and ports, and its worlds' slots.
fn open_shard(
    plan: &RunPlan,
    shared: &SharedRun,
    node: &Node<transport::Ipc>,
    thread: usize,
    shard: u32,
) -> Result<(ShardPorts, EventListener, ShardServices), DaemonError> {
    let layout: ObsLayout = plan.layout;
    let worlds: Vec<u32> = (0..plan.worlds)
        .filter(|w| w % plan.shards == shard)
        .collect();
    let sizes = ShardSizes {
        obs_words: layout.words(),
        max_outstanding: (worlds.len() * plan.config.n_vehicles() as usize).max(1),
    };
    let readers = Readers::new(&plan.run_id, shared.abort_flag(), plan.bounds())
        .of_thread(shared.pulses.clone(), thread);
    let obs = if plan.batched {
        transport::create_obs_batched(node, &plan.run_id, shard)?
    } else {
        let readers = if plan.train_batch.is_some() { 2 } else { 1 };
        transport::create_obs(node, &plan.run_id, shard, sizes, readers)?
    };
    let actions = transport::create_actions(node, &plan.run_id, shard, sizes)?;
    let obs_ready = transport::create_event(node, &run::obs_ready_event(&plan.run_id, shard))?;
    let actions_ready =
        transport::create_event(node, &run::actions_ready_event(&plan.run_id, shard))?;
    let on_full = |what: &str, drops| readers.on_full(format!("shard {shard}'s {what}"), drops);
    let obs_publisher = if plan.batched {
        transport::obs_batch_publisher(&obs, sizes, on_full("observations", true))?
    } else {
        transport::obs_publisher(&obs, sizes, on_full("observations", true))?
    };
    let mut streams = vec![obs];
    let training = match plan.train_batch {
        Some(_) => {
            let boundary = transport::create_stream(
                node,
                &run::boundary_service(&plan.run_id, shard),
                sizes.max_outstanding,
            )?;
            let ports = TrainingPorts {
                boundary: transport::stream_publisher(
                    &boundary,
                    sizes.obs_words,
                    on_full("boundary observations", false),
                )?,
            };
            streams.push(boundary);
            Some(ports)
        }
        None => None,
    };
    let outcomes = if plan.train_batch.is_some() || plan.batched {
        // A pass ends at most one episode a world: room for two passes.
        let service = transport::create_stream(
            node,
            &run::outcomes_service(&plan.run_id, shard),
            (2 * worlds.len()).max(64),
        )?;
        let publisher = transport::stream_publisher(
            &service,
            EPISODE_END_WORDS * plan.config.n_vehicles() as usize,
            on_full("episode outcomes", false),
        )?;
        streams.push(service);
        Some(publisher)
    } else {
        None
    };
    let p = ShardPorts {
        shard,
        obs: obs_publisher,
        training,
        outcomes,
        obs_ready: obs_ready
            .notifier_builder()
            .create()
            .map_err(transport::ctx("obs-ready notifier"))?,
        actions: actions
            .subscriber_builder()
            .create()
            .map_err(transport::ctx("actions subscriber"))?,
        slots: worlds
            .iter()
            .map(|&id| new_slot(plan, id))
            .collect::<Result<_, _>>()?,
        readers,
        quiet_since: Instant::now(),
        owes: false,
        unread: 0,
        streams,
    };
    let listener = actions_ready
        .listener_builder()
        .create()
        .map_err(transport::ctx("actions-ready listener"))?;
    Ok((p, listener, (actions, obs_ready, actions_ready)))
}

/// The thread's loop: step every world whose decisions were applied and
/// send its observations, close training windows, wait for actions and
/// apply the answered ones, until no episode is left or the run ends.
fn play(
    plan: &RunPlan,
    shared: &SharedRun,
    alive: &impl Fn(Activity),
    ports: &mut [ShardPorts],
    listeners: &[EventListener],
) -> Result<ThreadResult, DaemonError> {
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<transport::Ipc>()
        .map_err(transport::ctx("creating the waitset"))?;
    for p in ports.iter_mut() {
        p.learn_readers();
        p.quiet_since = Instant::now();
    }
    // Training: the window whose readers were learnt (the learner joins before it opens).
    let mut learnt_for: Option<u64> = None;
    let mut guards = Vec::new();
    for l in listeners {
        guards.push(
            waitset
                .attach_notification(l)
                .map_err(transport::ctx("attaching a listener"))?,
        );
    }
    let mut result = ThreadResult::default();
    let mut scratch = ObsScratch::default();
    let mut decisions: Vec<(VehicleId, Decision)> = Vec::new();
    let tick = Duration::from_millis(20);
    // Training: the window this thread has reported closed.
    let mut closed_for: Option<u64> = None;
    // Since when this thread has looked for answers without sleeping.
    let mut spinning_since: Option<Instant> = None;
    loop {
        alive(Activity::Playing);
        if shared.aborted() || shared.finish.load(Ordering::SeqCst) {
            break;
        }
        let window = plan
            .train_batch
            .map(|_| shared.window.load(Ordering::SeqCst));
        if window.is_some() && window != learnt_for && window != Some(crate::NO_WINDOW) {
            learnt_for = window;
            // A new window: the learner's update was no agent's silence.
            for p in ports.iter_mut() {
                p.learn_readers();
                p.quiet_since = Instant::now();
                p.owes = false;
                p.unread = 0;
            }
        }
        let (busy, all_held) = step_worlds(
            plan,
            shared,
            alive,
            ports,
            window,
            &mut scratch,
            &mut result,
        )?;
        if !busy {
            break;
        }
        if let Some(w) = window
            && (w == crate::NO_WINDOW || all_held)
        {
            if all_held && closed_for != Some(w) {
                closed_for = Some(w);
                close_window(plan, shared, alive, ports, w)?;
            }
            // Waiting for the learner's next version: look again shortly.
            std::thread::sleep(Duration::from_micros(500));
            continue;
        }
        // Wait for actions (or a tick, to check timeouts and the abort flag).
        let spin_began = *spinning_since.get_or_insert_with(Instant::now);
        if plan.busy_poll || spin_began.elapsed() < plan.spin {
            std::hint::spin_loop();
        } else {
            let outcome = waitset.wait_and_process_once_with_timeout(
                |id| {
                    for (l, g) in listeners.iter().zip(&guards) {
                        if id.has_event_from(g) {
                            // Consume the wake-up; the batches are read below.
                            let _ = l.try_wait(|_| {});
                        }
                    }
                    CallbackProgression::Continue
                },
                tick,
            );
            match outcome {
                // An interrupt by another signal (a stop and its SIGCONT)
                // is no stop: SIGINT and SIGTERM are termination requests.
                Ok(WaitSetRunResult::TerminationRequest) => {
                    shared.abort(DaemonError::Interrupted);
                    break;
                }
                Ok(_) => {}
                Err(e) => return Err(transport::ctx("waiting for actions")(e).into()),
            }
        }
        if take_answers(plan, shared, alive, ports, &mut result, &mut decisions)? {
            spinning_since = None;
        }
    }
    Ok(result)
}

/// Steps every world whose decisions were applied and sends its deciders'
/// observations (or, training with its share of the window reached, holds
/// it). Returns whether any world still plays, and whether every one holds.
fn step_worlds(
    plan: &RunPlan,
    shared: &SharedRun,
    alive: &impl Fn(Activity),
    ports: &mut [ShardPorts],
    window: Option<u64>,
    scratch: &mut ObsScratch,
    result: &mut ThreadResult,
) -> Result<(bool, bool), DaemonError> {
    let mut busy = false;
    let mut all_held = true;
    for p in ports.iter_mut() {
        let mut sent = 0usize;
        let mut pending = 0usize;
        let was_waiting = p.awaits_answers();
        for slot in &mut p.slots {
            alive(Activity::Playing);
            let why = |e: DaemonError| explain(&p.readers, &p.streams, p.shard, e);
            if slot.state == SlotState::Ready {
                let deciders =
                    advance(plan, shared, slot, p.outcomes.as_ref(), result).map_err(why)?;
                slot.state = if deciders {
                    SlotState::Unsent
                } else {
                    SlotState::Done
                };
            }
            if slot.state.unsent() && plan.batched {
                pending += slot.outstanding.len();
            } else if slot.state.unsent() {
                sent += offer(
                    plan,
                    shared,
                    slot,
                    &p.obs,
                    p.training.as_ref(),
                    window,
                    scratch,
                )
                .map_err(why)?;
            }
            busy |= slot.episode.is_some();
            all_held &=
                slot.episode.is_none() || window.is_some_and(|w| slot.state == SlotState::Held(w));
        }
        if pending > 0 {
            sent += offer_batch(plan, &mut p.slots, &p.obs, pending, scratch, alive)
                .map_err(|e| explain(&p.readers, &p.streams, p.shard, e))?;
        }
        let undelivered = p.readers.take_undelivered();
        p.unread += undelivered;
        for _ in 0..undelivered {
            result.rejections.refuse(
                Refusal::Undelivered,
                format!("shard {}: the agent's buffer is full", p.shard),
            );
        }
        result.published += sent as u64;
        if sent > 0 && !was_waiting && !p.owes {
            p.quiet_since = Instant::now();
            p.unread = 0;
        }
        if sent > 0 {
            p.obs_ready
                .notify_with_custom_event_id(EventId::new(EVENT_OBS_READY))
                .map_err(transport::ctx("notifying obs-ready"))?;
        }
    }
    Ok((busy, all_held))
}

/// Every world holds at window `w`'s close: the checkpoint's world states
/// (the learner's checkpoint of version w + 1 pairs with these worlds; they
/// are on disk before the window closes), then this thread's close.
fn close_window(
    plan: &RunPlan,
    shared: &SharedRun,
    alive: &impl Fn(Activity),
    ports: &[ShardPorts],
    w: u64,
) -> Result<(), DaemonError> {
    if let Some(c) = &plan.checkpoint
        && c.every > 0
        && (w + 1).is_multiple_of(c.every)
    {
        for slot in ports.iter().flat_map(|p| &p.slots) {
            alive(Activity::WritingCheckpoint);
            checkpoint::save(
                &c.dir,
                w + 1,
                &WorldState {
                    world: slot.id,
                    episode: slot.episode,
                    played: slot.played,
                    snapshot: slot.world.snapshot(),
                },
            )?;
        }
    }
    shared.threads_closed.fetch_add(1, Ordering::SeqCst);
    Ok(())
}

/// Reads every shard's answers, names an agent that hangs, falls back for
/// actions past their timeout, and applies each world's decisions once
/// all are answered. Returns whether any answer came.
fn take_answers(
    plan: &RunPlan,
    shared: &SharedRun,
    alive: &impl Fn(Activity),
    ports: &mut [ShardPorts],
    result: &mut ThreadResult,
    decisions: &mut Vec<(VehicleId, Decision)>,
) -> Result<bool, DaemonError> {
    let now = Instant::now();
    let mut heard = false;
    for p in ports.iter_mut() {
        if receive_actions(plan, shared, p, &mut result.rejections)? {
            heard = true;
            p.quiet_since = now;
            p.owes = false;
            p.unread = 0;
        } else if p.awaits_answers()
            && now.duration_since(p.quiet_since) >= plan.stall_timeout
            // Silent and not reading (or stopped): hung. A slow agent
            // (one long forward pass, say) reads what it is sent.
            && (p.unread > 0 || transport::process_stopped(shared.agent_pid(p.shard)))
        {
            return Err(DaemonError::AgentHung {
                shard: p.shard,
                pid: shared.agent_pid(p.shard),
                silent: now.duration_since(p.quiet_since),
            });
        }
        let mut timed_out = false;
        for slot in &mut p.slots {
            alive(Activity::Playing);
            if slot.state != SlotState::Awaiting {
                continue;
            }
            if slot.answered < slot.outstanding.len()
                && now.duration_since(slot.sent_at) >= plan.action_timeout
            {
                fall_back(plan, shared, p.shard, slot, result);
                timed_out = true;
            }
            if slot.answered == slot.outstanding.len() {
                apply_answers(slot, decisions)?;
                result.round_trips += 1;
            }
        }
        p.owes |= timed_out;
    }
    Ok(heard)
}

/// Missing actions: the documented fallback, each refused as missing.
fn fall_back(
    plan: &RunPlan,
    shared: &SharedRun,
    shard: u32,
    slot: &mut Slot,
    result: &mut ThreadResult,
) {
    for o in slot.outstanding.iter_mut().filter(|o| o.answer.is_none()) {
        result.rejections.refuse(
            Refusal::Missing,
            format!(
                "shard {} world {} vehicle {}: no action within {:?}",
                shard, slot.id, o.vehicle, plan.action_timeout
            ),
        );
        o.answer = Some(fallback(&mut slot.world, o.vehicle));
        shared.window_fallbacks.fetch_add(1, Ordering::SeqCst);
    }
    slot.answered = slot.outstanding.len();
}

/// A world's answered decisions, applied (and recorded); it is ready to step.
fn apply_answers(
    slot: &mut Slot,
    decisions: &mut Vec<(VehicleId, Decision)>,
) -> Result<(), DaemonError> {
    decisions.clear();
    decisions.extend(
        slot.outstanding
            .iter()
            .map(|o| (o.vehicle, Decision::Depot(o.answer.unwrap()))),
    );
    let time = slot.world.time();
    slot.world
        .apply(decisions)
        .map_err(|e| DaemonError::World {
            world: slot.id,
            why: e.to_string(),
        })?;
    if let Some(r) = &mut slot.recorder {
        r.step(time, decisions);
    }
    slot.outstanding.clear();
    slot.answered = 0;
    slot.state = SlotState::Ready;
    Ok(())
}

/// A world's slot: fresh, or as a resumed run's checkpoint left it (at an
/// active timestep, its deciders' observations not yet sent).
fn new_slot(plan: &RunPlan, id: u32) -> Result<Slot, DaemonError> {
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
    slot.world = World::restore(plan.config.clone(), state.snapshot.clone()).map_err(|e| {
        DaemonError::World {
            world: id,
            why: e.to_string(),
        }
    })?;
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
pub fn fallback(world: &mut World, vehicle: VehicleId) -> NodeId {
    let node = world.vehicles()[vehicle as usize].node;
    world.depots_by_distance(node)[0]
}

/// Advances one world to its next active timestep, finishing episodes (and
/// starting the next) on the way. Returns whether deciders wait there; false
/// once no episode is left.
fn advance(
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
fn series_next(plan: &RunPlan, slot: &Slot) -> Option<u64> {
    (plan.train_batch.is_some() || plan.batched).then(|| {
        crate::window::series_episode(plan.first_episode, plan.worlds, slot.id, slot.played)
    })
}

/// One past the run's last episode.
fn episodes_end(plan: &RunPlan) -> u64 {
    plan.first_episode.saturating_add(plan.episodes)
}

/// Every vehicle's close of an episode, one sample.
fn send_episode_end(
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

/// Sends a world's waiting deciders their observations, if the run is not
/// training or the open window has room; otherwise (once per window) sends
/// the learner every vehicle's boundary observation. Returns how many
/// observations went to the agent.
fn offer(
    plan: &RunPlan,
    shared: &SharedRun,
    slot: &mut Slot,
    obs: &WordsPublisher,
    training: Option<&TrainingPorts>,
    window: Option<u64>,
    scratch: &mut ObsScratch,
) -> Result<usize, DaemonError> {
    let version = match (window, plan.train_batch) {
        (None, _) | (_, None) => 0,
        (Some(crate::NO_WINDOW), _) => return Ok(0),
        (Some(w), Some(batch)) => {
            // Each world takes an equal share of the window, so which
            // decisions fall in it does not depend on timing.
            let quota = crate::window::quota(batch, plan.worlds);
            if slot.in_window.0 != w {
                slot.in_window = (w, 0);
            }
            if slot.in_window.1 >= quota {
                if slot.state != SlotState::Held(w) {
                    slot.state = SlotState::Held(w);
                    let t = training.expect("a training run has its streams");
                    send_boundary(plan, slot, &t.boundary, w, scratch)?;
                    shared
                        .window_boundary
                        .fetch_add(slot.world.vehicles().len() as u64, Ordering::SeqCst);
                }
                return Ok(0);
            }
            slot.in_window.1 += slot.outstanding.len() as u64;
            shared
                .window_published
                .fetch_add(slot.outstanding.len() as u64, Ordering::SeqCst);
            w as u32
        }
    };
    for o in slot.outstanding.iter_mut() {
        let kind = ("loaning an observation", "sending an observation");
        send_observation(plan, &mut slot.world, o.vehicle, obs, scratch, kind, |h| {
            h.policy_version = version
        })?;
        o.decision = slot.world.vehicles()[o.vehicle as usize].decisions;
    }
    slot.answered = 0;
    slot.sent_at = Instant::now();
    slot.state = SlotState::Awaiting;
    Ok(slot.outstanding.len())
}

/// A batched run: every waiting decider of the shard's worlds in one
/// sample, blocks back to back in world then decider order. Returns how
/// many observations went out.
fn offer_batch(
    plan: &RunPlan,
    slots: &mut [Slot],
    obs: &WordsPublisher,
    pending: usize,
    scratch: &mut ObsScratch,
    alive: &impl Fn(Activity),
) -> Result<usize, DaemonError> {
    let words = plan.layout.words();
    let sample = obs
        .loan_slice_uninit(pending * words)
        .map_err(transport::ctx("loaning an observation batch"))?;
    let mut sample = sample.write_from_fn(|_| 0u64);
    let mut blocks = sample.payload_mut().chunks_exact_mut(words);
    for slot in slots.iter_mut().filter(|s| s.state.unsent()) {
        alive(Activity::Playing);
        if let Some(dir) = &plan.snapshot_dir {
            alive(Activity::WritingState);
            write_state(dir, slot)?;
        }
        for o in slot.outstanding.iter_mut() {
            let block = blocks
                .next()
                .expect("the batch holds every pending decider");
            let block = bytemuck::cast_slice_mut(block);
            write_observation(plan, &mut slot.world, o.vehicle, block, scratch, |_| {})?;
            o.decision = slot.world.vehicles()[o.vehicle as usize].decisions;
        }
        slot.answered = 0;
        slot.sent_at = Instant::now();
        slot.state = SlotState::Awaiting;
    }
    sample
        .send()
        .map_err(transport::ctx("sending an observation batch"))?;
    Ok(pending)
}

/// The world's state as `world-W.json` in `dir`, whole or not at all
/// (written aside, then renamed).
fn write_state(dir: &std::path::Path, slot: &Slot) -> Result<(), DaemonError> {
    let path = dir.join(format!("world-{}.json", slot.id));
    let aside = dir.join(format!(".world-{}.json.part", slot.id));
    let text = serde_json::to_string(&slot.world.snapshot()).expect("a snapshot serialises");
    std::fs::write(&aside, text)
        .and_then(|_| std::fs::rename(&aside, &path))
        .map_err(|source| DaemonError::Write { path, source })
}

/// Every vehicle's observation at the window's boundary, its `prev_reward`
/// the reward its last decision earns (realised or in flight).
fn send_boundary(
    plan: &RunPlan,
    slot: &mut Slot,
    boundary: &WordsPublisher,
    window: u64,
    scratch: &mut ObsScratch,
) -> Result<(), DaemonError> {
    for v in 0..slot.world.vehicles().len() {
        let to_come = slot.world.reward_to_come(v);
        let kind = (
            "loaning a boundary observation",
            "sending a boundary observation",
        );
        send_observation(
            plan,
            &mut slot.world,
            v as VehicleId,
            boundary,
            scratch,
            kind,
            |h| crate::window::stamp_boundary(h, to_come, window),
        )?;
    }
    Ok(())
}

/// `vehicle`'s observation written into `block`, its header then stamped.
fn write_observation(
    plan: &RunPlan,
    world: &mut World,
    vehicle: VehicleId,
    block: &mut [u8],
    scratch: &mut ObsScratch,
    stamp: impl FnOnce(&mut ObsHeader),
) -> Result<(), DaemonError> {
    let mut writer = ObsWriter::new(&plan.layout, block)?;
    world.observe(vehicle, &mut writer, scratch);
    stamp(writer.sections().0);
    Ok(())
}

/// `vehicle`'s observation as one sample of `publisher`; `kind` names the
/// loan and the send in an error.
fn send_observation(
    plan: &RunPlan,
    world: &mut World,
    vehicle: VehicleId,
    publisher: &WordsPublisher,
    scratch: &mut ObsScratch,
    kind: (&'static str, &'static str),
    stamp: impl FnOnce(&mut ObsHeader),
) -> Result<(), DaemonError> {
    let sample = publisher
        .loan_slice_uninit(plan.layout.words())
        .map_err(transport::ctx(kind.0))?;
    let mut sample = sample.write_from_fn(|_| 0u64);
    let block = bytemuck::cast_slice_mut(sample.payload_mut());
    write_observation(plan, world, vehicle, block, scratch, stamp)?;
    sample.send().map_err(transport::ctx(kind.1))?;
    Ok(())
}

/// Drains the shard's action batches, refusing (and counting) every record
/// that does not answer an outstanding observation exactly. Returns whether
/// any batch came.
fn receive_actions(
    plan: &RunPlan,
    shared: &SharedRun,
    p: &mut ShardPorts,
    rej: &mut Rejections,
) -> Result<bool, DaemonError> {
    let mut heard = false;
    while let Some(sample) = p
        .actions
        .receive()
        .map_err(transport::ctx("receiving actions"))?
    {
        heard = true;
        let fallbacks = take_batch(plan, p.shard, &mut p.slots, sample.payload(), rej);
        shared
            .window_fallbacks
            .fetch_add(fallbacks, Ordering::SeqCst);
    }
    Ok(heard)
}

/// One action batch (any words a foreign process may send) against the
/// shard's worlds: each whole record answers an outstanding observation or
/// is refused and counted. Returns how many answers fell back.
fn take_batch(
    plan: &RunPlan,
    shard: u32,
    slots: &mut [Slot],
    words: &[u64],
    rej: &mut Rejections,
) -> u64 {
    let n_depots = plan.config.world.depots;
    let n_vehicles = plan.config.n_vehicles();
    let mut fallbacks = 0;
    if !words.len().is_multiple_of(ACTION_WORDS) {
        rej.refuse(
            Refusal::Malformed,
            format!(
                "shard {shard}: batch of {} words is not whole records",
                words.len()
            ),
        );
    }
    let records: &[ActionRecord] =
        bytemuck::cast_slice(&words[..words.len() / ACTION_WORDS * ACTION_WORDS]);
    for r in records {
        let Some(slot) = slots.iter_mut().find(|s| s.id == r.world) else {
            rej.refuse(
                Refusal::UnknownWorld,
                format!(
                    "shard {shard}: action for world {} it does not hold",
                    r.world
                ),
            );
            continue;
        };
        if r.vehicle >= n_vehicles {
            rej.refuse(
                Refusal::UnknownVehicle,
                format!(
                    "world {}: vehicle {} (the fleet has {n_vehicles})",
                    r.world, r.vehicle
                ),
            );
            continue;
        }
        // An observation not yet sent (a training window is full) is not awaited either.
        let awaited = slot.episode == Some(r.episode) && slot.state == SlotState::Awaiting;
        let found = slot
            .outstanding
            .iter_mut()
            .find(|o| o.vehicle == r.vehicle && o.decision == r.decision);
        let (true, Some(o)) = (awaited, found) else {
            rej.refuse(
                Refusal::Late,
                format!(
                    "world {} episode {} vehicle {} decision {}: not awaited",
                    r.world, r.episode, r.vehicle, r.decision
                ),
            );
            continue;
        };
        if o.answer.is_some() {
            rej.refuse(
                Refusal::Duplicate,
                format!(
                    "world {} vehicle {} decision {}: answered twice",
                    r.world, r.vehicle, r.decision
                ),
            );
            continue;
        }
        if r.depot >= n_depots {
            rej.refuse(
                Refusal::BadDepot,
                format!(
                    "world {} vehicle {}: depot {} of {n_depots}; falling back",
                    r.world, r.vehicle, r.depot
                ),
            );
            o.answer = Some(fallback(&mut slot.world, r.vehicle));
            fallbacks += 1;
        } else {
            o.answer = Some(r.depot as NodeId);
        }
        slot.answered += 1;
    }
    fallbacks
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A shard of three worlds at their first active timestep: worlds 0 and
    /// 1 have their observations out, world 2's are held unsent.
    fn shard() -> (RunPlan, Vec<Slot>) {
        let config = world::Config::preset("table1-row2").unwrap();
        let mut plan = RunPlan::new(config, "fuzz", 1, 3).unwrap();
        plan.episodes = 3;
        let shared = SharedRun::new(1);
        let mut result = ThreadResult::default();
        let mut slots: Vec<Slot> = (0..3).map(|id| new_slot(&plan, id).unwrap()).collect();
        for (i, slot) in slots.iter_mut().enumerate() {
            assert!(
                advance(&plan, &shared, slot, None, &mut result).unwrap(),
                "world {i} has deciders"
            );
            slot.state = SlotState::Unsent;
            if i < 2 {
                for o in slot.outstanding.iter_mut() {
                    o.decision = slot.world.vehicles()[o.vehicle as usize].decisions;
                }
                slot.state = SlotState::Awaiting;
            }
        }
        (plan, slots)
    }

    fn record() -> impl Strategy<Value = ActionRecord> {
        // Near the real values, so some are taken and every refusal is tried.
        (0u32..4, 0u64..4, 0u32..10, 0u32..3, 0u32..14, any::<u64>()).prop_map(
            |(world, episode, vehicle, decision, depot, noise)| ActionRecord {
                episode,
                world,
                vehicle,
                decision,
                depot,
                log_prob: f32::from_bits(noise as u32),
                value: f32::from_bits((noise >> 32) as u32),
                policy_version: noise as u32,
                _reserved: 0,
            },
        )
    }

    proptest! {
        // An action batch is words any process holding the shard's publisher
        // can send: every whole record is taken or refused and counted, a
        // taken answer is a depot, and nothing unsent is answered.
        #[test]
        fn any_action_batch_is_taken_or_refused_and_counted(
            records in proptest::collection::vec(record(), 0..40),
            tail in proptest::collection::vec(any::<u64>(), 0..5),
        ) {
            let (plan, mut slots) = shard();
            let mut words: Vec<u64> = bytemuck::cast_slice(&records).to_vec();
            words.extend(&tail);
            let mut rej = Rejections::default();
            take_batch(&plan, 0, &mut slots, &words, &mut rej);
            let whole = (words.len() / ACTION_WORDS) as u64;
            let taken: usize = slots.iter().map(|s| s.answered).sum();
            prop_assert_eq!(
                whole,
                taken as u64 + rej.unknown_world + rej.unknown_vehicle + rej.late + rej.duplicate
            );
            prop_assert_eq!(rej.malformed, !words.len().is_multiple_of(ACTION_WORDS) as u64);
            let n_depots = plan.config.world.depots as NodeId;
            for slot in &slots {
                let answers = slot.outstanding.iter().filter_map(|o| o.answer);
                prop_assert_eq!(answers.clone().count(), slot.answered);
                prop_assert!(answers.clone().all(|a| a < n_depots));
                prop_assert!(!slot.state.unsent() || slot.answered == 0);
            }
        }
    }
}
