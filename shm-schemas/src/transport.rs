//! The iceoryx2 services of a run, created by the daemon with the sizes the
//! run needs and opened by agents, so that every side agrees on them.

use crate::{private, run};
use iceoryx2::node::NodeView;
use iceoryx2::port::BackpressureFn;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

pub type Ipc = ipc::Service;
pub type IpcNode = Node<Ipc>;
pub type BytesService = publish_subscribe::PortFactory<Ipc, [u8], ()>;
pub type WordsService = publish_subscribe::PortFactory<Ipc, [u64], ()>;
pub type EventService = event::PortFactory<Ipc>;
pub type WordsPublisher = Publisher<Ipc, [u64], ()>;
pub type WordsSubscriber = Subscriber<Ipc, [u64], ()>;
pub type BytesPublisher = Publisher<Ipc, [u8], ()>;
pub type BytesSubscriber = Subscriber<Ipc, [u8], ()>;
pub type EventListener = Listener<Ipc>;
pub type EventNotifier = Notifier<Ipc>;

/// What went wrong in the shared-memory transport.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// An iceoryx2 call failed: what was being done, and iceoryx2's error
    /// (kept as the source; shown as iceoryx2 names it).
    #[error("{what}: {source:?}")]
    Ipc {
        what: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// SIGINT or SIGTERM ended a wait.
    #[error("interrupted (SIGINT or SIGTERM)")]
    Interrupted,
    /// A service another process creates did not appear in time.
    #[error("{cause} (waited {waited:?})")]
    NotInTime {
        #[source]
        cause: Box<TransportError>,
        waited: std::time::Duration,
    },
    /// A service another process creates will not appear: that process is gone.
    #[error("{cause}: its creator is gone")]
    CreatorGone {
        #[source]
        cause: Box<TransportError>,
    },
    #[error("no metadata on {service} within {waited:?}")]
    NoMeta {
        service: String,
        waited: std::time::Duration,
    },
    #[error("metadata is not valid JSON: {0}")]
    BadMeta(#[from] serde_json::Error),
    /// This user's private iceoryx2 ([`crate::private`]) cannot be set up.
    #[error("isolation: {0}")]
    Private(#[from] private::PrivateError),
    /// An agent's daemon left the node list (it died, or ended without STOP).
    #[error("the daemon is gone")]
    DaemonGone,
    /// An agent's daemon is listed but its heartbeat stopped: hung or stopped.
    #[error("the daemon is alive but has not beaten for {:.1} s (hung or stopped)", .0.as_secs_f64())]
    DaemonSilent(std::time::Duration),
}

/// Turns any iceoryx2 error into a [`TransportError`] naming what failed.
pub fn ctx<E: std::error::Error + Send + Sync + 'static>(
    what: impl std::fmt::Display,
) -> impl FnOnce(E) -> TransportError {
    move |e| TransportError::Ipc {
        what: what.to_string(),
        source: Box::new(e),
    }
}

fn service_name(name: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(name).map_err(ctx(format!("service name {name}")))
}

/// A node named `name` in this user's private iceoryx2 ([`crate::private`]);
/// SIGINT and SIGTERM end its waits instead of the process.
pub fn node(name: &str) -> Result<Node<Ipc>, TransportError> {
    set_log_level_from_env_or(LogLevel::Error);
    let node_name = NodeName::new(name).map_err(ctx(format!("node name {name}")))?;
    let node = NodeBuilder::new()
        .config(config()?)
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .map_err(ctx(format!("creating node {name}")))?;
    private::seal_shared_segments()?;
    Ok(node)
}

/// This user's iceoryx2 config: every node, listing and service of skyfleet uses it.
pub fn config() -> Result<&'static Config, TransportError> {
    Ok(private::config()?)
}

/// Removes what crashed processes left in shared memory; returns how many
/// dead nodes were cleaned.
pub fn cleanup_dead_nodes(node: &Node<Ipc>) -> u64 {
    node.try_cleanup_dead_nodes().cleanups
}

/// Whether a node of this name lives, died, or is not there at all.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Liveness {
    Alive,
    Dead,
    Missing,
}

/// The liveness of every node named in `names`, in one pass over the nodes.
pub fn liveness(names: &[String]) -> Vec<Liveness> {
    // A listing stops early when a node's files vanish under it (another run
    // removing its dead): it is taken again, so a live node is not missed.
    for _ in 0..4 {
        let (out, complete) = liveness_once(names);
        if complete {
            return out;
        }
    }
    liveness_once(names).0
}

fn liveness_once(names: &[String]) -> (Vec<Liveness>, bool) {
    let mut out = vec![Liveness::Missing; names.len()];
    let Ok(config) = config() else {
        return (out, true);
    };
    let listed = Node::<Ipc>::list(config, |state| {
        let (details, alive) = match &state {
            NodeState::Alive(view) => (view.details().clone(), true),
            NodeState::Dead(view) => (view.details().clone(), false),
            _ => (None, false),
        };
        if let Some(d) = details
            && let Some(i) = names.iter().position(|n| n.as_str() == d.name().as_str())
        {
            // A live node of the name wins over a dead one left earlier.
            if alive {
                out[i] = Liveness::Alive;
            } else if out[i] == Liveness::Missing {
                out[i] = Liveness::Dead;
            }
        }
        CallbackProgression::Continue
    });
    (out, listed.is_ok())
}

/// Sleeps `d` on `node`; an error only for SIGINT or SIGTERM. A sleep cut
/// short by any other signal (a stop and its SIGCONT: Ctrl-Z, then `fg`)
/// is no stop: a real termination request is seen at the next wait.
pub fn pause(node: &Node<Ipc>, d: std::time::Duration) -> Result<(), TransportError> {
    match node.wait(d) {
        Ok(()) | Err(iceoryx2::node::NodeWaitFailure::Interrupt) => Ok(()),
        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest) => {
            Err(TransportError::Interrupted)
        }
    }
}

/// Waits up to `d` for `listener`'s events, as [`pause`] does for signals.
pub fn wait_events(
    listener: &EventListener,
    d: std::time::Duration,
    on_event: impl FnMut(EventActivation),
) -> Result<(), TransportError> {
    use iceoryx2::port::listener::ListenerWaitError;
    match listener.timed_wait(on_event, d) {
        Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
        Err(e) => Err(ctx("waiting for events")(e)),
    }
}

/// Whether process `pid` is stopped (SIGSTOP, or a debugger's trace stop):
/// alive to the node list, yet doing nothing.
pub fn process_stopped(pid: u32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // The state follows the parenthesised command name, which may hold spaces.
    let state = stat
        .rsplit_once(')')
        .and_then(|(_, rest)| rest.trim_start().chars().next());
    matches!(state, Some('T' | 't'))
}

/// Whether an agent's daemon (node `daemon`) is gone: not alive in two
/// looks 100 ms apart, with no STOP pending on `listener` between them (a
/// daemon that said STOP may leave before the event is read: `stop` is set
/// then, and it is not gone but done).
pub fn daemon_gone(daemon: &str, listener: &EventListener, stop: &mut bool) -> bool {
    let daemon = [daemon.to_string()];
    if liveness(&daemon)[0] == Liveness::Alive {
        return false;
    }
    std::thread::sleep(std::time::Duration::from_millis(run::STOP_IN_FLIGHT_MS));
    let _ = listener.try_wait(|e| *stop |= e.id.as_value() == run::EVENT_STOP);
    !*stop && liveness(&daemon)[0] != Liveness::Alive
}

/// An agent's watch on its daemon while it has nothing to read: gone from
/// the node list ([`daemon_gone`]), or listed and silent on its heartbeat
/// for [`run::DAEMON_SILENCE_MS`] (SIGSTOP, a deadlock). Looks at most every
/// 250 ms.
pub struct DaemonWatch {
    daemon: String,
    heartbeat: Heartbeat,
    last_look: std::time::Instant,
}

impl DaemonWatch {
    /// Run `run_id`'s daemon, once its metadata is out.
    pub fn open(node: &Node<Ipc>, run_id: &str) -> Result<DaemonWatch, TransportError> {
        Ok(DaemonWatch {
            daemon: run::daemon_node(run_id),
            heartbeat: Heartbeat::open(node, run_id)?,
            last_look: std::time::Instant::now(),
        })
    }

    /// After an empty wake-up: an error once the daemon is gone or silent.
    /// `stop` is set when a STOP was pending (the daemon ended well).
    pub fn check(
        &mut self,
        listener: &EventListener,
        stop: &mut bool,
    ) -> Result<(), TransportError> {
        if self.last_look.elapsed() < std::time::Duration::from_millis(run::LOOK_MS) {
            return Ok(());
        }
        self.last_look = std::time::Instant::now();
        if daemon_gone(&self.daemon, listener, stop) {
            return Err(TransportError::DaemonGone);
        }
        match self.heartbeat.silent() {
            Some(quiet) if !*stop => Err(TransportError::DaemonSilent(quiet)),
            _ => Ok(()),
        }
    }
}

/// Every subscriber of `service`: its port id (what a backpressure handler
/// is told) and the name and pid of its node (empty and 0 if not listed).
pub fn subscribers_of(service: &WordsService) -> Vec<(u128, String, u32)> {
    use iceoryx2::service::port_factory::PortFactory as _;
    let mut subs = Vec::new();
    service.dynamic_config().list_subscribers(|d| {
        subs.push((d.subscriber_id.value(), d.node_id.value()));
        CallbackProgression::Continue
    });
    let mut nodes = Vec::new();
    let Ok(config) = config() else {
        return Vec::new();
    };
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Alive(view) = &state
            && let Some(d) = view.details()
        {
            let pid = view.id().pid::<Ipc>().map_or(0, |p| p.value() as u32);
            nodes.push((view.id().value(), d.name().as_str().to_string(), pid));
        }
        CallbackProgression::Continue
    });
    subs.into_iter()
        .map(|(port, node)| match nodes.iter().find(|n| n.0 == node) {
            Some((_, name, pid)) => (port, name.clone(), *pid),
            None => (port, String::new(), 0),
        })
        .collect()
}

/// Sizes of one shard's services.
#[derive(Clone, Copy, Debug)]
pub struct ShardSizes {
    /// u64 words of one observation block.
    pub obs_words: usize,
    /// Most observations that can be outstanding in the shard at once.
    pub max_outstanding: usize,
}

/// Nodes a run-wide service admits beyond its readers or writers: the
/// daemon, the launcher, the learner, a watcher. iceoryx2 counts every node
/// that opens a service, and its default (20) would cap a run's agents.
const OTHER_NODES: usize = 8;

/// What the run's `[u64]` services differ in; each has one publisher.
struct WordsLimits {
    safe_overflow: bool,
    buffer: usize,
    borrowed: usize,
    history: usize,
    subscribers: usize,
}

fn create_words(
    node: &Node<Ipc>,
    name: &str,
    l: WordsLimits,
) -> Result<WordsService, TransportError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[u64]>()
        .enable_safe_overflow(l.safe_overflow)
        .subscriber_max_buffer_size(l.buffer)
        .subscriber_max_borrowed_samples(l.borrowed)
        .history_size(l.history)
        .max_publishers(1)
        .max_subscribers(l.subscribers)
        .max_nodes(l.subscribers + OTHER_NODES)
        .create()
        .map_err(ctx(format!("creating {name}")))
}

/// The observation stream may not lose a sample: buffers hold the worst
/// backlog and a full buffer makes the publisher wait (no safe overflow).
/// `readers` subscribers at most (the agent, and the learner when training),
/// so no other process can read the samples or hold the daemon back.
pub fn create_obs(
    node: &Node<Ipc>,
    run_id: &str,
    shard: u32,
    s: ShardSizes,
    readers: usize,
) -> Result<WordsService, TransportError> {
    let name = run::obs_service(run_id, shard);
    let limits = WordsLimits {
        safe_overflow: false,
        buffer: s.max_outstanding,
        borrowed: s.max_outstanding,
        history: 0,
        subscribers: readers,
    };
    create_words(node, &name, limits)
}

/// A batched run's observation stream: a sample holds a whole pass's
/// observations of the shard (up to `max_outstanding` blocks), so a few
/// samples in flight cover the backlog; one subscriber, the agent.
pub fn create_obs_batched(
    node: &Node<Ipc>,
    run_id: &str,
    shard: u32,
) -> Result<WordsService, TransportError> {
    let name = run::obs_service(run_id, shard);
    let limits = WordsLimits {
        safe_overflow: false,
        buffer: BATCHED_OBS_BUFFER,
        borrowed: BATCHED_OBS_BORROWED,
        history: 0,
        subscribers: 1,
    };
    create_words(node, &name, limits)
}

/// Batches a batched run's agent may hold unread.
pub const BATCHED_OBS_BUFFER: usize = 8;
/// Batches a batched run's agent may hold at once (read, not yet released).
pub const BATCHED_OBS_BORROWED: usize = 8;

/// The batched stream's publisher: each sample sized for the shard's worst
/// pass. `on_full` decides what a send does while a reader's buffer is full.
pub fn obs_batch_publisher(
    service: &WordsService,
    s: ShardSizes,
    on_full: impl BackpressureFn + 'static,
) -> Result<WordsPublisher, TransportError> {
    service
        .publisher_builder()
        .initial_max_slice_len(s.obs_words * s.max_outstanding)
        .max_loaned_samples(2)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(on_full)
        .create()
        .map_err(ctx("creating the batched observation publisher"))
}

/// `on_full` decides what a send does while a reader's buffer is full.
pub fn obs_publisher(
    service: &WordsService,
    s: ShardSizes,
    on_full: impl BackpressureFn + 'static,
) -> Result<WordsPublisher, TransportError> {
    service
        .publisher_builder()
        .initial_max_slice_len(s.obs_words)
        .max_loaned_samples(4)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(on_full)
        .create()
        .map_err(ctx("creating the observation publisher"))
}

/// Action batches: a misbehaving agent that floods only loses its own
/// oldest batches (safe overflow), which the daemon then treats as missing.
/// One publisher, the shard's agent: no other process can act for it.
pub fn create_actions(
    node: &Node<Ipc>,
    run_id: &str,
    shard: u32,
    s: ShardSizes,
) -> Result<WordsService, TransportError> {
    let name = run::actions_service(run_id, shard);
    let limits = WordsLimits {
        safe_overflow: true,
        buffer: s.max_outstanding.max(16),
        borrowed: 4,
        history: 0,
        subscribers: 2,
    };
    create_words(node, &name, limits)
}

/// A shard agent's publisher of action batches, its slice sized for one
/// record per observation the agent can hold (`max_batch`, the obs
/// service's borrow limit), growing by powers of two past it.
pub fn action_publisher(
    actions: &WordsService,
    max_batch: usize,
) -> Result<WordsPublisher, TransportError> {
    actions
        .publisher_builder()
        .initial_max_slice_len(max_batch * run::ACTION_WORDS)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(ctx("action publisher"))
}

/// A training stream from the daemon to the learner (`boundary`,
/// `outcomes`, `window`): nothing may be lost, so a full buffer makes the
/// daemon wait. One reader (the learner, or a batched run's agent).
pub fn create_stream(
    node: &Node<Ipc>,
    name: &str,
    buffer: usize,
) -> Result<WordsService, TransportError> {
    let limits = WordsLimits {
        safe_overflow: false,
        buffer: buffer.max(1),
        borrowed: buffer.clamp(1, 64),
        history: 0,
        subscribers: 1,
    };
    create_words(node, name, limits)
}

/// `on_full` decides what a send does while the reader's buffer is full.
pub fn stream_publisher(
    service: &WordsService,
    max_words: usize,
    on_full: impl BackpressureFn + 'static,
) -> Result<WordsPublisher, TransportError> {
    service
        .publisher_builder()
        .initial_max_slice_len(max_words.max(1))
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(4)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(on_full)
        .create()
        .map_err(ctx("creating a training stream publisher"))
}

/// Sends `words` as one sample.
pub fn send_words(publisher: &WordsPublisher, words: &[u64]) -> Result<(), TransportError> {
    let sample = publisher
        .loan_slice_uninit(words.len())
        .map_err(ctx("loaning a sample"))?;
    let sample = sample.write_from_fn(|i| words[i]);
    sample.send().map(|_| ()).map_err(ctx("sending a sample"))
}

/// The learner's weights: only the newest version matters, so history 1
/// (a late joiner gets it) and safe overflow (a slow reader skips to it).
pub fn create_weights(
    node: &Node<Ipc>,
    run_id: &str,
    readers: usize,
) -> Result<BytesService, TransportError> {
    let name = run::weights_service(run_id);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .max_publishers(1)
        .max_subscribers(readers + 4)
        .max_nodes(readers + OTHER_NODES)
        .create()
        .map_err(ctx(format!("creating {name}")))
}

/// Opens a service another process creates, retrying until it exists,
/// `deadline` passes, or `alive()` says its creator is gone.
pub fn open_bytes_waiting(
    node: &Node<Ipc>,
    name: &str,
    deadline: std::time::Duration,
    alive: impl Fn() -> bool,
) -> Result<BytesService, TransportError> {
    let t0 = std::time::Instant::now();
    loop {
        match open_bytes(node, name) {
            Ok(s) => return Ok(s),
            Err(e) if t0.elapsed() > deadline => {
                return Err(TransportError::NotInTime {
                    cause: Box::new(e),
                    waited: deadline,
                });
            }
            Err(e)
                if t0.elapsed() > std::time::Duration::from_millis(run::CREATOR_GRACE_MS)
                    && !alive() =>
            {
                return Err(TransportError::CreatorGone { cause: Box::new(e) });
            }
            Err(_) => node
                .wait(std::time::Duration::from_millis(5))
                .map_err(|_| TransportError::Interrupted)?,
        }
    }
}

pub fn open_words(node: &Node<Ipc>, name: &str) -> Result<WordsService, TransportError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[u64]>()
        .open()
        .map_err(ctx(format!("opening {name}")))
}

/// An event service between the daemon and one shard's agent.
pub fn create_event(node: &Node<Ipc>, name: &str) -> Result<EventService, TransportError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(4)
        .max_listeners(4)
        .event_id_max_value(8)
        .create()
        .map_err(ctx(format!("creating {name}")))
}

pub fn open_event(node: &Node<Ipc>, name: &str) -> Result<EventService, TransportError> {
    node.service_builder(&service_name(name)?)
        .event()
        .open()
        .map_err(ctx(format!("opening {name}")))
}

/// The run's metadata (history 1, so a late joiner still reads it).
pub fn create_meta(
    node: &Node<Ipc>,
    run_id: &str,
    agents: usize,
) -> Result<BytesService, TransportError> {
    let name = run::meta_service(run_id);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .max_publishers(1)
        .max_subscribers(agents + 4)
        .max_nodes(agents + OTHER_NODES)
        .create()
        .map_err(ctx(format!("creating {name}")))
}

/// The run's metadata, published once (history 1) by a mirror of a run
/// (an agent host's, a learner's host's over rollout hosts): the publisher
/// lives while readers may still join.
pub struct MetaPublisher {
    publisher: BytesPublisher,
    _service: BytesService,
}

impl MetaPublisher {
    pub fn publish(
        node: &Node<Ipc>,
        meta: &run::RunMeta,
        agents: usize,
    ) -> Result<MetaPublisher, TransportError> {
        let service = create_meta(node, &meta.run_id, agents)?;
        let text = serde_json::to_vec(meta).expect("metadata serialises");
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(text.len())
            .create()
            .map_err(ctx("metadata publisher"))?;
        send_bytes(&publisher, &text)?;
        Ok(MetaPublisher {
            publisher,
            _service: service,
        })
    }

    /// Hands the metadata to readers that joined since: iceoryx2 gives a
    /// late subscriber the history only when the publisher looks.
    pub fn offer(&self) {
        let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(
            &self.publisher,
        );
    }
}

/// The daemon's heartbeat: only the newest beat matters (history 1, safe
/// overflow), so a reader that looks now and then sees whether any came.
pub fn create_heartbeat(
    node: &Node<Ipc>,
    run_id: &str,
    readers: usize,
) -> Result<WordsService, TransportError> {
    let name = run::heartbeat_service(run_id);
    let limits = WordsLimits {
        safe_overflow: true,
        buffer: 1,
        borrowed: 1,
        history: 1,
        subscribers: readers,
    };
    create_words(node, &name, limits)
}

/// The daemon's side of the heartbeat: a beat at most every
/// [`run::HEARTBEAT_MS`] (the daemon, and a mirror of a run on another host).
pub struct HeartbeatWriter {
    publisher: WordsPublisher,
    beats: u64,
    last: std::time::Instant,
    _service: WordsService,
}

impl HeartbeatWriter {
    /// Creates run `run_id`'s heartbeat, read by `agents` agents, the
    /// launcher and the learner.
    pub fn create(
        node: &Node<Ipc>,
        run_id: &str,
        agents: usize,
    ) -> Result<HeartbeatWriter, TransportError> {
        let service = create_heartbeat(node, run_id, agents + 4)?;
        let publisher = stream_publisher(&service, 1, |_: &iceoryx2::port::BackpressureInfo| {
            iceoryx2::port::BackpressureAction::DiscardData
        })?;
        let period = std::time::Duration::from_millis(run::HEARTBEAT_MS);
        Ok(HeartbeatWriter {
            publisher,
            beats: 0,
            // The first call beats at once.
            last: std::time::Instant::now() - period,
            _service: service,
        })
    }

    /// Beats if the last beat is [`run::HEARTBEAT_MS`] old.
    pub fn beat(&mut self) -> Result<(), TransportError> {
        if self.last.elapsed() >= std::time::Duration::from_millis(run::HEARTBEAT_MS) {
            self.last = std::time::Instant::now();
            self.beats += 1;
            send_words(&self.publisher, &[self.beats])?;
        }
        Ok(())
    }
}

/// A reader of the daemon's heartbeat.
pub struct Heartbeat {
    subscriber: WordsSubscriber,
    _service: WordsService,
    silence: run::Silence,
}

impl Heartbeat {
    /// Opens run `run_id`'s heartbeat (it exists once the metadata is out).
    pub fn open(node: &Node<Ipc>, run_id: &str) -> Result<Heartbeat, TransportError> {
        let service = open_words(node, &run::heartbeat_service(run_id))?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(ctx("heartbeat subscriber"))?;
        Ok(Heartbeat {
            subscriber,
            _service: service,
            silence: run::Silence::new(std::time::Instant::now()),
        })
    }

    /// How long this reader has looked and found no beat ([`run::Silence`]:
    /// a reader that was itself held up first looks again before it judges).
    pub fn silence(&mut self) -> std::time::Duration {
        let mut beat = false;
        while let Ok(Some(_)) = self.subscriber.receive() {
            beat = true;
        }
        self.silence.look(std::time::Instant::now(), beat)
    }

    /// Whether the daemon has been silent for longer than
    /// [`run::DAEMON_SILENCE_MS`]: hung or stopped.
    pub fn silent(&mut self) -> Option<std::time::Duration> {
        let quiet = self.silence();
        (quiet > std::time::Duration::from_millis(run::DAEMON_SILENCE_MS)).then_some(quiet)
    }
}

/// Agents' hellos, one publisher each; one subscriber, the daemon, so no
/// other process reads a hello (and the run token in it).
pub fn create_hello(
    node: &Node<Ipc>,
    run_id: &str,
    agents: usize,
) -> Result<BytesService, TransportError> {
    let name = run::hello_service(run_id);
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .history_size(0)
        .subscriber_max_buffer_size(agents + 4)
        .max_publishers(agents + 4)
        .max_subscribers(1)
        .max_nodes(agents + OTHER_NODES)
        .create()
        .map_err(ctx(format!("creating {name}")))
}

pub fn open_bytes(node: &Node<Ipc>, name: &str) -> Result<BytesService, TransportError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[u8]>()
        .open()
        .map_err(ctx(format!("opening {name}")))
}

/// Sends `bytes` as one sample.
pub fn send_bytes(publisher: &BytesPublisher, bytes: &[u8]) -> Result<(), TransportError> {
    let sample = publisher
        .loan_slice_uninit(bytes.len())
        .map_err(ctx("loaning a sample"))?;
    let sample = sample.write_from_fn(|i| bytes[i]);
    sample.send().map(|_| ()).map_err(ctx("sending a sample"))
}

/// Every service of the run still known to iceoryx2 (empty after a clean end).
pub fn services_of_run(run_id: &str) -> Vec<String> {
    let prefix = format!("skyfleet/{run_id}/");
    let mut found = Vec::new();
    use iceoryx2::service::Service as _;
    let Ok(config) = config() else {
        return found;
    };
    let _ = Ipc::list(config, |s: iceoryx2::service::ServiceDetails<Ipc>| {
        let name = s.static_details.name().as_str().to_string();
        if name.starts_with(&prefix) {
            found.push(name);
        }
        CallbackProgression::Continue
    });
    found
}

/// An agent's first step: the run's metadata (published with history 1),
/// waiting up to `timeout` for the daemon to publish it.
pub fn read_meta(
    node: &Node<Ipc>,
    run_id: &str,
    timeout: std::time::Duration,
) -> Result<run::RunMeta, TransportError> {
    read_meta_while(node, run_id, timeout, || true)
}

/// [`read_meta`], giving up early once `alive()` says the daemon is gone
/// (the learner, started after the daemon, knows it should be there).
pub fn read_meta_while(
    node: &Node<Ipc>,
    run_id: &str,
    timeout: std::time::Duration,
    alive: impl Fn() -> bool,
) -> Result<run::RunMeta, TransportError> {
    let t0 = std::time::Instant::now();
    let name = run::meta_service(run_id);
    let service = open_bytes_waiting(node, &name, timeout, alive)?;
    let sub = service
        .subscriber_builder()
        .create()
        .map_err(ctx("metadata subscriber"))?;
    loop {
        if let Some(sample) = sub.receive().map_err(ctx("reading metadata"))? {
            return Ok(serde_json::from_slice(sample.payload())?);
        }
        if t0.elapsed() > timeout {
            return Err(TransportError::NoMeta {
                service: name,
                waited: timeout,
            });
        }
        pause(node, std::time::Duration::from_millis(5))?;
    }
}

/// An agent's hello, sent once its shard's ports exist. Keep what it
/// returns alive for the run: the sample lives in the publisher's memory.
pub fn send_hello(
    node: &Node<Ipc>,
    hello: &run::Hello,
) -> Result<(BytesService, BytesPublisher), TransportError> {
    let service = open_bytes(node, &run::hello_service(&hello.run_id))?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(4096)
        .create()
        .map_err(ctx("hello publisher"))?;
    let text = serde_json::to_string(hello).expect("a hello serialises");
    send_bytes(&publisher, text.as_bytes())?;
    Ok((service, publisher))
}
