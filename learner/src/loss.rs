//! PPO's loss on one part of a minibatch (CleanRL's `ppo.py` terms): the
//! clipped surrogate, the value loss, and the entropy over the unmasked
//! depots only.

use burn::tensor::{Device, Tensor, TensorData};
use policy::{GraphBatch, PolicyNet, batch::NO_EDGE};

/// One part of a minibatch: its graphs and per-sample targets.
pub struct Part {
    pub batch: GraphBatch,
    /// [b, n_depots] one-hot of the chosen depot.
    pub chosen: Tensor<2>,
    pub old_log_prob: Tensor<1>,
    pub advantage: Tensor<1>,
    /// Value targets, in the critic's space (normalised where value norm is on).
    pub target: Tensor<1>,
    pub old_value: Tensor<1>,
    /// 1 / samples in the whole minibatch: each part's sum is its share of the mean.
    pub scale: f32,
}

/// The loss's settings.
#[derive(Clone, Copy, Debug)]
pub struct Coefficients {
    pub clip: f32,
    pub value: f32,
    pub entropy: f32,
    pub clip_value_loss: bool,
}

/// Sums over a part's samples, for the update's diagnostics.
#[derive(Clone, Copy, Debug, Default)]
pub struct Terms {
    pub samples: usize,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    /// (ratio - 1) - log ratio, the low-variance KL estimate.
    pub approx_kl: f64,
    pub clipped: usize,
}

impl Terms {
    pub fn add(&mut self, o: &Terms) {
        self.samples += o.samples;
        self.policy_loss += o.policy_loss;
        self.value_loss += o.value_loss;
        self.entropy += o.entropy;
        self.approx_kl += o.approx_kl;
        self.clipped += o.clipped;
    }
}

/// A depot whose log-probability is at least this is allowed (masked and
/// padding depots sit near -1e9).
const ALLOWED_ABOVE: f32 = NO_EDGE / 10.0;

fn host(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32")
}

/// The part's share of the minibatch loss, and its terms.
pub fn ppo_loss(net: &PolicyNet, part: &Part, c: Coefficients) -> (Tensor<1>, Terms) {
    let out = net.forward(&part.batch);
    let log_probs = out.log_probs; // [b, Nd]
    let new_log_prob = (log_probs.clone() * part.chosen.clone())
        .sum_dim(1)
        .squeeze_dim::<1>(1);
    let log_ratio = new_log_prob - part.old_log_prob.clone();
    let ratio = log_ratio.clone().exp();
    let surrogate = ratio.clone() * part.advantage.clone();
    let clipped = ratio.clone().clamp(1.0 - c.clip, 1.0 + c.clip) * part.advantage.clone();
    // -min(a, b) = max(-a, -b)
    let policy_loss = surrogate.neg().max_pair(clipped.neg());
    // Entropy from the unmasked entries only: p log p of a masked depot
    // would be 0 * -inf (NaN gradients) were the mask -inf.
    let allowed = log_probs.clone().greater_elem(ALLOWED_ABOVE).float();
    let safe = log_probs.clone() * allowed.clone();
    let entropy = (safe.clone().exp() * safe * allowed)
        .sum_dim(1)
        .squeeze_dim::<1>(1)
        .neg();
    let value = out.value;
    let err = value.clone() - part.target.clone();
    let value_loss = if c.clip_value_loss {
        let v_clip =
            part.old_value.clone() + (value - part.old_value.clone()).clamp(-c.clip, c.clip);
        let err_clip = v_clip - part.target.clone();
        err.clone()
            .powf_scalar(2.0)
            .max_pair(err_clip.powf_scalar(2.0))
            * 0.5
    } else {
        err.powf_scalar(2.0) * 0.5
    };
    let loss = (policy_loss.clone().sum() - entropy.clone().sum() * c.entropy
        + value_loss.clone().sum() * c.value)
        * part.scale;
    let lr = host(log_ratio);
    let terms = Terms {
        samples: lr.len(),
        policy_loss: host(policy_loss.sum()).iter().map(|&x| x as f64).sum(),
        value_loss: host(value_loss.sum()).iter().map(|&x| x as f64).sum(),
        entropy: host(entropy.sum()).iter().map(|&x| x as f64).sum(),
        approx_kl: lr.iter().map(|&l| (l as f64).exp_m1() - l as f64).sum(),
        clipped: lr
            .iter()
            .filter(|&&l| (l.exp() - 1.0).abs() > c.clip)
            .count(),
    };
    (loss, terms)
}

/// A `[n]` tensor of host values.
pub fn vector(values: Vec<f32>, device: &Device) -> Tensor<1> {
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), device)
}

/// [n, depots] one-hot rows.
pub fn one_hot(chosen: &[u32], depots: usize, device: &Device) -> Tensor<2> {
    let mut v = vec![0.0f32; chosen.len() * depots];
    for (i, &d) in chosen.iter().enumerate() {
        v[i * depots + d as usize] = 1.0;
    }
    Tensor::from_data(TensorData::new(v, [chosen.len(), depots]), device)
}
