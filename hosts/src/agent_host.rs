//! An agent host: serves the shards of runs whose daemon is on another
//! host. For each shard handed over (`export-shard` on the daemon's host)
//! it mirrors the run in this host's iceoryx2, as a daemon would create it
//! (the metadata, the heartbeat, the hello, the shard's four services), and
//! starts the agent command against the mirror, so any agent binary plays
//! unchanged. Each observation batch that comes is published here and
//! announced once; each action batch the agent sends goes back as it is.
//!
//! The daemon's side lost (its liveliness ended before its stop) stops
//! that shard's agent; the agent ending early ends this host's token for
//! the shard, which the daemon's side reports. Either way the run's other
//! shards and the next runs are served on.

use crate::child::{dies_with_this_process, stop};
use crate::error::{AgentHostError, LinkError};
use crate::export::say_ready;
use crate::link::{self, Liveliness, Side, declaring};
use crate::secret::{Secret, random_hex};
use crate::wire::{self, OBS_BATCH, OBS_STOP, OpenShard, ShardOpened};
use iceoryx2::prelude::*;
use shm_schemas::run::{self, EVENT_OBS_READY, EVENT_STOP, Hello, RunMeta};
use shm_schemas::transport::{self, ShardSizes, TransportError};
use shm_schemas::{LAYOUT_HASH, SCHEMA_VERSION};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The most observations a shard handed over may have outstanding (its
/// services' buffers are sized for them).
const MAX_OUTSTANDING: usize = 1 << 20;
/// The most u64 words of one observation block handed over.
const MAX_OBS_WORDS: usize = 1 << 20;
/// How long a started agent may take to greet: well within the daemon
/// side's wait for the answer ([`crate::export`]), so it hears why.
const GREET_MS: u64 = 15_000;

#[derive(clap::Args, Debug)]
pub struct AgentHostArgs {
    /// The Zenoh endpoint daemons' hosts connect to, e.g. tcp/0.0.0.0:7448.
    #[arg(long)]
    pub listen: String,
    /// The secret the daemons' hosts are given a copy of; made here (0600) if missing.
    #[arg(long, default_value = "skyfleet-agents.secret")]
    pub secret_file: PathBuf,
    /// Serve this many runs, then exit (default: until SIGINT or SIGTERM).
    #[arg(long)]
    pub runs: Option<u64>,
    /// The agent's command, after `--`; `--run-id R --shard S` are
    /// appended (and set as SKYFLEET_RUN_ID, SKYFLEET_SHARD).
    #[arg(last = true)]
    pub command: Vec<String>,
}

pub fn run(args: &AgentHostArgs) -> Result<(), AgentHostError> {
    if args.command.is_empty() {
        return Err(AgentHostError::NoCommand);
    }
    let secret = Secret::load_or_make(&args.secret_file, true).map_err(LinkError::from)?;
    link::count_refused_sessions();
    let link = link::open(Side::Listen(&args.listen), &secret)?;
    let s = &link.session;
    let queries = s
        .declare_queryable(wire::open_shard_key(&secret.run))
        .wait()
        .map_err(declaring("the shard queryable"))?;
    let host_node = transport::node(&format!("skyfleet-agent-host/{}", std::process::id()))?;
    eprintln!(
        "skyfleet-hosts agent-host: serving shards on {} (secret {})",
        args.listen,
        args.secret_file.display()
    );
    let mut mirror: Option<RunMirror> = None;
    let mut served = 0u64;
    let mut refused = 0u64;
    loop {
        if args.runs.is_some_and(|n| served >= n) && mirror.is_none() {
            eprintln!(
                "skyfleet-hosts agent-host: {served} runs served, {refused} shards refused, {} sessions refused",
                link::refused_sessions()
            );
            return Ok(());
        }
        transport::pause(&host_node, Duration::from_millis(5))
            .map_err(|_| AgentHostError::Interrupted)?;
        while let Ok(Some(query)) = queries.try_recv() {
            if let Err(why) = open(s, &secret.run, &query, &mut mirror, &args.command) {
                refused += 1;
                eprintln!("skyfleet-hosts agent-host: refused a shard: {why}");
                let reply = serde_json::to_vec(&ShardOpened::Refused { why }).expect("serialises");
                let _ = query.reply(query.key_expr().clone(), reply).wait();
            }
        }
        if let Some(m) = &mut mirror {
            m.tick(s, &secret.run)?;
            if m.finished() {
                eprintln!(
                    "skyfleet-hosts agent-host: run {} ended; {} bad hellos",
                    m.meta.run_id, m.bad_hellos
                );
                mirror = None;
                served += 1;
            }
        }
    }
}

/// Takes a shard handed over, or says why not.
fn open(
    s: &zenoh::Session,
    run: &str,
    query: &zenoh::query::Query,
    mirror: &mut Option<RunMirror>,
    command: &[String],
) -> Result<(), String> {
    let bytes = query.payload().map(|p| p.to_bytes().into_owned());
    let request: OpenShard = serde_json::from_slice(&bytes.unwrap_or_default())
        .map_err(|e| format!("not a shard handed over: {e}"))?;
    let meta = &request.meta;
    if let Some(why) = run::check_schema(
        SCHEMA_VERSION,
        LAYOUT_HASH,
        meta.schema_version,
        meta.layout_hash,
    ) {
        return Err(why);
    }
    if !run::valid_run_id(&meta.run_id) {
        return Err(format!("run id `{}` is not valid", meta.run_id));
    }
    if meta.trains || meta.batched {
        return Err("a remote agent serves rollouts (not batched, not training)".into());
    }
    if request.shard >= meta.shards || meta.shards > run::MAX_SHARDS {
        return Err(format!(
            "shard {} of {} shards is out of range",
            request.shard, meta.shards
        ));
    }
    if !(1..=MAX_OUTSTANDING).contains(&request.max_outstanding)
        || !(1..=MAX_OBS_WORDS).contains(&meta.obs_words)
    {
        return Err(format!(
            "sizes out of range: max_outstanding {} (1..={MAX_OUTSTANDING}), obs_words {} (1..={MAX_OBS_WORDS})",
            request.max_outstanding, meta.obs_words
        ));
    }
    if let Some(m) = mirror.as_ref()
        && m.meta.run_id != meta.run_id
    {
        return Err(format!("this host serves run {} now", m.meta.run_id));
    }
    if mirror.is_none() {
        *mirror = Some(RunMirror::new(meta.clone()).map_err(|e| e.to_string())?);
    }
    let m = mirror.as_mut().expect("made above");
    if m.shards.iter().any(|sh| sh.shard == request.shard) {
        return Err(format!("shard {} has its agent here", request.shard));
    }
    match ShardMirror::open(s, run, m, &request, query.clone(), command) {
        Ok(shard) => {
            m.shards.push(shard);
            Ok(())
        }
        Err(e) => {
            // A run whose first shard could not open was never served.
            if m.shards.is_empty() {
                *mirror = None;
            }
            Err(e.to_string())
        }
    }
}

/// A run as this host's agents see it: what its daemon would have made.
struct RunMirror {
    meta: RunMeta,
    node: transport::IpcNode,
    /// The agents' token (fresh for the run, handed to them as the launcher would).
    token: String,
    hello: transport::BytesSubscriber,
    heartbeat: transport::HeartbeatWriter,
    shards: Vec<ShardMirror>,
    bad_hellos: u64,
    meta_pub: transport::MetaPublisher,
    _hello: transport::BytesService,
}

impl RunMirror {
    fn new(meta: RunMeta) -> Result<RunMirror, AgentHostError> {
        let run_id = meta.run_id.clone();
        let node = transport::node(&run::daemon_node(&run_id))?;
        transport::cleanup_dead_nodes(&node);
        let agents = meta.shards as usize;
        let meta_pub = transport::MetaPublisher::publish(&node, &meta, agents)?;
        let heartbeat = transport::HeartbeatWriter::create(&node, &run_id, agents)?;
        let hello_service = transport::create_hello(&node, &run_id, agents)?;
        let hello = hello_service
            .subscriber_builder()
            .create()
            .map_err(transport::ctx("hello subscriber"))?;
        let token = random_hex(16).map_err(|source| AgentHostError::Io {
            what: "reading",
            path: "/dev/urandom".into(),
            source,
        })?;
        Ok(RunMirror {
            meta,
            node,
            token,
            hello,
            heartbeat,
            shards: Vec::new(),
            bad_hellos: 0,
            meta_pub,
            _hello: hello_service,
        })
    }

    fn finished(&self) -> bool {
        self.shards.iter().all(|s| s.ended.is_some())
    }

    /// One look: the beat, the hellos, each shard's agent and daemon side.
    fn tick(&mut self, s: &zenoh::Session, run: &str) -> Result<(), AgentHostError> {
        self.heartbeat.beat()?;
        // A new subscriber gets the metadata from history once we update.
        self.meta_pub.offer();
        while let Some(sample) = self
            .hello
            .receive()
            .map_err(transport::ctx("reading hellos"))?
        {
            let hello: Result<Hello, _> = serde_json::from_slice(sample.payload());
            if let Err(why) = self.greet(s, run, hello) {
                self.bad_hellos += 1;
                eprintln!("skyfleet-hosts agent-host: refused a hello: {why}");
            }
        }
        for shard in &mut self.shards {
            shard.look(&self.meta.run_id);
        }
        Ok(())
    }

    fn greet(
        &mut self,
        s: &zenoh::Session,
        run: &str,
        hello: Result<Hello, serde_json::Error>,
    ) -> Result<(), String> {
        let hello = hello.map_err(|e| format!("not JSON: {e}"))?;
        if hello.token != self.token {
            return Err(format!("shard {}: not the run's token", hello.shard));
        }
        let mismatch = hello.mismatch(&self.meta);
        let shard = self
            .shards
            .iter_mut()
            .find(|sh| sh.shard == hello.shard && sh.pending.is_some())
            .ok_or_else(|| format!("shard {} is not awaiting a hello", hello.shard))?;
        if let Some(why) = mismatch {
            // The agent with the run's token cannot play it: the daemon's
            // side hears why now, not a timeout later.
            shard.end(&format!("its agent refused the run: {why}"), true);
            return Err(why);
        }
        let key = wire::shard_key(run, &self.meta.run_id, shard.shard, "agent");
        shard.token = Some(
            s.liveliness()
                .declare_token(key)
                .wait()
                .map_err(|e| format!("declaring the agent's token: {e}"))?,
        );
        let query = shard.pending.take().expect("awaited");
        let reply = ShardOpened::Ready {
            agent: hello.agent,
            pid: hello.pid,
        };
        let reply = serde_json::to_vec(&reply).expect("serialises");
        if let Err(e) = query.reply(query.key_expr().clone(), reply).wait() {
            shard.end("the daemon's side did not take the answer", true);
            return Err(format!("answering the daemon's side: {e}"));
        }
        Ok(())
    }
}

impl Drop for RunMirror {
    fn drop(&mut self) {
        for shard in &mut self.shards {
            shard.end("this host stopped", true);
        }
    }
}

/// Counts of one mirrored shard, kept by its threads.
#[derive(Default)]
struct Books {
    batches: AtomicU64,
    observations: AtomicU64,
    bytes_in: AtomicU64,
    action_batches: AtomicU64,
    bytes_out: AtomicU64,
    malformed: AtomicU64,
}

/// One shard handed over: its services here, its agent, the two paths.
struct ShardMirror {
    shard: u32,
    child: Child,
    /// The daemon side's question, answered once the agent greets.
    pending: Option<zenoh::query::Query>,
    opened: Instant,
    /// When this host first saw the run's stop forwarded.
    stop_seen: Option<Instant>,
    token: Option<zenoh::liveliness::LivelinessToken>,
    export: Liveliness,
    /// The daemon said stop (the observations' path forwarded it).
    stopped: Arc<AtomicBool>,
    done: Arc<AtomicBool>,
    paths: Vec<JoinHandle<Result<(), TransportError>>>,
    books: Arc<Books>,
    ended: Option<String>,
    _services: (
        transport::WordsService,
        transport::WordsService,
        transport::EventService,
        transport::EventService,
    ),
}

impl ShardMirror {
    fn open(
        s: &zenoh::Session,
        run: &str,
        m: &RunMirror,
        request: &OpenShard,
        query: zenoh::query::Query,
        command: &[String],
    ) -> Result<ShardMirror, AgentHostError> {
        let (run_id, shard) = (m.meta.run_id.clone(), request.shard);
        let sizes = ShardSizes {
            obs_words: m.meta.obs_words,
            max_outstanding: request.max_outstanding,
        };
        let services = (
            transport::create_obs(&m.node, &run_id, shard, sizes, 1)?,
            transport::create_actions(&m.node, &run_id, shard, sizes)?,
            transport::create_event(&m.node, &run::obs_ready_event(&run_id, shard))?,
            transport::create_event(&m.node, &run::actions_ready_event(&run_id, shard))?,
        );
        let key = |what: &str| wire::shard_key(run, &run_id, shard, what);
        let export = Liveliness::watch(s, &key("export"))?;
        let (stopped, done) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicBool::new(false)),
        );
        let books = Arc::new(Books::default());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), TransportError>>();
        let obs_path = {
            let (s, key, run_id) = (s.clone(), key("obs"), run_id.clone());
            let (stopped, done, books, ready) = (
                stopped.clone(),
                done.clone(),
                books.clone(),
                ready_tx.clone(),
            );
            std::thread::spawn(move || {
                obs_up(
                    &s, &key, &run_id, shard, sizes, &stopped, done, &books, ready,
                )
            })
        };
        let actions_path = {
            let (s, key, run_id) = (s.clone(), key("actions"), run_id.clone());
            let (done, books) = (done.clone(), books.clone());
            std::thread::spawn(move || {
                actions_back(&s, &key, &run_id, shard, &done, &books, ready_tx)
            })
        };
        for _ in 0..2 {
            match ready_rx.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    done.store(true, Ordering::SeqCst);
                    return Err(e.into());
                }
                Err(_) => return Err(AgentHostError::Interrupted),
            }
        }
        let mut cmd = Command::new(&command[0]);
        cmd.args(&command[1..])
            .args(["--run-id", &run_id, "--shard", &shard.to_string()])
            .env("SKYFLEET_RUN_ID", &run_id)
            .env("SKYFLEET_SHARD", shard.to_string())
            .env("SKYFLEET_POLICY", &request.policy)
            .env(run::RUN_TOKEN_ENV, &m.token)
            .stdin(Stdio::null());
        dies_with_this_process(&mut cmd);
        let child = cmd.spawn().map_err(|source| {
            done.store(true, Ordering::SeqCst);
            AgentHostError::Io {
                what: "starting",
                path: PathBuf::from(&command[0]),
                source,
            }
        })?;
        eprintln!(
            "skyfleet-hosts agent-host: run {run_id} shard {shard}: started `{}` (pid {})",
            command.join(" "),
            child.id()
        );
        Ok(ShardMirror {
            shard,
            child,
            pending: Some(query),
            opened: Instant::now(),
            stop_seen: None,
            token: None,
            export,
            stopped,
            done,
            paths: vec![obs_path, actions_path],
            books,
            ended: None,
            _services: services,
        })
    }

    /// Ends the shard when its agent ended, its daemon side is lost, or a path failed.
    fn look(&mut self, run_id: &str) {
        if self.ended.is_some() {
            return;
        }
        let stopped = self.stopped.load(Ordering::SeqCst);
        if let Ok(Some(status)) = self.child.try_wait() {
            let why = if stopped && status.success() {
                "its agent ended at the run's end".to_string()
            } else {
                format!("its agent ended early ({status})")
            };
            self.end(&why, false);
        } else if self.export.gone() && !stopped {
            self.end(
                "the daemon's side is lost (its host gone or its link cut)",
                true,
            );
        } else if !self.export.seen_once
            && self.opened.elapsed() > Duration::from_millis(crate::link::LEASE_MS)
        {
            self.end("the daemon's side left before it was seen", true);
        } else if self.paths.iter().any(|p| p.is_finished()) && !stopped {
            self.end(
                "a path between the daemon's side and its agent failed",
                true,
            );
        } else if self.pending.is_some() && self.opened.elapsed() > Duration::from_millis(GREET_MS)
        {
            self.end("its agent did not greet in time", true);
        } else if stopped
            && self.stop_seen.get_or_insert_with(Instant::now).elapsed()
                > Duration::from_millis(run::STOP_GRACE_MS)
        {
            self.end("its agent did not end after the run's stop", true);
        } else {
            return;
        }
        let b = &self.books;
        eprintln!(
            "skyfleet-hosts agent-host: run {run_id} shard {}: {}; {} observations in {} batches ({} bytes), {} action batches back ({} bytes), {} malformed",
            self.shard,
            self.ended.as_deref().unwrap_or_default(),
            b.observations.load(Ordering::SeqCst),
            b.batches.load(Ordering::SeqCst),
            b.bytes_in.load(Ordering::SeqCst),
            b.action_batches.load(Ordering::SeqCst),
            b.bytes_out.load(Ordering::SeqCst),
            b.malformed.load(Ordering::SeqCst),
        );
    }

    fn end(&mut self, why: &str, stop_agent: bool) {
        if self.ended.is_some() {
            return;
        }
        if stop_agent {
            stop(&mut self.child);
        }
        // The daemon's side reads the token's end as the agent's.
        self.token = None;
        if let Some(query) = self.pending.take() {
            let reply = ShardOpened::Refused {
                why: why.to_string(),
            };
            let reply = serde_json::to_vec(&reply).expect("serialises");
            let _ = query.reply(query.key_expr().clone(), reply).wait();
        }
        self.done.store(true, Ordering::SeqCst);
        for path in self.paths.drain(..) {
            match path.join() {
                Ok(Err(e)) => eprintln!("skyfleet-hosts agent-host: shard {}: {e}", self.shard),
                Err(_) => eprintln!(
                    "skyfleet-hosts agent-host: shard {}: a path panicked",
                    self.shard
                ),
                Ok(Ok(())) => {}
            }
        }
        self.ended = Some(why.to_string());
    }
}

/// Observation batches from the daemon's side, published here block by
/// block and announced once a batch, as the daemon does after a pass.
#[allow(clippy::too_many_arguments)]
fn obs_up(
    s: &zenoh::Session,
    key: &str,
    run_id: &str,
    shard: u32,
    sizes: ShardSizes,
    stopped: &AtomicBool,
    done: Arc<AtomicBool>,
    books: &Books,
    ready: std::sync::mpsc::Sender<Result<(), TransportError>>,
) -> Result<(), TransportError> {
    let held = done.clone();
    let ports = (|| {
        let node = transport::node(&run::daemon_node(run_id))?;
        let obs = transport::open_words(&node, &run::obs_service(run_id, shard))?;
        let event = transport::open_event(&node, &run::obs_ready_event(run_id, shard))?;
        // The agent reads what it is sent; one that stops reading holds
        // the batch (and the daemon's side, which the daemon then names
        // as its stalled agent) until it does, or the shard ends.
        let publisher = transport::obs_publisher(
            &obs,
            sizes,
            move |info: &iceoryx2::port::BackpressureInfo| {
                let stalled = info.elapsed_time > Duration::from_millis(run::STALL_TIMEOUT_MS);
                if held.load(Ordering::SeqCst) || stalled {
                    // The path fails: the shard ends, and the daemon's
                    // side names its agent lost.
                    return iceoryx2::port::BackpressureAction::DiscardDataAndFail;
                }
                std::thread::sleep(Duration::from_micros(100));
                iceoryx2::port::BackpressureAction::Retry
            },
        )?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(transport::ctx("obs-ready notifier"))?;
        // Into a channel of its own: Zenoh's receiving task never waits
        // on a held agent (it would stop reading the link, liveliness and all).
        let (tx, rx) = std::sync::mpsc::channel();
        let sub = s
            .declare_subscriber(key)
            .callback(move |sample| {
                let _ = tx.send(sample);
            })
            .wait()
            .map_err(zenoh_error("the observation subscriber"))?;
        Ok((node, obs, event, publisher, notifier, (sub, rx)))
    })();
    // The spawner reports a failure to make the ports; this thread ends.
    let Some((_node, _obs, _event, publisher, notifier, (_sub, sub))) = say_ready(ports, &ready)
    else {
        return Ok(());
    };
    let notify = |id| {
        notifier
            .notify_with_custom_event_id(EventId::new(id))
            .map(|_| ())
            .map_err(transport::ctx("notifying obs-ready"))
    };
    while !done.load(Ordering::SeqCst) {
        let Ok(sample) = sub.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let bytes = sample.payload().to_bytes();
        books
            .bytes_in
            .fetch_add(bytes.len() as u64, Ordering::SeqCst);
        let words = wire::bytes_to_words(&bytes).unwrap_or_default();
        match words.first() {
            Some(&OBS_STOP) if words.len() == 1 => {
                stopped.store(true, Ordering::SeqCst);
                notify(EVENT_STOP)?;
                return Ok(());
            }
            Some(&OBS_BATCH) if (words.len() - 1).is_multiple_of(sizes.obs_words) => {
                for block in words[1..].chunks_exact(sizes.obs_words) {
                    transport::send_words(&publisher, block)?;
                }
                books.batches.fetch_add(1, Ordering::SeqCst);
                books.observations.fetch_add(
                    ((words.len() - 1) / sizes.obs_words) as u64,
                    Ordering::SeqCst,
                );
                notify(EVENT_OBS_READY)?;
            }
            _ => {
                books.malformed.fetch_add(1, Ordering::SeqCst);
            }
        }
    }
    Ok(())
}

/// The agent's action batches, back to the daemon's side as they are.
fn actions_back(
    s: &zenoh::Session,
    key: &str,
    run_id: &str,
    shard: u32,
    done: &AtomicBool,
    books: &Books,
    ready: std::sync::mpsc::Sender<Result<(), TransportError>>,
) -> Result<(), TransportError> {
    let ports = (|| {
        let node = transport::node(&run::daemon_node(run_id))?;
        let actions = transport::open_words(&node, &run::actions_service(run_id, shard))?;
        let event = transport::open_event(&node, &run::actions_ready_event(run_id, shard))?;
        let sub = actions
            .subscriber_builder()
            .create()
            .map_err(transport::ctx("action subscriber"))?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(transport::ctx("actions-ready listener"))?;
        let publisher = s
            .declare_publisher(key.to_string())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(zenoh_error("the action publisher"))?;
        Ok((node, actions, event, sub, listener, publisher))
    })();
    // The spawner reports a failure to make the ports; this thread ends.
    let Some((_node, _actions, _event, sub, listener, publisher)) = say_ready(ports, &ready) else {
        return Ok(());
    };
    while !done.load(Ordering::SeqCst) {
        transport::wait_events(&listener, Duration::from_millis(100), |_| {})?;
        while let Some(sample) = sub.receive().map_err(transport::ctx("receiving actions"))? {
            let bytes = wire::words_to_bytes(sample.payload());
            books.action_batches.fetch_add(1, Ordering::SeqCst);
            books
                .bytes_out
                .fetch_add(bytes.len() as u64, Ordering::SeqCst);
            publisher
                .put(bytes)
                .wait()
                .map_err(zenoh_error("sending actions"))?;
        }
    }
    Ok(())
}

fn zenoh_error(what: &'static str) -> impl FnOnce(zenoh::Error) -> TransportError {
    move |source| TransportError::Ipc {
        what: what.into(),
        source,
    }
}
