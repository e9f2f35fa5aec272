//! What a run's daemon reports when it ends: the refusals it counted and
//! its result line, typed on both sides of the process boundary.

use serde::{Deserialize, Serialize};

/// Records refused from agents, by kind, plus the actions that never came.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rejections {
    pub unknown_world: u64,
    pub unknown_vehicle: u64,
    pub bad_depot: u64,
    pub duplicate: u64,
    /// For an episode, vehicle or decision not awaited now (late or unsolicited).
    pub late: u64,
    pub malformed: u64,
    /// Observations not answered within the action timeout (fallback applied).
    pub missing: u64,
    /// Hellos refused: not JSON, without the run's token, for a shard that
    /// does not exist or already has its agent.
    pub bad_hello: u64,
    /// Observations not delivered to a reader whose buffer was full (an
    /// agent that stopped reading; its decisions then fall back as missing).
    pub undelivered: u64,
    #[serde(skip)]
    logged: u64,
}

/// Why a record from an agent was refused (or an answer never came).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refusal {
    UnknownWorld,
    UnknownVehicle,
    BadDepot,
    Duplicate,
    Late,
    Malformed,
    Missing,
    BadHello,
    Undelivered,
}

impl Rejections {
    /// Counts a refusal and logs the first few on stderr.
    pub fn refuse(&mut self, kind: Refusal, what: String) {
        let counter = match kind {
            Refusal::UnknownWorld => &mut self.unknown_world,
            Refusal::UnknownVehicle => &mut self.unknown_vehicle,
            Refusal::BadDepot => &mut self.bad_depot,
            Refusal::Duplicate => &mut self.duplicate,
            Refusal::Late => &mut self.late,
            Refusal::Malformed => &mut self.malformed,
            Refusal::Missing => &mut self.missing,
            Refusal::BadHello => &mut self.bad_hello,
            Refusal::Undelivered => &mut self.undelivered,
        };
        *counter += 1;
        self.log(&format!("{kind:?}"), what);
    }

    fn log(&mut self, kind: &str, what: String) {
        if self.logged < 20 {
            eprintln!("env-daemon: refused ({kind}): {what}");
        } else if self.logged == 20 {
            eprintln!("env-daemon: further refusals are counted, not logged");
        }
        self.logged += 1;
    }
    pub fn add(&mut self, o: &Rejections) {
        self.unknown_world += o.unknown_world;
        self.unknown_vehicle += o.unknown_vehicle;
        self.bad_depot += o.bad_depot;
        self.duplicate += o.duplicate;
        self.late += o.late;
        self.malformed += o.malformed;
        self.missing += o.missing;
        self.bad_hello += o.bad_hello;
        self.undelivered += o.undelivered;
    }
    pub fn total(&self) -> u64 {
        self.unknown_world
            + self.unknown_vehicle
            + self.bad_depot
            + self.duplicate
            + self.late
            + self.malformed
            + self.missing
            + self.bad_hello
            + self.undelivered
    }
}

/// The daemon's answer, printed as one `result {json}` line on its stdout
/// and parsed by the launcher: `R` is the evaluation report (world's
/// `EvalReport`). Unknown or missing fields are an error, not a zero.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunResult<R> {
    pub report: R,
    pub rejected: Rejections,
    pub shards: u32,
    pub worlds: u32,
    pub threads: u32,
    /// World-timesteps whose observations went out and whose actions came back.
    pub round_trips: u64,
    /// Observations sent to agents; each becomes one applied decision (the
    /// agent's, or the fallback), so this equals the report's decisions.
    pub published: u64,
    /// Episodes whose books did not balance at their end (requests =
    /// delivered + queued + in flight; fleet reward = the vehicles' sum):
    /// must be 0.
    pub unbalanced_episodes: u64,
    /// Seconds of play (the handshake left out).
    pub seconds: f64,
}
