//! Every policy a skyfleet binary plays, by its command-line name: the
//! baselines, then the networks of [`Architecture`]. Adding a network is a
//! line there; every binary's parsing and help follow from this one list.

use crate::{ActionRule, Architecture, DeviceError, NetPolicy, WeightsError, device};
use clap::builder::PossibleValue;
use std::path::{Path, PathBuf};
use std::sync::LazyLock;
use world::Policy;
use world::baselines::Baseline;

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
            PolicyName::Random => Baseline::Random.name(),
            PolicyName::Greedy => Baseline::Greedy.name(),
            PolicyName::Odla => Baseline::Odla.name(),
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
    /// else the seeded initialisation `init_seed`, on `device_name`, and
    /// decides by `rule`).
    pub fn posg(
        self,
        weights: Option<&Path>,
        device_name: &str,
        init_seed: u64,
        rule: ActionRule,
    ) -> Result<Box<dyn Policy>, PolicyError> {
        self.check_rule(rule)?;
        match self {
            PolicyName::Random => Ok(Box::new(world::baselines::RandomPolicy)),
            PolicyName::Greedy => Ok(Box::new(world::baselines::Greedy)),
            PolicyName::Odla => Err(PolicyError::OdlaAsAgent),
            PolicyName::Net(arch) => {
                let dev = device(device_name)?;
                let net = NetPolicy::new(arch, weights, dev, init_seed)?;
                Ok(Box::new(net.deciding_by(rule)))
            }
        }
    }

    /// Who decides in an in-process evaluation.
    pub fn controller(
        self,
        weights: Option<&Path>,
        device_name: &str,
        init_seed: u64,
        rule: ActionRule,
    ) -> Result<world::Controller, PolicyError> {
        self.check_rule(rule)?;
        match self {
            PolicyName::Odla => Ok(world::Controller::of(Baseline::Odla)),
            other => other
                .posg(weights, device_name, init_seed, rule)
                .map(world::Controller::Posg),
        }
    }

    /// A baseline has no distribution to take the mode of: refused, not ignored.
    fn check_rule(self, rule: ActionRule) -> Result<(), PolicyError> {
        if rule == ActionRule::Sample || self.architecture().is_some() {
            return Ok(());
        }
        Err(PolicyError::ModeOfBaseline { policy: self })
    }
}

/// Why a named policy could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(
        "odla is a centralised planner (it reads the whole state): it plays in \
         `skyfleet eval`, not through agents"
    )]
    OdlaAsAgent,
    #[error("--actions mode applies to a network policy; {policy} decides by its own rule")]
    ModeOfBaseline { policy: PolicyName },
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
}

/// How a network policy is made, as every binary's command line says it
/// (flattened into skyfleet's commands and agent-worker).
#[derive(clap::Args, Clone, Debug)]
pub struct NetArgs {
    /// Weights for a network policy (burn's record file); without, a seeded random initialisation.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Where a network runs: cpu (burn's flex backend) | wgpu.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Seed of a network's random initialisation (without --weights).
    #[arg(long, default_value_t = 0)]
    pub init_seed: u64,
    /// How a network decides: sample (a draw from its distribution, as in
    /// training) | mode (its most probable depot).
    #[arg(long, value_enum, default_value_t = ActionRule::Sample)]
    pub actions: ActionRule,
}

impl NetArgs {
    /// The controller for `name`: ODLA, a baseline, or a network.
    pub fn controller(&self, name: PolicyName) -> Result<world::Controller, PolicyError> {
        name.controller(
            self.weights.as_deref(),
            &self.device,
            self.init_seed,
            self.actions,
        )
    }

    /// The policy `name` as an agent plays it.
    pub fn posg(&self, name: PolicyName) -> Result<Box<dyn Policy>, PolicyError> {
        name.posg(
            self.weights.as_deref(),
            &self.device,
            self.init_seed,
            self.actions,
        )
    }

    /// How reports name what played: the policy, and " (mode)" when a
    /// network played its mode.
    pub fn label(&self, name: PolicyName) -> String {
        match self.actions {
            ActionRule::Sample => name.name().to_string(),
            ActionRule::Mode => format!("{} (mode)", name.name()),
        }
    }

    /// The network `arch` itself (its weights can be swapped later).
    pub fn network(&self, arch: Architecture) -> Result<NetPolicy, PolicyError> {
        let net = NetPolicy::new(
            arch,
            self.weights.as_deref(),
            device(&self.device)?,
            self.init_seed,
        )?;
        Ok(net.deciding_by(self.actions))
    }

    /// The same arguments for another binary (agent-worker).
    pub fn as_args(&self) -> Vec<String> {
        let mut args = Vec::new();
        if let Some(w) = &self.weights {
            args.extend(["--weights".to_string(), w.display().to_string()]);
        }
        args.extend(["--device".to_string(), self.device.clone()]);
        args.extend(["--init-seed".to_string(), self.init_seed.to_string()]);
        if self.actions == ActionRule::Mode {
            args.extend(["--actions".to_string(), "mode".to_string()]);
        }
        args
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
        assert!(
            PolicyName::Odla
                .posg(None, "cpu", 0, ActionRule::Sample)
                .is_err()
        );
    }
}
