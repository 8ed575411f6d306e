//! The human driver model: Treiber's Intelligent Driver Model with the paper's altruism term,
//! a hidden two-state Markov mode and an i.i.d. impulse (paper §II-A and §V-A).

use crate::config::ScenarioConfig;
use crate::math::exp;
use crate::rng::EpisodeRng;
use serde::Serialize;

/// One driver's parameters, drawn i.i.d. per driver from the config's ranges, so that the
/// prior over drivers is exchangeable (paper Assumption 1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DriverParams {
    /// IDM desired speed `v0`, m/s.
    pub desired_speed: f64,
    /// IDM desired time headway `T`, s.
    pub time_headway: f64,
    /// IDM maximum acceleration `a`, m/s².
    pub max_accel: f64,
    /// IDM comfortable deceleration `b`, m/s².
    pub comfort_decel: f64,
    /// IDM jam distance `s0`, m.
    pub jam_distance: f64,
    /// IDM free-road exponent `δ` (4 in Treiber's model).
    pub exponent: f64,
    /// Altruism level `rho_n >= 0`, m/s²; 0 for a driver who never yields.
    pub altruism: f64,
}

impl DriverParams {
    /// Draws one driver from the config's prior.
    pub fn sample(cfg: &ScenarioConfig, rng: &mut EpisodeRng) -> Self {
        let desired_speed = rng.range(cfg.idm_desired_speed_min, cfg.idm_desired_speed_max);
        let time_headway = rng.range(cfg.idm_time_headway_min, cfg.idm_time_headway_max);
        let max_accel = rng.range(cfg.idm_max_accel_min, cfg.idm_max_accel_max);
        let selfish = rng.bernoulli(cfg.selfish_fraction);
        let altruism_draw = rng.range(cfg.altruism_min, cfg.altruism_max);
        Self {
            desired_speed,
            time_headway,
            max_accel,
            comfort_decel: cfg.idm_comfort_decel,
            jam_distance: cfg.idm_jam_distance,
            exponent: cfg.idm_exponent,
            altruism: if selfish { 0.0 } else { altruism_draw },
        }
    }

    /// A typical driver (T = 1.5 s, a = 1.5 m/s², b = 2 m/s², s0 = 2 m, δ = 4) with the given
    /// desired speed and altruism: for constructed scenarios in tests and examples.
    pub fn typical(desired_speed: f64, altruism: f64) -> Self {
        Self {
            desired_speed,
            time_headway: 1.5,
            max_accel: 1.5,
            comfort_decel: 2.0,
            jam_distance: 2.0,
            exponent: 4.0,
            altruism,
        }
    }

    /// The per-driver constants the simulator needs every step, computed once.
    pub fn constants(&self) -> DriverConstants {
        DriverConstants {
            max_accel: self.max_accel,
            time_headway: self.time_headway,
            jam_distance: self.jam_distance,
            exponent: self.exponent,
            altruism: self.altruism,
            inv_desired_speed: 1.0 / self.desired_speed,
            inv_two_sqrt_ab: 1.0 / (2.0 * (self.max_accel * self.comfort_decel).sqrt()),
        }
    }

    /// IDM desired gap `s*(v, dv) = s0 + max(0, v T + v dv / (2 sqrt(a b)))`, m.
    pub fn desired_gap(&self, v: f64, dv: f64) -> f64 {
        self.constants().desired_gap(v, dv)
    }

    /// IDM acceleration at speed `v`; `leader` is `(gap, v - v_leader)` with `gap` the
    /// bumper-to-bumper distance, or `None` on a free road.
    pub fn idm_accel(&self, v: f64, leader: Option<(f64, f64)>) -> f64 {
        let (gap, dv) = leader.unwrap_or(FREE_ROAD);
        self.constants().idm_accel(v, gap, dv)
    }

    /// The steady-state gap behind a leader at the same speed `v` (IDM equilibrium),
    /// `s*(v) / sqrt(1 - (v/v0)^δ)`, m; infinite at or above the desired speed.
    pub fn equilibrium_gap(&self, v: f64) -> f64 {
        let free = (v / self.desired_speed).powf(self.exponent);
        if free >= 1.0 {
            return f64::INFINITY;
        }
        self.desired_gap(v, 0.0) / (1.0 - free).sqrt()
    }

    /// The paper's yielding term `rho exp(-alpha dp²)`, m/s², to be subtracted.
    pub fn yielding(&self, alpha: f64, dp: f64) -> f64 {
        self.constants().yielding(alpha, dp)
    }
}

/// `(gap, v - v_leader)` of a free road: a leader infinitely far ahead exerts no interaction
/// (the desired gap over an infinite gap is 0), so the IDM needs no separate free-road branch.
pub const FREE_ROAD: (f64, f64) = (f64::INFINITY, 0.0);

/// One driver as the simulator's hot loop needs it: the [`DriverParams`] that enter the model
/// every step, with the divisions and the square root done once per driver.
/// [`DriverParams`] delegates its model functions here, so the IDM is written once.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriverConstants {
    /// IDM maximum acceleration `a`, m/s².
    pub max_accel: f64,
    /// IDM desired time headway `T`, s.
    pub time_headway: f64,
    /// IDM jam distance `s0`, m.
    pub jam_distance: f64,
    /// IDM free-road exponent `δ`; exactly 4 takes a fast path without `powf`.
    pub exponent: f64,
    /// Altruism level `rho`, m/s²; 0 switches the yielding term off.
    pub altruism: f64,
    /// `1 / v0`.
    pub inv_desired_speed: f64,
    /// `1 / (2 sqrt(a b))`.
    pub inv_two_sqrt_ab: f64,
}

impl DriverConstants {
    /// IDM desired gap `s*(v, dv)`, m.
    #[inline]
    pub fn desired_gap(&self, v: f64, dv: f64) -> f64 {
        let dynamic = v * self.time_headway + v * dv * self.inv_two_sqrt_ab;
        self.jam_distance + if dynamic > 0.0 { dynamic } else { 0.0 }
    }

    /// IDM acceleration at speed `v` behind a leader `gap` m ahead (bumper to bumper) whose
    /// speed is `v - dv`; [`FREE_ROAD`] for no leader. Gaps below 1 cm count as 1 cm.
    #[inline]
    pub fn idm_accel(&self, v: f64, gap: f64, dv: f64) -> f64 {
        let ratio = v * self.inv_desired_speed;
        let free = if self.exponent == 4.0 {
            let r2 = ratio * ratio;
            r2 * r2
        } else {
            ratio.powf(self.exponent)
        };
        let s = self.desired_gap(v, dv) / if gap > 0.01 { gap } else { 0.01 };
        self.max_accel * (1.0 - free - s * s)
    }

    /// The yielding term `rho exp(-alpha dp²)`, m/s².
    #[inline]
    pub fn yielding(&self, alpha: f64, dp: f64) -> f64 {
        let e = alpha * dp * dp;
        // exp(-40) is far below any resolution that matters (and selfish drivers have rho = 0).
        if self.altruism > 0.0 && e <= 40.0 {
            self.altruism * exp(-e)
        } else {
            0.0
        }
    }
}

/// The driver's hidden internal state `s_n(t)` (paper eq. (4)): a two-state Markov chain.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum DriverMode {
    /// Follows the IDM and, if altruistic, yields to the merging CAV.
    Attentive,
    /// Ignores the CAV and drives with a larger impulse.
    Inattentive,
}

impl DriverMode {
    /// The probability per step of leaving this mode.
    pub fn switch_probability(self, cfg: &ScenarioConfig) -> f64 {
        match self {
            DriverMode::Attentive => cfg.p_become_inattentive,
            DriverMode::Inattentive => cfg.p_become_attentive,
        }
    }

    /// The other mode.
    pub fn other(self) -> Self {
        match self {
            DriverMode::Attentive => DriverMode::Inattentive,
            DriverMode::Inattentive => DriverMode::Attentive,
        }
    }

    /// The mode's name in recordings: `attentive` or `inattentive`.
    pub fn as_str(self) -> &'static str {
        match self {
            DriverMode::Attentive => "attentive",
            DriverMode::Inattentive => "inattentive",
        }
    }
}

/// One HDV acceleration: IDM behind a leader `gap` m ahead closing at `dv` ([`FREE_ROAD`] for
/// none), minus the yielding term when attentive and the CAV is on the ramp `cav_on_ramp_dp` m
/// behind, plus the impulse; clipped to the physical limits.
#[inline]
#[allow(clippy::too_many_arguments)]
pub fn hdv_acceleration(
    cfg: &ScenarioConfig,
    driver: &DriverConstants,
    mode: DriverMode,
    v: f64,
    gap: f64,
    dv: f64,
    cav_on_ramp_dp: Option<f64>,
    standard_normal: f64,
) -> f64 {
    let mut a = driver.idm_accel(v, gap, dv);
    let impulse_scale = match mode {
        DriverMode::Attentive => {
            if let Some(dp) = cav_on_ramp_dp {
                a -= driver.yielding(cfg.altruism_sensitivity, dp);
            }
            1.0
        }
        DriverMode::Inattentive => cfg.inattentive_impulse_scale,
    };
    a += cfg.impulse_std * impulse_scale * standard_normal;
    // `clamp` without its NaN handling and bounds assertion (the config is validated).
    let a = if a < -cfg.hard_brake { -cfg.hard_brake } else { a };
    if a > cfg.hdv_accel_limit {
        cfg.hdv_accel_limit
    } else {
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn driver() -> DriverParams {
        DriverParams::typical(30.0, 2.0)
    }

    #[test]
    fn idm_free_road_accelerates_below_and_brakes_above_desired_speed() {
        let d = driver();
        assert!((d.idm_accel(0.0, None) - 1.5).abs() < 1e-12);
        assert!(d.idm_accel(20.0, None) > 0.0);
        assert!(d.idm_accel(30.0, None).abs() < 1e-12);
        assert!(d.idm_accel(35.0, None) < 0.0);
    }

    #[test]
    fn idm_is_zero_at_equilibrium_gap() {
        let d = driver();
        for v in [5.0, 15.0, 25.0] {
            let s = d.equilibrium_gap(v);
            assert!(d.idm_accel(v, Some((s, 0.0))).abs() < 1e-9, "v {v}");
            assert!(d.idm_accel(v, Some((0.8 * s, 0.0))) < 0.0);
            assert!(d.idm_accel(v, Some((1.2 * s, 0.0))) > 0.0);
        }
        assert_eq!(d.equilibrium_gap(30.0), f64::INFINITY);
    }

    #[test]
    fn generic_exponent_matches_fast_path() {
        let mut d = driver();
        let fast = d.idm_accel(21.0, Some((30.0, 1.0)));
        d.exponent = 4.0 + 1e-15;
        let slow = d.idm_accel(21.0, Some((30.0, 1.0)));
        assert!((fast - slow).abs() < 1e-9);
    }

    #[test]
    fn yielding_decays_with_distance_and_is_zero_for_selfish() {
        let d = driver();
        assert!((d.yielding(0.005, 0.0) - 2.0).abs() < 1e-12);
        assert!(d.yielding(0.005, 10.0) > d.yielding(0.005, 20.0));
        assert_eq!(d.yielding(0.005, 200.0), 0.0);
        let selfish = DriverParams { altruism: 0.0, ..d };
        assert_eq!(selfish.yielding(0.005, 0.0), 0.0);
    }

    #[test]
    fn modes_know_their_switch_probability_and_the_other_mode() {
        let cfg = ScenarioConfig::default();
        assert_eq!(DriverMode::Attentive.switch_probability(&cfg), 0.01);
        assert_eq!(DriverMode::Inattentive.switch_probability(&cfg), 0.05);
        assert_eq!(DriverMode::Attentive.other(), DriverMode::Inattentive);
        assert_eq!(DriverMode::Inattentive.other(), DriverMode::Attentive);
    }
}
