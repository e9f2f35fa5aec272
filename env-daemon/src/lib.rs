//! env-daemon: advances many worlds and publishes, for every deciding
//! vehicle, its HIG over iceoryx2 shared memory to the agent of the world's
//! shard; collects their actions and moves each world on as soon as its own
//! vehicles have answered.
//!
//! Order of a run (docs/protocol.md): clean what crashed runs left, create
//! every service, publish the run's metadata, wait for one hello per shard
//! and check it, then play; at the end notify STOP on every shard.

pub mod backpressure;
pub mod checkpoint;
pub mod episodes;
mod error;
use training::Trainer;
pub mod pulse;
pub mod serial;
pub mod shard;
mod training;
pub mod window;

pub use error::DaemonError;
pub use pulse::{Activity, PulseWatch, Pulses};
use shm_schemas::run::{self, Hello, RunMeta};
use shm_schemas::transport::{self, Liveness};
use shm_schemas::{LAYOUT_HASH, ObsLayout, SCHEMA_VERSION};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use std::time::{Duration, Instant};
use world::observation::layout_for;
use world::{Config, EvalReport};

/// Everything fixed about a run before it starts.
#[derive(Clone, Debug)]
pub struct RunPlan {
    pub run_id: String,
    pub config: Config,
    pub layout: ObsLayout,
    pub shards: u32,
    /// The run's worlds: world w plays the series w, w + worlds, ...
    pub worlds: u32,
    /// The worlds this daemon steps (all of them, unless the run is spread
    /// over hosts: each host's daemon steps its range).
    pub world_range: std::ops::Range<u32>,
    pub threads: u32,
    pub episodes: u64,
    pub seed: u64,
    pub policy_name: String,
    pub action_timeout: Duration,
    pub hello_timeout: Duration,
    /// An agent sent observations that answers nothing for this long is
    /// hung: it is named and the run stops.
    pub stall_timeout: Duration,
    /// The run's secret ([`run::RUN_TOKEN_ENV`]); a hello without it is
    /// refused and counted. Empty: any hello of the run is taken.
    pub token: String,
    pub busy_poll: bool,
    /// After answers arrive, look for the next ones this long before
    /// sleeping on the actions event: an agent that answers within it (one
    /// world's Python env) is caught without the wake-up's latency.
    pub spin: Duration,
    /// What the run serves, and so what each shard publishes and when a
    /// world holds (shard/offer.rs).
    pub mode: Mode,
    /// Training: where world states are checkpointed.
    pub checkpoint: Option<checkpoint::CheckpointPlan>,
    /// Training: the checkpoint this run continues from.
    pub resume: Option<checkpoint::Resumed>,
    /// The index of the first episode played (episodes first..first + episodes).
    pub first_episode: u64,
    /// Writes each world's state (`world-W.json`) here before its
    /// observations go out, for a renderer (the Python env's `render()`).
    pub snapshot_dir: Option<std::path::PathBuf>,
    /// Records every episode's decisions into this replay file.
    pub record: Option<std::path::PathBuf>,
    /// Writes each ended episode's statistics here, a JSON line each
    /// ([`world::EpisodeLine`]): a host's part of a run spread over hosts.
    pub episode_log: Option<std::path::PathBuf>,
}

/// The daemon's three ways of serving a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// A sample a world's observation to its shard's agent, the next
    /// episode to whichever world asks (`skyfleet rollout`, an agent
    /// binary).
    Rollout,
    /// One `obs` sample per shard and pass, holding every observation of
    /// the pass back to back, and `outcomes` for every ended episode: what
    /// a batched agent (the Python `vector_env`) reads in one call.
    Batched,
    /// Windows of `batch` decisions (synchronous PPO's batch) for a
    /// learner beside the agents; episodes until the learner's last
    /// version.
    Training { batch: u64 },
}

impl Mode {
    /// The window's decisions, in a training run.
    pub fn train_batch(self) -> Option<u64> {
        match self {
            Mode::Training { batch } => Some(batch),
            Mode::Rollout | Mode::Batched => None,
        }
    }

    pub fn trains(self) -> bool {
        matches!(self, Mode::Training { .. })
    }

    pub fn batched(self) -> bool {
        self == Mode::Batched
    }

    /// Each world plays a fixed series of episodes, and ended episodes go
    /// out on `outcomes` (training and batched runs).
    pub fn keyed_series(self) -> bool {
        self != Mode::Rollout
    }
}

/// An action timeout this long or longer never fires in practice: the run
/// has none (a Python trainer may think for minutes).
pub const NO_ACTION_TIMEOUT: Duration = Duration::from_secs(24 * 3600);

impl RunPlan {
    /// Whether an unanswered observation falls back after the action timeout.
    pub fn falls_back(&self) -> bool {
        self.action_timeout < NO_ACTION_TIMEOUT
    }

    /// The default stall bound: at least [`run::STALL_TIMEOUT_MS`] and four
    /// action timeouts, so a slow agent is never taken for a hung one.
    pub fn default_stall_timeout(action_timeout: Duration) -> Duration {
        Duration::from_millis(run::STALL_TIMEOUT_MS).max(action_timeout.saturating_mul(4))
    }

    /// How long each reader may hold the daemon's sends.
    pub fn bounds(&self) -> backpressure::Bounds {
        backpressure::Bounds {
            agent_drops: self.falls_back(),
            agent: self.stall_timeout,
        }
    }

    /// Training: the first window (policy version) this run plays.
    pub fn first_window(&self) -> u64 {
        self.resume.as_ref().map_or(0, |r| r.version)
    }

    pub fn meta(&self) -> RunMeta {
        RunMeta {
            run_id: self.run_id.clone(),
            schema_version: SCHEMA_VERSION,
            layout_hash: LAYOUT_HASH,
            obs_words: self.layout.words(),
            cap_vehicles: self.layout.capacity.vehicles,
            cap_depots: self.layout.capacity.depots,
            cap_payloads: self.layout.capacity.payloads,
            shards: self.shards,
            worlds: self.worlds,
            n_vehicles: self.config.n_vehicles(),
            n_depots: self.config.world.depots,
            seed: self.seed,
            episodes: self.episodes,
            config_toml: self.config.to_toml(),
            trains: self.mode.trains(),
            batched: self.mode.batched(),
            first_episode: self.first_episode,
        }
    }
}

/// State the daemon's threads share.
#[derive(Default)]
pub struct SharedRun {
    /// The episodes in play, and the report of those ended.
    episodes: Mutex<episodes::Episodes>,
    pub episodes_done: AtomicU64,
    pub services_ready: AtomicUsize,
    pub go: AtomicBool,
    /// Shared with the publishers' backpressure handlers: a stopping run
    /// fails a send that waits for a reader.
    abort: Arc<AtomicBool>,
    /// Each shard's agent's pid, from its hello.
    pub agent_pids: Mutex<Vec<u32>>,
    reason: Mutex<Option<DaemonError>>,
    /// When the handshake ended and play began.
    started: Mutex<Option<Instant>>,
    /// Training: the open window (= policy version), [`NO_WINDOW`] before the first.
    pub window: AtomicU64,
    /// Training: observations published for acting in the open window.
    pub window_published: AtomicU64,
    /// Training: threads whose worlds all wait at the open window's boundary.
    pub threads_closed: AtomicUsize,
    pub window_boundary: AtomicU64,
    pub window_episodes: AtomicU64,
    pub window_fallbacks: AtomicU64,
    /// Training: the learner's last version came; threads end.
    pub finish: AtomicBool,
    /// The daemon's threads, and how many have played all their worlds.
    pub threads: AtomicUsize,
    pub threads_done: AtomicUsize,
    /// Shards told STOP: their agents may exit, which is then no death.
    stopped: Mutex<Vec<u32>>,
    /// When each thread last showed life (shared with its publishers'
    /// handlers, which wait inside its sends).
    pub pulses: Arc<Pulses>,
}

/// No training window has opened yet.
pub const NO_WINDOW: u64 = u64::MAX;

/// A daemon thread silent this long is stuck: it beats once a world in
/// every pass of its loop (which waits 20 ms at most for actions), and
/// its waits inside sends and its file writes beat as they go.
pub const THREAD_STUCK: Duration = Duration::from_millis(run::DAEMON_SILENCE_MS);
/// What a thread found stuck once gets to end after the stop, before the
/// daemon exits without it.
pub const STUCK_AGAIN: Duration = Duration::from_millis(500);

impl SharedRun {
    pub fn new(threads: usize) -> SharedRun {
        SharedRun {
            window: AtomicU64::new(NO_WINDOW),
            pulses: Arc::new(Pulses::new(threads)),
            ..SharedRun::default()
        }
    }

    /// Stops the run; the first reason given is the one reported.
    pub fn abort(&self, why: DaemonError) {
        let mut r = self.reason.lock().expect("no thread panics holding it");
        if r.is_none() {
            *r = Some(why);
        }
        self.abort.store(true, Ordering::SeqCst);
    }
    pub fn aborted(&self) -> bool {
        self.abort.load(Ordering::SeqCst)
    }
    pub fn abort_flag(&self) -> Arc<AtomicBool> {
        self.abort.clone()
    }
    pub fn shard_stopped(&self, shard: u32) {
        self.stopped
            .lock()
            .expect("no thread panics holding it")
            .push(shard);
    }
    fn is_stopped(&self, shard: usize) -> bool {
        let stopped = self.stopped.lock().expect("no thread panics holding it");
        stopped.contains(&(shard as u32))
    }
    /// The pid the agent of `shard` gave in its hello (0 before it).
    pub fn agent_pid(&self, shard: u32) -> u32 {
        let pids = self.agent_pids.lock().expect("no thread panics holding it");
        pids.get(shard as usize).copied().unwrap_or(0)
    }
    pub fn episodes(&self) -> std::sync::MutexGuard<'_, episodes::Episodes> {
        self.episodes.lock().expect("no thread panics holding it")
    }
    pub fn take_reason(&self) -> Option<DaemonError> {
        self.reason
            .lock()
            .expect("no thread panics holding it")
            .take()
    }
}

/// The daemon's answer, printed as one `result {json}` line.
pub type RunResult = shm_schemas::result::RunResult<EvalReport>;
pub use shm_schemas::result::{Refusal, Rejections};

impl RunPlan {
    pub fn new(
        config: Config,
        run_id: &str,
        shards: u32,
        worlds: u32,
    ) -> Result<RunPlan, DaemonError> {
        if !run::valid_run_id(run_id) {
            return Err(DaemonError::RunId(run_id.to_string()));
        }
        if shards == 0 || shards > run::MAX_SHARDS {
            return Err(DaemonError::OutOfRange {
                flag: "workers",
                value: shards.into(),
                allowed: format!("1..={}", run::MAX_SHARDS),
            });
        }
        if worlds < shards || worlds > run::MAX_WORLDS {
            return Err(DaemonError::OutOfRange {
                flag: "envs",
                value: worlds.into(),
                allowed: format!(
                    "{shards}..={} (at least one world per worker)",
                    run::MAX_WORLDS
                ),
            });
        }
        Ok(RunPlan {
            run_id: run_id.to_string(),
            layout: layout_for(&config),
            config,
            shards,
            worlds,
            world_range: 0..worlds,
            threads: 1,
            episodes: 1,
            seed: 0,
            policy_name: "agent".into(),
            action_timeout: Duration::from_millis(run::ACTION_TIMEOUT_MS),
            hello_timeout: Duration::from_millis(run::HELLO_TIMEOUT_MS),
            stall_timeout: RunPlan::default_stall_timeout(Duration::from_millis(
                run::ACTION_TIMEOUT_MS,
            )),
            token: String::new(),
            busy_poll: false,
            spin: Duration::ZERO,
            mode: Mode::Rollout,
            checkpoint: None,
            resume: None,
            first_episode: 0,
            snapshot_dir: None,
            record: None,
            episode_log: None,
        })
    }
}

impl RunPlan {
    /// Steps only the worlds `first..end` of the run's (a host's share of a
    /// run spread over hosts), at least one a shard.
    pub fn with_world_range(mut self, first: u32, end: u32) -> Result<RunPlan, DaemonError> {
        if first >= end || end > self.worlds || end - first < self.shards {
            return Err(DaemonError::WorldRange {
                first,
                end,
                worlds: self.worlds,
                shards: self.shards,
            });
        }
        self.world_range = first..end;
        Ok(self)
    }
}

/// Runs the whole plan; `progress(done)` is called as episodes finish.
pub fn run(plan: &RunPlan, mut progress: impl FnMut(u64)) -> Result<RunResult, DaemonError> {
    let node = transport::node(&format!("{}-main", run::daemon_node(&plan.run_id)))?;
    let cleaned = transport::cleanup_dead_nodes(&node);
    if cleaned > 0 {
        eprintln!("env-daemon: removed what {cleaned} dead node(s) left in shared memory");
    }
    let threads = plan.threads.clamp(1, plan.shards);
    let shared = SharedRun::new(threads as usize);
    *shared.episodes() = episodes::Episodes::new(plan.first_episode);
    if let Some(path) = &plan.episode_log {
        let file = std::fs::File::create(path).map_err(|source| DaemonError::EpisodeLog {
            path: path.clone(),
            source,
        })?;
        shared.episodes().log_to(file);
    }
    shared.threads.store(threads as usize, Ordering::SeqCst);
    let outcome = std::thread::scope(|scope| -> Result<Vec<shard::ThreadResult>, DaemonError> {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let shards: Vec<u32> = (0..plan.shards).filter(|s| s % threads == t).collect();
                let shared = &shared;
                // A failure is reported through `shared` at once, so the others stop.
                scope.spawn(move || {
                    let _done = pulse::DoneOnDrop(&shared.pulses, t as usize);
                    shard::run_thread(plan, shared, t as usize, shards).map_err(|e| shared.abort(e))
                })
            })
            .collect();
        let mut hellos = Rejections::default();
        let conducted = conduct(
            plan,
            &node,
            &shared,
            threads as usize,
            &mut hellos,
            &mut progress,
        );
        // The threads end on the stop; one that does not while it shows no
        // life never will (a write that hangs), and the scope would wait
        // for it for ever: the daemon says why and exits, and the next run
        // removes what it leaves. One already found stuck gets no more time.
        let patience = match &conducted {
            Err(DaemonError::ThreadStuck { .. }) => STUCK_AGAIN,
            _ => THREAD_STUCK,
        };
        if let Err(e) = conducted {
            shared.abort(e);
        }
        let mut watch = PulseWatch::new(&shared.pulses);
        while handles.iter().any(|h| !h.is_finished()) {
            if watch.stuck(&shared.pulses, patience).is_some() {
                let why = shared.take_reason().unwrap_or(DaemonError::ThreadsHung);
                eprintln!("env-daemon: {why}");
                std::process::exit(1);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let mut results = vec![shard::ThreadResult {
            rejections: hellos,
            ..Default::default()
        }];
        for h in handles {
            match h.join() {
                Ok(Ok(r)) => results.push(r),
                Ok(Err(())) => {}
                Err(_) => shared.abort(DaemonError::ThreadPanicked),
            }
        }
        match shared.take_reason() {
            Some(why) => Err(why),
            None => Ok(results),
        }
    });
    // A dead agent's ports and node stay in shared memory until someone
    // removes them: the daemon does, whatever ended the run.
    let cleaned = transport::cleanup_dead_nodes(&node);
    if cleaned > 0 {
        eprintln!("env-daemon: removed what {cleaned} dead node(s) left in shared memory");
    }
    let outcome = outcome?;
    // Decisions per second of play, the handshake left out.
    let started = shared
        .started
        .lock()
        .expect("no thread panics holding it")
        .unwrap_or_else(Instant::now);
    let seconds = started.elapsed().as_secs_f64();
    let mut rejected = Rejections::default();
    let round_trips = outcome.iter().map(|r| r.round_trips).sum();
    let published = outcome.iter().map(|r| r.published).sum();
    let unbalanced_episodes = outcome.iter().map(|r| r.unbalanced).sum();
    let mut replay = plan
        .record
        .as_ref()
        .map(|_| world::replay::Replay::new(&plan.config, plan.seed, &plan.policy_name));
    for r in outcome {
        rejected.add(&r.rejections);
        if let Some(replay) = &mut replay {
            replay.episodes.extend(r.records);
        }
    }
    if let (Some(path), Some(replay)) = (&plan.record, &mut replay) {
        replay.episodes.sort_by_key(|e| e.episode);
        replay.write(path).map_err(DaemonError::Replay)?;
    }
    // Metrics over episodes in index order: the same sums, whoever played them.
    let mut episodes = std::mem::take(&mut *shared.episodes());
    if let Some(path) = &plan.episode_log {
        episodes
            .finish_log()
            .map_err(|source| DaemonError::EpisodeLog {
                path: path.clone(),
                source,
            })?;
    }
    Ok(RunResult {
        report: episodes
            .into_report()
            .finish(&plan.policy_name, plan.seed, seconds),
        rejected,
        shards: plan.shards,
        worlds: plan.worlds,
        threads,
        round_trips,
        published,
        unbalanced_episodes,
        seconds,
    })
}

/// The main thread: metadata, handshake, then liveness of every agent until
/// the threads are done.
fn conduct(
    plan: &RunPlan,
    node: &iceoryx2::node::Node<transport::Ipc>,
    shared: &SharedRun,
    threads: usize,
    hellos_refused: &mut Rejections,
    progress: &mut impl FnMut(u64),
) -> Result<(), DaemonError> {
    let agents = plan.shards as usize;
    let meta_service = transport::create_meta(node, &plan.run_id, agents)?;
    let hello_service = transport::create_hello(node, &plan.run_id, agents)?;
    // The one reader's slot is taken at once, before anyone can open the service.
    let hellos = hello_service
        .subscriber_builder()
        .create()
        .map_err(transport::ctx("creating the hello subscriber"))?;
    let meta_pub = meta_service
        .publisher_builder()
        .initial_max_slice_len(64 * 1024)
        .allocation_strategy(iceoryx2::prelude::AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(transport::ctx("creating the metadata publisher"))?;
    let window_service = match plan.mode {
        Mode::Training { .. } => Some(transport::create_stream(
            node,
            &run::window_service(&plan.run_id),
            4,
        )?),
        Mode::Rollout | Mode::Batched => None,
    };
    // The hello timeout counts from here, the services' creation included.
    let t0 = Instant::now();
    let mut c = Conductor {
        plan,
        node,
        shared,
        threads,
        heartbeat: transport::HeartbeatWriter::create(node, &plan.run_id, agents)?,
        pulses: PulseWatch::new(&shared.pulses),
    };
    while shared
        .services_ready
        .load(std::sync::atomic::Ordering::SeqCst)
        < threads
    {
        if shared.aborted() {
            return Ok(());
        }
        c.tick()?;
        c.wait("while creating services")?;
    }
    let meta = plan.meta();
    transport::send_bytes(
        &meta_pub,
        serde_json::to_string(&meta)
            .expect("meta serialises")
            .as_bytes(),
    )?;
    let mut greeter = Greeter {
        token: &plan.token,
        meta: &meta,
        pids: vec![0; agents],
        refused: hellos_refused,
    };
    c.handshake(&mut greeter, &hellos, &meta_pub, t0)?;
    c.watch_play(&mut greeter, &hellos, window_service.as_ref(), progress)
}

/// The daemon's main thread while its threads play: the handshake, then
/// the progress, the training windows and the watch over every process.
struct Conductor<'a> {
    plan: &'a RunPlan,
    node: &'a iceoryx2::node::Node<transport::Ipc>,
    shared: &'a SharedRun,
    threads: usize,
    heartbeat: transport::HeartbeatWriter,
    pulses: PulseWatch,
}

impl Conductor<'_> {
    /// A beat, and a playing thread that stopped beating named.
    fn tick(&mut self) -> Result<(), DaemonError> {
        self.stuck()?;
        Ok(self.heartbeat.beat()?)
    }

    fn stuck(&mut self) -> Result<(), DaemonError> {
        match self.pulses.stuck(&self.shared.pulses, THREAD_STUCK) {
            Some((thread, doing, silent)) => {
                let threads = self.threads as u32;
                let shards = (0..self.plan.shards).filter(|s| s % threads == thread as u32);
                Err(DaemonError::ThreadStuck {
                    thread,
                    shards: shards.map(|s| s.to_string()).collect::<Vec<_>>().join(", "),
                    doing,
                    silent,
                })
            }
            None => Ok(()),
        }
    }

    fn wait(&self, what: &'static str) -> Result<(), DaemonError> {
        transport::pause(self.node, Duration::from_millis(5))
            .map_err(|_| DaemonError::InterruptedWhile(what))
    }

    /// One hello per shard, each checked against the metadata; then the go.
    fn handshake(
        &mut self,
        greeter: &mut Greeter<'_>,
        hellos: &transport::BytesSubscriber,
        meta_pub: &transport::BytesPublisher,
        t0: Instant,
    ) -> Result<(), DaemonError> {
        let (plan, shared) = (self.plan, self.shared);
        while greeter.pids.contains(&0) {
            if t0.elapsed() > plan.hello_timeout {
                let missing: Vec<usize> = (0..plan.shards as usize)
                    .filter(|&s| greeter.pids[s] == 0)
                    .collect();
                return Err(DaemonError::NoHello {
                    missing,
                    waited: plan.hello_timeout,
                });
            }
            // New subscribers get the metadata from history once we update.
            let _ =
                iceoryx2::port::update_connections::UpdateConnections::update_connections(meta_pub);
            greeter.read(hellos)?;
            self.tick()?;
            self.wait("during the handshake")?;
        }
        *shared
            .agent_pids
            .lock()
            .expect("no thread panics holding it") = greeter.pids.clone();
        *shared.started.lock().expect("no thread panics holding it") = Some(Instant::now());
        shared.go.store(true, std::sync::atomic::Ordering::SeqCst);
        Ok(())
    }

    /// Play: report progress, run the training windows, and notice a dead
    /// agent (or learner) within a second.
    fn watch_play(
        &mut self,
        greeter: &mut Greeter<'_>,
        hellos: &transport::BytesSubscriber,
        window_service: Option<&transport::WordsService>,
        progress: &mut impl FnMut(u64),
    ) -> Result<(), DaemonError> {
        let (plan, shared) = (self.plan, self.shared);
        let agents = plan.shards as usize;
        let mut trainer = plan.mode.trains().then(Trainer::new);
        let readers = backpressure::Readers::new(&plan.run_id, shared.abort_flag(), plan.bounds());
        let window_pub = match window_service {
            Some(w) => Some(transport::stream_publisher(
                w,
                shm_schemas::training::WINDOW_END_WORDS,
                readers.on_full("the window stream".into(), false),
            )?),
            None => None,
        };
        let mut watched: Vec<String> = (0..plan.shards)
            .map(|s| run::agent_node(&plan.run_id, s))
            .collect();
        let mut last_check = Instant::now();
        // A process counts as lost after two looks in a row (200 ms apart) without it.
        let mut unseen = vec![0u32; agents + 1];
        let mut reported = 0;
        loop {
            let done = shared
                .episodes_done
                .load(std::sync::atomic::Ordering::SeqCst);
            if done != reported {
                reported = done;
                progress(done);
            }
            if shared.aborted() || done >= plan.episodes || shared.finish.load(Ordering::SeqCst) {
                return Ok(());
            }
            // A hello now is for a shard that has its agent: refused, counted.
            greeter.read(hellos)?;
            self.heartbeat.beat()?;
            if let (Some(t), Some(w)) = (&mut trainer, &window_pub) {
                let was_connecting = t.is_connecting();
                if let Err(e) = t.advance(plan, self.node, shared, self.threads, w) {
                    let services: Vec<_> = window_service.into_iter().collect();
                    return Err(readers.stalled(&services).map_or(e, DaemonError::Stalled));
                }
                if was_connecting && !t.is_connecting() {
                    watched.push(run::learner_node(&plan.run_id));
                }
            }
            if last_check.elapsed() >= Duration::from_millis(run::DAEMON_LOOK_MS) {
                last_check = Instant::now();
                self.stuck()?;
                self.lost(&watched, &mut unseen)?;
            }
            self.wait("while playing")?;
        }
    }

    /// A watched process (the agents, then the learner) missing from two
    /// looks in a row, named.
    fn lost(&self, watched: &[String], unseen: &mut [u32]) -> Result<(), DaemonError> {
        let agents = self.plan.shards as usize;
        for (s, state) in transport::liveness(watched).into_iter().enumerate() {
            unseen[s] = if state == Liveness::Alive || (s < agents && self.shared.is_stopped(s)) {
                0
            } else {
                unseen[s] + 1
            };
            if unseen[s] >= 2 {
                let what = if state == Liveness::Dead {
                    "died"
                } else {
                    "is gone"
                };
                if s == agents {
                    return Err(DaemonError::Learner(format!("{what}; stopping the run")));
                }
                return Err(DaemonError::AgentGone { shard: s, what });
            }
        }
        Ok(())
    }
}

/// Reads hellos: each must be JSON, carry the run's token and greet a shard
/// of this run that has no agent yet; any other is refused and counted
/// (the run waits for the real one). A hello with the token but another
/// schema is the launched agent itself: the run cannot be played.
struct Greeter<'a> {
    token: &'a str,
    meta: &'a RunMeta,
    /// Each shard's agent's pid; 0 while it has not greeted.
    pids: Vec<u32>,
    refused: &'a mut Rejections,
}

impl Greeter<'_> {
    fn read(&mut self, hellos: &transport::BytesSubscriber) -> Result<(), DaemonError> {
        while let Some(sample) = hellos
            .receive()
            .map_err(transport::ctx("receiving hellos"))?
        {
            self.take(sample.payload())?;
        }
        Ok(())
    }

    /// One hello's bytes: taken, refused and counted, or (a launched agent
    /// of another schema) the end of the run.
    fn take(&mut self, bytes: &[u8]) -> Result<(), DaemonError> {
        use shm_schemas::result::Refusal::BadHello;
        let hello: Hello = match serde_json::from_slice(bytes) {
            Ok(h) => h,
            Err(e) => {
                self.refused
                    .refuse(BadHello, format!("a hello that is not valid JSON: {e}"));
                return Ok(());
            }
        };
        let who = format!("hello for shard {} from pid {}", hello.shard, hello.pid);
        if hello.token != self.token {
            self.refused
                .refuse(BadHello, format!("{who}: without the run's token"));
            return Ok(());
        }
        if let Some(why) = hello.mismatch(self.meta) {
            // Another run or no such shard: a stray. Our own agent of
            // another schema: the run cannot be played.
            if hello.run_id != self.meta.run_id || hello.shard >= self.meta.shards {
                self.refused.refuse(BadHello, format!("{who}: {why}"));
                return Ok(());
            }
            return Err(DaemonError::Refused(why));
        }
        let pid = &mut self.pids[hello.shard as usize];
        if *pid != 0 {
            self.refused.refuse(
                BadHello,
                format!("{who}: the shard has its agent (pid {pid})"),
            );
            return Ok(());
        }
        *pid = hello.pid.max(1);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn plan() -> RunPlan {
        let mut plan = RunPlan::new(Config::preset("table1-row2").unwrap(), "r", 3, 3).unwrap();
        plan.token = "0123456789abcdef".into();
        plan
    }

    fn hello(run: &str, shard: u32, schema: u32, token: &str) -> Vec<u8> {
        let mut h = Hello::new(run, shard, "fuzz");
        h.schema_version = schema;
        h.token = token.into();
        serde_json::to_vec(&h).unwrap()
    }

    #[test]
    fn a_world_range_is_a_share_of_the_runs_worlds_one_a_shard_at_least() {
        let run = |shards| RunPlan::new(Config::preset("table1-row2").unwrap(), "r", shards, 16);
        let p = run(2).unwrap().with_world_range(8, 16).unwrap();
        assert_eq!((p.world_range.clone(), p.worlds), (8..16, 16));
        for (first, end, shards) in [(8, 8, 1), (9, 8, 1), (0, 17, 1), (15, 16, 2)] {
            let err = run(shards)
                .unwrap()
                .with_world_range(first, end)
                .unwrap_err();
            assert!(
                err.to_string()
                    .starts_with(&format!("--world-range = {first}..{end} is out of range")),
                "{err}"
            );
        }
    }

    #[test]
    fn only_a_launched_agent_greets_and_each_shard_once() {
        let plan = plan();
        let meta = plan.meta();
        let mut refused = Rejections::default();
        let mut g = Greeter {
            token: &plan.token,
            meta: &meta,
            pids: vec![0; 3],
            refused: &mut refused,
        };
        g.take(&hello("r", 1, SCHEMA_VERSION, "0123456789abcdef"))
            .unwrap();
        assert_ne!(g.pids[1], 0);
        for forged in [
            b"{".to_vec(),
            hello("r", 2, SCHEMA_VERSION, ""),
            hello("r", 1, SCHEMA_VERSION, "0123456789abcdef"),
            hello("r", 3, SCHEMA_VERSION, "0123456789abcdef"),
            hello("q", 2, SCHEMA_VERSION, "0123456789abcdef"),
        ] {
            g.take(&forged).unwrap();
        }
        assert_eq!((g.pids[0], g.pids[2]), (0, 0));
        let e = g.take(&hello("r", 2, 99, "0123456789abcdef")).unwrap_err();
        assert!(
            matches!(&e, DaemonError::Refused(why) if why.contains("schema version mismatch")),
            "{e}"
        );
        assert_eq!(refused.bad_hello, 5);
    }

    proptest! {
        // A hello is bytes any local process can send: it is taken, or
        // refused and counted; only the token's holder of another schema
        // ends the run.
        #[test]
        fn any_hello_is_taken_refused_or_of_the_launched_agent(
            garbage in proptest::collection::vec(any::<u8>(), 0..300),
            shard in 0u32..5,
            schema in prop_oneof![Just(SCHEMA_VERSION), any::<u32>()],
            token in prop_oneof![Just("0123456789abcdef".to_string()), "[0-9a-f]{0,17}"],
            run in prop_oneof![Just("r".to_string()), "[a-z]{1,3}"],
        ) {
            let plan = plan();
            let meta = plan.meta();
            let mut refused = Rejections::default();
            let mut g = Greeter { token: &plan.token, meta: &meta, pids: vec![0; 3], refused: &mut refused };
            prop_assert!(g.take(&garbage).is_ok());
            let outcome = g.take(&hello(&run, shard, schema, &token));
            let launched = token == plan.token && run == "r" && shard < 3;
            prop_assert_eq!(outcome.is_err(), launched && schema != SCHEMA_VERSION);
            let greeted = g.pids.iter().filter(|&&p| p != 0).count() as u64;
            prop_assert_eq!(greeted, (launched && schema == SCHEMA_VERSION) as u64);
            // Each of the two hellos is counted once: refused, greeted or fatal.
            prop_assert_eq!(refused.bad_hello + greeted + outcome.is_err() as u64, 2);
        }
    }
}
