//! A training window's rules, the same wherever its worlds are stepped
//! (the daemon's threads, or `skyfleet train --serial` in one process):
//! which episodes a world plays, how many decisions it gives a window, what
//! its boundary observations and episode ends say.

use shm_schemas::training::EpisodeEnd;
use shm_schemas::{FLAG_BOUNDARY, ObsHeader, ObsLayout, ObsWriter, SchemaError};
use world::World;
use world::observation::ObsScratch;
use world::world::VehicleId;

/// Each world takes an equal share of a window of `batch` decisions, so
/// which decisions fall in it does not depend on timing. A world whose
/// share is reached holds at its next active timestep.
pub fn quota(batch: u64, worlds: u32) -> u64 {
    batch.div_ceil(worlds as u64)
}

/// The episode world `world` plays after `played` episodes: the fixed
/// series first + w, first + w + N, ..., whoever steps it.
pub fn series_episode(first: u64, worlds: u32, world: u32, played: u64) -> u64 {
    first.saturating_add(world as u64 + worlds as u64 * played)
}

/// Every vehicle's close of `world`'s episode `episode`.
pub fn episode_ends(world: &World, episode: u64, slot: u32) -> Vec<EpisodeEnd> {
    let stats = world.stats();
    let n = world.vehicles().len() as u32;
    world
        .final_rewards()
        .zip(world.vehicles())
        .enumerate()
        .map(|(v, (final_reward, veh))| EpisodeEnd {
            episode,
            world: slot,
            vehicle: v as u32,
            decisions: veh.decisions,
            final_reward: final_reward as f32,
            requests: stats.requests as u32,
            delivered: stats.delivered as u32,
            fleet_reward: stats.fleet_reward as f32,
            n_vehicles: n,
        })
        .collect()
}

/// `vehicle`'s observation written into `block`, its header then stamped.
pub fn write_observation(
    layout: &ObsLayout,
    world: &mut World,
    vehicle: VehicleId,
    block: &mut [u8],
    scratch: &mut ObsScratch,
    stamp: impl FnOnce(&mut ObsHeader),
) -> Result<(), SchemaError> {
    let mut writer = ObsWriter::new(layout, block)?;
    world.observe(vehicle, &mut writer, scratch);
    stamp(writer.sections().0);
    Ok(())
}

/// A boundary observation's header: flagged, its `prev_reward` what the
/// vehicle's last decision earns (`to_come`, realised or in flight).
pub fn stamp_boundary(h: &mut ObsHeader, to_come: f64, window: u64) {
    h.flags |= FLAG_BOUNDARY;
    h.prev_reward = to_come as f32;
    h.policy_version = window as u32;
}
