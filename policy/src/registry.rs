//! Every policy a skyfleet binary plays, by its command-line name: the
//! baselines, then the networks of [`Architecture`]. Adding a network is a
//! line there; every binary's parsing and help follow from this one list.

use crate::{Architecture, NetPolicy, device};
use clap::builder::PossibleValue;
use std::path::Path;
use std::sync::LazyLock;
use world::Policy;

/// A policy by name (`random`, `greedy`, `odla` or a network).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyName {
    Random,
    Greedy,
    /// The centralised planner: it sees the whole state, so it plays
    /// in-process only (`eval`), never through agents.
    Odla,
    Net(Architecture),
}

static ALL: LazyLock<Vec<PolicyName>> = LazyLock::new(|| {
    [PolicyName::Random, PolicyName::Greedy, PolicyName::Odla]
        .into_iter()
        .chain(Architecture::ALL.map(PolicyName::Net))
        .collect()
});

impl PolicyName {
    pub fn all() -> &'static [PolicyName] {
        &ALL
    }

    pub fn name(self) -> &'static str {
        match self {
            PolicyName::Random => "random",
            PolicyName::Greedy => "greedy",
            PolicyName::Odla => "odla",
            PolicyName::Net(a) => a.name(),
        }
    }

    pub fn from_name(name: &str) -> Option<PolicyName> {
        Self::all().iter().copied().find(|p| p.name() == name)
    }

    pub fn architecture(self) -> Option<Architecture> {
        match self {
            PolicyName::Net(a) => Some(a),
            _ => None,
        }
    }

    /// The policy that decides from observations (a network gets `weights`,
    /// else the seeded initialisation `init_seed`, on `device_name`).
    pub fn posg(
        self,
        weights: Option<&Path>,
        device_name: &str,
        init_seed: u64,
    ) -> Result<Box<dyn Policy>, String> {
        match self {
            PolicyName::Random => Ok(Box::new(world::baselines::RandomPolicy)),
            PolicyName::Greedy => Ok(Box::new(world::baselines::Greedy)),
            PolicyName::Odla => Err(
                "odla is a centralised planner (it reads the whole state): it plays in \
                 `skyfleet eval`, not through agents"
                    .into(),
            ),
            PolicyName::Net(arch) => {
                let dev = device(device_name)?;
                let net =
                    NetPolicy::new(arch, weights, dev, init_seed).map_err(|e| e.to_string())?;
                Ok(Box::new(net))
            }
        }
    }

    /// Who decides in an in-process evaluation.
    pub fn controller(
        self,
        weights: Option<&Path>,
        device_name: &str,
        init_seed: u64,
    ) -> Result<world::Controller, String> {
        match self {
            PolicyName::Odla => world::Controller::baseline("odla"),
            other => other
                .posg(weights, device_name, init_seed)
                .map(world::Controller::Posg),
        }
    }
}

impl std::fmt::Display for PolicyName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl clap::ValueEnum for PolicyName {
    fn value_variants<'a>() -> &'a [Self] {
        Self::all()
    }
    fn to_possible_value(&self) -> Option<PossibleValue> {
        Some(PossibleValue::new(self.name()))
    }
}

impl clap::ValueEnum for Architecture {
    fn value_variants<'a>() -> &'a [Self] {
        &Architecture::ALL
    }
    fn to_possible_value(&self) -> Option<PossibleValue> {
        Some(PossibleValue::new(self.name()))
    }
}

impl std::fmt::Display for Architecture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    #[test]
    fn every_name_parses_back_and_the_networks_follow_architecture() {
        for p in PolicyName::all() {
            assert_eq!(PolicyName::from_name(p.name()), Some(*p));
            assert_eq!(PolicyName::from_str(p.name(), false), Ok(*p));
        }
        assert_eq!(PolicyName::all().len(), 3 + Architecture::ALL.len());
        assert!(PolicyName::from_str("hetgat-encdec-masked-dself", false).is_ok());
        assert!(PolicyName::from_str("nope", false).is_err());
        assert!(PolicyName::Odla.posg(None, "cpu", 0).is_err());
    }
}
