//! The learner: multi-agent PPO for the policy every vehicle shares (CTDE).
//! It reads the daemon's observation graphs and the workers' action
//! records straight from shared memory, joins them into sequences, trains,
//! and publishes each new version's weights back to the workers.
//!
//! A window (one synchronous PPO batch) reads top to bottom in `main.rs`:
//! collect ([`source`]) -> join and advantages ([`buffer`], [`gae`]) ->
//! epochs of minibatches ([`ppo`], [`loss`]) -> publish ([`source::Source::publish`]).

pub mod alive;
pub mod buffer;
pub mod checkpoint;
pub mod config;
pub mod gae;
pub mod loss;
pub mod ppo;
pub mod report;
pub mod source;
pub mod tensorboard;
pub mod trainer;

pub use config::{SPEC_DECISIONS, TrainConfig};
