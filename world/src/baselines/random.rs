//! Uniform over the depots the rebalancing mask leaves selectable.

use crate::keyed;
use crate::policy::{ActionChoice, Policy};
use shm_schemas::ObsReader;

#[derive(Default)]
pub struct RandomPolicy;

impl Policy for RandomPolicy {
    fn name(&self) -> &'static str {
        super::Baseline::Random.name()
    }

    fn act(&mut self, obs: &ObsReader<'_>, draw: u64) -> ActionChoice {
        let mask = obs.action_mask();
        let n = mask.iter().filter(|&&m| m != 0).count();
        // The mask never hides every depot; guard anyway for foreign blocks.
        let (n, use_mask) = if n == 0 {
            (mask.len(), false)
        } else {
            (n, true)
        };
        let k = keyed::index(draw, n);
        let depot = mask
            .iter()
            .enumerate()
            .filter(|&(_, &m)| !use_mask || m != 0)
            .nth(k)
            .map(|(d, _)| d)
            .expect("k < n");
        ActionChoice {
            depot: depot as u16,
            log_prob: -(n as f32).ln(),
            value: 0.0,
        }
    }
}
