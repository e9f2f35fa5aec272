//! The training settings (SPEC "Training"), every one overridable in a TOML
//! file; a bad value is refused naming the field and its allowed range.

use serde::{Deserialize, Serialize};

/// SPEC's schedule: decisions trained on (and the learning rate's decay).
pub const SPEC_DECISIONS: u64 = 300_000;

/// PPO's settings. Defaults are the paper's; the options the paper does not
/// name take the defaults of CleanRL's `ppo.py` (advantage normalisation per
/// minibatch, global gradient-norm clip 0.5), stated beside each field;
/// MAPPO's value normalisation is an option.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Decisions a batch (one synchronous window): 1200.
    pub batch_decisions: u64,
    /// Decisions a minibatch: 48.
    pub minibatch: usize,
    /// Passes over each batch: 8.
    pub epochs: usize,
    /// PPO's ratio clip: 0.1.
    pub clip: f32,
    /// Value-loss coefficient: 5e-3.
    pub value_coef: f32,
    /// Entropy coefficient: 1e-2 for Enc-Dec, 1e-3 for HetGAT and HetGCN
    /// when left out.
    pub entropy_coef: Option<f32>,
    /// Discount per decision: 0.99.
    pub gamma: f32,
    /// GAE's lambda: 0.95.
    pub gae_lambda: f32,
    /// Adam's learning rate decays linearly from `lr_start` to `lr_end`
    /// over `lr_decay_decisions` decisions (1e-4 -> 1e-5 over 300,000).
    pub lr_start: f64,
    pub lr_end: f64,
    pub lr_decay_decisions: u64,
    /// Normalise advantages within each minibatch (CleanRL): on.
    pub advantage_norm: bool,
    /// Predict returns normalised by running statistics (MAPPO's ValueNorm):
    /// off. With normalised targets the paper's 5e-3 value coefficient
    /// starves the critic (explained variance stayed at 0 over a whole
    /// run); the paper's raw returns give it gradients it can use.
    pub value_norm: bool,
    /// Clip the global gradient norm to this (CleanRL's 0.5); 0 turns it off.
    pub max_grad_norm: f32,
    /// CleanRL's clipped value loss (by `clip`): off.
    pub clip_value_loss: bool,
    /// Evaluate on fixed episode seeds every this many updates (0: never): 10.
    pub eval_every: u64,
    /// Episodes of each evaluation: 20.
    pub eval_episodes: u64,
    /// Write a checkpoint every this many updates: 25.
    pub checkpoint_every: u64,
}

impl Default for TrainConfig {
    fn default() -> TrainConfig {
        TrainConfig {
            batch_decisions: 1200,
            minibatch: 48,
            epochs: 8,
            clip: 0.1,
            value_coef: 5e-3,
            entropy_coef: None,
            gamma: 0.99,
            gae_lambda: 0.95,
            lr_start: 1e-4,
            lr_end: 1e-5,
            lr_decay_decisions: SPEC_DECISIONS,
            advantage_norm: true,
            value_norm: false,
            max_grad_norm: 0.5,
            clip_value_loss: false,
            eval_every: 10,
            eval_episodes: 20,
            checkpoint_every: shm_schemas::training::DEFAULT_CHECKPOINT_EVERY,
        }
    }
}

/// A setting outside its range, or a file that does not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrainConfigError {
    #[error("training config field {field} = {value} is out of range: allowed {allowed}")]
    Range {
        field: &'static str,
        value: String,
        allowed: &'static str,
    },
    #[error("training config {path}: {message}")]
    File { path: String, message: String },
}

impl TrainConfig {
    pub fn from_toml(text: &str, path: &str) -> Result<TrainConfig, TrainConfigError> {
        let c: TrainConfig = toml::from_str(text).map_err(|e| TrainConfigError::File {
            path: path.into(),
            message: e.to_string(),
        })?;
        c.validate()?;
        Ok(c)
    }

    pub fn from_file(path: &std::path::Path) -> Result<TrainConfig, TrainConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainConfigError::File {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        TrainConfig::from_toml(&text, &path.display().to_string())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a training config serialises")
    }

    /// The entropy coefficient for `arch` (SPEC's per-network default).
    pub fn entropy_coef_for(&self, arch: policy::Architecture) -> f32 {
        self.entropy_coef
            .unwrap_or(if arch.enc_dec() { 1e-2 } else { 1e-3 })
    }

    /// Adam's learning rate after `decisions` decisions of training.
    pub fn learning_rate(&self, decisions: u64) -> f64 {
        if self.lr_decay_decisions == 0 {
            return self.lr_end;
        }
        let f = (decisions as f64 / self.lr_decay_decisions as f64).min(1.0);
        self.lr_start + (self.lr_end - self.lr_start) * f
    }

    pub fn validate(&self) -> Result<(), TrainConfigError> {
        fn range(
            field: &'static str,
            value: impl ToString,
            ok: bool,
            allowed: &'static str,
        ) -> Result<(), TrainConfigError> {
            if ok {
                Ok(())
            } else {
                Err(TrainConfigError::Range {
                    field,
                    value: value.to_string(),
                    allowed,
                })
            }
        }
        let c = self;
        range(
            "batch_decisions",
            c.batch_decisions,
            (1..=1_000_000).contains(&c.batch_decisions),
            "1..=1000000",
        )?;
        range(
            "minibatch",
            c.minibatch,
            c.minibatch >= 1 && c.minibatch as u64 <= c.batch_decisions,
            "1..=batch_decisions",
        )?;
        range("epochs", c.epochs, (1..=100).contains(&c.epochs), "1..=100")?;
        range("clip", c.clip, c.clip > 0.0 && c.clip < 1.0, "(0, 1)")?;
        range(
            "value_coef",
            c.value_coef,
            (0.0..=100.0).contains(&c.value_coef),
            "0..=100",
        )?;
        if let Some(e) = c.entropy_coef {
            range("entropy_coef", e, (0.0..=1.0).contains(&e), "0..=1")?;
        }
        range("gamma", c.gamma, (0.0..=1.0).contains(&c.gamma), "0..=1")?;
        range(
            "gae_lambda",
            c.gae_lambda,
            (0.0..=1.0).contains(&c.gae_lambda),
            "0..=1",
        )?;
        range(
            "lr_start",
            c.lr_start,
            c.lr_start > 0.0 && c.lr_start <= 1.0,
            "(0, 1]",
        )?;
        range(
            "lr_end",
            c.lr_end,
            c.lr_end > 0.0 && c.lr_end <= 1.0,
            "(0, 1]",
        )?;
        range(
            "max_grad_norm",
            c.max_grad_norm,
            c.max_grad_norm >= 0.0 && c.max_grad_norm.is_finite(),
            "0 (off) or above",
        )?;
        range(
            "eval_episodes",
            c.eval_episodes,
            (1..=10_000).contains(&c.eval_episodes),
            "1..=10000",
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_and_a_file_overrides_them() {
        let c = TrainConfig::default();
        assert_eq!((c.batch_decisions, c.minibatch, c.epochs), (1200, 48, 8));
        assert_eq!(c.entropy_coef_for(policy::Architecture::EncDecMasked), 1e-2);
        assert_eq!(c.entropy_coef_for(policy::Architecture::HetGcn), 1e-3);
        let f = TrainConfig::from_toml("epochs = 2\nclip = 0.2\n", "t.toml").unwrap();
        assert_eq!((f.epochs, f.clip, f.minibatch), (2, 0.2, 48));
        let round = TrainConfig::from_toml(&f.to_toml(), "r.toml").unwrap();
        assert_eq!(round, f);
    }

    #[test]
    fn bad_fields_are_named_with_their_range() {
        let e = TrainConfig::from_toml("clip = 1.5\n", "t.toml")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "training config field clip = 1.5 is out of range: allowed (0, 1)"
        );
        let e = TrainConfig::from_toml("minibatch = 5000\n", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("minibatch = 5000") && e.contains("batch_decisions"),
            "{e}"
        );
        let e = TrainConfig::from_toml("epoch = 3\n", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("t.toml") && e.contains("epoch"), "{e}");
    }

    #[test]
    fn the_learning_rate_decays_linearly_then_holds() {
        let c = TrainConfig::default();
        assert_eq!(c.learning_rate(0), 1e-4);
        assert!((c.learning_rate(150_000) - 5.5e-5).abs() < 1e-12);
        assert!((c.learning_rate(300_000) - 1e-5).abs() < 1e-12);
        assert!((c.learning_rate(900_000) - 1e-5).abs() < 1e-12);
    }
}
