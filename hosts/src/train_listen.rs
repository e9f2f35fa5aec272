//! The learner's host of a training run spread over rollout hosts
//! (`skyfleet train --listen`): it gives each actor host that asks a range
//! of the run's worlds, and mirrors the run here in iceoryx2 as one daemon
//! would make it (the metadata, the heartbeat, a shard a host with its
//! `obs`, `actions`, `boundary` and `outcomes`, the `window` stream), so the
//! learner joins it unchanged. Each host's frames are published into its
//! shard in the order they came; a window ends here once every host's end
//! of it has come (their counts summed); each version's weights go to every
//! host. A lost host stops the run (named, with its worlds): `skyfleet train
//! --resume --listen` goes on from the last checkpoint, whose world states
//! the hosts carried here.

use crate::error::TrainListenError;
use crate::link::{self, Liveliness, Side, declaring};
use crate::secret::Secret;
use crate::wire::{self, TrainShare, TrainSpec, WorkReply, WorkRequest, frame};
use serde::Serialize;
use shm_schemas::run::{self, RunMeta};
use shm_schemas::training::{
    WINDOW_END_WORDS, WindowEnd, checkpoint_folder, checkpoint_world_file, decode_weights_header,
};
use shm_schemas::transport::{self, Liveness, ShardSizes};
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// How long each host that was given its worlds has to say it is ready.
const READY_TIMEOUT_S: u64 = 60;

#[derive(clap::Args, Debug)]
pub struct TrainListenArgs {
    /// The Zenoh endpoint rollout hosts connect to, e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    pub listen: String,
    /// The run's iceoryx2 name on this host (the learner's `--run-id`).
    #[arg(long)]
    pub run_id: String,
    #[command(flatten)]
    pub world: world::cli::WorldChoice,
    /// The network the hosts' agents run.
    #[arg(long)]
    pub policy: String,
    /// The run's worlds, shared among the hosts.
    #[arg(long)]
    pub envs: u32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub train_batch: u64,
    /// Where the hosts' world states are written (the run's checkpoints).
    #[arg(long)]
    pub checkpoint_dir: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub checkpoint_every: u64,
    /// Resume from this checkpoint: each host gets its worlds' states.
    #[arg(long, requires = "checkpoint_dir")]
    pub resume_version: Option<u64>,
    #[arg(long, default_value_t = run::STALL_TIMEOUT_MS)]
    pub stall_timeout_ms: u64,
    /// The run's secret; made here (0600) if it does not exist.
    #[arg(long, default_value = "skyfleet-run.secret")]
    pub secret_file: PathBuf,
    /// Stop if the hosts have not taken every world within this long.
    #[arg(long, default_value_t = 120)]
    pub join_timeout_s: u64,
    /// Write what the hosts did (JSON) here at the end, failed or not.
    #[arg(long)]
    pub books: Option<PathBuf>,
}

/// One rollout host's share, as the books report it.
#[derive(Debug, Default, Serialize)]
pub struct HostBook {
    pub first_world: u32,
    pub end_world: u32,
    pub workers: u32,
    pub decisions: u64,
    pub bytes: u64,
    /// joined | ready | done | lost: ... | failed: ...
    pub state: String,
}

/// What the hosts did, written to `--books`.
#[derive(Debug, Default, Serialize)]
pub struct Books {
    pub hosts: std::collections::BTreeMap<String, HostBook>,
    /// Requests refused: a bad name, too few worlds left, every world hosted.
    pub refused_requests: u64,
    /// Sessions refused in the handshake: hosts without the run's secret.
    pub refused_sessions: u64,
    pub bytes_received: u64,
    pub bytes_per_decision: f64,
    pub windows: u64,
    /// Why the run stopped early, if it did (the launcher's error).
    pub stopped: Option<String>,
    /// The window in play when the run stopped early (a host lost): its
    /// decisions and those since the last checkpoint are played again by
    /// `--resume` (result.json's `decisions_redone`).
    pub stopped_in_window: Option<u64>,
}

/// A host of the run, from its answer on.
struct Host {
    name: String,
    first: u32,
    end: u32,
    token: Liveliness,
    beats: link::Heard,
    _up: zenoh::pubsub::Subscriber<()>,
    ready: bool,
    done: bool,
    /// Its end of the open window.
    window: Option<WindowEnd>,
}

/// One mirrored shard's publishers (a host's streams here).
struct ShardOut {
    obs: transport::WordsPublisher,
    actions: transport::WordsPublisher,
    boundary: transport::WordsPublisher,
    outcomes: transport::WordsPublisher,
}

pub fn run(args: &TrainListenArgs) -> Result<(), TrainListenError> {
    let secret =
        Secret::load_or_make(&args.secret_file, true).map_err(crate::error::LinkError::from)?;
    link::count_refused_sessions();
    let link = link::open(Side::Listen(&args.listen), &secret)?;
    let mut books = Books::default();
    let result = serve(args, &link.session, &secret, &mut books);
    books.refused_sessions = link::refused_sessions();
    books.stopped = result.as_ref().err().map(|e| e.to_string());
    if let Some(path) = &args.books {
        let text = serde_json::to_string_pretty(&books).expect("books serialise");
        std::fs::write(path, text).map_err(|source| TrainListenError::Io {
            what: "writing",
            path: path.clone(),
            source,
        })?;
    }
    if let Err(e) = result {
        // Said and gone at once: closing a session whose link was cut
        // while busy waits for its socket's linger (10 s); an exit does not.
        eprintln!("skyfleet-hosts train-listen: {e}");
        std::process::exit(2);
    }
    Ok(())
}

fn serve(
    args: &TrainListenArgs,
    s: &zenoh::Session,
    secret: &Secret,
    books: &mut Books,
) -> Result<(), TrainListenError> {
    let config = args.world.load()?;
    let layout = world::observation::layout_for(&config);
    if args.envs == 0 || args.envs > run::MAX_WORLDS {
        return Err(TrainListenError::OutOfRange {
            flag: "envs",
            value: args.envs.to_string(),
            allowed: format!("1..={}", run::MAX_WORLDS),
        });
    }
    let spec = TrainSpec {
        schema_version: shm_schemas::SCHEMA_VERSION,
        layout_hash: shm_schemas::LAYOUT_HASH,
        world_toml: config.to_toml(),
        policy: args.policy.clone(),
        seed: args.seed,
        batch: args.train_batch,
        worlds: args.envs,
        checkpoint_every: args.checkpoint_every,
        stall_timeout_ms: args.stall_timeout_ms,
        obs_words: layout.words() as u64,
    };
    let _token = s
        .liveliness()
        .declare_token(wire::listener_token(&secret.run))
        .wait()
        .map_err(declaring("the listener's liveliness token"))?;
    let weights_out = s
        .declare_publisher(wire::train_weights_key(&secret.run))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(declaring("the weights publisher"))?;
    eprintln!(
        "skyfleet-hosts: training run {} listens on {}; on each rollout host, with a copy of {}: \
         skyfleet actor --connect <this host's endpoint> --secret-file <the copy> --envs N",
        secret.run,
        args.listen,
        args.secret_file.display()
    );
    let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
    let _beating = link::Beating::start(s, wire::train_beat_key(&secret.run))?;

    let work = s
        .declare_queryable(wire::work_key(&secret.run))
        .wait()
        .map_err(declaring("the work queryable"))?;
    let (mut hosts, rx) = join(args, s, secret, &work, &spec, books)?;
    let mirror = Mirror::create(args, &config, &layout, &hosts)?;
    // The launcher starts the learner now.
    println!("ready");
    let _ = std::io::stdout().flush();
    relay(args, &weights_out, &work, mirror, &mut hosts, &rx, books)
}

/// A host that asks once the run has begun: refused, and counted.
fn refuse_late(work: &Work, books: &mut Books) {
    while let Ok(Some(q)) = work.try_recv() {
        books.refused_requests += 1;
        let why = format!(
            "every world of the run is hosted ({} hosts), and the run has begun",
            books.hosts.len()
        );
        let json = serde_json::to_vec(&WorkReply::Refused { why }).expect("a reply serialises");
        let _ = q.reply(q.key_expr().clone(), json).wait();
    }
}

/// Every message of every host, tagged with its host, in arrival order.
type Inbox = mpsc::Receiver<(usize, Vec<u8>)>;

/// The `work` queryable: hosts ask it for their share.
type Work = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

/// Hosts take ranges of worlds in the order they ask, until every world is
/// taken and every host is ready.
fn join(
    args: &TrainListenArgs,
    s: &zenoh::Session,
    secret: &Secret,
    work: &Work,
    spec: &TrainSpec,
    books: &mut Books,
) -> Result<(Vec<Host>, Inbox), TrainListenError> {
    let (tx, rx) = mpsc::channel::<(usize, Vec<u8>)>();
    let mut hosts: Vec<Host> = Vec::new();
    let t0 = Instant::now();
    let mut all_taken_at: Option<Instant> = None;
    loop {
        check_interrupted()?;
        let taken = hosts.last().map_or(0, |h| h.end);
        if let Ok(Some(q)) = work.recv_timeout(Duration::from_millis(10)) {
            let bytes = q
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            let reply = match serde_json::from_slice::<WorkRequest>(&bytes) {
                Ok(req) => match share_for(&req, taken, spec, &hosts) {
                    Ok((first, end)) => {
                        let resume = match args.resume_version {
                            Some(v) => Some((v, states(args, v, first..end)?)),
                            None => None,
                        };
                        let h = hosts.len();
                        let tx = tx.clone();
                        let up = s
                            .declare_subscriber(wire::train_up_key(&secret.run, &req.host))
                            .callback(move |sample| {
                                let _ = tx.send((h, sample.payload().to_bytes().into_owned()));
                            })
                            .wait()
                            .map_err(declaring("a host's up stream"))?;
                        let token =
                            Liveliness::watch(s, &wire::actor_token(&secret.run, &req.host))?;
                        let beats = link::Heard::listen(
                            s,
                            &wire::train_host_beat_key(&secret.run, &req.host),
                        )?;
                        books.hosts.insert(
                            req.host.clone(),
                            HostBook {
                                first_world: first,
                                end_world: end,
                                workers: req.workers.unwrap_or(1),
                                state: "joined".into(),
                                ..HostBook::default()
                            },
                        );
                        eprintln!(
                            "skyfleet-hosts: rollout host {} plays worlds {first}..{end}",
                            req.host
                        );
                        hosts.push(Host {
                            name: req.host.clone(),
                            first,
                            end,
                            token,
                            beats,
                            _up: up,
                            ready: false,
                            done: false,
                            window: None,
                        });
                        WorkReply::Train {
                            share: Box::new(TrainShare {
                                spec: spec.clone(),
                                first,
                                end,
                                resume,
                            }),
                        }
                    }
                    Err(why) => {
                        books.refused_requests += 1;
                        WorkReply::Refused { why }
                    }
                },
                Err(e) => {
                    books.refused_requests += 1;
                    WorkReply::Refused {
                        why: format!("a request that does not parse: {e}"),
                    }
                }
            };
            let json = serde_json::to_vec(&reply).expect("a reply serialises");
            let _ = q.reply(q.key_expr().clone(), json).wait();
        }
        while let Ok((h, bytes)) = rx.try_recv() {
            let words = wire::bytes_to_words(&bytes).ok_or_else(|| TrainListenError::Garbled {
                host: hosts[h].name.clone(),
                why: "a message that is no whole number of words".into(),
            })?;
            for (tag, body) in frame::parse(&words).map_err(|why| TrainListenError::Garbled {
                host: hosts[h].name.clone(),
                why,
            })? {
                match tag {
                    frame::READY => {
                        hosts[h].ready = true;
                        book(books, &hosts[h]).state = "ready".into();
                    }
                    frame::FAILED => return Err(failed(books, &hosts[h], body)),
                    _ => {
                        return Err(TrainListenError::Garbled {
                            host: hosts[h].name.clone(),
                            why: format!("a frame of kind {tag} before the run started"),
                        });
                    }
                }
            }
        }
        for h in &mut hosts {
            if h.token.gone() || h.beats.lost() {
                return Err(lost(books, h, None));
            }
        }
        let all_taken = hosts.last().is_some_and(|h| h.end == args.envs);
        if all_taken && all_taken_at.is_none() {
            all_taken_at = Some(Instant::now());
        }
        if all_taken && hosts.iter().all(|h| h.ready) {
            break;
        }
        if !all_taken && t0.elapsed() > Duration::from_secs(args.join_timeout_s) {
            return Err(TrainListenError::NotHosted {
                taken,
                worlds: args.envs,
                secs: args.join_timeout_s,
            });
        }
        if let Some(at) = all_taken_at
            && at.elapsed() > Duration::from_secs(READY_TIMEOUT_S)
            && let Some(h) = hosts.iter().find(|h| !h.ready)
        {
            return Err(TrainListenError::NotReady {
                host: h.name.clone(),
                secs: READY_TIMEOUT_S,
            });
        }
    }
    Ok((hosts, rx))
}

/// The run as one daemon of a shard a host would make it here: what the
/// learner joins.
struct Mirror {
    node: transport::IpcNode,
    meta: transport::MetaPublisher,
    heartbeat: transport::HeartbeatWriter,
    shards: Vec<ShardOut>,
    window: transport::WordsPublisher,
    obs_words: usize,
    learner: [String; 1],
    _services: Vec<transport::WordsService>,
}

impl Mirror {
    fn create(
        args: &TrainListenArgs,
        config: &world::Config,
        layout: &shm_schemas::ObsLayout,
        hosts: &[Host],
    ) -> Result<Mirror, TrainListenError> {
        let node = transport::node(&run::daemon_node(&args.run_id))?;
        transport::cleanup_dead_nodes(&node);
        let meta = RunMeta {
            run_id: args.run_id.clone(),
            schema_version: shm_schemas::SCHEMA_VERSION,
            layout_hash: shm_schemas::LAYOUT_HASH,
            obs_words: layout.words(),
            cap_vehicles: layout.capacity.vehicles,
            cap_depots: layout.capacity.depots,
            cap_payloads: layout.capacity.payloads,
            shards: hosts.len() as u32,
            worlds: args.envs,
            n_vehicles: config.n_vehicles(),
            n_depots: config.world.depots,
            seed: args.seed,
            episodes: u64::MAX,
            config_toml: config.to_toml(),
            trains: true,
            batched: false,
            first_episode: 0,
        };
        let meta_pub = transport::MetaPublisher::publish(&node, &meta, 1)?;
        let heartbeat = transport::HeartbeatWriter::create(&node, &args.run_id, 1)?;
        let learner = [run::learner_node(&args.run_id)];
        let mut services = Vec::new();
        let mut shards = Vec::new();
        for (i, h) in hosts.iter().enumerate() {
            let shard = i as u32;
            // A window's share of the host's worlds, and their boundary
            // observations, fit the learner's buffers whole.
            let worlds = (h.end - h.first) as usize;
            let quota = args.train_batch.div_ceil(args.envs as u64) as usize;
            let sizes = ShardSizes {
                obs_words: layout.words(),
                max_outstanding: worlds * (quota + config.n_vehicles() as usize) + 64,
            };
            let obs = transport::create_obs(&node, &args.run_id, shard, sizes, 1)?;
            // No safe overflow (unlike a daemon's): the records must all reach the learner.
            let actions = transport::create_stream(
                &node,
                &run::actions_service(&args.run_id, shard),
                sizes.max_outstanding,
            )?;
            let boundary = transport::create_stream(
                &node,
                &run::boundary_service(&args.run_id, shard),
                sizes.max_outstanding,
            )?;
            let outcomes = transport::create_stream(
                &node,
                &run::outcomes_service(&args.run_id, shard),
                sizes.max_outstanding,
            )?;
            let learner = learner.clone();
            let on_full = move || {
                let learner = learner.clone();
                move |info: &iceoryx2::port::BackpressureInfo| {
                    // The learner reads as it collects; one gone never will.
                    let gone = info.elapsed_time > Duration::from_secs(1)
                        && transport::liveness(&learner)[0] != Liveness::Alive;
                    if gone || INTERRUPTED.load(Ordering::SeqCst) {
                        return iceoryx2::port::BackpressureAction::DiscardDataAndFail;
                    }
                    std::thread::sleep(Duration::from_micros(100));
                    iceoryx2::port::BackpressureAction::Retry
                }
            };
            shards.push(ShardOut {
                // A frame's blocks go as one sample: the learner reads a
                // sample of several blocks back to back.
                obs: transport::stream_publisher(&obs, sizes.obs_words, on_full())?,
                actions: transport::stream_publisher(&actions, run::ACTION_WORDS * 64, on_full())?,
                boundary: transport::stream_publisher(&boundary, sizes.obs_words, on_full())?,
                outcomes: transport::stream_publisher(&outcomes, 64, on_full())?,
            });
            services.extend([obs, actions, boundary, outcomes]);
        }
        let window_service =
            transport::create_stream(&node, &run::window_service(&args.run_id), 4)?;
        let window = transport::stream_publisher(
            &window_service,
            WINDOW_END_WORDS,
            |_: &iceoryx2::port::BackpressureInfo| iceoryx2::port::BackpressureAction::Retry,
        )?;
        services.push(window_service);

        Ok(Mirror {
            node,
            meta: meta_pub,
            heartbeat,
            shards,
            window,
            obs_words: layout.words(),
            learner,
            _services: services,
        })
    }

    /// The learner's weights, if it has made them yet (it does once it
    /// has read the metadata).
    fn look_for_learner(
        &self,
        run_id: &str,
    ) -> Result<Option<(transport::BytesService, transport::BytesSubscriber)>, TrainListenError>
    {
        self.meta.offer();
        let Ok(service) = transport::open_bytes(&self.node, &run::weights_service(run_id)) else {
            return Ok(None);
        };
        let weights = service
            .subscriber_builder()
            .create()
            .map_err(transport::ctx("the weights subscriber"))?;
        Ok(Some((service, weights)))
    }
}

/// Each version down to every host, each host's frames into its shard, a
/// window's end once every host's has come; until every host is done
/// after the last version.
fn relay(
    args: &TrainListenArgs,
    weights_out: &zenoh::pubsub::Publisher<'_>,
    work: &Work,
    mut m: Mirror,
    hosts: &mut [Host],
    rx: &Inbox,
    books: &mut Books,
) -> Result<(), TrainListenError> {
    // The learner's weights, once it has joined (the hosts are watched
    // meanwhile, and the heartbeat goes on: the launcher watches it).
    let mut learner = None;
    let t0 = Instant::now();
    let mut last_sent = false;
    let mut open: Option<u64> = None;
    let mut last_look = Instant::now();
    loop {
        check_interrupted()?;
        m.heartbeat.beat()?;
        if learner.is_none() {
            learner = m.look_for_learner(&args.run_id)?;
            if learner.is_none() && t0.elapsed() > Duration::from_millis(run::PEER_START_MS) {
                return Err(TrainListenError::LearnerLate(run::PEER_START_MS / 1000));
            }
        }
        let weights = learner.as_ref().map(|(_, w)| w);
        while let Some(sample) = match weights {
            Some(w) => w.receive().map_err(transport::ctx("receiving weights"))?,
            None => None,
        } {
            let header = decode_weights_header(sample.payload())
                .map_err(|e| TrainListenError::LearnerWeights(e.to_string()))?;
            weights_out
                .put(sample.payload().to_vec())
                .wait()
                .map_err(|source| TrainListenError::Send { source })?;
            last_sent |= header.flags & shm_schemas::training::WEIGHTS_LAST != 0;
            open = Some(header.version);
            books.stopped_in_window = Some(header.version);
        }
        match rx.recv_timeout(Duration::from_millis(1)) {
            Ok((h, bytes)) => {
                book(books, &hosts[h]).bytes += bytes.len() as u64;
                books.bytes_received += bytes.len() as u64;
                let words =
                    wire::bytes_to_words(&bytes).ok_or_else(|| TrainListenError::Garbled {
                        host: hosts[h].name.clone(),
                        why: "a message that is no whole number of words".into(),
                    })?;
                let frames = frame::parse(&words).map_err(|why| TrainListenError::Garbled {
                    host: hosts[h].name.clone(),
                    why,
                })?;
                for (tag, body) in frames {
                    let frame = Frame { tag, body, open };
                    apply(args, books, &mut hosts[h], &m.shards[h], frame, m.obs_words)?;
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            // Each host's subscriber holds a sender while the run lives.
            Err(mpsc::RecvTimeoutError::Disconnected) => return Err(TrainListenError::LinkGone),
        }
        if let Some(v) = open
            && hosts.iter().all(|h| h.window.is_some())
        {
            let mut end = WindowEnd {
                version: v,
                ..WindowEnd::default()
            };
            for h in hosts.iter_mut() {
                let e = h.window.take().expect("every host's end came");
                if e.version != v {
                    return Err(TrainListenError::Garbled {
                        host: h.name.clone(),
                        why: format!("it closed window {} while {v} was open", e.version),
                    });
                }
                end.decisions += e.decisions;
                end.boundary += e.boundary;
                end.episodes += e.episodes;
                end.fallbacks += e.fallbacks;
            }
            transport::send_words(&m.window, bytemuck::cast_slice(std::slice::from_ref(&end)))?;
            books.windows += 1;
            open = None;
        }
        if last_sent && hosts.iter().all(|h| h.done) {
            books.stopped_in_window = None;
            break;
        }
        if last_look.elapsed() > Duration::from_millis(run::LOOK_MS) {
            last_look = Instant::now();
            m.meta.offer();
            refuse_late(work, books);
            for h in hosts.iter_mut() {
                if !h.done && (h.token.gone() || h.beats.lost()) {
                    return Err(lost(books, h, books.stopped_in_window));
                }
            }
            // After the last version the learner may end before the hosts.
            if !last_sent
                && learner.is_some()
                && transport::liveness(&m.learner)[0] == Liveness::Dead
            {
                return Err(TrainListenError::LearnerGone);
            }
        }
    }
    let decisions: u64 = books.hosts.values().map(|h| h.decisions).sum();
    books.bytes_per_decision = books.bytes_received as f64 / decisions.max(1) as f64;
    Ok(())
}

fn check_interrupted() -> Result<(), TrainListenError> {
    if INTERRUPTED.load(Ordering::SeqCst) {
        return Err(TrainListenError::Interrupted);
    }
    Ok(())
}

fn book<'a>(books: &'a mut Books, h: &Host) -> &'a mut HostBook {
    books
        .hosts
        .get_mut(&h.name)
        .expect("every host has its book")
}

/// The worlds a host asking now gets, or why none.
fn share_for(
    req: &WorkRequest,
    taken: u32,
    spec: &TrainSpec,
    hosts: &[Host],
) -> Result<(u32, u32), String> {
    if !wire::valid_host(&req.host) {
        return Err(format!("`{}` is not a host name", req.host));
    }
    if hosts.iter().any(|h| h.name == req.host) {
        return Err(format!("a host named {} is in the run already", req.host));
    }
    if taken == spec.worlds {
        return Err(format!(
            "every world of the run is hosted ({} worlds over {} hosts)",
            spec.worlds,
            hosts.len()
        ));
    }
    let envs = req.envs.unwrap_or(1).max(1);
    let workers = req.workers.unwrap_or(1).max(1);
    let end = taken.saturating_add(envs).min(spec.worlds);
    if end - taken < workers {
        return Err(format!(
            "{} worlds are left for this host, fewer than its --workers {workers}",
            end - taken
        ));
    }
    Ok((taken, end))
}

/// The checkpoint files of `worlds` in version `v`, as written.
fn states(
    args: &TrainListenArgs,
    v: u64,
    worlds: std::ops::Range<u32>,
) -> Result<Vec<(u32, String)>, TrainListenError> {
    let dir = args.checkpoint_dir.as_ref().expect("clap requires it");
    worlds
        .map(|w| {
            let path = checkpoint_world_file(dir, v, w);
            std::fs::read_to_string(&path)
                .map(|t| (w, t))
                .map_err(|source| TrainListenError::Io {
                    what: "reading",
                    path,
                    source,
                })
        })
        .collect()
}

/// A frame of a host's, and the window open as it came.
struct Frame<'a> {
    tag: u64,
    body: &'a [u64],
    open: Option<u64>,
}

/// One frame of a host's, published into its shard here.
fn apply(
    args: &TrainListenArgs,
    books: &mut Books,
    h: &mut Host,
    out: &ShardOut,
    frame: Frame<'_>,
    obs_words: usize,
) -> Result<(), TrainListenError> {
    let Frame { tag, body, open } = frame;
    let garbled = |why: String| TrainListenError::Garbled {
        host: h.name.clone(),
        why,
    };
    match tag {
        frame::OBS | frame::BOUNDARY => {
            if !body.len().is_multiple_of(obs_words) {
                return Err(garbled("observation blocks of the wrong size".into()));
            }
            let publisher = if tag == frame::OBS {
                book(books, h).decisions += (body.len() / obs_words) as u64;
                &out.obs
            } else {
                &out.boundary
            };
            transport::send_words(publisher, body)?;
        }
        frame::ACTIONS => transport::send_words(&out.actions, body)?,
        frame::ENDS => transport::send_words(&out.outcomes, body)?,
        frame::WINDOW => {
            if body.len() != WINDOW_END_WORDS || h.window.is_some() {
                return Err(garbled("a window end out of place".into()));
            }
            h.window = Some(bytemuck::pod_read_unaligned(bytemuck::cast_slice(body)));
        }
        frame::STATE => {
            let [version, world, rest @ ..] = body else {
                return Err(garbled("a world state without its header".into()));
            };
            let world = u32::try_from(*world).unwrap_or(u32::MAX);
            if !(h.first..h.end).contains(&world) {
                return Err(garbled(format!("a state of world {world}, not its own")));
            }
            // Only the checkpoint the open window's close makes.
            let due = open
                .map(|w| w + 1)
                .filter(|v| args.checkpoint_every > 0 && v.is_multiple_of(args.checkpoint_every));
            if due != Some(*version) {
                return Err(garbled(format!(
                    "a state for checkpoint {version}, which is not due"
                )));
            }
            let data =
                frame::unbytes(rest).ok_or_else(|| garbled("a world state cut short".into()))?;
            if let Some(dir) = &args.checkpoint_dir {
                let folder = checkpoint_folder(dir, *version);
                let path = checkpoint_world_file(dir, *version, world);
                let io = |what, path: &std::path::Path| {
                    let path = path.to_path_buf();
                    move |source| TrainListenError::Io { what, path, source }
                };
                std::fs::create_dir_all(&folder).map_err(io("creating", &folder))?;
                let tmp = path.with_extension("json.tmp");
                std::fs::write(&tmp, &data).map_err(io("writing", &tmp))?;
                std::fs::rename(&tmp, &path).map_err(io("writing", &path))?;
            }
        }
        frame::DONE => {
            h.done = true;
            book(books, h).state = "done".into();
        }
        frame::FAILED => return Err(failed(books, h, body)),
        _ => return Err(garbled(format!("a frame of kind {tag} out of place"))),
    }
    Ok(())
}

fn failed(books: &mut Books, h: &Host, body: &[u64]) -> TrainListenError {
    let why = frame::unbytes(body)
        .map(|b| String::from_utf8_lossy(&b).into_owned())
        .unwrap_or_else(|| "(unreadable)".into());
    book(books, h).state = format!("failed: {why}");
    TrainListenError::HostFailed {
        host: h.name.clone(),
        why,
    }
}

fn lost(books: &mut Books, h: &Host, window: Option<u64>) -> TrainListenError {
    book(books, h).state = "lost".into();
    TrainListenError::HostLost {
        host: h.name.clone(),
        first: h.first,
        end: h.end,
        window,
    }
}
