//! Scenario configuration: every number of the merge world, with the defaults of DESIGN.md §3.

use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::error::{ConfigError, EnvError};

/// Most HDVs in one episode, the initial platoon and every vehicle that entered upstream
/// (the size of the fixed buffers).
pub const MAX_HDVS: usize = 64;
/// Largest initial platoon.
pub const MAX_PLATOON: usize = 32;
/// Largest number of merge candidates.
pub const MAX_CANDIDATES: usize = 32;
/// Smallest time step, s.
pub const MIN_DT: f64 = 1e-3;
/// Longest episode, s.
pub const MAX_TIME_LIMIT: f64 = 600.0;
/// Most steps in an episode (`time_limit / dt`).
pub const MAX_STEPS: usize = 100_000;
/// Ceiling of every speed, m/s (360 km/h).
pub const MAX_SPEED: f64 = 100.0;
/// Ceiling of every acceleration, m/s².
pub const MAX_ACCEL: f64 = 20.0;

/// Every parameter of the merge world. Units are SI (m, s, m/s, m/s²).
///
/// Unknown keys are rejected when a config is read, so a typo never silently falls back to a
/// default. Call [`ScenarioConfig::validate`] (the environment does) before use.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScenarioConfig {
    /// Simulation and control time step, s.
    pub dt: f64,
    /// Episode time limit, s (truncation).
    pub time_limit: f64,
    /// Number of merge candidates `L`.
    pub num_candidates: usize,
    /// Position of the first candidate along the road, m (the CAV starts at 0 on the ramp).
    pub first_candidate: f64,
    /// Distance between consecutive candidates, m.
    pub candidate_spacing: f64,
    /// Body length of every vehicle, m.
    pub vehicle_length: f64,
    /// Required time headway at the merge `delta` of eq. (5), s.
    pub delta: f64,
    /// Once the CAV has merged, the episode settles when every HDV has reached the merge point
    /// or this long has passed since the merge (then the missing headways exceed it), s.
    pub settle_horizon: f64,

    /// CAV acceleration limits `u_min < 0 < u_max` of eq. (2), m/s².
    pub cav_u_min: f64,
    /// Upper CAV acceleration limit `u_max > 0` of eq. (2), m/s².
    pub cav_u_max: f64,
    /// CAV speed limits `0 < v_min < v_max` of eq. (3), m/s.
    pub cav_v_min: f64,
    /// Upper CAV speed limit `v_max > v_min` of eq. (3), m/s.
    pub cav_v_max: f64,
    /// Range of the CAV's entry speed, m/s.
    pub cav_entry_speed_min: f64,
    /// Upper end of the entry speed range, m/s; the entry speed is drawn uniformly at reset and
    /// the range must lie within `[cav_v_min, cav_v_max]`.
    pub cav_entry_speed_max: f64,

    /// Range of the platoon size.
    pub hdv_count_min: usize,
    /// Largest platoon size, at most [`MAX_PLATOON`]; the size is drawn uniformly in
    /// `hdv_count_min..=hdv_count_max` at reset.
    pub hdv_count_max: usize,
    /// Range of the HDVs' initial speeds, m/s.
    pub hdv_speed_min: f64,
    /// Upper end of the HDVs' initial speed range, m/s (each speed drawn uniformly).
    pub hdv_speed_max: f64,
    /// Range of the initial time gaps between consecutive HDVs, s.
    pub hdv_gap_min: f64,
    /// Upper end of the initial time gap range, s (each gap drawn uniformly).
    pub hdv_gap_max: f64,
    /// Spread of the platoon's placement: the point of the platoon drawn to meet the CAV arrives
    /// at the middle of the merging section within this many seconds of the CAV's nominal
    /// arrival.
    pub arrival_jitter: f64,

    /// IDM desired speed range, m/s.
    pub idm_desired_speed_min: f64,
    /// Upper end of the IDM desired speed range `v0`, m/s (drawn uniformly per driver).
    pub idm_desired_speed_max: f64,
    /// IDM desired time headway range, s.
    pub idm_time_headway_min: f64,
    /// Upper end of the IDM desired time headway range `T`, s (drawn uniformly per driver).
    pub idm_time_headway_max: f64,
    /// IDM maximum acceleration range, m/s².
    pub idm_max_accel_min: f64,
    /// Upper end of the IDM maximum acceleration range `a`, m/s² (drawn uniformly per driver).
    pub idm_max_accel_max: f64,
    /// IDM comfortable deceleration, m/s².
    pub idm_comfort_decel: f64,
    /// IDM jam distance, m.
    pub idm_jam_distance: f64,
    /// IDM free-road exponent.
    pub idm_exponent: f64,

    /// Fraction of drivers who never yield (`rho = 0`).
    pub selfish_fraction: f64,
    /// Altruism level range of the yielding drivers, m/s².
    pub altruism_min: f64,
    /// Upper end of the yielding drivers' altruism range `rho`, m/s² (drawn uniformly).
    pub altruism_max: f64,
    /// Sensitivity `alpha` of the yielding term `rho exp(-alpha dp²)`, 1/m².
    pub altruism_sensitivity: f64,

    /// Standard deviation of the i.i.d. driving impulse on the acceleration, m/s².
    pub impulse_std: f64,
    /// Hidden driver mode: probability per step that an attentive driver becomes inattentive.
    pub p_become_inattentive: f64,
    /// Probability per step that an inattentive driver becomes attentive again.
    pub p_become_attentive: f64,
    /// Probability that a driver starts the episode inattentive.
    pub p_start_inattentive: f64,
    /// Inattentive drivers do not yield and their impulse is this many times larger.
    pub inattentive_impulse_scale: f64,
    /// Observation-dependent mode switching (paper eq. (4), `P(s(t+1) | s(t), o(t+1))`): per
    /// step, the extra probability that an inattentive driver becomes attentive while it is
    /// alerted, that is while the CAV is on the ramp within `alert_distance` of it or its gap to
    /// its leader closes faster than `alert_closing_speed`. 0 (the default): modes follow the
    /// traffic-independent chain alone.
    pub alert_switch_probability: f64,
    /// Longitudinal distance to the CAV on the ramp that alerts a driver, m.
    pub alert_distance: f64,
    /// Closing speed on its leader that alerts a driver, m/s.
    pub alert_closing_speed: f64,
    /// Upstream inflow: mean rate of the Poisson process of HDVs arriving at `inflow_entry`
    /// during the episode, vehicles per second (0, the default: the platoon drawn at reset is
    /// all the traffic). An arrival enters once the vehicle ahead in the highway lane is a safe
    /// gap in front of the entry point (its own speed times a time gap drawn like the initial
    /// gaps, plus a body and the jam distance), one per step; until then it waits.
    pub inflow_rate: f64,
    /// Where inflow vehicles enter the highway lane (and come into the coordinator's view), m
    /// on the road's axis; upstream of the first candidate.
    pub inflow_entry: f64,
    /// Hardest braking any HDV can do, m/s² (positive).
    pub hard_brake: f64,
    /// Largest acceleration any HDV can do, m/s².
    pub hdv_accel_limit: f64,

    /// Number of HDV rows in the environment's observation.
    pub obs_vehicles: usize,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            dt: 0.1,
            time_limit: 60.0,
            num_candidates: 10,
            first_candidate: 200.0,
            candidate_spacing: 20.0,
            vehicle_length: 5.0,
            delta: 1.0,
            settle_horizon: 5.0,
            cav_u_min: -4.0,
            cav_u_max: 2.5,
            cav_v_min: 5.0,
            cav_v_max: 35.0,
            cav_entry_speed_min: 15.0,
            cav_entry_speed_max: 25.0,
            hdv_count_min: 3,
            hdv_count_max: 8,
            hdv_speed_min: 22.0,
            hdv_speed_max: 30.0,
            hdv_gap_min: 1.0,
            hdv_gap_max: 3.0,
            arrival_jitter: 2.0,
            idm_desired_speed_min: 25.0,
            idm_desired_speed_max: 33.0,
            idm_time_headway_min: 1.0,
            idm_time_headway_max: 2.0,
            idm_max_accel_min: 1.0,
            idm_max_accel_max: 2.0,
            idm_comfort_decel: 2.0,
            idm_jam_distance: 2.0,
            idm_exponent: 4.0,
            selfish_fraction: 0.5,
            altruism_min: 1.0,
            altruism_max: 4.0,
            altruism_sensitivity: 0.005,
            impulse_std: 0.3,
            p_become_inattentive: 0.01,
            p_become_attentive: 0.05,
            p_start_inattentive: 0.15,
            inattentive_impulse_scale: 2.0,
            alert_switch_probability: 0.0,
            alert_distance: 30.0,
            alert_closing_speed: 5.0,
            inflow_rate: 0.0,
            inflow_entry: -200.0,
            hard_brake: 8.0,
            hdv_accel_limit: 3.0,
            obs_vehicles: 8,
        }
    }
}

include!(concat!(env!("OUT_DIR"), "/config_docs.rs"));

/// `text` in lines of at most `width` characters, broken at spaces.
fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines = vec![String::new()];
    for word in text.split_whitespace() {
        let line = lines.last_mut().expect("one line");
        if !line.is_empty() && line.len() + 1 + word.len() > width {
            lines.push(word.to_string());
        } else {
            if !line.is_empty() {
                line.push(' ');
            }
            line.push_str(word);
        }
    }
    lines
}

fn rule(field: &'static str, rule: &str) -> ConfigError {
    ConfigError::Invalid {
        field,
        rule: rule.to_string(),
    }
}

fn finite(field: &'static str, x: f64) -> Result<(), ConfigError> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(rule(field, "must be a finite number"))
    }
}

fn positive(field: &'static str, x: f64) -> Result<(), ConfigError> {
    finite(field, x)?;
    if x > 0.0 {
        Ok(())
    } else {
        Err(rule(field, "must be > 0"))
    }
}

fn non_negative(field: &'static str, x: f64) -> Result<(), ConfigError> {
    finite(field, x)?;
    if x >= 0.0 {
        Ok(())
    } else {
        Err(rule(field, "must be >= 0"))
    }
}

fn probability(field: &'static str, x: f64) -> Result<(), ConfigError> {
    finite(field, x)?;
    if (0.0..=1.0).contains(&x) {
        Ok(())
    } else {
        Err(rule(field, "must be a probability in [0, 1]"))
    }
}

fn ordered(lo_field: &'static str, lo: f64, hi_field: &'static str, hi: f64) -> Result<(), ConfigError> {
    finite(lo_field, lo)?;
    finite(hi_field, hi)?;
    if lo <= hi {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            field: lo_field,
            rule: format!("must be <= {hi_field} ({lo} > {hi})"),
        })
    }
}

impl ScenarioConfig {
    /// Checks every field; the error names the first field that breaks its rule.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("dt", self.dt)?;
        positive("time_limit", self.time_limit)?;
        if self.time_limit < self.dt {
            return Err(rule("time_limit", "must be at least one time step dt"));
        }
        if self.num_candidates == 0 || self.num_candidates > MAX_CANDIDATES {
            return Err(ConfigError::Invalid {
                field: "num_candidates",
                rule: format!("must be in 1..={MAX_CANDIDATES}"),
            });
        }
        positive("first_candidate", self.first_candidate)?;
        positive("candidate_spacing", self.candidate_spacing)?;
        positive("vehicle_length", self.vehicle_length)?;
        non_negative("delta", self.delta)?;
        positive("settle_horizon", self.settle_horizon)?;

        finite("cav_u_min", self.cav_u_min)?;
        if self.cav_u_min >= 0.0 {
            return Err(rule("cav_u_min", "must be < 0"));
        }
        positive("cav_u_max", self.cav_u_max)?;
        positive("cav_v_min", self.cav_v_min)?;
        finite("cav_v_max", self.cav_v_max)?;
        if self.cav_v_max <= self.cav_v_min {
            return Err(rule("cav_v_max", "must be > cav_v_min"));
        }
        ordered(
            "cav_entry_speed_min",
            self.cav_entry_speed_min,
            "cav_entry_speed_max",
            self.cav_entry_speed_max,
        )?;
        if self.cav_entry_speed_min < self.cav_v_min || self.cav_entry_speed_max > self.cav_v_max {
            return Err(rule(
                "cav_entry_speed_min",
                "entry speeds must lie within [cav_v_min, cav_v_max]",
            ));
        }

        if self.hdv_count_min == 0 {
            return Err(rule("hdv_count_min", "must be >= 1"));
        }
        if self.hdv_count_max > MAX_PLATOON {
            return Err(ConfigError::Invalid {
                field: "hdv_count_max",
                rule: format!("must be <= {MAX_PLATOON}"),
            });
        }
        if self.hdv_count_min > self.hdv_count_max {
            return Err(rule("hdv_count_min", "must be <= hdv_count_max"));
        }
        positive("hdv_speed_min", self.hdv_speed_min)?;
        ordered("hdv_speed_min", self.hdv_speed_min, "hdv_speed_max", self.hdv_speed_max)?;
        positive("hdv_gap_min", self.hdv_gap_min)?;
        ordered("hdv_gap_min", self.hdv_gap_min, "hdv_gap_max", self.hdv_gap_max)?;
        non_negative("arrival_jitter", self.arrival_jitter)?;

        positive("idm_desired_speed_min", self.idm_desired_speed_min)?;
        ordered(
            "idm_desired_speed_min",
            self.idm_desired_speed_min,
            "idm_desired_speed_max",
            self.idm_desired_speed_max,
        )?;
        positive("idm_time_headway_min", self.idm_time_headway_min)?;
        ordered(
            "idm_time_headway_min",
            self.idm_time_headway_min,
            "idm_time_headway_max",
            self.idm_time_headway_max,
        )?;
        positive("idm_max_accel_min", self.idm_max_accel_min)?;
        ordered(
            "idm_max_accel_min",
            self.idm_max_accel_min,
            "idm_max_accel_max",
            self.idm_max_accel_max,
        )?;
        positive("idm_comfort_decel", self.idm_comfort_decel)?;
        non_negative("idm_jam_distance", self.idm_jam_distance)?;
        positive("idm_exponent", self.idm_exponent)?;

        probability("selfish_fraction", self.selfish_fraction)?;
        non_negative("altruism_min", self.altruism_min)?;
        ordered("altruism_min", self.altruism_min, "altruism_max", self.altruism_max)?;
        non_negative("altruism_sensitivity", self.altruism_sensitivity)?;
        non_negative("impulse_std", self.impulse_std)?;
        probability("p_become_inattentive", self.p_become_inattentive)?;
        probability("p_become_attentive", self.p_become_attentive)?;
        probability("p_start_inattentive", self.p_start_inattentive)?;
        non_negative("inattentive_impulse_scale", self.inattentive_impulse_scale)?;
        probability("alert_switch_probability", self.alert_switch_probability)?;
        positive("alert_distance", self.alert_distance)?;
        positive("alert_closing_speed", self.alert_closing_speed)?;
        positive("hard_brake", self.hard_brake)?;
        positive("hdv_accel_limit", self.hdv_accel_limit)?;
        non_negative("inflow_rate", self.inflow_rate)?;
        finite("inflow_entry", self.inflow_entry)?;
        if self.obs_vehicles == 0 || self.obs_vehicles > MAX_HDVS {
            return Err(ConfigError::Invalid {
                field: "obs_vehicles",
                rule: format!("must be in 1..={MAX_HDVS}"),
            });
        }
        self.validate_ranges()
    }

    /// Finite values can still be far outside anything physical (`hdv_speed_max = 1e300` gave
    /// NaN states, `dt = 1e-300` an endless planner loop): every field has a physical ceiling,
    /// and the limits below keep every position inside the observation box (`1e5` m).
    fn validate_ranges(&self) -> Result<(), ConfigError> {
        if self.dt < MIN_DT || self.dt > 1.0 {
            return Err(rule("dt", &format!("must lie in [{MIN_DT}, 1] s")));
        }
        if self.time_limit > MAX_TIME_LIMIT {
            return Err(rule("time_limit", &format!("must be <= {MAX_TIME_LIMIT} s")));
        }
        if self.max_steps() > MAX_STEPS {
            return Err(rule(
                "time_limit",
                &format!("time_limit / dt must be <= {MAX_STEPS} steps"),
            ));
        }
        if self.settle_horizon <= self.delta {
            return Err(rule(
                "settle_horizon",
                "must exceed delta (a merge record settled earlier would count every merge as a violation)",
            ));
        }
        let ceilings: [(&'static str, f64, f64); 24] = [
            ("first_candidate", self.first_candidate, 5_000.0),
            ("candidate_spacing", self.candidate_spacing, 1_000.0),
            ("vehicle_length", self.vehicle_length, 30.0),
            ("delta", self.delta, 60.0),
            ("settle_horizon", self.settle_horizon, 600.0),
            ("cav_u_min", -self.cav_u_min, MAX_ACCEL),
            ("cav_u_max", self.cav_u_max, MAX_ACCEL),
            ("cav_v_max", self.cav_v_max, MAX_SPEED),
            ("hdv_speed_max", self.hdv_speed_max, MAX_SPEED),
            ("hdv_gap_max", self.hdv_gap_max, 10.0),
            ("arrival_jitter", self.arrival_jitter, 60.0),
            ("idm_desired_speed_max", self.idm_desired_speed_max, MAX_SPEED),
            ("idm_time_headway_max", self.idm_time_headway_max, 10.0),
            ("idm_max_accel_max", self.idm_max_accel_max, MAX_ACCEL),
            ("idm_comfort_decel", self.idm_comfort_decel, MAX_ACCEL),
            ("idm_jam_distance", self.idm_jam_distance, 30.0),
            ("idm_exponent", self.idm_exponent, 10.0),
            ("altruism_max", self.altruism_max, MAX_ACCEL),
            ("altruism_sensitivity", self.altruism_sensitivity, 10.0),
            ("impulse_std", self.impulse_std, MAX_ACCEL),
            ("inattentive_impulse_scale", self.inattentive_impulse_scale, 10.0),
            ("hard_brake", self.hard_brake, MAX_ACCEL),
            ("hdv_accel_limit", self.hdv_accel_limit, MAX_ACCEL),
            ("alert_distance", self.alert_distance, 1_000.0),
        ];
        for (field, value, ceiling) in ceilings {
            if value > ceiling {
                return Err(rule(
                    field,
                    &format!("must be at most {ceiling} in magnitude (got {value})"),
                ));
            }
        }
        if self.candidate_spacing <= self.cav_v_max * self.dt {
            return Err(rule(
                "candidate_spacing",
                "must exceed cav_v_max * dt (a step must not cross two candidates: the world merges at the first one crossed)",
            ));
        }
        self.validate_inflow()?;
        if self.merge_section_end() > 10_000.0 {
            return Err(rule(
                "candidate_spacing",
                "the merging section must end within 10 km (first_candidate + (L-1) candidate_spacing)",
            ));
        }
        Ok(())
    }

    /// The inflow must fit the buffers: the platoon plus the arrivals of an episode stay within
    /// [`MAX_HDVS`] but with negligible probability (the Poisson count's mean plus six standard
    /// deviations; should it happen, later arrivals wait), and the entry lies upstream of the
    /// candidates, within the observation box.
    fn validate_inflow(&self) -> Result<(), ConfigError> {
        if self.inflow_rate > 2.0 {
            return Err(rule(
                "inflow_rate",
                "must be at most 2 vehicles/s (7,200 veh/h, three times a lane's capacity)",
            ));
        }
        let expected = self.inflow_rate * self.time_limit;
        if self.inflow_rate > 0.0 && self.hdv_count_max as f64 + expected + 6.0 * expected.sqrt() > MAX_HDVS as f64 {
            return Err(rule(
                "inflow_rate",
                &format!(
                    "hdv_count_max + inflow_rate * time_limit (+ 6 standard deviations) must stay within {MAX_HDVS} HDVs per episode"
                ),
            ));
        }
        if self.inflow_entry > self.first_candidate - self.vehicle_length || self.inflow_entry < -10_000.0 {
            return Err(rule(
                "inflow_entry",
                "must lie upstream of the first candidate by a body length, and within 10 km of the ramp entry",
            ));
        }
        Ok(())
    }

    /// Parses a config from TOML text (missing keys take their defaults) and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, EnvError> {
        Self::from_toml_str_over(&Self::default(), text)
    }

    /// Parses a config from JSON text (missing keys take their defaults) and validates it.
    pub fn from_json_str(text: &str) -> Result<Self, EnvError> {
        Self::from_json_str_over(&Self::default(), text)
    }

    /// Reads a `.toml` or `.json` file, chosen by its extension (missing keys take their
    /// defaults).
    pub fn from_path(path: &Path) -> Result<Self, EnvError> {
        Self::from_path_over(&Self::default(), path)
    }

    /// `base` with the keys of TOML text over it (a file given with a preset overrides just
    /// the keys it names), validated; unknown keys are errors.
    pub fn from_toml_str_over(base: &Self, text: &str) -> Result<Self, EnvError> {
        let over: serde_json::Value = toml::from_str(text).map_err(|e| EnvError::Parse(e.to_string()))?;
        Self::overlay(base, over, text)
    }

    /// `base` with the keys of JSON text over it, validated; unknown keys and keys given twice
    /// are errors (TOML refuses a repeated key; JSON parsers keep the last one, silently). A
    /// UTF-8 byte-order mark is skipped, as TOML's parser skips it.
    pub fn from_json_str_over(base: &Self, text: &str) -> Result<Self, EnvError> {
        let body = text.strip_prefix('\u{feff}').unwrap_or(text);
        let UniqueKeys(over) = serde_json::from_str(body).map_err(|e| EnvError::Parse(e.to_string()))?;
        Self::overlay(base, serde_json::Value::Object(over), body)
    }

    /// `base` with the keys of a `.toml` or `.json` file over it (chosen by the extension).
    pub fn from_path_over(base: &Self, path: &Path) -> Result<Self, EnvError> {
        let text = std::fs::read_to_string(path).map_err(|e| EnvError::Io(format!("{}: {e}", path.display())))?;
        let in_file = |e: EnvError| match e {
            EnvError::Parse(m) => EnvError::Parse(format!("{}: {m}", path.display())),
            EnvError::Config(ConfigError::Invalid { field, rule }) => EnvError::InvalidInFile {
                path: path.display().to_string(),
                field,
                rule,
            },
            other => other,
        };
        match path.extension().and_then(|e| e.to_str()) {
            Some("json") => Self::from_json_str_over(base, &text).map_err(in_file),
            Some("toml") => Self::from_toml_str_over(base, &text).map_err(in_file),
            _ => Err(EnvError::Parse(format!(
                "{}: config files must end in .toml or .json",
                path.display()
            ))),
        }
    }

    /// `base` with the keys of `over` (parsed from `text`) over it, validated. A value of the
    /// wrong type is reported with its key and the line of `text` that holds it.
    fn overlay(base: &Self, over: serde_json::Value, text: &str) -> Result<Self, EnvError> {
        let serde_json::Value::Object(over) = over else {
            return Err(EnvError::Parse("a config is a table of keys and values".into()));
        };
        let base_value = serde_json::to_value(base).expect("a config serialises");
        let with = |entries: &mut dyn Iterator<Item = (&String, &serde_json::Value)>| {
            let mut merged = base_value.clone();
            let table = merged.as_object_mut().expect("a config is an object");
            for (k, v) in entries {
                table.insert(k.clone(), v.clone());
            }
            serde_json::from_value::<Self>(merged)
        };
        let cfg = match with(&mut over.iter()) {
            Ok(cfg) => cfg,
            // The error of the whole table names no key: find the first key that fails alone.
            Err(e) => {
                let Some((key, value, err)) = over
                    .iter()
                    .find_map(|(k, v)| with(&mut std::iter::once((k, v))).err().map(|err| (k, v, err)))
                else {
                    return Err(EnvError::Parse(e.to_string()));
                };
                let line = key_line(text, key).map_or(String::new(), |n| format!(" (line {n})"));
                let hint = if value.is_null() {
                    "; NaN and infinities are not config values"
                } else {
                    ""
                };
                return Err(EnvError::Parse(format!("`{key}`{line}: {err}{hint}")));
            }
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The config as TOML that `--config` reads back, every key preceded by its documentation
    /// as comment lines (`confmerge config --defaults`).
    pub fn to_commented_toml(&self) -> String {
        let table = toml::Table::try_from(self).expect("a config serialises to TOML");
        let mut out = String::new();
        for (key, doc) in CONFIG_DOCS {
            for line in wrap(doc, 96) {
                out.push_str("# ");
                out.push_str(&line);
                out.push('\n');
            }
            let value = table.get(*key).expect("every documented field serialises");
            out.push_str(&format!("{key} = {value}\n\n"));
        }
        out
    }

    /// The default scenario without randomness in the drivers' behaviour (no impulse, always
    /// attentive) and a fixed platoon size: for constructed scenarios in tests and examples.
    pub fn noise_free(num_hdvs: usize) -> Self {
        Self {
            impulse_std: 0.0,
            p_start_inattentive: 0.0,
            p_become_inattentive: 0.0,
            hdv_count_min: num_hdvs,
            hdv_count_max: num_hdvs,
            ..Self::default()
        }
    }

    /// Position of candidate `l` (0-based) along the road, m.
    #[inline]
    pub fn candidate_position(&self, l: usize) -> f64 {
        self.first_candidate + l as f64 * self.candidate_spacing
    }

    /// End of the merging section: the last candidate, m.
    pub fn merge_section_end(&self) -> f64 {
        self.candidate_position(self.num_candidates - 1)
    }

    /// Time limit in steps.
    pub fn max_steps(&self) -> usize {
        (self.time_limit / self.dt).round() as usize
    }
}

/// A JSON table whose keys are each given once ([`ScenarioConfig::from_json_str_over`]).
struct UniqueKeys(serde_json::Map<String, serde_json::Value>);

impl<'de> Deserialize<'de> for UniqueKeys {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Table;
        impl<'de> serde::de::Visitor<'de> for Table {
            type Value = UniqueKeys;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("a config: a table of keys and values")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<UniqueKeys, A::Error> {
                let mut out = serde_json::Map::new();
                while let Some(key) = map.next_key::<String>()? {
                    if out.contains_key(&key) {
                        return Err(serde::de::Error::custom(format!("key `{key}` is given twice")));
                    }
                    out.insert(key, map.next_value()?);
                }
                Ok(UniqueKeys(out))
            }
        }
        deserializer.deserialize_map(Table)
    }
}

/// The line (from 1) of config text `text` where key `key` is set: the first line that starts
/// with `key` (TOML) or `"key"` (JSON) followed by `=` or `:`.
fn key_line(text: &str, key: &str) -> Option<usize> {
    let quoted = format!("\"{key}\"");
    text.lines()
        .position(|line| {
            let line = line.trim_start().trim_start_matches(['{', ',']).trim_start();
            [key, quoted.as_str()].iter().any(|k| {
                line.strip_prefix(k)
                    .is_some_and(|rest| rest.trim_start().starts_with(['=', ':']))
            })
        })
        .map(|i| i + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_commented_toml_reads_back_and_documents_every_key() {
        let text = ScenarioConfig::default().to_commented_toml();
        assert_eq!(ScenarioConfig::from_toml_str(&text).unwrap(), ScenarioConfig::default());
        let keys = serde_json::to_value(ScenarioConfig::default()).unwrap();
        let keys = keys.as_object().unwrap();
        assert_eq!(CONFIG_DOCS.len(), keys.len(), "every field has its doc");
        for (key, doc) in CONFIG_DOCS {
            assert!(keys.contains_key(*key), "{key}");
            assert!(!doc.is_empty(), "{key} has a doc comment");
            assert!(text.contains(&format!("\n{key} = ")), "{key} is written");
        }
        assert!(
            text.contains("# Simulation and control time step, s.\ndt = 0.1\n"),
            "{}",
            &text[..200]
        );
    }

    #[test]
    fn default_is_valid() {
        ScenarioConfig::default().validate().unwrap();
    }

    #[test]
    fn each_broken_rule_names_its_field() {
        type Breaker = fn(&mut ScenarioConfig);
        let cases: Vec<(&str, Breaker)> = vec![
            ("dt", |c| c.dt = 0.0),
            ("dt", |c| c.dt = f64::NAN),
            ("time_limit", |c| c.time_limit = -1.0),
            ("num_candidates", |c| c.num_candidates = 0),
            ("candidate_spacing", |c| c.candidate_spacing = 0.0),
            ("first_candidate", |c| c.first_candidate = -5.0),
            ("vehicle_length", |c| c.vehicle_length = 0.0),
            ("delta", |c| c.delta = -0.1),
            ("cav_u_min", |c| c.cav_u_min = 0.5),
            ("cav_u_max", |c| c.cav_u_max = -1.0),
            ("cav_v_min", |c| c.cav_v_min = 0.0),
            ("cav_v_max", |c| c.cav_v_max = 4.0),
            ("cav_entry_speed_min", |c| c.cav_entry_speed_min = 30.0),
            ("cav_entry_speed_min", |c| c.cav_entry_speed_min = 1.0),
            ("hdv_count_min", |c| c.hdv_count_min = 0),
            ("hdv_count_min", |c| c.hdv_count_min = 9),
            ("hdv_count_max", |c| c.hdv_count_max = 100),
            ("hdv_speed_min", |c| c.hdv_speed_min = 40.0),
            ("hdv_gap_min", |c| c.hdv_gap_min = 0.0),
            ("idm_desired_speed_min", |c| c.idm_desired_speed_min = 50.0),
            ("idm_time_headway_min", |c| c.idm_time_headway_min = 0.0),
            ("idm_max_accel_min", |c| c.idm_max_accel_min = 5.0),
            ("idm_comfort_decel", |c| c.idm_comfort_decel = 0.0),
            ("idm_jam_distance", |c| c.idm_jam_distance = -1.0),
            ("idm_exponent", |c| c.idm_exponent = 0.0),
            ("selfish_fraction", |c| c.selfish_fraction = 1.5),
            ("altruism_min", |c| c.altruism_min = 5.0),
            ("altruism_sensitivity", |c| c.altruism_sensitivity = -1.0),
            ("impulse_std", |c| c.impulse_std = f64::INFINITY),
            ("p_become_inattentive", |c| c.p_become_inattentive = -0.1),
            ("p_become_attentive", |c| c.p_become_attentive = 2.0),
            ("p_start_inattentive", |c| c.p_start_inattentive = f64::NAN),
            ("alert_switch_probability", |c| c.alert_switch_probability = 1.5),
            ("alert_distance", |c| c.alert_distance = 0.0),
            ("alert_closing_speed", |c| c.alert_closing_speed = -1.0),
            ("hard_brake", |c| c.hard_brake = 0.0),
            ("hdv_accel_limit", |c| c.hdv_accel_limit = 0.0),
            ("obs_vehicles", |c| c.obs_vehicles = 0),
            ("settle_horizon", |c| c.settle_horizon = 0.0),
            ("dt", |c| c.dt = 1e-300),
            ("time_limit", |c| c.time_limit = 1e6),
            ("settle_horizon", |c| c.settle_horizon = 0.5),
            ("hdv_speed_max", |c| c.hdv_speed_max = 1e300),
            ("first_candidate", |c| c.first_candidate = 1e300),
            ("first_candidate", |c| c.first_candidate = 2e5),
            ("cav_u_min", |c| c.cav_u_min = -1e9),
            ("candidate_spacing", |c| {
                c.first_candidate = 5_000.0;
                c.candidate_spacing = 999.0;
            }),
            ("candidate_spacing", |c| c.candidate_spacing = 3.0),
        ];
        for (field, breaker) in cases {
            let mut cfg = ScenarioConfig::default();
            breaker(&mut cfg);
            match cfg.validate() {
                Err(ConfigError::Invalid { field: f, rule }) => {
                    assert_eq!(f, field, "wrong field reported (rule: {rule})");
                    assert!(!rule.is_empty());
                }
                Ok(()) => panic!("{field}: broken config accepted"),
            }
        }
    }

    /// A value of the wrong type is reported with its key and line, in TOML and JSON; a JSON key
    /// given twice is refused; a byte-order mark is skipped in JSON as in TOML.
    #[test]
    fn a_bad_value_names_its_key_and_line() {
        let cases: [(&str, bool, &str); 7] = [
            (
                "dt = 0.1\ncav_u_max = \"fast\"\n",
                true,
                "`cav_u_max` (line 2): invalid type: string \"fast\"",
            ),
            ("dt = nan\n", true, "`dt` (line 1): invalid type: null"),
            ("hdv_count_min = 5.0\n", true, "`hdv_count_min` (line 1)"),
            (
                "{\n  \"dt\": 0.1,\n  \"num_candidates\": 1180591620717411303424\n}",
                false,
                "`num_candidates` (line 3)",
            ),
            ("{\"dt\": 0.1, \"dt\": 0.2}", false, "key `dt` is given twice"),
            ("{\"dt\": true}", false, "`dt` (line 1): invalid type: boolean"),
            ("[1, 2]", false, "a config: a table of keys and values"),
        ];
        for (text, toml, expected) in cases {
            let err = if toml {
                ScenarioConfig::from_toml_str(text)
            } else {
                ScenarioConfig::from_json_str(text)
            }
            .unwrap_err()
            .to_string();
            assert!(err.contains(expected), "{text:?}: {err}");
        }
        assert!(ScenarioConfig::from_toml_str("dt = nan")
            .unwrap_err()
            .to_string()
            .contains("NaN"));
        let bom = ScenarioConfig::from_json_str("\u{feff}{\"dt\": 0.05}").unwrap();
        assert_eq!(bom.dt, 0.05);
        // From a file, the error names the file too.
        let dir = std::env::temp_dir().join(format!("confmerge-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.toml");
        std::fs::write(&path, "dt = 0.1\ncav_u_max = \"fast\"\n").unwrap();
        let err = ScenarioConfig::from_path(&path).unwrap_err().to_string();
        assert!(
            err.contains("bad.toml") && err.contains("`cav_u_max` (line 2)"),
            "{err}"
        );
        // A value that breaks a rule, too (TOML and JSON).
        for (name, text) in [("rule.toml", "dt = -1.0\n"), ("rule.json", "{\"dt\": -1.0}")] {
            let path = dir.join(name);
            std::fs::write(&path, text).unwrap();
            let err = ScenarioConfig::from_path(&path).unwrap_err().to_string();
            assert!(err.contains(name) && err.contains("`dt` must be > 0"), "{err}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn reads_toml_and_json_and_rejects_unknown_keys() {
        let cfg = ScenarioConfig::from_toml_str("dt = 0.05\nnum_candidates = 4\n").unwrap();
        assert_eq!(cfg.dt, 0.05);
        assert_eq!(cfg.num_candidates, 4);
        let cfg = ScenarioConfig::from_json_str(r#"{"delta": 1.5}"#).unwrap();
        assert_eq!(cfg.delta, 1.5);
        let err = ScenarioConfig::from_toml_str("dtt = 0.1\n").unwrap_err();
        assert!(err.to_string().contains("dtt"), "{err}");
        let err = ScenarioConfig::from_json_str(r#"{"dt": -1}"#).unwrap_err();
        assert!(err.to_string().contains("dt"), "{err}");
        let err = ScenarioConfig::from_toml_str("dt = \"fast\"\n").unwrap_err();
        assert!(matches!(err, EnvError::Parse(_)));
    }
}
