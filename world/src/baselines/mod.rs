//! The reference policies: random and greedy (POSG, from the observation
//! alone) and ODLA (centralised, from the full state).

pub mod assignment;
mod greedy;
mod odla;
mod random;

pub use greedy::Greedy;
pub use odla::Odla;
pub use random::RandomPolicy;

/// The reference policies by name: the one list every binary's names,
/// parsing and help come from (`policy::PolicyName` adds the networks).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Baseline {
    Random,
    Greedy,
    Odla,
}

impl Baseline {
    pub const ALL: [Baseline; 3] = [Baseline::Random, Baseline::Greedy, Baseline::Odla];

    pub fn name(self) -> &'static str {
        match self {
            Baseline::Random => "random",
            Baseline::Greedy => "greedy",
            Baseline::Odla => "odla",
        }
    }

    pub fn from_name(name: &str) -> Option<Baseline> {
        Baseline::ALL.into_iter().find(|b| b.name() == name)
    }
}
