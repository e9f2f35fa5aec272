//! What the learner reports, as the types its readers share: the launcher
//! (its progress bar, its summary, `skyfleet curves`) parses these, not
//! string keys, so a renamed field fails to compile or to parse, never
//! shows as NaN. The learner prints a `MetricsRow` per update on a
//! `progress ` line (and into metrics.jsonl and metrics.csv) and the
//! `Outcome` on its `result ` line (and into result.json).

use crate::buffer::Dropped;
use crate::ppo::UpdateStats;
use serde::{Deserialize, Serialize};

/// One line of metrics.jsonl (and a row of metrics.csv), per update.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MetricsRow {
    pub update: u64,
    pub version: u64,
    pub decisions: u64,
    pub episodes: u64,
    /// Over the episodes that ended in this update's window.
    pub fleet_reward: f64,
    pub fulfilment_pct: f64,
    pub window_episodes: usize,
    pub published: u64,
    pub used: u64,
    pub dropped: u64,
    #[serde(flatten)]
    pub stats: UpdateStats,
    pub collect_s: f64,
    pub update_s: f64,
    pub publish_s: f64,
    pub wall_s: f64,
    pub decisions_per_s: f64,
    pub eval_fleet_reward: Option<f64>,
    pub eval_fulfilment_pct: Option<f64>,
}

/// A training run's result (result.json, `skyfleet train --json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    pub policy: String,
    pub updates: u64,
    pub decisions: u64,
    pub episodes: u64,
    pub wall_s: f64,
    pub decisions_per_s: f64,
    pub updates_per_s: f64,
    /// Shares of wall time.
    pub collect_share: f64,
    pub update_share: f64,
    pub publish_share: f64,
    /// Every observation published for acting: used + dropped.
    pub published: u64,
    pub used: u64,
    pub dropped: Dropped,
    /// Observations the learner never received (must be 0).
    pub not_received: u64,
    pub boundary_observations: u64,
    pub fallbacks: u64,
    pub final_weights: String,
    pub best_weights: Option<String>,
    pub best_eval_fleet_reward: Option<f64>,
    pub last_fleet_reward: f64,
    /// The checkpoint this run was resumed from, and the decisions of the
    /// interrupted run after it (trained again, from the same worlds).
    pub resumed_from_version: Option<u64>,
    pub decisions_redone: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_and_outcomes_read_back_as_written() {
        let row = MetricsRow {
            update: 3,
            decisions: 3600,
            fleet_reward: 81.5,
            stats: UpdateStats {
                approx_kl: 0.01,
                ..UpdateStats::default()
            },
            eval_fleet_reward: Some(90.0),
            ..MetricsRow::default()
        };
        let text = serde_json::to_string(&row).unwrap();
        assert!(text.contains("\"approx_kl\":0.01"), "flattened: {text}");
        assert_eq!(serde_json::from_str::<MetricsRow>(&text).unwrap(), row);
        let outcome = Outcome {
            policy: "hetgat".into(),
            decisions: 3600,
            ..Outcome::default()
        };
        let text = serde_json::to_string(&outcome).unwrap();
        assert_eq!(serde_json::from_str::<Outcome>(&text).unwrap(), outcome);
        // A field that is not there is an error, not a NaN.
        assert!(serde_json::from_str::<MetricsRow>("{\"decisions\": 1}").is_err());
    }
}
