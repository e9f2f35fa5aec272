//! An actor host: asks the listener for a part of the run, plays it here
//! with `skyfleet rollout` (its daemon and agent-workers over this host's
//! iceoryx2, as any local run), sends the part's episodes back, and asks
//! again until the listener says the run is finished.
//!
//! The listener's host lost (its liveliness ended) stops the part in play
//! and this host within the link's lease; the local rollout failing is
//! reported to the listener, which gives the part to another host, and
//! this host leaves.

use crate::child::{dies_with_this_process, stop};
use crate::error::ActorError;
use crate::link::{self, Liveliness, Side, declaring};
use crate::secret::Secret;
use crate::wire::{self, Part, PartDone, PartFailed, PlaySpec, WorkReply, WorkRequest};
use std::io::BufRead;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// How long a question to the listener may go unanswered before it is
/// asked again (the listener checked alive in between).
const ASK_TIMEOUT_MS: u64 = 10_000;

#[derive(clap::Args, Debug)]
pub struct ActorArgs {
    /// The listener's Zenoh endpoint, e.g. tcp/10.0.0.1:7447.
    #[arg(long)]
    pub connect: String,
    /// A copy of the listener's run secret.
    #[arg(long)]
    pub secret_file: PathBuf,
    /// Worlds this host plays at once.
    #[arg(long, default_value_t = 4)]
    pub envs: u32,
    /// Agent processes on this host.
    #[arg(long, default_value_t = 1)]
    pub workers: u32,
    /// What the listener calls this host (default: its hostname and pid).
    #[arg(long)]
    pub name: Option<String>,
    /// Give up if no session with the listener opens within this long.
    #[arg(long, default_value_t = 10)]
    pub connect_timeout_s: u64,
}

pub fn run(args: &ActorArgs) -> Result<(), ActorError> {
    let secret =
        Secret::load_or_make(&args.secret_file, false).map_err(crate::error::LinkError::from)?;
    let name = match &args.name {
        Some(n) => n.clone(),
        None => format!("{}-{}", hostname(), std::process::id()),
    };
    if !wire::valid_host(&name) {
        return Err(ActorError::Name(name));
    }
    let link = link::open(
        Side::Connect {
            endpoint: &args.connect,
            timeout_ms: args.connect_timeout_s * 1000,
        },
        &secret,
    )?;
    let s = &link.session;
    let mut watch = ListenerWatch(Liveliness::watch(s, &wire::listener_token(&secret.run))?);
    let t0 = Instant::now();
    while !watch.0.seen() {
        if t0.elapsed() > Duration::from_secs(args.connect_timeout_s) || watch.0.lost {
            return Err(ActorError::NoListener {
                run: secret.run.clone(),
                secs: args.connect_timeout_s,
            });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _token = s
        .liveliness()
        .declare_token(wire::actor_token(&secret.run, &name))
        .wait()
        .map_err(declaring("this host's liveliness token"))?;
    let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
    let scratch = Scratch::new()?;
    let mut weights: Option<PathBuf> = None;
    let mut request = WorkRequest {
        host: name.clone(),
        envs: Some(args.envs.max(args.workers)),
        workers: Some(args.workers.max(1)),
        done: None,
        failed: None,
    };
    loop {
        let reply = ask(s, &secret.run, &request, &mut watch)?;
        request.done = None;
        match reply {
            WorkReply::Finished => return Ok(()),
            WorkReply::Refused { why } => return Err(ActorError::NotTaken(why)),
            WorkReply::Wait { ms } => pause(Duration::from_millis(ms.min(5_000)), &mut watch)?,
            WorkReply::Train { share } => {
                let workers = args.workers.max(1);
                let hosting = crate::train_host::Hosting {
                    session: s,
                    run: &secret.run,
                    host: &name,
                    workers,
                    share: &share,
                    scratch: &scratch,
                };
                let played = crate::train_host::play(&hosting, &mut watch);
                if let Err(e) = played {
                    // Said and gone at once: closing a session whose link
                    // was cut while busy waits for its socket's linger (10 s).
                    eprintln!("skyfleet-hosts actor: {e}");
                    drop(scratch);
                    std::process::exit(2);
                }
                return Ok(());
            }
            WorkReply::Play { part, spec } => {
                spec.check().map_err(ActorError::Refused)?;
                if let (Some(bytes), None) = (spec.weights_bytes, &weights) {
                    weights = Some(fetch_weights(s, &secret.run, bytes, &scratch)?);
                }
                match play(args, &part, &spec, weights.as_deref(), &scratch, &mut watch)? {
                    Ok(episodes) => {
                        request.done = Some(PartDone {
                            part: part.id,
                            episodes,
                        })
                    }
                    Err(why) => {
                        eprintln!("skyfleet-hosts actor {name}: part {}: {why}", part.id);
                        request.failed = Some(PartFailed {
                            part: part.id,
                            why: why.clone(),
                        });
                        let _ = ask(s, &secret.run, &request, &mut watch);
                        return Err(ActorError::PartFailed { part: part.id, why });
                    }
                }
            }
        }
    }
}

/// The listener's liveliness, as this host sees it.
pub(crate) struct ListenerWatch(Liveliness);

impl ListenerWatch {
    pub(crate) fn check(&mut self) -> Result<(), ActorError> {
        if INTERRUPTED.load(Ordering::SeqCst) {
            return Err(ActorError::Interrupted);
        }
        if !self.0.seen() {
            return Err(ActorError::ListenerLost);
        }
        Ok(())
    }
}

fn pause(d: Duration, watch: &mut ListenerWatch) -> Result<(), ActorError> {
    let t0 = Instant::now();
    while t0.elapsed() < d {
        watch.check()?;
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

fn ask(
    s: &zenoh::Session,
    run: &str,
    request: &WorkRequest,
    watch: &mut ListenerWatch,
) -> Result<WorkReply, ActorError> {
    let payload = serde_json::to_vec(request).expect("a request serialises");
    loop {
        watch.check()?;
        let replies = s
            .get(wire::work_key(run))
            .payload(payload.clone())
            .timeout(Duration::from_millis(ASK_TIMEOUT_MS))
            .wait()
            .map_err(ActorError::Query)?;
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(ASK_TIMEOUT_MS) {
            watch.check()?;
            match replies.recv_timeout(Duration::from_millis(50)) {
                Ok(Some(reply)) => match reply.result() {
                    Ok(sample) => {
                        return serde_json::from_slice(&sample.payload().to_bytes())
                            .map_err(ActorError::Garbled);
                    }
                    Err(e) => {
                        let why = e.payload().try_to_string().unwrap_or_default().into_owned();
                        return Err(ActorError::Refused(why));
                    }
                },
                Ok(None) => {}
                // The query ended without an answer: asked again.
                Err(_) => break,
            }
        }
    }
}

fn fetch_weights(
    s: &zenoh::Session,
    run: &str,
    bytes: u64,
    scratch: &Scratch,
) -> Result<PathBuf, ActorError> {
    let replies = s
        .get(wire::weights_key(run))
        .timeout(Duration::from_millis(ASK_TIMEOUT_MS))
        .wait()
        .map_err(ActorError::Query)?;
    let reply = replies
        .recv()
        .map_err(|_| ActorError::Refused("no weights came".into()))?;
    let sample = reply
        .result()
        .map_err(|e| ActorError::Refused(e.payload().try_to_string().unwrap_or_default().into()))?;
    let data = sample.payload().to_bytes();
    if data.len() as u64 != bytes {
        return Err(ActorError::Refused(format!(
            "the weights came as {} bytes, not the {bytes} announced",
            data.len()
        )));
    }
    let path = scratch.dir.join("weights.bpk");
    scratch.write(&path, &data)?;
    Ok(path)
}

/// Plays `part` with `skyfleet rollout` on this host: its episodes, or why not.
fn play(
    args: &ActorArgs,
    part: &Part,
    spec: &PlaySpec,
    weights: Option<&Path>,
    scratch: &Scratch,
    watch: &mut ListenerWatch,
) -> Result<Result<Vec<world::EpisodeLine>, String>, ActorError> {
    let world = scratch.dir.join("world.toml");
    scratch.write(&world, spec.world_toml.as_bytes())?;
    let log = scratch.dir.join(format!("part-{}.jsonl", part.id));
    let skyfleet = std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(|d| d.join("skyfleet")))
        .unwrap_or_else(|| PathBuf::from("skyfleet"));
    let mut cmd = Command::new(&skyfleet);
    // Every value as `--flag=value`: nothing the listener sent can be a flag.
    cmd.arg("rollout")
        .arg(format!("--config={}", world.display()))
        .arg(format!("--policy={}", spec.policy))
        .arg(format!("--device={}", spec.device))
        .arg(format!("--init-seed={}", spec.init_seed))
        .arg(format!("--actions={}", spec.actions))
        .arg(format!("--seed={}", spec.seed))
        .arg(format!("--action-timeout-ms={}", spec.action_timeout_ms))
        .arg(format!("--first-episode={}", part.first))
        .arg(format!("--episodes={}", part.count))
        .arg(format!("--episode-log={}", log.display()))
        .arg(format!("--workers={}", args.workers))
        .arg(format!("--envs={}", args.envs.max(args.workers)))
        .arg("--json");
    if let Some(ms) = spec.stall_timeout_ms {
        cmd.arg(format!("--stall-timeout-ms={ms}"));
    }
    if let Some(w) = weights {
        cmd.arg(format!("--weights={}", w.display()));
    }
    cmd.stdin(Stdio::null()).stdout(Stdio::null());
    dies_with_this_process(&mut cmd);
    let mut child = cmd.spawn().map_err(|source| ActorError::Io {
        what: "starting",
        path: skyfleet.clone(),
        source,
    })?;
    let status = loop {
        if let Err(e) = watch.check() {
            stop(&mut child);
            return Err(e);
        }
        match child.try_wait() {
            Ok(Some(status)) => break status,
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => {
                stop(&mut child);
                return Ok(Err(format!("waiting for the local rollout: {e}")));
            }
        }
    };
    if !status.success() {
        return Ok(Err(format!("the local rollout ended with {status}")));
    }
    let file = std::fs::File::open(&log).map_err(|source| ActorError::Io {
        what: "reading",
        path: log.clone(),
        source,
    })?;
    let mut lines = Vec::new();
    for line in std::io::BufReader::new(file).lines() {
        let line = line.map_err(|source| ActorError::Io {
            what: "reading",
            path: log.clone(),
            source,
        })?;
        match serde_json::from_str(&line) {
            Ok(l) => lines.push(l),
            Err(e) => return Ok(Err(format!("the episode log has a bad line: {e}"))),
        }
    }
    let _ = std::fs::remove_file(&log);
    Ok(Ok(lines))
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .ok()
        .filter(|h| wire::valid_host(h))
        .unwrap_or_else(|| "host".into())
}

/// This process's private files (the world, the weights, the episode
/// logs), removed with it.
pub(crate) struct Scratch {
    pub(crate) dir: PathBuf,
}

impl Scratch {
    fn new() -> Result<Scratch, ActorError> {
        let dir = std::env::temp_dir().join(format!("skyfleet-actor-{}", std::process::id()));
        std::fs::DirBuilder::new()
            .mode(0o700)
            .recursive(true)
            .create(&dir)
            .map_err(|source| ActorError::Io {
                what: "creating",
                path: dir.clone(),
                source,
            })?;
        Ok(Scratch { dir })
    }

    pub(crate) fn write(&self, path: &Path, data: &[u8]) -> Result<(), ActorError> {
        use std::io::Write;
        let io = |source| ActorError::Io {
            what: "writing",
            path: path.to_path_buf(),
            source,
        };
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(path)
            .map_err(io)?;
        f.write_all(data).map_err(io)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
