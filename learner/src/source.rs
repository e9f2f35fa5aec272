//! The learner's side of shared memory: it subscribes to every shard's
//! observations, action records, boundary observations and episode ends,
//! and to the daemon's window ends, copying each block once into the
//! window's buffer; and it publishes each policy version's weights.

use crate::buffer::WindowData;
use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::*;
use shm_schemas::run::{self, RunMeta};
use shm_schemas::training::{
    EPISODE_END_WORDS, EpisodeEnd, WEIGHTS_HEADER_BYTES, WindowEnd, encode_weights,
};
use shm_schemas::transport::{
    self, BytesPublisher, BytesService, Ipc, Liveness, TransportError, WordsService,
    WordsSubscriber,
};
use shm_schemas::{ActionRecord, LAYOUT_HASH, SCHEMA_VERSION};
use std::time::{Duration, Instant};

struct ShardStreams {
    obs: WordsSubscriber,
    actions: WordsSubscriber,
    boundary: WordsSubscriber,
    outcomes: WordsSubscriber,
}

/// Counts of what came in, over the whole run.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Received {
    pub observations: u64,
    pub actions: u64,
    pub boundary: u64,
    pub episode_ends: u64,
}

pub struct Source {
    pub node: Node<Ipc>,
    pub meta: RunMeta,
    shards: Vec<ShardStreams>,
    window: WordsSubscriber,
    weights: BytesPublisher,
    _services: (Vec<WordsService>, BytesService),
    daemon: [String; 1],
    pub received: Received,
}

/// Why the learner cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The daemon broke the protocol.
    #[error("{0}")]
    Protocol(String),
    #[error("the daemon is gone while window {0} was being collected")]
    DaemonGone(u64),
    #[error("interrupted (SIGINT or SIGTERM); the run was stopped")]
    Interrupted,
    #[error("refused to join run {run}: {why}")]
    Refused { run: String, why: String },
}

impl Source {
    /// Joins run `run_id` as its learner, with a weights publisher sized for
    /// `n_params` parameters.
    pub fn join(run_id: &str, n_params: usize) -> Result<Source, SourceError> {
        let node = transport::node(&run::learner_node(run_id))?;
        // Started after the daemon: its leaving ends the wait.
        let daemon = [run::daemon_node(run_id)];
        let meta = transport::read_meta_while(
            &node,
            run_id,
            Duration::from_millis(run::PEER_START_MS),
            || transport::liveness(&daemon)[0] == Liveness::Alive,
        )?;
        if let Some(why) = run::check_schema(
            SCHEMA_VERSION,
            LAYOUT_HASH,
            meta.schema_version,
            meta.layout_hash,
        ) {
            return Err(SourceError::Refused {
                run: meta.run_id,
                why,
            });
        }
        if !meta.trains {
            return Err(SourceError::Refused {
                run: meta.run_id,
                why: "the run does not train (start env-daemon with --train-batch)".into(),
            });
        }
        let mut services = Vec::new();
        let mut shards = Vec::new();
        let sub = |s: &WordsService| -> Result<WordsSubscriber, TransportError> {
            s.subscriber_builder()
                .create()
                .map_err(transport::ctx("a learner subscriber"))
        };
        for shard in 0..meta.shards {
            let open = |name: String| transport::open_words(&node, &name);
            let obs = open(run::obs_service(run_id, shard))?;
            let actions = open(run::actions_service(run_id, shard))?;
            let boundary = open(run::boundary_service(run_id, shard))?;
            let outcomes = open(run::outcomes_service(run_id, shard))?;
            shards.push(ShardStreams {
                obs: sub(&obs)?,
                actions: sub(&actions)?,
                boundary: sub(&boundary)?,
                outcomes: sub(&outcomes)?,
            });
            services.extend([obs, actions, boundary, outcomes]);
        }
        let window_service = transport::open_words(&node, &run::window_service(run_id))?;
        let window = sub(&window_service)?;
        services.push(window_service);
        let weights_service = transport::create_weights(&node, run_id, meta.shards as usize + 1)?;
        let weights = weights_service
            .publisher_builder()
            .initial_max_slice_len(WEIGHTS_HEADER_BYTES + 4 * n_params)
            .max_loaned_samples(2)
            .create()
            .map_err(transport::ctx("creating the weights publisher"))?;
        Ok(Source {
            daemon: [run::daemon_node(run_id)],
            node,
            meta,
            shards,
            window,
            weights,
            _services: (services, weights_service),
            received: Received::default(),
        })
    }

    /// Publishes policy `version` (flag bits as in `shm_schemas::training`).
    pub fn publish(
        &self,
        arch: u32,
        version: u64,
        flags: u32,
        params: &[f32],
    ) -> Result<(), TransportError> {
        transport::send_bytes(&self.weights, &encode_weights(arch, version, flags, params))
    }

    /// Moves everything waiting in the streams into `data`.
    fn drain(&mut self, data: &mut WindowData) -> Result<(), TransportError> {
        let r = &mut self.received;
        let obs_words = self.meta.obs_words;
        for s in &self.shards {
            while let Some(sample) = s
                .obs
                .receive()
                .map_err(transport::ctx("receiving observations"))?
            {
                for block in blocks(sample.payload(), obs_words, data) {
                    r.observations += 1;
                    data.add_observation(block);
                }
            }
            while let Some(sample) = s
                .actions
                .receive()
                .map_err(transport::ctx("receiving actions"))?
            {
                let words = sample.payload();
                let whole = words.len() / run::ACTION_WORDS * run::ACTION_WORDS;
                for a in bytemuck::cast_slice::<u64, ActionRecord>(&words[..whole]) {
                    r.actions += 1;
                    data.add_action(a);
                }
            }
            while let Some(sample) = s
                .boundary
                .receive()
                .map_err(transport::ctx("receiving boundary observations"))?
            {
                for block in blocks(sample.payload(), obs_words, data) {
                    r.boundary += 1;
                    data.add_boundary(block);
                }
            }
            while let Some(sample) = s
                .outcomes
                .receive()
                .map_err(transport::ctx("receiving episode ends"))?
            {
                let words = sample.payload();
                let whole = words.len() / EPISODE_END_WORDS * EPISODE_END_WORDS;
                for e in bytemuck::cast_slice::<u64, EpisodeEnd>(&words[..whole]) {
                    r.episode_ends += 1;
                    data.add_end(e);
                }
            }
        }
        Ok(())
    }

    /// Collects window `version` until the daemon closes it.
    pub fn collect(&mut self, version: u64) -> Result<WindowData, SourceError> {
        let mut data = WindowData::default();
        let mut last_look = Instant::now();
        loop {
            crate::alive::beat();
            // Late subscribers (the daemon, the agents) get the current
            // version from history once the publisher looks for them.
            let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(
                &self.weights,
            );
            self.drain(&mut data)?;
            if let Some(sample) = self
                .window
                .receive()
                .map_err(transport::ctx("receiving a window end"))?
            {
                let end: WindowEnd =
                    bytemuck::pod_read_unaligned(bytemuck::cast_slice(sample.payload()));
                if end.version != version {
                    return Err(SourceError::Protocol(format!(
                        "the daemon closed window {} while {version} was open",
                        end.version
                    )));
                }
                // Everything of the window was sent before its end.
                self.drain(&mut data)?;
                data.end = Some(end);
                return Ok(data);
            }
            if last_look.elapsed() > Duration::from_millis(run::LOOK_MS) {
                last_look = Instant::now();
                self.offer_history();
                if transport::liveness(&self.daemon)[0] != Liveness::Alive {
                    std::thread::sleep(Duration::from_millis(100));
                    if transport::liveness(&self.daemon)[0] != Liveness::Alive {
                        return Err(SourceError::DaemonGone(version));
                    }
                }
            }
            transport::pause(&self.node, Duration::from_micros(300))
                .map_err(|_| SourceError::Interrupted)?;
        }
    }

    /// Hands the last version (history 1) to a reader that subscribed after
    /// it was published: iceoryx2 does so only when the publisher looks.
    fn offer_history(&self) {
        let _ = self.weights.update_connections();
    }

    /// Keeps this learner's services (the last version's weights) until the
    /// daemon has read them and ended, at most `limit`: a learner that
    /// leaves at once would be taken for one that died.
    pub fn await_daemon_end(&self, limit: Duration) -> Result<(), SourceError> {
        let t0 = Instant::now();
        while transport::liveness(&self.daemon)[0] == Liveness::Alive && t0.elapsed() < limit {
            self.offer_history();
            transport::pause(&self.node, Duration::from_millis(20))
                .map_err(|_| SourceError::Interrupted)?;
        }
        Ok(())
    }
}

/// The blocks of an observation sample: one (a daemon's), or several back
/// to back (the mirror of rollout hosts, hosts/); a sample of no whole
/// number of blocks is refused.
fn blocks<'a>(
    words: &'a [u64],
    obs_words: usize,
    data: &mut WindowData,
) -> std::slice::ChunksExact<'a, u64> {
    if obs_words == 0 || words.is_empty() || !words.len().is_multiple_of(obs_words) {
        data.refused += 1;
        return words[..0].chunks_exact(1);
    }
    words.chunks_exact(obs_words)
}

/// The learner binary's windows: the daemon's, over shared memory.
impl crate::trainer::Windows for Source {
    type Error = SourceError;

    fn publish(
        &mut self,
        arch: u32,
        version: u64,
        last: bool,
        params: &[f32],
    ) -> Result<(), SourceError> {
        let flags = if last {
            shm_schemas::training::WEIGHTS_LAST
        } else {
            0
        };
        Ok(Source::publish(self, arch, version, flags, params)?)
    }

    fn collect(&mut self, version: u64) -> Result<WindowData, SourceError> {
        Source::collect(self, version)
    }

    fn finish_unread(&mut self) -> Result<(), SourceError> {
        // Nothing collected, so the daemon may not have read the version yet.
        self.await_daemon_end(Duration::from_millis(run::DAEMON_END_MS))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sample_holds_whole_blocks_or_is_refused() {
        let mut data = WindowData::default();
        let words: Vec<u64> = (0..12).collect();
        let got: Vec<&[u64]> = blocks(&words, 4, &mut data).collect();
        assert_eq!(got, [&words[0..4], &words[4..8], &words[8..12]]);
        assert_eq!(blocks(&words[..4], 4, &mut data).count(), 1);
        assert_eq!(data.refused, 0);
        assert_eq!(blocks(&words[..6], 4, &mut data).count(), 0);
        assert_eq!(blocks(&[], 4, &mut data).count(), 0);
        assert_eq!(data.refused, 2);
    }
}
