//! The services of one run, their names, event ids and handshake messages.
//! Every name carries the run id, so two runs on one machine never meet.

use serde::{Deserialize, Serialize};

/// How long the daemon waits for an observation's action before it plays
/// the fallback, unless told otherwise (`--action-timeout-ms`).
pub const ACTION_TIMEOUT_MS: u64 = 2_000;
/// How long the daemon waits for every agent's hello, and an agent for the
/// run's metadata, unless told otherwise.
pub const HELLO_TIMEOUT_MS: u64 = 30_000;
/// An agent that is sent observations and answers nothing for this long
/// (and at least four action timeouts) is hung: the run names it and stops.
pub const STALL_TIMEOUT_MS: u64 = 10_000;

/// A stall bound [`check_stall_timeout`] refuses.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "--stall-timeout-ms = {ms} is out of range: allowed {least}.. \
     (at least 1000 and the action timeout)"
)]
pub struct StallTimeoutError {
    pub ms: u64,
    pub least: u64,
}

/// Refuses a stall bound below a second (a dead agent, noticed in 0.4 s,
/// could read as hung) or below the action timeout. The launcher and the
/// daemon both check with it.
pub fn check_stall_timeout(ms: u64, action_timeout_ms: u64) -> Result<(), StallTimeoutError> {
    let least = 1000.max(action_timeout_ms);
    if ms < least {
        return Err(StallTimeoutError { ms, least });
    }
    Ok(())
}
/// The daemon beats on `heartbeat` this often while it runs.
pub const HEARTBEAT_MS: u64 = 200;
/// A daemon alive in the node list that has not beaten for this long is
/// hung or stopped (SIGSTOP): its agents and launcher stop.
pub const DAEMON_SILENCE_MS: u64 = 5_000;
/// A watcher whose own looks come further apart than this was itself held
/// (a long step, the machine paused, the whole run stopped with Ctrl-Z):
/// its silence clocks start again rather than count the pause. Every
/// watcher of signs of life follows it (heartbeat readers, the daemon's
/// thread watch, the launcher's learner watch).
pub const WATCHER_HELD_MS: u64 = 1_000;

/// Every watcher of another process's node (an agent or the learner of
/// the daemon's, the launcher of the daemon's heartbeat) looks this often;
/// the daemon looks at its agents and its learner every
/// [`DAEMON_LOOK_MS`], and takes one missing from two looks in a row for
/// lost. Together with [`DAEMON_SILENCE_MS`] and [`WATCHER_HELD_MS`], the
/// bounds every liveness watch of a run uses.
pub const LOOK_MS: u64 = 250;
/// How often the daemon looks at its agents' and learner's nodes.
pub const DAEMON_LOOK_MS: u64 = 200;
/// How long a process waits at its start for a peer's first sign (the
/// run's metadata, the learner's weights service).
pub const PEER_START_MS: u64 = 60_000;
/// A service not there yet is taken for its creator's death only after
/// this long, and only if the creator is then not alive (it may be starting).
pub const CREATOR_GRACE_MS: u64 = 1_000;
/// A daemon missing from the node list may have said STOP just before it
/// left: an agent reads its events once more after this long.
pub const STOP_IN_FLIGHT_MS: u64 = 100;
/// How long an agent of a training run waits for a version an
/// observation asks for.
pub const VERSION_WAIT_MS: u64 = 120_000;
/// How long a launcher gives the processes it started to end once told to
/// (SIGINT, SIGTERM, or the daemon's STOP to its agents) before it kills
/// them or goes on without them.
pub const STOP_GRACE_MS: u64 = 3_000;
/// How long the training launcher reads an ended learner's last lines, and
/// then waits for the daemon and the agents to end on its last version.
pub const END_GRACE_MS: u64 = 5_000;
/// How long a learner that has nothing more to collect waits for the daemon
/// to read its last version and end.
pub const DAEMON_END_MS: u64 = 30_000;

/// The one silence clock every liveness watch of a run keeps (an agent's
/// and the launcher's on the daemon's heartbeat, the daemon's on its
/// threads' pulses, the launcher's on the learner's lines and stopped
/// state): how long since the last look that saw a sign of life. A look
/// further than [`WATCHER_HELD_MS`] after the one before starts the clock
/// again: the watcher itself was held (a long step, the machine paused,
/// the whole run stopped with Ctrl-Z), and a pause of its own is nobody's
/// silence.
#[derive(Clone, Copy, Debug)]
pub struct Silence {
    since: std::time::Instant,
    last_look: std::time::Instant,
}

impl Silence {
    /// A clock that starts now.
    pub fn new(now: std::time::Instant) -> Silence {
        Silence {
            since: now,
            last_look: now,
        }
    }

    /// One look at `now`; `sign`: a sign of life came since the last look.
    /// Returns how long the watched has been silent.
    pub fn look(&mut self, now: std::time::Instant, sign: bool) -> std::time::Duration {
        let held = now.saturating_duration_since(self.last_look)
            > std::time::Duration::from_millis(WATCHER_HELD_MS);
        self.last_look = now;
        if sign || held {
            self.since = now;
        }
        now.saturating_duration_since(self.since)
    }
}

/// The environment variable through which a launcher hands the daemon and
/// each agent it starts the run's secret; an agent's hello carries it, and
/// the daemon refuses (and counts) a hello without it.
pub const RUN_TOKEN_ENV: &str = "SKYFLEET_RUN_TOKEN";

/// This process's run token (empty when it was started without one).
pub fn run_token_from_env() -> String {
    std::env::var(RUN_TOKEN_ENV).unwrap_or_default()
}

/// The kernel's random source could not be read for a run token.
#[derive(Debug, thiserror::Error)]
#[error("reading /dev/urandom for the run token: {0}")]
pub struct TokenError(#[source] pub std::io::Error);

/// A fresh run token: 128 bits from the kernel's random source, as hex.
pub fn fresh_run_token() -> Result<String, TokenError> {
    use std::io::Read;
    let mut bytes = [0u8; 16];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .map_err(TokenError)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Event id on `obs-ready`: new observations wait in the shard's `obs` service.
pub const EVENT_OBS_READY: usize = 1;
/// Event id on `obs-ready`: the run is over; agents exit.
pub const EVENT_STOP: usize = 2;
/// Event id on `actions-ready`: new action batches wait in `actions`.
pub const EVENT_ACTIONS_READY: usize = 1;

/// The longest a process of a run polls for its peer's answer before it
/// sleeps on the peer's event (`env-daemon --spin-us`, the Python envs'
/// `spin_us` and `daemon_spin_us`), in microseconds.
pub const MAX_SPIN_US: u64 = 10_000;

/// The most shards (agent processes) a run may have, and worlds.
pub const MAX_SHARDS: u32 = 256;
pub const MAX_WORLDS: u32 = 65_536;

/// u64 words of one action record in an `actions` sample.
pub const ACTION_WORDS: usize = std::mem::size_of::<crate::ActionRecord>() / 8;

/// A run id is 1 to 32 characters of [A-Za-z0-9_-].
pub fn valid_run_id(run: &str) -> bool {
    !run.is_empty()
        && run.len() <= 32
        && run
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// Every service and node name of a run as a template (`{run}`: the run id,
/// `{shard}`: the shard), with the name the generated Python module gives it.
/// The functions below fill them in.
pub const NAME_TEMPLATES: &[(&str, &str)] = &[
    ("META_SERVICE", META_SERVICE),
    ("HEARTBEAT_SERVICE", HEARTBEAT_SERVICE),
    ("HELLO_SERVICE", HELLO_SERVICE),
    ("OBS_SERVICE", OBS_SERVICE),
    ("OBS_READY_EVENT", OBS_READY_EVENT),
    ("ACTIONS_SERVICE", ACTIONS_SERVICE),
    ("ACTIONS_READY_EVENT", ACTIONS_READY_EVENT),
    ("OUTCOMES_SERVICE", OUTCOMES_SERVICE),
    ("BOUNDARY_SERVICE", BOUNDARY_SERVICE),
    ("WINDOW_SERVICE", WINDOW_SERVICE),
    ("WEIGHTS_SERVICE", WEIGHTS_SERVICE),
    ("LEARNER_NODE", LEARNER_NODE),
    ("DAEMON_NODE", DAEMON_NODE),
    ("AGENT_NODE", AGENT_NODE),
];

const META_SERVICE: &str = "skyfleet/{run}/meta";
/// The daemon's heartbeat: a counter, history 1.
const HEARTBEAT_SERVICE: &str = "skyfleet/{run}/heartbeat";
const HELLO_SERVICE: &str = "skyfleet/{run}/hello";
const OBS_SERVICE: &str = "skyfleet/{run}/shard/{shard}/obs";
const OBS_READY_EVENT: &str = "skyfleet/{run}/shard/{shard}/obs-ready";
const ACTIONS_SERVICE: &str = "skyfleet/{run}/shard/{shard}/actions";
const ACTIONS_READY_EVENT: &str = "skyfleet/{run}/shard/{shard}/actions-ready";
/// Training and batched runs: the daemon's episode ends of a shard.
const OUTCOMES_SERVICE: &str = "skyfleet/{run}/shard/{shard}/outcomes";
/// Training only: a shard's boundary observations at a window's close.
const BOUNDARY_SERVICE: &str = "skyfleet/{run}/shard/{shard}/boundary";
/// Training only: the daemon's window ends.
const WINDOW_SERVICE: &str = "skyfleet/{run}/window";
/// Training only: the learner's weights, one sample a policy version.
const WEIGHTS_SERVICE: &str = "skyfleet/{run}/weights";
const LEARNER_NODE: &str = "skyfleet/{run}/learner";
const DAEMON_NODE: &str = "skyfleet/{run}/daemon";
const AGENT_NODE: &str = "skyfleet/{run}/agent/{shard}";

fn fill(template: &str, run: &str) -> String {
    template.replace("{run}", run)
}

fn fill_shard(template: &str, run: &str, shard: u32) -> String {
    fill(template, run).replace("{shard}", &shard.to_string())
}

pub fn meta_service(run: &str) -> String {
    fill(META_SERVICE, run)
}
pub fn heartbeat_service(run: &str) -> String {
    fill(HEARTBEAT_SERVICE, run)
}
pub fn hello_service(run: &str) -> String {
    fill(HELLO_SERVICE, run)
}
pub fn obs_service(run: &str, shard: u32) -> String {
    fill_shard(OBS_SERVICE, run, shard)
}
pub fn obs_ready_event(run: &str, shard: u32) -> String {
    fill_shard(OBS_READY_EVENT, run, shard)
}
pub fn actions_service(run: &str, shard: u32) -> String {
    fill_shard(ACTIONS_SERVICE, run, shard)
}
pub fn actions_ready_event(run: &str, shard: u32) -> String {
    fill_shard(ACTIONS_READY_EVENT, run, shard)
}
pub fn outcomes_service(run: &str, shard: u32) -> String {
    fill_shard(OUTCOMES_SERVICE, run, shard)
}
pub fn boundary_service(run: &str, shard: u32) -> String {
    fill_shard(BOUNDARY_SERVICE, run, shard)
}
pub fn window_service(run: &str) -> String {
    fill(WINDOW_SERVICE, run)
}
pub fn weights_service(run: &str) -> String {
    fill(WEIGHTS_SERVICE, run)
}
pub fn learner_node(run: &str) -> String {
    fill(LEARNER_NODE, run)
}
pub fn daemon_node(run: &str) -> String {
    fill(DAEMON_NODE, run)
}
pub fn agent_node(run: &str, shard: u32) -> String {
    fill_shard(AGENT_NODE, run, shard)
}

/// Published once by the daemon (history 1) before anything else: what an
/// agent must know, and check, before it subscribes to its shard.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunMeta {
    pub run_id: String,
    pub schema_version: u32,
    pub layout_hash: u64,
    /// u64 words of every observation sample.
    pub obs_words: usize,
    pub cap_vehicles: u16,
    pub cap_depots: u16,
    pub cap_payloads: u16,
    pub shards: u32,
    pub worlds: u32,
    pub n_vehicles: u32,
    pub n_depots: u32,
    pub seed: u64,
    pub episodes: u64,
    /// The run's whole config, as TOML.
    pub config_toml: String,
    /// A training run: observations carry the policy version that must
    /// answer them, and agents take each version's weights from `weights`.
    #[serde(default)]
    pub trains: bool,
    /// A batched run (`env-daemon --batched`): each `obs` sample holds
    /// every observation a pass over the shard's worlds produced, blocks
    /// back to back, and `outcomes` carries every ended episode.
    #[serde(default)]
    pub batched: bool,
    /// The index of the run's first episode (episodes first..first + episodes).
    #[serde(default)]
    pub first_episode: u64,
}

/// Sent once by each agent on `hello` after it has opened its shard's services.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    pub run_id: String,
    pub shard: u32,
    pub schema_version: u32,
    pub layout_hash: u64,
    pub pid: u32,
    /// A free-form name of the agent program.
    pub agent: String,
    /// The run's secret as the launcher handed it ([`RUN_TOKEN_ENV`]).
    #[serde(default)]
    pub token: String,
}

impl Hello {
    /// This build's hello for `shard` of run `run_id`.
    pub fn new(run_id: &str, shard: u32, agent: &str) -> Hello {
        Hello {
            run_id: run_id.into(),
            shard,
            schema_version: crate::SCHEMA_VERSION,
            layout_hash: crate::LAYOUT_HASH,
            pid: std::process::id(),
            agent: agent.into(),
            token: run_token_from_env(),
        }
    }

    /// Why this agent cannot join the run, if it cannot.
    pub fn mismatch(&self, meta: &RunMeta) -> Option<String> {
        if self.run_id != meta.run_id {
            return Some(format!(
                "agent of shard {} is for run {}, not {}",
                self.shard, self.run_id, meta.run_id
            ));
        }
        if self.shard >= meta.shards {
            return Some(format!(
                "agent names shard {}, but the run has {} shards",
                self.shard, meta.shards
            ));
        }
        check_schema(
            self.schema_version,
            self.layout_hash,
            meta.schema_version,
            meta.layout_hash,
        )
        .map(|e| {
            format!(
                "agent `{}` of shard {} (pid {}): {e}",
                self.agent, self.shard, self.pid
            )
        })
    }
}

/// The handshake's check, the same words on both sides.
pub fn check_schema(
    theirs_version: u32,
    theirs_hash: u64,
    ours_version: u32,
    ours_hash: u64,
) -> Option<String> {
    if theirs_version != ours_version {
        return Some(format!(
            "schema version mismatch: agent speaks {theirs_version}, daemon speaks {ours_version}"
        ));
    }
    if theirs_hash != ours_hash {
        return Some(format!(
            "layout hash mismatch: agent has {theirs_hash:#018x}, daemon has {ours_hash:#018x}"
        ));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_silence_restarts_with_a_sign_and_after_a_held_watcher() {
        use std::time::{Duration, Instant};
        let t0 = Instant::now();
        let ms = |n| t0 + Duration::from_millis(n);
        let mut s = Silence::new(t0);
        assert_eq!(s.look(ms(200), false), Duration::from_millis(200));
        assert_eq!(s.look(ms(400), true), Duration::ZERO);
        assert_eq!(s.look(ms(600), false), Duration::from_millis(200));
        assert_eq!(s.look(ms(800), false), Duration::from_millis(400));
        // The watcher was held for 5 s: its own pause is no silence.
        assert_eq!(s.look(ms(5800), false), Duration::ZERO);
        assert_eq!(s.look(ms(6000), false), Duration::from_millis(200));
    }

    #[test]
    fn run_ids_and_names() {
        assert!(valid_run_id("abc-12_X"));
        assert!(!valid_run_id(""));
        assert!(!valid_run_id("a/b"));
        assert!(!valid_run_id(&"x".repeat(33)));
        assert_eq!(obs_service("r1", 3), "skyfleet/r1/shard/3/obs");
        assert_eq!(ACTION_WORDS, 5);
    }

    #[test]
    fn handshake_refuses_other_versions_and_hashes() {
        let meta = RunMeta {
            run_id: "r".into(),
            schema_version: 1,
            layout_hash: 7,
            obs_words: 10,
            cap_vehicles: 1,
            cap_depots: 1,
            cap_payloads: 1,
            shards: 2,
            worlds: 2,
            n_vehicles: 1,
            n_depots: 1,
            seed: 0,
            episodes: 1,
            config_toml: String::new(),
            trains: false,
            batched: false,
            first_episode: 0,
        };
        let ok = Hello {
            run_id: "r".into(),
            shard: 1,
            schema_version: 1,
            layout_hash: 7,
            pid: 1,
            agent: "a".into(),
            token: String::new(),
        };
        assert_eq!(ok.mismatch(&meta), None);
        let e = Hello {
            layout_hash: 8,
            ..ok.clone()
        }
        .mismatch(&meta)
        .unwrap();
        assert!(e.contains("layout hash mismatch"), "{e}");
        let e = Hello {
            schema_version: 2,
            ..ok.clone()
        }
        .mismatch(&meta)
        .unwrap();
        assert!(e.contains("schema version mismatch"), "{e}");
        assert!(
            Hello { shard: 2, ..ok }
                .mismatch(&meta)
                .unwrap()
                .contains("2 shards")
        );
    }
}
