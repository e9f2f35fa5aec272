//! The daemon's side of a shard whose agent runs on another host. The
//! launcher starts it as the shard's agent (`skyfleet rollout
//! --remote-agent`): to the daemon it is that agent, reading the shard's
//! observations and greeting with the run's token. It hands the shard to
//! the agent host, which mirrors it in its own iceoryx2 and starts the
//! real agent there, then carries each pass's observations over in one
//! message and the agent's action batches back, unchanged: the daemon
//! checks and counts them as a local agent's.
//!
//! The agent host lost (its agent ended early, its process or link gone)
//! ends this process with an error, so the daemon sees its agent gone and
//! the run stops, naming the shard (docs/protocol.md, "A dead agent").

use crate::error::{ExportError, LinkError};
use crate::link::{self, Liveliness, Side, declaring};
use crate::secret::Secret;
use crate::wire::{self, OBS_BATCH, OBS_STOP, OpenShard, ShardOpened};
use iceoryx2::prelude::*;
use shm_schemas::run::{self, EVENT_ACTIONS_READY, EVENT_STOP, Hello, RunMeta};
use shm_schemas::transport::{self, TransportError};
use shm_schemas::{LAYOUT_HASH, SCHEMA_VERSION};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// What this process leaves of the daemon's wait for its hello: for its
/// own greeting once the agent host has answered.
const HELLO_MARGIN_MS: u64 = 2_000;

#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    /// The agent host's Zenoh endpoint, e.g. tcp/10.0.0.2:7448.
    #[arg(long)]
    pub connect: String,
    /// A copy of the agent host's secret.
    #[arg(long)]
    pub secret_file: PathBuf,
    #[arg(long, default_value_t = 10)]
    pub connect_timeout_s: u64,
    /// The run and shard (the launcher appends them).
    #[arg(long)]
    pub run_id: String,
    #[arg(long)]
    pub shard: u32,
}

/// A shard's observations and actions as they crossed, for the log line.
#[derive(Default)]
struct Crossed {
    batches: u64,
    observations: u64,
    bytes: u64,
}

pub fn run(args: &ExportArgs) -> Result<(), ExportError> {
    // The daemon waits HELLO_TIMEOUT_MS for this shard's hello from about now.
    let started = Instant::now();
    let secret = Secret::load_or_make(&args.secret_file, false).map_err(LinkError::from)?;
    let node = transport::node(&run::agent_node(&args.run_id, args.shard))?;
    let meta = transport::read_meta(
        &node,
        &args.run_id,
        Duration::from_millis(run::HELLO_TIMEOUT_MS),
    )?;
    check(&meta, args.shard)?;
    let obs = transport::open_words(&node, &run::obs_service(&args.run_id, args.shard))?;
    let obs_ready = transport::open_event(&node, &run::obs_ready_event(&args.run_id, args.shard))?;
    let max_outstanding = obs.static_config().subscriber_max_borrowed_samples();
    // The shard's ports before the hello: they are its only ones.
    let sub = obs
        .subscriber_builder()
        .create()
        .map_err(transport::ctx("observation subscriber"))?;
    let listener = obs_ready
        .listener_builder()
        .create()
        .map_err(transport::ctx("obs-ready listener"))?;

    let link = link::open(
        Side::Connect {
            endpoint: &args.connect,
            timeout_ms: args.connect_timeout_s * 1000,
        },
        &secret,
    )?;
    let s = &link.session;
    let key = |what: &str| wire::shard_key(&secret.run, &args.run_id, args.shard, what);
    let _token = s
        .liveliness()
        .declare_token(key("export"))
        .wait()
        .map_err(declaring("this shard's liveliness token"))?;
    let mut agent = Liveliness::watch(s, &key("agent"))?;
    let publisher = s
        .declare_publisher(key("obs"))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(declaring("the observation publisher"))?;

    // The actions' path has its own thread and node: iceoryx2's ports stay
    // on the thread that made them, and each path waits on its own source.
    let done = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let down = {
        let (session, key, done) = (s.clone(), key("actions"), done.clone());
        let (run_id, shard) = (args.run_id.clone(), args.shard);
        std::thread::spawn(move || {
            actions_down(
                &session,
                &key,
                &run_id,
                shard,
                max_outstanding,
                &done,
                ready_tx,
            )
        })
    };
    let stopped = |e: ExportError, done: &AtomicBool| {
        done.store(true, Ordering::SeqCst);
        e
    };
    match ready_rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e),
        Err(_) => return Err(join(down).err().unwrap_or(ExportError::Interrupted)),
    }

    let left = Duration::from_millis(run::HELLO_TIMEOUT_MS - HELLO_MARGIN_MS)
        .saturating_sub(started.elapsed())
        .max(Duration::from_secs(1));
    let opened = open_remote(s, &secret.run, &meta, args.shard, max_outstanding, left)
        .map_err(|e| stopped(e, &done))?;
    eprintln!(
        "skyfleet-hosts export-shard {}: its agent is `{}` (pid {}) on {}",
        args.shard, opened.0, opened.1, args.connect
    );
    let t0 = Instant::now();
    while !agent.seen() {
        if agent.lost || t0.elapsed() > Duration::from_millis(run::STOP_GRACE_MS) {
            done.store(true, Ordering::SeqCst);
            return Err(ExportError::AgentLost { shard: args.shard });
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let name = format!("export-shard to {} ({})", args.connect, opened.0);
    let _hello = transport::send_hello(&node, &Hello::new(&args.run_id, args.shard, &name))
        .map_err(|e| stopped(e.into(), &done))?;

    let forwarded = forward_obs(
        &node, &meta, &sub, &listener, &publisher, &mut agent, &down, args.shard,
    );
    done.store(true, Ordering::SeqCst);
    let (crossed, actions) = match (forwarded, join(down)) {
        (Ok(c), Ok(a)) => (c, a),
        // The actions' path failed first: its error says why.
        (Err(ExportError::AgentLost { .. }), Err(e)) | (Err(e), _) | (_, Err(e)) => return Err(e),
    };
    eprintln!(
        "skyfleet-hosts export-shard {}: {} observations in {} batches out ({} bytes), {} action batches in ({} bytes)",
        args.shard,
        crossed.observations,
        crossed.batches,
        crossed.bytes,
        actions.batches,
        actions.bytes
    );
    Ok(())
}

/// What a remote agent can serve: this build's schema, a rollout's shard.
fn check(meta: &RunMeta, shard: u32) -> Result<(), ExportError> {
    if let Some(why) = run::check_schema(
        SCHEMA_VERSION,
        LAYOUT_HASH,
        meta.schema_version,
        meta.layout_hash,
    ) {
        return Err(ExportError::Schema {
            run_id: meta.run_id.clone(),
            why,
        });
    }
    let unsupported = |what| ExportError::Unsupported {
        run_id: meta.run_id.clone(),
        what,
    };
    if meta.trains {
        return Err(unsupported("a training run"));
    }
    if meta.batched {
        return Err(unsupported("batched"));
    }
    if shard >= meta.shards {
        return Err(ExportError::NoShard {
            shard,
            shards: meta.shards,
        });
    }
    Ok(())
}

/// Hands the shard to the agent host; its agent's name and pid once it greeted.
fn open_remote(
    s: &zenoh::Session,
    run: &str,
    meta: &RunMeta,
    shard: u32,
    max_outstanding: usize,
    timeout: Duration,
) -> Result<(String, u32), ExportError> {
    let request = OpenShard {
        meta: meta.clone(),
        shard,
        max_outstanding,
        policy: std::env::var("SKYFLEET_POLICY").unwrap_or_default(),
    };
    let replies = s
        .get(wire::open_shard_key(run))
        .payload(serde_json::to_vec(&request).expect("a request serialises"))
        .timeout(timeout)
        .wait()
        .map_err(|source| ExportError::Query { shard, source })?;
    let no_answer = ExportError::NoAnswer {
        shard,
        secs: timeout.as_secs(),
    };
    let reply = replies.recv().map_err(|_| no_answer)?;
    let sample = reply.result().map_err(|e| ExportError::Refused {
        shard,
        why: e.payload().try_to_string().unwrap_or_default().into_owned(),
    })?;
    match serde_json::from_slice(&sample.payload().to_bytes()).map_err(ExportError::Garbled)? {
        ShardOpened::Ready { agent, pid } => Ok((agent, pid)),
        ShardOpened::Refused { why } => Err(ExportError::Refused { shard, why }),
    }
}

/// Carries each pass's observations to the agent host until the daemon
/// says stop, then the stop, and waits for the remote agent to end.
#[allow(clippy::too_many_arguments)]
fn forward_obs(
    node: &transport::IpcNode,
    meta: &RunMeta,
    sub: &transport::WordsSubscriber,
    listener: &transport::EventListener,
    publisher: &zenoh::pubsub::Publisher<'_>,
    agent: &mut Liveliness,
    down: &std::thread::JoinHandle<Result<Crossed, ExportError>>,
    shard: u32,
) -> Result<Crossed, ExportError> {
    let mut daemon = transport::DaemonWatch::open(node, &meta.run_id)?;
    let mut crossed = Crossed::default();
    let mut batch: Vec<u64> = Vec::new();
    let mut stop = false;
    loop {
        transport::wait_events(listener, Duration::from_millis(100), |e| {
            stop |= e.id.as_value() == EVENT_STOP
        })?;
        transport::pause(node, Duration::ZERO).map_err(|_| ExportError::Interrupted)?;
        batch.clear();
        batch.push(OBS_BATCH);
        let mut n = 0u64;
        while let Some(sample) = sub
            .receive()
            .map_err(transport::ctx("receiving observations"))?
        {
            batch.extend_from_slice(sample.payload());
            n += 1;
        }
        if n > 0 {
            let bytes = wire::words_to_bytes(&batch);
            crossed.bytes += bytes.len() as u64;
            crossed.batches += 1;
            crossed.observations += n;
            publisher.put(bytes).wait().map_err(ExportError::Send)?;
        } else if !stop {
            daemon
                .check(listener, &mut stop)
                .map_err(ExportError::DaemonLost)?;
        }
        if agent.gone() || down.is_finished() {
            return Err(ExportError::AgentLost { shard });
        }
        if stop {
            break;
        }
    }
    publisher
        .put(wire::words_to_bytes(&[OBS_STOP]))
        .wait()
        .map_err(ExportError::Send)?;
    // The agent host drops its agent's token once the agent has ended.
    let t0 = Instant::now();
    while !agent.gone() && t0.elapsed() < Duration::from_millis(run::END_GRACE_MS) {
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(crossed)
}

/// The agent's action batches, from the agent host to the daemon: each
/// as it came (cut to whole words), so the daemon checks and counts it.
fn actions_down(
    s: &zenoh::Session,
    key: &str,
    run_id: &str,
    shard: u32,
    max_outstanding: usize,
    done: &AtomicBool,
    ready: std::sync::mpsc::Sender<Result<(), ExportError>>,
) -> Result<Crossed, ExportError> {
    let ports = (|| -> Result<_, ExportError> {
        let node = transport::node(&run::agent_node(run_id, shard))?;
        let actions = transport::open_words(&node, &run::actions_service(run_id, shard))?;
        let ready_event = transport::open_event(&node, &run::actions_ready_event(run_id, shard))?;
        let publisher = transport::action_publisher(&actions, max_outstanding)?;
        let notifier = ready_event
            .notifier_builder()
            .create()
            .map_err(transport::ctx("actions-ready notifier"))?;
        let sub = s
            .declare_subscriber(key)
            .wait()
            .map_err(declaring("the action subscriber"))?;
        Ok((node, actions, ready_event, publisher, notifier, sub))
    })();
    // The spawner reports a failure to make the ports; this thread ends.
    let Some((_node, _actions, _event, publisher, notifier, sub)) = say_ready(ports, &ready) else {
        return Ok(Crossed::default());
    };
    let mut crossed = Crossed::default();
    while !done.load(Ordering::SeqCst) {
        let Ok(Some(sample)) = sub.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let bytes = sample.payload().to_bytes();
        crossed.batches += 1;
        crossed.bytes += bytes.len() as u64;
        let whole = &bytes[..bytes.len() / 8 * 8];
        let words = wire::bytes_to_words(whole).expect("whole words");
        if words.is_empty() {
            continue;
        }
        transport::send_words(&publisher, &words)?;
        notifier
            .notify_with_custom_event_id(EventId::new(EVENT_ACTIONS_READY))
            .map_err(transport::ctx("notifying actions-ready"))?;
    }
    Ok(crossed)
}

fn join(
    handle: std::thread::JoinHandle<Result<Crossed, ExportError>>,
) -> Result<Crossed, ExportError> {
    handle.join().unwrap_or_else(|_| {
        Err(ExportError::Transport(TransportError::Ipc {
            what: "the actions' thread".into(),
            source: "it panicked".into(),
        }))
    })
}

/// Tells a path's spawner whether the path's ports were made (its error if
/// not): the ports, for the path to go on with.
pub(crate) fn say_ready<T, E>(
    made: Result<T, E>,
    ready: &std::sync::mpsc::Sender<Result<(), E>>,
) -> Option<T> {
    match made {
        Ok(ports) => {
            let _ = ready.send(Ok(()));
            Some(ports)
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            None
        }
    }
}
