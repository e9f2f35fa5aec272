//! What a decentralised policy is: one observation in, one depot out.

use shm_schemas::ObsReader;

/// One policy's answer to one observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActionChoice {
    /// Global depot id.
    pub depot: u16,
    /// Log-probability of `depot` under the policy (0 for deterministic rules).
    pub log_prob: f32,
    /// The critic's value estimate (0 where there is none).
    pub value: f32,
}

/// A POSG policy shared by every vehicle. `draw` is the keyed random word of
/// this decision (see [`decision_key`]): a policy that samples uses it, and
/// nothing else, so its choices do not depend on batching or process layout.
pub trait Policy: Send {
    fn name(&self) -> &'static str;
    fn act(&mut self, obs: &ObsReader<'_>, draw: u64) -> ActionChoice;

    /// Acts on many observations; networks override this to batch.
    fn act_batch(&mut self, obs: &[ObsReader<'_>], draws: &[u64], out: &mut Vec<ActionChoice>) {
        out.clear();
        out.extend(obs.iter().zip(draws).map(|(o, &d)| self.act(o, d)));
    }
}

/// The random word for vehicle `vehicle`'s decision `decision` in episode
/// `episode` of a run seeded `seed`.
pub fn decision_key(seed: u64, episode: u64, vehicle: u32, decision: u32) -> u64 {
    crate::keyed::key(&[
        seed,
        crate::keyed::Stream::Policy as u64,
        episode,
        vehicle as u64,
        decision as u64,
    ])
}
