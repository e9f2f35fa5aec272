//! Zenoh sessions as a run opens them: peer to peer, no multicast or
//! gossip scouting (only the endpoints named), nothing listening unless
//! `--listen` says so, user-password authentication with the run's secret
//! (the listener checks each host that opens a session), and a short lease
//! so that a cut link is noticed in seconds.

use crate::error::LinkError;
use crate::secret::{Dictionary, Secret, USER};
use std::sync::atomic::{AtomicU64, Ordering};
use zenoh::Wait;

/// A link's lease (ms): a host whose link is cut is noticed within it.
pub const LEASE_MS: u64 = 3_000;

/// The longest a send may wait for room in a link's queue (ms) before the
/// link is taken for dead.
pub const BLOCK_BEFORE_CLOSE_MS: u64 = 2_000;

/// An open session and the dictionary file it checks credentials against.
pub struct Link {
    pub session: zenoh::Session,
    _dictionary: Dictionary,
}

/// Where this side of the link stands.
pub enum Side<'a> {
    /// Accepts hosts on this endpoint.
    Listen(&'a str),
    /// Opens a session with the listener on this endpoint, trying for `timeout_ms`.
    Connect { endpoint: &'a str, timeout_ms: u64 },
}

fn set(config: &mut zenoh::Config, key: &str, value: String) -> Result<(), LinkError> {
    config
        .insert_json5(key, &value)
        .map_err(|source| LinkError::Config {
            what: format!("{key} = {value}"),
            source,
        })
}

fn json(s: &str) -> String {
    serde_json::to_string(s).expect("a string serialises")
}

pub fn open(side: Side<'_>, secret: &Secret) -> Result<Link, LinkError> {
    let dictionary = secret.dictionary()?;
    let mut c = zenoh::Config::default();
    set(&mut c, "mode", json("peer"))?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "transport/link/tx/lease", LEASE_MS.to_string())?;
    // A blocked send (a full queue on a cut link) closes the session after
    // this long, not Zenoh's 5 s: the loss is then noticed within 5 s.
    set(
        &mut c,
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        (BLOCK_BEFORE_CLOSE_MS * 1000).to_string(),
    )?;
    set(&mut c, "transport/auth/usrpwd/user", json(USER))?;
    set(
        &mut c,
        "transport/auth/usrpwd/password",
        json(&secret.password),
    )?;
    set(
        &mut c,
        "transport/auth/usrpwd/dictionary_file",
        json(&dictionary.path.display().to_string()),
    )?;
    let endpoint = match side {
        Side::Listen(e) => {
            set(&mut c, "listen/endpoints", format!("[{}]", json(e)))?;
            set(&mut c, "connect/endpoints", "[]".into())?;
            e
        }
        Side::Connect {
            endpoint,
            timeout_ms,
        } => {
            // A peer listens on every address by default: this one does not.
            set(&mut c, "listen/endpoints", "[]".into())?;
            set(&mut c, "connect/endpoints", format!("[{}]", json(endpoint)))?;
            set(&mut c, "connect/timeout_ms", timeout_ms.to_string())?;
            set(&mut c, "connect/exit_on_failure", "true".into())?;
            endpoint
        }
    };
    let session = zenoh::open(c).wait().map_err(|source| LinkError::Open {
        endpoint: endpoint.to_string(),
        source,
    })?;
    Ok(Link {
        session,
        _dictionary: dictionary,
    })
}

/// Maps a Zenoh declaration's error to what was declared.
pub fn declaring(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> LinkError {
    let what = what.into();
    move |source| LinkError::Declare { what, source }
}

/// Sessions this process refused in Zenoh's handshake: a host without the
/// run's password (none, or another). Zenoh tells the application nothing
/// of them; it logs each failed accept as a debug event naming the
/// authentication step that failed, which [`count_refused_sessions`] counts.
static REFUSED_SESSIONS: AtomicU64 = AtomicU64::new(0);

/// How many sessions were refused so far (after [`count_refused_sessions`]).
pub fn refused_sessions() -> u64 {
    REFUSED_SESSIONS.load(Ordering::SeqCst)
}

/// Where Zenoh logs a failed accept (zenoh-transport 1.10's
/// `unicast::establishment::accept`), and the words its authentication
/// steps' errors start with.
const ACCEPT_TARGET: &str = "zenoh_transport::unicast::establishment::accept";
const AUTH_STEPS: [&str; 2] = ["UsrPwd extension", "Auth extension"];

/// A tracing subscriber that sees only Zenoh's failed-accept events (every
/// other callsite stays disabled, so costs nothing) and counts those that
/// an authentication step refused.
struct RefusalCounter;

struct Message(String);

impl tracing::field::Visit for Message {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

impl tracing::Subscriber for RefusalCounter {
    fn register_callsite(
        &self,
        m: &'static tracing::Metadata<'static>,
    ) -> tracing::subscriber::Interest {
        if self.enabled(m) {
            tracing::subscriber::Interest::always()
        } else {
            tracing::subscriber::Interest::never()
        }
    }

    fn enabled(&self, m: &tracing::Metadata<'_>) -> bool {
        m.is_event() && m.target() == ACCEPT_TARGET && *m.level() == tracing::Level::DEBUG
    }

    fn max_level_hint(&self) -> Option<tracing::level_filters::LevelFilter> {
        Some(tracing::level_filters::LevelFilter::DEBUG)
    }

    fn new_span(&self, _: &tracing::span::Attributes<'_>) -> tracing::span::Id {
        tracing::span::Id::from_u64(1)
    }

    fn record(&self, _: &tracing::span::Id, _: &tracing::span::Record<'_>) {}

    fn record_follows_from(&self, _: &tracing::span::Id, _: &tracing::span::Id) {}

    fn event(&self, event: &tracing::Event<'_>) {
        let mut message = Message(String::new());
        event.record(&mut message);
        if AUTH_STEPS.iter().any(|s| message.0.contains(s)) {
            REFUSED_SESSIONS.fetch_add(1, Ordering::SeqCst);
        }
    }

    fn enter(&self, _: &tracing::span::Id) {}

    fn exit(&self, _: &tracing::span::Id) {}
}

/// Starts counting refused sessions ([`refused_sessions`]): a listening
/// process calls it once, before it opens its session.
pub fn count_refused_sessions() {
    let _ = tracing::subscriber::set_global_default(RefusalCounter);
}

/// The other side's liveliness token, as this side sees it.
pub struct Liveliness {
    sub: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    pub seen_once: bool,
    pub lost: bool,
}

impl Liveliness {
    pub fn watch(s: &zenoh::Session, key: &str) -> Result<Liveliness, LinkError> {
        let sub = s
            .liveliness()
            .declare_subscriber(key)
            .history(true)
            .wait()
            .map_err(declaring(format!("the liveliness of {key}")))?;
        Ok(Liveliness {
            sub,
            seen_once: false,
            lost: false,
        })
    }

    fn look(&mut self) {
        while let Ok(Some(sample)) = self.sub.try_recv() {
            match sample.kind() {
                zenoh::sample::SampleKind::Put => self.seen_once = true,
                zenoh::sample::SampleKind::Delete => self.lost = true,
            }
        }
    }

    /// Whether the token is there now.
    pub fn seen(&mut self) -> bool {
        self.look();
        self.seen_once && !self.lost
    }

    /// Whether the token was there and is gone.
    pub fn gone(&mut self) -> bool {
        self.look();
        self.lost
    }
}

/// How often a training run's sides beat to each other (ms).
pub const BEAT_MS: u64 = 500;

/// Beats on a key every [`BEAT_MS`], from a thread of its own, until
/// dropped. A side that hears no beat for [`LEASE_MS`] takes the other for
/// lost: Zenoh's own notice of a cut link can wait for a socket's linger
/// (10 s) when the link was busy as it went down.
pub struct Beating {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Beating {
    pub fn start(s: &zenoh::Session, key: String) -> Result<Beating, LinkError> {
        let publisher = s
            .declare_publisher(key.clone())
            // A beat never waits for room, and goes ahead of the data
            // (its own queue): on a busy link it is not silence.
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .priority(zenoh::qos::Priority::RealTime)
            .express(true)
            .wait()
            .map_err(declaring(format!("the beat on {key}")))?;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stopping = stop.clone();
        let thread = std::thread::spawn(move || {
            while !stopping.load(Ordering::SeqCst) {
                let _ = publisher.put(Vec::<u8>::new()).wait();
                std::thread::sleep(std::time::Duration::from_millis(BEAT_MS));
            }
        });
        Ok(Beating {
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for Beating {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// When the other side's beats last came (kept by Zenoh's own thread, so
/// a busy reader is never taken for a silent peer).
pub struct Heard {
    /// Milliseconds after `t0` of the last beat; 0 before the first.
    last_ms: std::sync::Arc<AtomicU64>,
    t0: std::time::Instant,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Heard {
    pub fn listen(s: &zenoh::Session, key: &str) -> Result<Heard, LinkError> {
        let last_ms = std::sync::Arc::new(AtomicU64::new(0));
        let t0 = std::time::Instant::now();
        let last = last_ms.clone();
        let sub = s
            .declare_subscriber(key)
            .callback(move |_| {
                last.store((t0.elapsed().as_millis() as u64).max(1), Ordering::SeqCst);
            })
            .wait()
            .map_err(declaring(format!("the beats on {key}")))?;
        Ok(Heard {
            last_ms,
            t0,
            _sub: sub,
        })
    }

    /// Whether beats came and then none for [`LEASE_MS`].
    pub fn lost(&self) -> bool {
        let last = self.last_ms.load(Ordering::SeqCst);
        last > 0 && (self.t0.elapsed().as_millis() as u64).saturating_sub(last) > LEASE_MS
    }
}
