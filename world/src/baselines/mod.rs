//! The reference policies: random and greedy (POSG, from the observation
//! alone) and ODLA (centralised, from the full state).

pub mod assignment;
mod greedy;
mod odla;
mod random;

pub use greedy::Greedy;
pub use odla::Odla;
pub use random::RandomPolicy;
