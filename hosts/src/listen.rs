//! The listener of a rollout spread over hosts: it cuts the run's episodes
//! into parts, hands a part to whichever actor host asks, takes back each
//! part's episodes, and folds them in episode order into one report, the
//! report `skyfleet eval` gives for the same seed (an episode's play
//! depends on the seed and its index alone, whoever plays it).
//!
//! A host lost (its session ended: its process gone, or its link silent
//! for the lease) gives its part back to the queue, for the next host that
//! asks; a host that joins late asks like any other. Nothing is dropped:
//! every episode of the report was played whole, once, by one host.

use crate::error::ListenError;
use crate::link::{self, Side, declaring};
use crate::secret::Secret;
use crate::wire::{self, Part, PlaySpec, WorkReply, WorkRequest};
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use world::{EpisodeStats, ReportBuilder};
use zenoh::Wait;

pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// How long the listener answers "finished" after the last episode, for
/// the hosts still asking.
const LINGER_MS: u64 = 5_000;

#[derive(clap::Args, Debug)]
pub struct ListenArgs {
    /// The Zenoh endpoint hosts connect to, e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    pub listen: String,
    #[command(flatten)]
    pub world: world::cli::WorldChoice,
    #[arg(long, default_value = "greedy")]
    pub policy: String,
    /// A network's weights, sent to each host that plays.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[arg(long, default_value = "cpu")]
    pub device: String,
    #[arg(long, default_value_t = 0)]
    pub init_seed: u64,
    #[arg(long, default_value = "sample")]
    pub actions: String,
    #[arg(long, default_value_t = 20)]
    pub episodes: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 0)]
    pub first_episode: u64,
    #[arg(long, default_value_t = 250)]
    pub action_timeout_ms: u64,
    #[arg(long)]
    pub stall_timeout_ms: Option<u64>,
    /// The run's secret; made here (0600) if it does not exist.
    #[arg(long, default_value = "skyfleet-run.secret")]
    pub secret_file: PathBuf,
    /// Episodes a part (default: an eighth of the run).
    #[arg(long)]
    pub part: Option<u64>,
    /// Stop if no host has asked for work for this long while episodes
    /// are left to play.
    #[arg(long, default_value_t = 120)]
    pub join_timeout_s: u64,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// One host's share of the run, as the result reports it.
#[derive(Debug, Default, Serialize)]
pub struct HostBook {
    pub episodes: u64,
    pub parts: u64,
    /// joined | left | lost: ... | failed: ...
    pub state: String,
}

/// What the run adds to the evaluation report.
#[derive(Debug, Default, Serialize)]
pub struct Books {
    pub hosts: BTreeMap<String, HostBook>,
    /// Episodes handed out again after their host was lost or failed.
    pub reissued_episodes: u64,
    /// Requests refused: a bad host name, a part not this host's, a part
    /// whose episodes are not the part's.
    pub refused_requests: u64,
    /// Sessions refused in the handshake: hosts without the run's secret.
    pub refused_sessions: u64,
    /// Bytes of the hosts' requests (the episodes' counts, JSON).
    pub bytes_received: u64,
    /// bytes_received over the run's decisions.
    pub bytes_per_decision: f64,
}

struct Run {
    spec: PlaySpec,
    pending: VecDeque<Part>,
    /// Parts out, and the host that plays each.
    out: BTreeMap<u64, (String, Part)>,
    done: BTreeMap<u64, EpisodeStats>,
    books: Books,
    total: u64,
    last_ask: Instant,
}

pub fn run(args: &ListenArgs) -> Result<(), ListenError> {
    let config = args.world.load()?;
    if args.episodes == 0 {
        return Err(ListenError::OutOfRange {
            flag: "episodes",
            value: "0".into(),
            allowed: "1..",
        });
    }
    let part_len = args.part.unwrap_or(args.episodes.div_ceil(8)).max(1);
    if args.part == Some(0) {
        return Err(ListenError::OutOfRange {
            flag: "part",
            value: "0".into(),
            allowed: "1..",
        });
    }
    let weights = match &args.weights {
        Some(p) => Some(std::fs::read(p).map_err(|source| ListenError::Weights {
            path: p.clone(),
            source,
        })?),
        None => None,
    };
    let spec = PlaySpec {
        world_toml: config.to_toml(),
        policy: args.policy.clone(),
        device: args.device.clone(),
        init_seed: args.init_seed,
        actions: args.actions.clone(),
        weights_bytes: weights.as_ref().map(|w| w.len() as u64),
        seed: args.seed,
        action_timeout_ms: args.action_timeout_ms,
        stall_timeout_ms: args.stall_timeout_ms,
    };
    spec.check().map_err(|why| ListenError::OutOfRange {
        flag: "policy",
        value: why,
        allowed: "words of [A-Za-z0-9-]",
    })?;
    let secret =
        Secret::load_or_make(&args.secret_file, true).map_err(crate::error::LinkError::from)?;
    link::count_refused_sessions();
    let link = link::open(Side::Listen(&args.listen), &secret)?;
    let s = &link.session;
    let _token = s
        .liveliness()
        .declare_token(wire::listener_token(&secret.run))
        .wait()
        .map_err(declaring("the listener's liveliness token"))?;
    let hosts = s
        .liveliness()
        .declare_subscriber(wire::actor_tokens(&secret.run))
        .history(true)
        .wait()
        .map_err(declaring("the hosts' liveliness"))?;
    let work = s
        .declare_queryable(wire::work_key(&secret.run))
        .wait()
        .map_err(declaring("the work queryable"))?;
    let weights_q = s
        .declare_queryable(wire::weights_key(&secret.run))
        .wait()
        .map_err(declaring("the weights queryable"))?;
    eprintln!(
        "skyfleet-hosts: run {} listens on {}; on each actor host, with a copy of {}: \
         skyfleet actor --connect <this host's endpoint> --secret-file <the copy>",
        secret.run,
        args.listen,
        args.secret_file.display()
    );
    let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));

    let end = args.first_episode + args.episodes;
    let pending = (args.first_episode..end)
        .step_by(part_len as usize)
        .enumerate()
        .map(|(i, first)| Part {
            id: i as u64,
            first,
            count: part_len.min(end - first),
        })
        .collect();
    let mut run = Run {
        spec,
        pending,
        out: BTreeMap::new(),
        done: BTreeMap::new(),
        books: Books::default(),
        total: args.episodes,
        last_ask: Instant::now(),
    };
    let t0 = Instant::now();
    let mut finished_at: Option<Instant> = None;
    loop {
        if INTERRUPTED.load(Ordering::SeqCst) {
            return Err(ListenError::Interrupted);
        }
        while let Ok(Some(sample)) = hosts.try_recv() {
            let key = sample.key_expr().as_str().to_string();
            let host = key.rsplit('/').next().unwrap_or_default().to_string();
            match sample.kind() {
                zenoh::sample::SampleKind::Put => run.joined(&host),
                zenoh::sample::SampleKind::Delete => run.lost(&host),
            }
        }
        while let Ok(Some(q)) = weights_q.try_recv() {
            if let Some(w) = &weights {
                let _ = q.reply(q.key_expr().clone(), w.clone()).wait();
            } else {
                let _ = q.reply_err("this run plays no weights file").wait();
            }
        }
        if let Ok(Some(q)) = work.recv_timeout(Duration::from_millis(20)) {
            let bytes = q
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            run.books.bytes_received += bytes.len() as u64;
            let reply = match serde_json::from_slice::<WorkRequest>(&bytes) {
                Ok(req) => run.answer(req),
                Err(e) => {
                    run.books.refused_requests += 1;
                    WorkReply::Refused {
                        why: format!("a request that does not parse: {e}"),
                    }
                }
            };
            let json = serde_json::to_vec(&reply).expect("a reply serialises");
            let _ = q.reply(q.key_expr().clone(), json).wait();
        }
        let complete = run.done.len() as u64 == run.total;
        if complete && finished_at.is_none() {
            finished_at = Some(Instant::now());
        }
        if let Some(at) = finished_at {
            let live = run.books.hosts.values().any(|h| h.state == "joined");
            if !live || at.elapsed() > Duration::from_millis(LINGER_MS) {
                break;
            }
        } else if run.last_ask.elapsed() > Duration::from_secs(args.join_timeout_s) {
            let live = run.books.hosts.values().any(|h| h.state == "joined");
            if run.books.hosts.is_empty() {
                return Err(ListenError::NoHost(args.join_timeout_s));
            }
            if !live {
                let lost = run
                    .books
                    .hosts
                    .iter()
                    .map(|(h, b)| format!("{h} {}", b.state))
                    .collect::<Vec<_>>()
                    .join(", ");
                return Err(ListenError::AllLost {
                    left: run.total - run.done.len() as u64,
                    lost,
                });
            }
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    let label = match args.actions.as_str() {
        "mode" => format!("{} (mode)", args.policy),
        _ => args.policy.clone(),
    };
    let mut report = ReportBuilder::default();
    run.done.values().for_each(|s| report.add(s));
    let report = report.finish(&label, args.seed, seconds);
    run.books.bytes_per_decision = run.books.bytes_received as f64 / report.decisions.max(1) as f64;
    run.books.refused_sessions = link::refused_sessions();
    if args.json {
        let mut v = serde_json::to_value(&report).expect("a report serialises");
        let books = serde_json::to_value(&run.books).expect("books serialise");
        let obj = v.as_object_mut().expect("a report is an object");
        for (k, val) in books.as_object().expect("books are an object") {
            obj.insert(k.clone(), val.clone());
        }
        println!("{v}");
    } else {
        println!("{report}");
        for (h, b) in &run.books.hosts {
            println!(
                "host {h}: {} episodes in {} parts, {}",
                b.episodes, b.parts, b.state
            );
        }
        println!(
            "reissued episodes {}, refused requests {}, refused sessions {}, {} bytes received ({:.2} a decision)",
            run.books.reissued_episodes,
            run.books.refused_requests,
            run.books.refused_sessions,
            run.books.bytes_received,
            run.books.bytes_per_decision
        );
    }
    Ok(())
}

impl Run {
    fn joined(&mut self, host: &str) {
        let book = self.books.hosts.entry(host.to_string()).or_default();
        if book.state != "joined" {
            eprintln!("skyfleet-hosts: actor host {host} joined");
            book.state = "joined".into();
        }
        self.last_ask = Instant::now();
    }

    fn lost(&mut self, host: &str) {
        let back = self.take_back(host);
        let book = self.books.hosts.entry(host.to_string()).or_default();
        if book.state == "joined" {
            book.state = if back.is_empty() {
                "left".into()
            } else {
                "lost: its session ended with a part unplayed".into()
            };
        }
        for p in &back {
            eprintln!(
                "skyfleet-hosts: actor host {host} lost (its session ended): its part {} \
                 (episodes {}..{}) goes to the next host that asks",
                p.id,
                p.first,
                p.first + p.count
            );
        }
        self.last_ask = Instant::now();
    }

    /// `host`'s parts out, back to the front of the queue.
    fn take_back(&mut self, host: &str) -> Vec<Part> {
        let ids: Vec<u64> = self
            .out
            .iter()
            .filter(|(_, (h, _))| h == host)
            .map(|(id, _)| *id)
            .collect();
        let mut back = Vec::new();
        for id in ids.into_iter().rev() {
            let (_, p) = self.out.remove(&id).expect("listed");
            self.books.reissued_episodes += p.count;
            self.pending.push_front(p);
            back.push(p);
        }
        back
    }

    fn refuse(&mut self, why: String) -> WorkReply {
        self.books.refused_requests += 1;
        eprintln!("skyfleet-hosts: refused a request: {why}");
        WorkReply::Refused { why }
    }

    fn answer(&mut self, req: WorkRequest) -> WorkReply {
        if !wire::valid_host(&req.host) {
            return self.refuse(format!("host name `{}`", req.host));
        }
        self.last_ask = Instant::now();
        let host = req.host;
        if let Some(done) = req.done {
            match self.out.get(&done.part) {
                Some((h, part)) if *h == host => {
                    let part = *part;
                    let mut got: Vec<u64> = done.episodes.iter().map(|l| l.episode).collect();
                    got.sort_unstable();
                    got.dedup();
                    let want: Vec<u64> = (part.first..part.first + part.count).collect();
                    if got != want || done.episodes.len() as u64 != part.count {
                        self.take_back(&host);
                        return self.refuse(format!(
                            "host {host}'s part {} holds other episodes than {}..{}",
                            part.id,
                            part.first,
                            part.first + part.count
                        ));
                    }
                    self.out.remove(&part.id);
                    for l in done.episodes {
                        self.done.insert(l.episode, l.stats);
                    }
                    let book = self.books.hosts.entry(host.clone()).or_default();
                    book.episodes += part.count;
                    book.parts += 1;
                    eprintln!(
                        "skyfleet-hosts: {}/{} episodes ({host} played {}..{})",
                        self.done.len(),
                        self.total,
                        part.first,
                        part.first + part.count
                    );
                }
                _ => {
                    return self.refuse(format!(
                        "host {host} sent part {}, which is not out to it",
                        done.part
                    ));
                }
            }
        }
        if let Some(f) = req.failed {
            let back = self.take_back(&host);
            let book = self.books.hosts.entry(host.clone()).or_default();
            book.state = format!("failed: {}", f.why);
            eprintln!(
                "skyfleet-hosts: actor host {host} failed part {}: {}; {} episodes go to the next host that asks",
                f.part,
                f.why,
                back.iter().map(|p| p.count).sum::<u64>()
            );
            return WorkReply::Finished;
        }
        // A host asking again without its part (a reply lost) gets it again.
        if let Some((_, part)) = self.out.values().find(|(h, _)| *h == host) {
            return WorkReply::Play {
                part: *part,
                spec: Box::new(self.spec.clone()),
            };
        }
        match self.pending.pop_front() {
            Some(part) => {
                self.out.insert(part.id, (host, part));
                WorkReply::Play {
                    part,
                    spec: Box::new(self.spec.clone()),
                }
            }
            None if self.out.is_empty() => WorkReply::Finished,
            None => WorkReply::Wait { ms: 200 },
        }
    }
}
