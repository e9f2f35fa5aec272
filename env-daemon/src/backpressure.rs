//! What a send does while a reader's buffer is full. The daemon's streams
//! do not overflow (the learner may lose nothing), so a reader that stops
//! reading would hold a send, and the run, for ever. Here each full reader
//! is treated by its role: an agent's undelivered observation falls back
//! (counted, then missing) when the run has an action timeout, and an agent
//! that keeps a send waiting past the stall bound fails it; the learner
//! (which evaluates and checkpoints for as long as it needs between
//! windows) is waited for while it lives. A run that is stopping (a dead
//! learner is noticed by the conductor) fails any waiting send, and
//! [`Readers::stalled`] names who held it.

use crate::{Activity, Pulses};
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use shm_schemas::transport::{self, WordsService};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Who a subscriber is, from its node's name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    Agent,
    /// The learner, or a reader not identified: waited for while the run lives.
    Learner,
}

/// How long each reader may hold a send.
#[derive(Clone, Copy, Debug)]
pub struct Bounds {
    /// An agent's observation is dropped at once when its buffer is full
    /// (true when an action timeout will fall back for it).
    pub agent_drops: bool,
    pub agent: Duration,
}

/// A send that failed because a reader held it.
#[derive(Clone, Debug)]
pub struct Stall {
    port: u128,
    waited: Duration,
    stream: String,
}

#[derive(Default)]
struct State {
    roles: HashMap<u128, Role>,
    stalled: Option<Stall>,
    undelivered: u64,
}

/// The readers of one shard's streams, shared with their publishers' handlers.
#[derive(Clone)]
pub struct Readers {
    run_id: String,
    state: Arc<Mutex<State>>,
    stopping: Arc<AtomicBool>,
    bounds: Bounds,
    /// The daemon thread whose sends wait here: each wait shows it alive.
    thread: Option<(Arc<Pulses>, usize)>,
}

impl Readers {
    pub fn new(run_id: &str, stopping: Arc<AtomicBool>, bounds: Bounds) -> Readers {
        Readers {
            run_id: run_id.to_string(),
            state: Arc::default(),
            stopping,
            bounds,
            thread: None,
        }
    }

    /// Sends of daemon thread `thread` wait here.
    pub fn of_thread(mut self, pulses: Arc<Pulses>, thread: usize) -> Readers {
        self.thread = Some((pulses, thread));
        self
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().expect("no handler panics holding it")
    }

    /// Learns the roles of `service`'s subscribers (at the go, and when a
    /// training window opens: by then every legitimate reader has joined).
    pub fn learn(&self, service: &WordsService) {
        if let Some((pulses, thread)) = &self.thread {
            // A node listing a stream: many of them on a thread with many shards.
            pulses.beat(*thread, Activity::Playing);
        }
        let learner = shm_schemas::run::learner_node(&self.run_id);
        let found = transport::subscribers_of(service);
        let mut s = self.lock();
        for (port, node, _) in found {
            // A node not listed (its details unreadable) gets the lenient role.
            let role = if node == learner || node.is_empty() {
                Role::Learner
            } else {
                Role::Agent
            };
            s.roles.insert(port, role);
        }
    }

    /// The handler for a publisher of `stream` (for example "shard 2's
    /// observations"); `drops` says whether an agent's sample may be dropped.
    pub fn on_full(
        &self,
        stream: String,
        drops: bool,
    ) -> impl Fn(&BackpressureInfo) -> BackpressureAction + Send + 'static {
        let readers = self.clone();
        move |info: &BackpressureInfo| {
            if let Some((pulses, thread)) = &readers.thread {
                pulses.beat(*thread, Activity::Sending);
            }
            if readers.stopping.load(Ordering::SeqCst) {
                return BackpressureAction::DiscardDataAndFail;
            }
            let mut s = readers.lock();
            let role = s
                .roles
                .get(&info.receiver_port_id)
                .copied()
                .unwrap_or(Role::Learner);
            if role == Role::Agent && drops && readers.bounds.agent_drops {
                s.undelivered += 1;
                return BackpressureAction::DiscardData;
            }
            if role == Role::Learner || info.elapsed_time < readers.bounds.agent {
                return BackpressureAction::Retry;
            }
            s.stalled = Some(Stall {
                port: info.receiver_port_id,
                waited: info.elapsed_time,
                stream: stream.clone(),
            });
            BackpressureAction::DiscardDataAndFail
        }
    }

    /// Observations dropped for a full agent since the last call.
    pub fn take_undelivered(&self) -> u64 {
        std::mem::take(&mut self.lock().undelivered)
    }

    /// After a failed send: who held it, in words, if a reader did.
    pub fn stalled(&self, services: &[&WordsService]) -> Option<String> {
        let stall = self.lock().stalled.clone()?;
        let who = services
            .iter()
            .flat_map(|s| transport::subscribers_of(s))
            .find(|(port, _, _)| *port == stall.port)
            .map_or_else(
                || format!("subscriber {:#x}", stall.port),
                |(_, node, pid)| format!("`{node}` (pid {pid})"),
            );
        Some(format!(
            "{who} read nothing of {} for {:.1} s; stopping the run",
            stall.stream,
            stall.waited.as_secs_f64()
        ))
    }
}
