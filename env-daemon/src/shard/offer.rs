//! What a world publishes, by mode: a rollout sends each world's deciders
//! as they come; training sends them while the world's share of the open
//! window lasts, then holds it with its boundary observations; a batched
//! run sends every waiting decider of the shard in one sample.

use super::*;

/// Sends a world's waiting deciders their observations, if the run is not
/// training or the open window has room; otherwise (once per window) sends
/// the learner every vehicle's boundary observation. Returns how many
/// observations went to the agent.
pub(super) fn offer(
    plan: &RunPlan,
    shared: &SharedRun,
    slot: &mut Slot,
    obs: &WordsPublisher,
    training: Option<&TrainingPorts>,
    window: Option<u64>,
    scratch: &mut ObsScratch,
) -> Result<usize, DaemonError> {
    let version = match (window, plan.mode.train_batch()) {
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
pub(super) fn offer_batch(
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
            crate::window::write_observation(
                &plan.layout,
                &mut slot.world,
                o.vehicle,
                block,
                scratch,
                |_| {},
            )?;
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
pub(super) fn write_state(dir: &std::path::Path, slot: &Slot) -> Result<(), DaemonError> {
    let path = dir.join(format!("world-{}.json", slot.id));
    let aside = dir.join(format!(".world-{}.json.part", slot.id));
    let text = serde_json::to_string(&slot.world.snapshot()).expect("a snapshot serialises");
    std::fs::write(&aside, text)
        .and_then(|_| std::fs::rename(&aside, &path))
        .map_err(|source| DaemonError::Write { path, source })
}

/// Every vehicle's observation at the window's boundary, its `prev_reward`
/// the reward its last decision earns (realised or in flight).
pub(super) fn send_boundary(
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

/// `vehicle`'s observation as one sample of `publisher`; `kind` names the
/// loan and the send in an error.
pub(super) fn send_observation(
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
    crate::window::write_observation(&plan.layout, world, vehicle, block, scratch, stamp)?;
    sample.send().map_err(transport::ctx(kind.1))?;
    Ok(())
}
