//! `skyfleet train --serial`: the world, the acting policy and the learner
//! in this one process (Sample Factory's serial mode): no shared memory, no
//! child process, so one PPO iteration can be stepped through in a
//! debugger. The windows are the daemon's (`env_daemon::serial`), chosen by
//! the network an agent-worker would run (on the CPU), and the learner's
//! loop is the learner binary's (`learner::trainer`): the same command
//! gives the same metrics rows and final weights either way.

use crate::error::CommandError;
use crate::train::Training;
use env_daemon::checkpoint::CheckpointPlan;
use env_daemon::serial::SerialWorlds;
use learner::buffer::WindowData;
use learner::report::{MetricsRow, Outcome};
use learner::trainer::{Settings, Windows};

/// The run's worlds and the acting version of the network.
struct SerialSource {
    worlds: SerialWorlds,
    acting: policy::NetPolicy,
}

/// Why the serial run's windows cannot go on.
#[derive(Debug, thiserror::Error)]
enum SerialSourceError {
    #[error(transparent)]
    Worlds(#[from] env_daemon::serial::SerialError),
    /// The acting network refused the learner's version.
    #[error("the acting network: {0}")]
    Weights(#[source] policy::weights::FlatError),
}

impl Windows for SerialSource {
    type Error = SerialSourceError;

    fn publish(
        &mut self,
        arch: u32,
        _version: u64,
        _last: bool,
        params: &[f32],
    ) -> Result<(), SerialSourceError> {
        self.acting
            .load_flat(arch, params)
            .map_err(SerialSourceError::Weights)
    }

    fn collect(&mut self, version: u64) -> Result<WindowData, SerialSourceError> {
        let parts = self.worlds.play_window(version, &mut self.acting)?;
        let mut data = WindowData::default();
        parts
            .observations
            .iter()
            .for_each(|b| data.add_observation(b));
        parts.actions.iter().for_each(|a| data.add_action(a));
        parts.boundary.iter().for_each(|b| data.add_boundary(b));
        parts.ends.iter().for_each(|e| data.add_end(e));
        data.end = Some(parts.end);
        Ok(data)
    }
}

/// Trains as [`crate::train::run`] does, in this process.
pub fn run(
    t: &Training,
    mut on_progress: impl FnMut(&MetricsRow),
) -> Result<Outcome, CommandError> {
    let arch = t.arch;
    let config = match &t.train_config {
        Some(p) => learner::TrainConfig::from_file(p)?,
        None => learner::TrainConfig::default(),
    };
    let dir = t.out.join("checkpoints");
    let mut worlds = SerialWorlds::new(&t.world, t.seed, t.envs, t.batch);
    if t.checkpoint_every > 0 {
        worlds = worlds.with_checkpoints(CheckpointPlan {
            dir: dir.clone(),
            every: t.checkpoint_every,
        });
    }
    if let Some(v) = t.resume {
        let from = env_daemon::checkpoint::load(&dir, v, t.envs, &t.world)?;
        worlds.resume(&t.world, &from)?;
    }
    let acting = policy::NetPolicy::new(arch, None, policy::cpu(), 0)?;
    let settings = Settings {
        policy: arch,
        device: t.device.clone(),
        init_seed: t.init_seed,
        init_weights: t.init_weights.clone(),
        seed: t.seed,
        decisions: t.decisions,
        config,
        out: t.out.clone(),
        resume_version: t.resume,
    };
    let mut source = SerialSource { worlds, acting };
    learner::trainer::train(&settings, &t.world, &mut source, |row| {
        on_progress(row);
        Ok(())
    })
    .map_err(CommandError::from)
}
