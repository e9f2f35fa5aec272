//! One daemon thread: the worlds of its shards, their observation streams
//! out and action streams in. A world waits only for its own vehicles'
//! actions; whichever world is answered first moves on first.
//!
//! This file is the thread's loop (open the shards, step and offer, wait,
//! take the answers); `slot.rs` is one world and how it steps, whatever the
//! mode; `offer.rs` what each mode publishes and when a training world
//! holds; `answers.rs` the agent's action batches, taken or refused.

use crate::DaemonError;
use crate::backpressure::Readers;
use crate::checkpoint::{self, WorldState};
use crate::{Activity, Mode, Refusal, Rejections, RunPlan, SharedRun};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use shm_schemas::run::{self, ACTION_WORDS, EVENT_OBS_READY, EVENT_STOP};
use shm_schemas::training::EPISODE_END_WORDS;
use shm_schemas::transport::{
    self, EventListener, EventNotifier, ShardSizes, WordsPublisher, WordsService, WordsSubscriber,
};
use shm_schemas::{ActionRecord, ObsHeader, ObsLayout};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use world::World;
use world::observation::ObsScratch;
use world::replay::{EpisodeRecord, Recorder};
use world::world::{Decision, NodeId, VehicleId};

mod answers;
mod offer;
mod slot;

use answers::receive_actions;
use offer::{offer, offer_batch};
use slot::*;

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
    if plan.mode.batched() {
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
    let worlds: Vec<u32> = (plan.world_range.clone())
        .filter(|w| w % plan.shards == shard)
        .collect();
    let sizes = ShardSizes {
        obs_words: layout.words(),
        max_outstanding: (worlds.len() * plan.config.n_vehicles() as usize).max(1),
    };
    let readers = Readers::new(&plan.run_id, shared.abort_flag(), plan.bounds())
        .of_thread(shared.pulses.clone(), thread);
    let obs = if plan.mode.batched() {
        transport::create_obs_batched(node, &plan.run_id, shard)?
    } else {
        // A training run's learner reads the observations beside the agent.
        let readers = if plan.mode.trains() { 2 } else { 1 };
        transport::create_obs(node, &plan.run_id, shard, sizes, readers)?
    };
    let actions = transport::create_actions(node, &plan.run_id, shard, sizes)?;
    let obs_ready = transport::create_event(node, &run::obs_ready_event(&plan.run_id, shard))?;
    let actions_ready =
        transport::create_event(node, &run::actions_ready_event(&plan.run_id, shard))?;
    let on_full = |what: &str, drops| readers.on_full(format!("shard {shard}'s {what}"), drops);
    let obs_publisher = if plan.mode.batched() {
        transport::obs_batch_publisher(&obs, sizes, on_full("observations", true))?
    } else {
        transport::obs_publisher(&obs, sizes, on_full("observations", true))?
    };
    let mut streams = vec![obs];
    let training = match plan.mode {
        Mode::Training { .. } => {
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
        Mode::Rollout | Mode::Batched => None,
    };
    let outcomes = if plan.mode.keyed_series() {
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
            .mode
            .trains()
            .then(|| shared.window.load(Ordering::SeqCst));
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
            if slot.state.unsent() && plan.mode.batched() {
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
        && let Some(version) = c.due_after(w)
    {
        for slot in ports.iter().flat_map(|p| &p.slots) {
            alive(Activity::WritingCheckpoint);
            let state = WorldState::of(slot.id, slot.episode, slot.played, &slot.world);
            checkpoint::save(&c.dir, version, &state)?;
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
        .map_err(|source| DaemonError::World {
            world: slot.id,
            source,
        })?;
    if let Some(r) = &mut slot.recorder {
        r.step(time, decisions);
    }
    slot.outstanding.clear();
    slot.answered = 0;
    slot.state = SlotState::Ready;
    Ok(())
}
