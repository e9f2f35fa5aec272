//! World and episode configuration: TOML via serde, SPEC's defaults, presets,
//! and validation that names the field, the value and the allowed range.

use serde::{Deserialize, Serialize};

/// Which Poisson rate set depots draw from each episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Yield {
    /// lambda_d uniform over {0.01, 0.05, 0.025}.
    High,
    /// lambda_d uniform over {0.005, 0.025, 0.0125}.
    Low,
}

impl Yield {
    pub fn rates(self) -> [f64; 3] {
        match self {
            Yield::High => [0.01, 0.05, 0.025],
            Yield::Low => [0.005, 0.025, 0.0125],
        }
    }
}

/// How payload requests are populated and when an episode ends.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Arrivals every `arrival_interval` dt; at most `max_decisions` per vehicle.
    OnDemand,
    /// Queues filled once at t = 0; ends when all are delivered or at the horizon.
    OneShot,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Side of the square service area, in cells.
    pub grid_size: u32,
    pub depots: u32,
    pub clients: u32,
    /// Vehicles of capacity class 1, 2 and 3.
    pub fleet: [u32; 3],
    /// Cells per dt.
    pub speed: f64,
    /// Most requests a depot queue holds.
    pub p_max: u32,
    /// dt between arrival draws (on-demand).
    pub arrival_interval: u32,
    #[serde(rename = "yield")]
    pub yield_: Yield,
    /// Multiplies every depot's arrival rate (table1-row6 doubles them).
    pub rate_multiplier: f64,
    /// Standard deviation of a request's size around alpha_d.
    pub size_sd: f64,
    /// Standard deviation of the trip length l* (cells).
    pub trip_length_sd: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            grid_size: 24,
            depots: 10,
            clients: 12,
            fleet: [2, 2, 2],
            speed: 0.7,
            p_max: 5,
            arrival_interval: 50,
            yield_: Yield::High,
            rate_multiplier: 1.0,
            size_sd: 0.1,
            trip_length_sd: 10.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeConfig {
    pub mode: Mode,
    /// Episode length in dt; decisions happen at t < horizon.
    pub horizon: u32,
    /// T: most decisions per vehicle (on-demand only).
    pub max_decisions: u32,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        EpisodeConfig {
            mode: Mode::OnDemand,
            horizon: 400,
            max_decisions: 50,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationConfig {
    /// k_v: vehicles in view, the ego vehicle included.
    pub k_v: u32,
    /// k_d: depots in view.
    pub k_d: u32,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        ObservationConfig { k_v: 5, k_d: 5 }
    }
}

/// Payoff(p) = q1 l^2 + q2 l + q3 Cap(p); the approach costs q4 per cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    pub q1: f64,
    pub q2: f64,
    pub q3: f64,
    pub q4: f64,
    /// Reward on arriving at a depot with no suitable payload.
    pub empty_trip_penalty: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            q1: -0.0167,
            q2: 1.0,
            q3: 2.0,
            q4: 0.2,
            empty_trip_penalty: -5.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub world: WorldConfig,
    pub episode: EpisodeConfig,
    pub observation: ObservationConfig,
    pub reward: RewardConfig,
}

/// A config that cannot be used, with what was wrong with it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("config field `{field}` = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        field: &'static str,
        value: String,
        allowed: String,
    },
    #[error("config could not be parsed: {0}")]
    Parse(String),
    #[error("unknown preset `{name}`; known presets: {known}")]
    UnknownPreset { name: String, known: String },
    #[error("config file {path}: {message}")]
    File { path: String, message: String },
    #[error("no world named: give --preset NAME or --config FILE")]
    Missing,
}

/// Every preset, by name, with its TOML text (also in `world/presets/`).
pub const PRESETS: [(&str, &str); 8] = [
    (
        "train-oneshot",
        include_str!("../presets/train-oneshot.toml"),
    ),
    ("table1-row1", include_str!("../presets/table1-row1.toml")),
    ("table1-row2", include_str!("../presets/table1-row2.toml")),
    ("table1-row3", include_str!("../presets/table1-row3.toml")),
    ("table1-row4", include_str!("../presets/table1-row4.toml")),
    ("table1-row5", include_str!("../presets/table1-row5.toml")),
    ("table1-row6", include_str!("../presets/table1-row6.toml")),
    ("low-yield", include_str!("../presets/low-yield.toml")),
];

fn range<T: std::fmt::Display + PartialOrd>(
    field: &'static str,
    value: T,
    lo: T,
    hi: T,
) -> Result<(), ConfigError> {
    if value >= lo && value <= hi {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value: value.to_string(),
            allowed: format!("{lo}..={hi}"),
        })
    }
}

fn finite(field: &'static str, value: f64, allowed: &str) -> Result<(), ConfigError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value: value.to_string(),
            allowed: allowed.into(),
        })
    }
}

/// Limits that keep every index of the wire layout inside a u16.
pub const MAX_DEPOTS: u32 = 1024;
pub const MAX_VEHICLES: u32 = 4096;
pub const MAX_K_V: u32 = 64;
pub const MAX_P_MAX: u32 = 64;

impl Config {
    pub fn preset(name: &str) -> Result<Config, ConfigError> {
        let text = PRESETS
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, t)| *t)
            .ok_or_else(|| ConfigError::UnknownPreset {
                name: name.to_string(),
                known: PRESETS
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", "),
            })?;
        Config::from_toml(text)
    }

    /// Parses and validates; fields left out take SPEC's defaults.
    pub fn from_toml(text: &str) -> Result<Config, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn from_file(path: &std::path::Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::File {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Config::from_toml(&text).map_err(|e| ConfigError::File {
            path: path.display().to_string(),
            message: e.to_string(),
        })
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a config always serialises")
    }

    pub fn n_vehicles(&self) -> u32 {
        self.world.fleet.iter().sum()
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let w = &self.world;
        range("world.grid_size", w.grid_size, 2, 4096)?;
        range("world.depots", w.depots, 1, MAX_DEPOTS)?;
        range("world.clients", w.clients, 0, 65_535 - w.depots)?;
        let quadrant_cells = (w.grid_size / 2).pow(2);
        range(
            "world.depots + world.clients",
            w.depots + w.clients,
            2,
            4 * quadrant_cells,
        )?;
        for (i, field) in ["world.fleet[0]", "world.fleet[1]", "world.fleet[2]"]
            .iter()
            .enumerate()
        {
            range(field, w.fleet[i], 0, MAX_VEHICLES)?;
        }
        range(
            "world.fleet (total vehicles)",
            self.n_vehicles(),
            1,
            MAX_VEHICLES,
        )?;
        finite("world.speed", w.speed, "a finite number > 0")?;
        range("world.speed", w.speed, 1e-3, w.grid_size as f64 * 2.0)?;
        range("world.p_max", w.p_max, 1, MAX_P_MAX)?;
        range("world.arrival_interval", w.arrival_interval, 1, 1_000_000)?;
        finite("world.rate_multiplier", w.rate_multiplier, "0..=100")?;
        range("world.rate_multiplier", w.rate_multiplier, 0.0, 100.0)?;
        finite("world.size_sd", w.size_sd, "0..=10")?;
        range("world.size_sd", w.size_sd, 0.0, 10.0)?;
        finite("world.trip_length_sd", w.trip_length_sd, "0..=1000")?;
        range("world.trip_length_sd", w.trip_length_sd, 0.0, 1000.0)?;
        let e = &self.episode;
        range("episode.horizon", e.horizon, 1, 1_000_000)?;
        range("episode.max_decisions", e.max_decisions, 1, 1_000_000)?;
        let o = &self.observation;
        range("observation.k_v", o.k_v, 1, MAX_K_V)?;
        range("observation.k_d", o.k_d, 1, w.depots)?;
        let r = &self.reward;
        for (field, value) in [
            ("reward.q1", r.q1),
            ("reward.q2", r.q2),
            ("reward.q3", r.q3),
            ("reward.q4", r.q4),
            ("reward.empty_trip_penalty", r.empty_trip_penalty),
        ] {
            finite(field, value, "-1e6..=1e6")?;
            range(field, value, -1e6, 1e6)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_parses_and_validates() {
        for (name, _) in PRESETS {
            Config::preset(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        let row6 = Config::preset("table1-row6").unwrap();
        assert_eq!(row6.world.rate_multiplier, 2.0);
        assert_eq!(row6.world.fleet, [4, 4, 7]);
        let train = Config::preset("train-oneshot").unwrap();
        assert_eq!(train.episode.mode, Mode::OneShot);
        assert_eq!(train.episode.horizon, 100);
        assert_eq!(
            Config::preset("low-yield").unwrap().world.yield_,
            Yield::Low
        );
    }

    #[test]
    fn bad_values_name_field_value_and_range() {
        let err = Config::from_toml("[world]\ndepots = 0\n")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("world.depots") && err.contains("= 0") && err.contains("1..=1024"),
            "{err}"
        );
        let err = Config::from_toml("[observation]\nk_d = 11\n")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("observation.k_d") && err.contains("11") && err.contains("1..=10"),
            "{err}"
        );
        let err = Config::from_toml("[world]\nspeed = -1.0\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("world.speed"), "{err}");
        let err = Config::from_toml("[world]\nfleet = [0, 0, 0]\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("world.fleet"), "{err}");
        let err = Config::from_toml("[world]\nrate_multiplier = nan\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("world.rate_multiplier"), "{err}");
        let err = Config::from_toml("[world]\ndepotz = 3\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("depotz"), "{err}");
        let err = Config::from_toml("[world]\ngrid_size = 4\ndepots = 10\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("world.depots + world.clients"), "{err}");
        let err = Config::preset("nope").unwrap_err().to_string();
        assert!(err.contains("table1-row1"), "{err}");
    }

    #[test]
    fn defaults_are_specs_and_round_trip() {
        let cfg = Config::default();
        assert_eq!(cfg.world.speed, 0.7);
        assert_eq!(cfg.reward.q1, -0.0167);
        cfg.validate().unwrap();
        assert_eq!(Config::from_toml(&cfg.to_toml()).unwrap(), cfg);
    }

    mod hostile {
        use super::*;
        use crate::world::{Decision, World};
        use proptest::prelude::*;

        /// Values a hand-edited or foreign config might hold.
        fn value() -> impl Strategy<Value = String> {
            prop_oneof![
                (-5i64..70_000).prop_map(|v| v.to_string()),
                any::<i64>().prop_map(|v| v.to_string()),
                any::<f64>().prop_map(|v| format!("{v:?}")),
                Just("nan".to_string()),
                Just("-inf".to_string()),
                Just("18446744073709551616".to_string()),
                Just("\"text\"".to_string()),
                Just("[1, 2]".to_string()),
                Just("true".to_string()),
                Just("{ a = 1 }".to_string()),
            ]
        }

        /// A preset with some of its values replaced.
        fn edited() -> impl Strategy<Value = String> {
            (
                0..PRESETS.len(),
                proptest::collection::vec((any::<prop::sample::Index>(), value()), 1..4),
            )
                .prop_map(|(preset, edits)| {
                    let mut lines: Vec<String> =
                        PRESETS[preset].1.lines().map(str::to_string).collect();
                    let settable: Vec<usize> = (0..lines.len())
                        .filter(|&i| lines[i].contains(" = "))
                        .collect();
                    for (at, v) in edits {
                        if settable.is_empty() {
                            break;
                        }
                        let i = settable[at.index(settable.len())];
                        let key = lines[i].split(" = ").next().unwrap_or("").to_string();
                        lines[i] = format!("{key} = {v}");
                    }
                    lines.join("\n")
                })
        }

        proptest! {
            #![proptest_config(ProptestConfig::with_cases(200))]
            // A config file is refused with a message naming what is wrong,
            // or it is valid and a world built from it plays.
            #[test]
            fn any_config_is_refused_with_a_reason_or_plays(
                text in prop_oneof![edited(), ".{0,200}"],
            ) {
                match Config::from_toml(&text) {
                    Err(e) => prop_assert!(!e.to_string().is_empty()),
                    Ok(cfg) => {
                        prop_assert!(cfg.validate().is_ok());
                        let mut w = World::new(cfg);
                        w.reset(1, 0, 0);
                        for _ in 0..3 {
                            let Some(deciders) = w.next_deciders() else { break };
                            let deciders = deciders.to_vec();
                            let decisions: Vec<_> = deciders
                                .iter()
                                .map(|&v| {
                                    let node = w.vehicles()[v as usize].node;
                                    (v, Decision::Depot(w.depots_by_distance(node)[0]))
                                })
                                .collect();
                            w.apply(&decisions).unwrap();
                        }
                    }
                }
            }
        }
    }
}
