//! Generalised advantage estimation over one vehicle's decisions in a
//! window, and MAPPO's running normalisation of value targets.

/// How a vehicle's sequence of decisions in a window ends.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SequenceEnd {
    /// The episode ended after the last decision: nothing follows.
    Done,
    /// Cut by the window's boundary: the value of the next observation.
    Bootstrap(f32),
}

/// Advantages and returns (advantage + value) of one sequence with
/// per-decision `rewards` and critic `values`.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    end: SequenceEnd,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    assert_eq!(rewards.len(), values.len());
    let n = rewards.len();
    let mut adv = vec![0.0f32; n];
    let mut next_value = match end {
        SequenceEnd::Done => 0.0,
        SequenceEnd::Bootstrap(v) => v,
    };
    let mut running = 0.0f32;
    for t in (0..n).rev() {
        let delta = rewards[t] + gamma * next_value - values[t];
        running = delta + gamma * lambda * running;
        adv[t] = running;
        next_value = values[t];
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// Running mean and variance of value targets (MAPPO's `ValueNorm`: an
/// exponential moving average with weight `beta`, debiased). With it the
/// critic predicts normalised returns, whatever their scale.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ValueNorm {
    pub mean: f64,
    pub mean_sq: f64,
    pub debias: f64,
    pub beta: f64,
}

impl Default for ValueNorm {
    fn default() -> ValueNorm {
        ValueNorm {
            mean: 0.0,
            mean_sq: 0.0,
            debias: 0.0,
            beta: 0.99999,
        }
    }
}

impl ValueNorm {
    /// (mean, std) of what has been seen; (0, 1) before anything.
    pub fn stats(&self) -> (f64, f64) {
        if self.debias == 0.0 {
            return (0.0, 1.0);
        }
        // MAPPO clamps the debiasing term at its epsilon.
        let d = self.debias.max(1e-5);
        let mean = self.mean / d;
        let var = (self.mean_sq / d - mean * mean).max(1e-2);
        (mean, var.sqrt())
    }

    /// Folds one batch of targets in.
    pub fn update(&mut self, xs: &[f32]) {
        if xs.is_empty() {
            return;
        }
        let n = xs.len() as f64;
        let m = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
        let sq = xs.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>() / n;
        // MAPPO weighs a whole batch as one step of the average.
        let w = self.beta;
        self.mean = self.mean * w + m * (1.0 - w);
        self.mean_sq = self.mean_sq * w + sq * (1.0 - w);
        self.debias = self.debias * w + (1.0 - w);
    }

    pub fn normalize(&self, x: f32) -> f32 {
        let (m, s) = self.stats();
        ((x as f64 - m) / s) as f32
    }

    pub fn denormalize(&self, x: f32) -> f32 {
        let (m, s) = self.stats();
        (x as f64 * s + m) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-4, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn an_ended_sequence_as_computed_by_hand() {
        // V = 0, rewards 1, 1, 1, then the episode ends (the case):
        // A_2 = 1, A_1 = 1 + 0.99*0.95*1 = 1.9405, A_0 = 1 + 0.9405*1.9405.
        let (adv, ret) = gae(&[1.0, 1.0, 1.0], &[0.0; 3], SequenceEnd::Done, 0.99, 0.95);
        close(&adv, &[2.82504, 1.9405, 1.0]);
        close(&ret, &adv);
    }

    #[test]
    fn a_cut_sequence_bootstraps_from_the_next_value() {
        // One decision, reward 2, V(s) = 1, V(s') = 3: delta = 2 + 0.9*3 - 1.
        let (adv, ret) = gae(&[2.0], &[1.0], SequenceEnd::Bootstrap(3.0), 0.9, 0.5);
        close(&adv, &[3.7]);
        close(&ret, &[4.7]);
        // Two decisions: A_1 = 0 + 0.9*3 - 2 = 0.7; delta_0 = 1 + 0.9*2 - 1 = 1.8,
        // A_0 = 1.8 + 0.9*0.5*0.7 = 2.115.
        let (adv, _) = gae(
            &[1.0, 0.0],
            &[1.0, 2.0],
            SequenceEnd::Bootstrap(3.0),
            0.9,
            0.5,
        );
        close(&adv, &[2.115, 0.7]);
    }

    #[test]
    fn value_norm_learns_scale_and_inverts() {
        let mut n = ValueNorm {
            beta: 0.5,
            ..ValueNorm::default()
        };
        assert_eq!(n.stats(), (0.0, 1.0));
        n.update(&[10.0, 30.0]);
        // One batch, debiased: mean 20, variance 100.
        let (m, s) = n.stats();
        assert!(
            (m - 20.0).abs() < 1e-9 && (s - 10.0).abs() < 1e-9,
            "{m} {s}"
        );
        assert!((n.normalize(30.0) - 1.0).abs() < 1e-6);
        assert!((n.denormalize(n.normalize(17.5)) - 17.5).abs() < 1e-4);
    }
}
