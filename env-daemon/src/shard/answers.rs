//! The agent's answers: every action batch taken or refused, and counted.

use super::*;

/// Drains the shard's action batches, refusing (and counting) every record
/// that does not answer an outstanding observation exactly. Returns whether
/// any batch came.
pub(super) fn receive_actions(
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
pub(super) fn take_batch(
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
