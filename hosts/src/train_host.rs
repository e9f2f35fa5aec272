//! A rollout host's share of a training run (`skyfleet actor`, answered
//! `Train` by `skyfleet train --listen`): this host's daemon steps the
//! worlds of its range with its agent-workers over this host's iceoryx2, as
//! in a local run, and this process takes the learner's place here: it
//! reads what the learner would (observations, action records, boundary
//! observations, episode ends, window ends, and at each checkpoint the
//! worlds' states) and sends it up in order, and it publishes each version
//! the learner's host sends down as the learner would.

use crate::actor::{ListenerWatch, Scratch};
use crate::child::{dies_with_this_process, stop};
use crate::error::ActorError;
use crate::wire::{self, TrainShare, frame};
use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::AllocationStrategy;
use shm_schemas::run;
use shm_schemas::training::{
    WEIGHTS_LAST, checkpoint_folder, checkpoint_world_file, decode_weights_header,
};
use shm_schemas::transport::{self, WordsSubscriber};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The bridge's shortest and longest look between passes.
const IDLE_MIN: Duration = Duration::from_micros(200);
const IDLE_MAX: Duration = Duration::from_millis(5);

struct ShardIn {
    obs: WordsSubscriber,
    actions: WordsSubscriber,
    boundary: WordsSubscriber,
    outcomes: WordsSubscriber,
}

/// The local processes of this host's share: the daemon first.
struct Local {
    children: Vec<(String, Child)>,
}

/// What names this host's own run.
struct LocalRun<'a> {
    id: &'a str,
    token: &'a str,
    world: &'a std::path::Path,
    checkpoints: &'a std::path::Path,
}

impl Local {
    /// This host's daemon (its worlds of the share) and agent-workers.
    fn start(share: &TrainShare, workers: u32, this: &LocalRun<'_>) -> Result<Local, ActorError> {
        let bin = |name: &str| {
            std::env::current_exe()
                .ok()
                .and_then(|p| p.parent().map(|d| d.join(name)))
                .unwrap_or_else(|| PathBuf::from(name))
        };
        let spec = &share.spec;
        let mut children = Local {
            children: Vec::new(),
        };
        let mut spawn = |who: String, mut cmd: Command| -> Result<(), ActorError> {
            cmd.env(run::RUN_TOKEN_ENV, this.token)
                .stdin(Stdio::null())
                .stdout(Stdio::null());
            dies_with_this_process(&mut cmd);
            let child = cmd.spawn().map_err(|source| ActorError::Io {
                what: "starting",
                path: PathBuf::from(cmd.get_program()),
                source,
            })?;
            children.children.push((who, child));
            Ok(())
        };
        // Every value as `--flag=value`: nothing the listener sent can be a flag.
        let mut daemon = Command::new(bin("env-daemon"));
        daemon
            .arg(format!("--run-id={}", this.id))
            .arg(format!("--config={}", this.world.display()))
            .arg(format!("--workers={workers}"))
            .arg(format!("--envs={}", spec.worlds))
            .arg(format!("--world-range={}..{}", share.first, share.end))
            .arg(format!("--seed={}", spec.seed))
            .arg(format!("--policy-name={}", spec.policy))
            .arg(format!("--train-batch={}", spec.batch))
            .arg(format!("--stall-timeout-ms={}", spec.stall_timeout_ms));
        if spec.checkpoint_every > 0 {
            daemon
                .arg(format!("--checkpoint-dir={}", this.checkpoints.display()))
                .arg(format!("--checkpoint-every={}", spec.checkpoint_every));
        }
        if let Some((v, _)) = &share.resume {
            daemon.arg(format!("--resume-version={v}"));
        }
        spawn("this host's daemon".into(), daemon)?;
        for shard in 0..workers {
            let mut agent = Command::new(bin("agent-worker"));
            agent
                .arg(format!("--run-id={}", this.id))
                .arg(format!("--shard={shard}"))
                .arg(format!("--policy={}", spec.policy))
                .arg("--device=cpu")
                // A network follows the learner's versions; a fixed policy
                // (a benchmark's random agents) stamps the version asked for.
                .arg("--fixed-in-training");
            spawn(format!("the agent of shard {shard}"), agent)?;
        }
        Ok(children)
    }

    fn stop_all(&mut self) {
        for (_, c) in self.children.iter_mut().rev() {
            stop(c);
        }
    }
}

impl Drop for Local {
    fn drop(&mut self) {
        self.stop_all();
    }
}

/// The world's config and, resuming, this host's worlds' states, written
/// where the daemon reads them: (the config, the checkpoint folder).
fn write_share(share: &TrainShare, scratch: &Scratch) -> Result<(PathBuf, PathBuf), ActorError> {
    let world = scratch.dir.join("world.toml");
    scratch.write(&world, share.spec.world_toml.as_bytes())?;
    let checkpoints = scratch.dir.join("checkpoints");
    if let Some((v, states)) = &share.resume {
        std::fs::create_dir_all(checkpoint_folder(&checkpoints, *v)).map_err(|source| {
            ActorError::Io {
                what: "creating",
                path: checkpoints.clone(),
                source,
            }
        })?;
        for (w, text) in states {
            if !(share.first..share.end).contains(w) {
                return Err(ActorError::Refused(format!(
                    "a state of world {w}, not this host's"
                )));
            }
            scratch.write(
                &checkpoint_world_file(&checkpoints, *v, *w),
                text.as_bytes(),
            )?;
        }
    }
    Ok((world, checkpoints))
}

/// This host's part of a training run: the session, the run's and this
/// host's names, its agents, its share and its scratch folder.
#[derive(Clone, Copy)]
pub struct Hosting<'a> {
    pub session: &'a zenoh::Session,
    pub run: &'a str,
    pub host: &'a str,
    pub workers: u32,
    pub share: &'a TrainShare,
    pub scratch: &'a Scratch,
}

/// Plays `share` until the learner's last version; `Ok` once this host's
/// daemon ended well on it. A failure is told to the learner's host (a
/// `failed` frame with the reason) before it is returned.
pub fn play(h: &Hosting<'_>, watch: &mut ListenerWatch) -> Result<(), ActorError> {
    let up = h
        .session
        .declare_publisher(wire::train_up_key(h.run, h.host))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|source| ActorError::Send { source })?;
    let played = play_share(h, &up, watch);
    if let Err(e) = &played
        && !matches!(e, ActorError::ListenerLost | ActorError::Interrupted)
    {
        let mut f = Vec::new();
        frame::push(
            &mut f,
            frame::FAILED,
            &frame::bytes(e.to_string().as_bytes()),
        );
        let _ = up.put(wire::words_to_bytes(&f)).wait();
    }
    played
}

fn play_share(
    h: &Hosting<'_>,
    up: &zenoh::pubsub::Publisher<'_>,
    watch: &mut ListenerWatch,
) -> Result<(), ActorError> {
    let Hosting {
        session: s,
        run: run_name,
        host,
        workers,
        share,
        scratch,
    } = *h;
    let spec = &share.spec;
    let refused = |why: String| ActorError::Refused(why);
    crate::wire::PlaySpec::check_word("policy", &spec.policy).map_err(refused)?;
    if !(share.first < share.end && share.end <= spec.worlds) {
        return Err(refused(format!(
            "worlds {}..{} of a run of {}",
            share.first, share.end, spec.worlds
        )));
    }
    let _beating = crate::link::Beating::start(s, wire::train_host_beat_key(run_name, host))?;
    let learner_host = crate::link::Heard::listen(s, &wire::train_beat_key(run_name))?;
    let send = |words: &[u64]| {
        up.put(wire::words_to_bytes(words))
            .wait()
            .map_err(|source| ActorError::Send { source })
    };
    let (world, checkpoints) = write_share(share, scratch)?;

    // This host's run: its own name and token, the learner's place taken here.
    let local = format!("h{:x}{:x}", std::process::id(), nanos() & 0xff_ffff);
    transport::config()?;
    let token = run::fresh_run_token()?;
    let node = transport::node(&run::learner_node(&local))?;
    let weights_service = transport::create_weights(&node, &local, workers as usize + 1)?;
    let weights = weights_service
        .publisher_builder()
        .initial_max_slice_len(1 << 16)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(2)
        .create()
        .map_err(transport::ctx("creating the weights publisher"))?;
    let (wtx, wrx) = std::sync::mpsc::channel::<Vec<u8>>();
    let _down = s
        .declare_subscriber(wire::train_weights_key(run_name))
        .callback(move |sample| {
            let _ = wtx.send(sample.payload().to_bytes().into_owned());
        })
        .wait()
        .map_err(|source| ActorError::Send { source })?;

    let local_run = LocalRun {
        id: &local,
        token: &token,
        world: &world,
        checkpoints: &checkpoints,
    };
    let mut children = Local::start(share, workers, &local_run)?;

    // The learner's side of this host's run, as the learner joins one.
    let meta = {
        // The daemon's own end (a bad state file, say) ends the wait at once.
        let daemon = std::cell::RefCell::new(&mut children.children[0].1);
        let read = transport::read_meta_while(
            &node,
            &local,
            Duration::from_millis(run::PEER_START_MS),
            || matches!(daemon.borrow_mut().try_wait(), Ok(None)),
        );
        let ended = daemon.borrow_mut().try_wait().ok().flatten();
        match (read, ended) {
            (Ok(meta), _) => meta,
            (Err(_), Some(status)) => {
                return Err(ActorError::ChildStopped {
                    who: "this host's daemon".into(),
                    status: status.to_string(),
                });
            }
            (Err(e), None) => return Err(ActorError::DaemonNotStarted(e)),
        }
    };
    let differs = [
        (
            "wire schema version",
            meta.schema_version as u64,
            spec.schema_version as u64,
        ),
        (
            "observation layout hash",
            meta.layout_hash,
            spec.layout_hash,
        ),
        (
            "observation block's words",
            meta.obs_words as u64,
            spec.obs_words,
        ),
    ];
    if let Some(&(what, here, learner)) = differs.iter().find(|(_, a, b)| a != b) {
        return Err(ActorError::OtherBuild {
            what,
            here,
            learner,
        });
    }
    let sub = |name: String| -> Result<(transport::WordsService, WordsSubscriber), ActorError> {
        let service = transport::open_words(&node, &name)?;
        let sub = service
            .subscriber_builder()
            .create()
            .map_err(transport::ctx("a bridge subscriber"))?;
        Ok((service, sub))
    };
    let mut services = Vec::new();
    let mut shards = Vec::new();
    for shard in 0..meta.shards {
        let (a, obs) = sub(run::obs_service(&local, shard))?;
        let (b, actions) = sub(run::actions_service(&local, shard))?;
        let (c, boundary) = sub(run::boundary_service(&local, shard))?;
        let (d, outcomes) = sub(run::outcomes_service(&local, shard))?;
        services.extend([a, b, c, d]);
        shards.push(ShardIn {
            obs,
            actions,
            boundary,
            outcomes,
        });
    }
    let (e, window) = sub(run::window_service(&local))?;
    services.push(e);
    let mut ready = Vec::new();
    frame::push(&mut ready, frame::READY, &[]);
    send(&ready)?;
    eprintln!(
        "skyfleet-hosts actor {host}: training, worlds {}..{} of {}, {workers} agents",
        share.first, share.end, spec.worlds
    );

    let mut last = false;
    let mut last_look = Instant::now();
    let mut out = Vec::new();
    // Idle (the learner's update), this loop sleeps ever longer, up to
    // IDLE_MAX (its wake-ups would take the update's cores); the next
    // version wakes it at once.
    let mut idle = IDLE_MIN;
    let mut arrived: Option<Vec<u8>> = None;
    loop {
        let mut busy = false;
        for bytes in arrived.take().into_iter().chain(wrx.try_iter()) {
            let h =
                decode_weights_header(&bytes).map_err(|e| ActorError::BadWeights(e.to_string()))?;
            last |= h.flags & WEIGHTS_LAST != 0;
            transport::send_bytes(&weights, &bytes)?;
            busy = true;
        }
        drain(&shards, &mut out)?;
        if let Some(sample) = window
            .receive()
            .map_err(transport::ctx("receiving a window end"))?
        {
            // Everything of the window was sent before its end.
            drain(&shards, &mut out)?;
            let end: shm_schemas::training::WindowEnd =
                bytemuck::pod_read_unaligned(bytemuck::cast_slice(sample.payload()));
            let version = end.version + 1;
            if spec.checkpoint_every > 0 && version.is_multiple_of(spec.checkpoint_every) {
                for w in share.first..share.end {
                    let path = checkpoint_world_file(&checkpoints, version, w);
                    let data = std::fs::read(&path).map_err(|source| ActorError::Io {
                        what: "reading",
                        path,
                        source,
                    })?;
                    let mut body = vec![version, w as u64];
                    body.extend(frame::bytes(&data));
                    frame::push(&mut out, frame::STATE, &body);
                }
                // The learner's host keeps them; this host needs none after.
                let _ = std::fs::remove_dir_all(checkpoint_folder(&checkpoints, version));
            }
            frame::push(&mut out, frame::WINDOW, sample.payload());
        }
        if !out.is_empty() {
            busy = true;
            if let Err(e) = send(&out) {
                // A send fails once the link is gone: named as such.
                children.stop_all();
                let lost = learner_host.lost().then_some(ActorError::ListenerLost);
                return Err(watch.check().err().or(lost).unwrap_or(e));
            }
            out.clear();
        }
        if last_look.elapsed() > Duration::from_millis(run::LOOK_MS) {
            last_look = Instant::now();
            // A late reader of the weights gets the newest once the publisher looks.
            let _ = weights.update_connections();
            let lost = watch.check().and_then(|_| match learner_host.lost() {
                true => Err(ActorError::ListenerLost),
                false => Ok(()),
            });
            if let Err(e) = lost {
                children.stop_all();
                return Err(e);
            }
            for i in 0..children.children.len() {
                let (who, c) = &mut children.children[i];
                let Ok(Some(status)) = c.try_wait() else {
                    continue;
                };
                if i == 0 && status.success() && last {
                    // The last version's end: everything is up; the agents follow.
                    drain(&shards, &mut out)?;
                    frame::push(&mut out, frame::DONE, &[]);
                    send(&out)?;
                    let t0 = Instant::now();
                    while t0.elapsed() < Duration::from_millis(run::END_GRACE_MS)
                        && children.children[1..]
                            .iter_mut()
                            .any(|(_, c)| matches!(c.try_wait(), Ok(None)))
                    {
                        std::thread::sleep(Duration::from_millis(10));
                    }
                    drop(services);
                    return Ok(());
                }
                if i > 0 && status.success() && last {
                    continue;
                }
                let err = ActorError::ChildStopped {
                    who: who.clone(),
                    status: status.to_string(),
                };
                children.stop_all();
                return Err(err);
            }
        }
        idle = if busy {
            IDLE_MIN
        } else {
            (idle * 2).min(IDLE_MAX)
        };
        if idle == IDLE_MIN {
            transport::pause(&node, idle).map_err(|_| {
                children.stop_all();
                ActorError::Interrupted
            })?;
        } else {
            arrived = wrx.recv_timeout(idle).ok();
        }
    }
}

/// Everything waiting in the shards' streams, as frames onto `out` (each
/// sample copied once, straight into its frame).
fn drain(shards: &[ShardIn], out: &mut Vec<u64>) -> Result<(), ActorError> {
    for sh in shards {
        for (tag, s, what) in [
            (frame::OBS, &sh.obs, "observations"),
            (frame::ACTIONS, &sh.actions, "action records"),
            (frame::BOUNDARY, &sh.boundary, "boundary observations"),
            (frame::ENDS, &sh.outcomes, "episode ends"),
        ] {
            let at = out.len();
            out.extend([tag, 0]);
            while let Some(sample) = s.receive().map_err(transport::ctx(what))? {
                out.extend_from_slice(sample.payload());
            }
            match out.len() - at - 2 {
                0 => out.truncate(at),
                len => out[at + 1] = len as u64,
            }
        }
    }
    Ok(())
}

fn nanos() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos() as u64)
}
