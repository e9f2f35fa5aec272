//! The world model of skyfleet, shared by the env-daemon, in-process
//! evaluation and the learner's periodic evaluation: the partially observable AAM game of
//! the paper as `SPEC.md` fixes it.
//!
//! Data flows one way: [`world`] (state and dynamics) -> [`observation`]
//! (the HIG of a deciding vehicle) -> [`policy`] (a depot) -> back to the
//! world; [`eval`] drives that loop in-process.

pub mod baselines;
pub mod cli;
pub mod config;
pub mod eval;
pub mod keyed;
pub mod observation;
pub mod policy;
pub mod replay;
pub mod world;

pub use config::{Config, ConfigError, Mode, Yield};
pub use eval::{
    Controller, EvalReport, MeanStd, ReportBuilder, Runner, UnknownBaseline, evaluate,
    evaluate_recording, evaluate_with,
};
pub use policy::{ActionChoice, Policy, decision_key};
pub use world::{
    Decision, EpisodeLine, EpisodeStats, RestoreError, StateError, World, WorldSnapshot,
};
