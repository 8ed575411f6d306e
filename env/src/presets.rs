//! Named scenarios: the paper's defaults and traffic in which the safety margins matter, each
//! with the sources of its numbers. One registry ([`PRESETS`]), reached by name from the CLI
//! (`--scenario NAME`), Gymnasium (`confmerge/RampMerge-<Name>-v0`) and Python
//! (`confmerge.scenarios()`). Presets are meant to be realistic traffic, not tuned to favour a
//! method: every change from `paper` is a range taken from its source.

use crate::config::ScenarioConfig;
use crate::error::EnvError;

/// One named scenario.
#[derive(Clone, Copy)]
pub struct Preset {
    /// Name on the command line and in tables (lower case).
    pub name: &'static str,
    /// The Gymnasium id's part (`confmerge/RampMerge-<gym_name>-v0`).
    pub gym_name: &'static str,
    /// One line on what the traffic is.
    pub description: &'static str,
    /// Where its numbers come from.
    pub sources: &'static str,
    /// Builds the config.
    pub build: fn() -> ScenarioConfig,
}

impl std::fmt::Debug for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Preset").field("name", &self.name).finish()
    }
}

/// Every preset, `paper` first.
pub const PRESETS: &[Preset] = &[
    Preset {
        name: "paper",
        gym_name: "Paper",
        description:
            "the paper's merge with DESIGN.md's defaults: IDM time headways 1-2 s, initial gaps 1-3 s, 3-8 HDVs",
        sources: "DESIGN.md §3; IDM parameters of Treiber, Hennecke and Helbing (2000), Phys. Rev. E 62, 1805 \
                  (T = 1.6 s, s0 = 2 m, b = 1.67 m/s²)",
        build: ScenarioConfig::default,
    },
    Preset {
        name: "peak",
        gym_name: "Peak",
        description: "peak-hour drivers who keep short headways: IDM time headways 0.5-1.0 s",
        sources: "time headways below 1 s are common in dense freeway traffic: the highD data set (Krajewski et al. \
                  2018, IEEE ITSC) shows time-headway distributions with most mass between 0.5 and 1.5 s; Treiber \
                  and Kesting (2013), Traffic Flow Dynamics, Springer, §11.3, give T about 1 s for dense traffic",
        build: || ScenarioConfig {
            idm_time_headway_min: 0.5,
            idm_time_headway_max: 1.0,
            ..ScenarioConfig::default()
        },
    },
    Preset {
        name: "dense",
        gym_name: "Dense",
        description: "near-capacity flow: initial gaps 0.8-1.8 s at 18-26 m/s, 6-12 HDVs",
        sources: "the Highway Capacity Manual (TRB 2010, ch. 11) puts the base capacity of a basic freeway lane at \
                  2,400 pc/h (a mean headway of 1.5 s) with speeds dropping below free flow near capacity",
        build: || ScenarioConfig {
            hdv_gap_min: 0.8,
            hdv_gap_max: 1.8,
            hdv_speed_min: 18.0,
            hdv_speed_max: 26.0,
            hdv_count_min: 6,
            hdv_count_max: 12,
            ..ScenarioConfig::default()
        },
    },
    Preset {
        name: "distracted",
        gym_name: "Distracted",
        description: "drivers inattentive half of the time (switching 0.03 / 0.03 per step), with 1.5x the impulse",
        sources: "in the SHRP2 naturalistic driving study drivers were engaged in distracting secondary tasks during \
                  about half of their driving time (Dingus et al. 2016, PNAS 113(10), 2636-2641): a stationary \
                  inattentive share of 0.5; the larger impulse is this project's choice, not a fitted value",
        build: || ScenarioConfig {
            p_become_inattentive: 0.03,
            p_become_attentive: 0.03,
            p_start_inattentive: 0.5,
            impulse_std: 0.45,
            ..ScenarioConfig::default()
        },
    },
    Preset {
        name: "inflow",
        gym_name: "Inflow",
        description: "the paper's traffic with more HDVs entering 200 m upstream of the ramp entry: Poisson arrivals \
                      at 0.4 veh/s (1,440 veh/h), so the CAV cannot wait for the platoon to pass",
        sources: "a flow of 1,440 veh/h/lane at the paper's speeds (about 26 m/s, 58 mi/h) is a density of about 25 \
                  veh/mi/lane, the boundary of levels of service C and D in the Highway Capacity Manual's freeway \
                  density thresholds (TRB 2010, ch. 11: C up to 26, D up to 35 pc/mi/ln; base capacity 2,400 \
                  pc/h/ln); Poisson arrivals are the textbook model of uncongested freeway arrivals (May 1990, \
                  Traffic Flow Fundamentals, Prentice Hall, ch. 2)",
        build: || ScenarioConfig {
            inflow_rate: 0.4,
            ..ScenarioConfig::default()
        },
    },
    Preset {
        name: "dense-inflow",
        gym_name: "DenseInflow",
        description: "near-capacity flow with light upstream inflow: `dense`'s platoon (gaps 0.8-1.8 s at 18-26 m/s, \
                      6-12 HDVs) and Poisson arrivals at 0.2 veh/s 200 m upstream, so the platoon never ends",
        sources: "`dense` and `inflow` combined (their sources); the rate 0.2 veh/s (720 veh/h) on top of a \
                  near-capacity platoon is this project's choice, the mix issue #28 asked for",
        build: || ScenarioConfig {
            inflow_rate: 0.2,
            ..(PRESETS[2].build)()
        },
    },
];

/// Which scenario a model or a calibration was made for: the preset it equals (or `custom`) and
/// the fingerprint of the whole config, so that a model is never used in another scenario by
/// mistake.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ScenarioStamp {
    /// The preset the config equals, or `custom`.
    pub name: String,
    /// FNV-1a hash of the config's JSON (every field).
    pub fingerprint: String,
}

impl ScenarioStamp {
    /// The stamp of `cfg`.
    pub fn of(cfg: &ScenarioConfig) -> Self {
        let name = PRESETS
            .iter()
            .find(|p| (p.build)() == *cfg)
            .map_or("custom", |p| p.name)
            .to_string();
        let json = serde_json::to_string(cfg).expect("a config serialises");
        Self {
            name,
            fingerprint: crate::io::fnv1a_hex(json.into_bytes()),
        }
    }
}

impl std::fmt::Display for ScenarioStamp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.name, self.fingerprint)
    }
}

/// The preset called `name`.
pub fn preset(name: &str) -> Result<&'static Preset, EnvError> {
    PRESETS
        .iter()
        .find(|p| p.name == name)
        .ok_or_else(|| EnvError::UnknownPreset {
            name: name.to_string(),
            known: preset_names().join(", "),
        })
}

/// Every preset's name, `paper` first.
pub fn preset_names() -> Vec<&'static str> {
    PRESETS.iter().map(|p| p.name).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_reads_back_from_its_commented_toml() {
        for preset in PRESETS {
            let cfg = (preset.build)();
            let text = cfg.to_commented_toml();
            assert_eq!(ScenarioConfig::from_toml_str(&text).unwrap(), cfg, "{}", preset.name);
        }
    }

    #[test]
    fn a_file_over_a_preset_overrides_only_its_keys() {
        let peak = (preset("peak").unwrap().build)();
        let cfg = ScenarioConfig::from_toml_str_over(&peak, "delta = 1.5\n").unwrap();
        assert_eq!(cfg.delta, 1.5);
        assert_eq!(
            cfg.idm_time_headway_max, peak.idm_time_headway_max,
            "the preset's value stays"
        );
        assert!(ScenarioConfig::from_json_str_over(&peak, r#"{"deltaa": 1.0}"#).is_err());
        assert!(ScenarioConfig::from_json_str_over(&peak, "[1, 2]").is_err());
        assert!(
            ScenarioConfig::from_json_str_over(&peak, r#"{"dt": -1.0}"#).is_err(),
            "validated"
        );
    }

    #[test]
    fn every_preset_is_valid_and_named_once() {
        for (i, p) in PRESETS.iter().enumerate() {
            (p.build)().validate().unwrap_or_else(|e| panic!("{}: {e}", p.name));
            assert!(PRESETS[..i]
                .iter()
                .all(|q| q.name != p.name && q.gym_name != p.gym_name));
            assert_eq!(preset(p.name).unwrap().name, p.name);
        }
        assert_eq!((PRESETS[0].build)(), ScenarioConfig::default(), "paper is the default");
        assert!(matches!(preset("rush"), Err(EnvError::UnknownPreset { .. })));
        let peak = (preset("peak").unwrap().build)();
        assert_eq!(ScenarioStamp::of(&peak).name, "peak");
        let custom = ScenarioConfig { delta: 1.3, ..peak };
        let stamp = ScenarioStamp::of(&custom);
        assert_eq!(stamp.name, "custom");
        assert_ne!(stamp.fingerprint, ScenarioStamp::of(&peak).fingerprint);
    }
}
