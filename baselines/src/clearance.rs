//! Clearance at the lane change: a safe longitudinal distance between the CAV and its new
//! leader and follower at the moment it changes lane.
//!
//! The paper's constraint (5) is a headway in *time* at the candidate: an HDV that is predicted
//! to reach the candidate more than `delta` after the CAV passes it, whatever their distance in
//! space. A yielding HDV a few metres behind the CAV at 8 m/s is predicted to arrive seconds
//! later, and the lane change puts the two bodies on top of each other (traced in `dense`,
//! seed 10000010: the CAV merges at 200.0 m with HDV 5 at 197.98 m). The distance that matters
//! at the lane change is the one of the responsibility-sensitive safety model (RSS,
//! Shalev-Shwartz, Shammah, Shashua 2017, "On a Formal Model of Safe and Scalable Self-driving
//! Cars", Definition 1), in the simplified form with one braking rate for both vehicles: the rear
//! vehicle, at `v_r`, reacts after `rho` and then brakes at `b`; the front one, at `v_f`, brakes at
//! `b` at once. They do not touch if the bumper-to-bumper gap is at least
//!
//! ```text
//!     d(v_r, v_f) = max(0, v_r rho + (v_r² - v_f²) / (2 b)) + d0
//! ```
//!
//! with `d0` the standstill distance. For the follower the rear vehicle is the HDV and the front
//! one the CAV; for the leader, mirrored.
//!
//! [`Clearance::lane_change_clear`] applies it to measured states: the CAV's position and speed
//! after the step it would merge in (the world's arithmetic), the HDVs' carried over the step at
//! their current speeds. A planner with a gate ([`crate::PlannerPolicy::with_gate`]) starts a
//! lane change only where it holds, else postpones (slows down and re-plans).

use confmerge_env::{ScenarioConfig, Traffic};
use serde::Serialize;

/// The RSS distance's parameters (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Clearance {
    /// Reaction time `rho` of the rear vehicle, s.
    pub reaction: f64,
    /// Braking rate `b` of both vehicles, m/s² (positive).
    pub braking: f64,
    /// Standstill distance `d0`, m (bumper to bumper).
    pub standstill: f64,
    /// Body length, m: the gap is the distance between the vehicles' reference points less it.
    pub length: f64,
}

/// Default reaction time of the gate, s. The simulated drivers react within a step (their IDM
/// reads the state at the start of each step), so `rho = dt` is what the driver model gives;
/// the default is this project's more cautious choice, half a second, which covers a driver
/// whose impulse pushes against the braking for a few steps (`dense`: see the README's table of
/// gate settings, made with `--param gate_reaction=...`).
pub const DEFAULT_GATE_REACTION: f64 = 0.5;

impl Clearance {
    /// The gate's parameters for scenario `cfg`: reaction `reaction` s; one braking rate, the
    /// CAV's hardest (`-cav_u_min`, or the HDVs' `hard_brake` if that is gentler): the rate the
    /// CAV can always brake at as the rear vehicle, and what it brakes at as the front one.
    /// (The single rate is the issue's simplified RSS: an HDV in front that brakes harder than
    /// the CAV can, up to `hard_brake`, is not covered; the IDM brakes that hard only when
    /// already too close.) The IDM's jam distance is `d0`; the scenario's body length.
    pub fn from_config(cfg: &ScenarioConfig, reaction: f64) -> Self {
        Self {
            reaction,
            braking: (-cfg.cav_u_min).min(cfg.hard_brake),
            standstill: cfg.idm_jam_distance,
            length: cfg.vehicle_length,
        }
    }

    /// The bumper-to-bumper gap a rear vehicle at `v_rear` needs behind a front one at
    /// `v_front`, m.
    #[inline]
    pub fn required_gap(&self, v_rear: f64, v_front: f64) -> f64 {
        let d = v_rear * self.reaction + (v_rear * v_rear - v_front * v_front) / (2.0 * self.braking);
        d.max(0.0) + self.standstill
    }

    /// The fastest a rear vehicle may go behind a front one at `v_front` with a bumper-to-bumper
    /// `gap`: the largest `v_rear >= 0` with `required_gap(v_rear, v_front) <= gap` (the
    /// distance grows with `v_rear`); `None` when the gap is below `d0` (no speed will do).
    #[inline]
    pub fn max_rear_speed(&self, gap: f64, v_front: f64) -> Option<f64> {
        let slack = gap - self.standstill;
        if slack.is_nan() || slack < 0.0 {
            return None; // below d0, or NaN
        }
        // v rho + (v² - v_f²) / 2b = slack, for v >= 0.
        let br = self.braking * self.reaction;
        Some(-br + (br * br + v_front * v_front + 2.0 * self.braking * slack).sqrt())
    }

    /// The slowest a front vehicle may go ahead of a rear one at `v_rear` with a bumper-to-bumper
    /// `gap`: the smallest `v_front >= 0` with `required_gap(v_rear, v_front) <= gap` (the
    /// distance shrinks as `v_front` grows); `None` when the gap is below `d0`.
    #[inline]
    pub fn min_front_speed(&self, gap: f64, v_rear: f64) -> Option<f64> {
        let slack = gap - self.standstill;
        if slack.is_nan() || slack < 0.0 {
            return None; // below d0, or NaN
        }
        let square = v_rear * v_rear + 2.0 * self.braking * (v_rear * self.reaction - slack);
        Some(square.max(0.0).sqrt())
    }

    /// Whether a rear vehicle at `(p, v)` = `rear` is far enough behind a front one at `front`.
    #[inline]
    pub fn holds(&self, rear: (f64, f64), front: (f64, f64)) -> bool {
        front.0 - rear.0 - self.length >= self.required_gap(rear.1, front.1)
    }

    /// Whether the CAV, changing lane at `(p_cav, v_cav)` at the end of the current step of
    /// `traffic`, has the clearance to its new leader and follower there: the HDVs' positions
    /// carried over the step at their current speeds, the leader the nearest HDV ahead of
    /// `p_cav` (the world's slot rule: strictly ahead), the follower the nearest one at or
    /// behind it. HDVs that have not entered the road yet are not in `traffic`.
    pub fn lane_change_clear(&self, traffic: &Traffic<'_>, p_cav: f64, v_cav: f64) -> bool {
        let dt = traffic.cfg.dt;
        let mut leader: Option<(f64, f64)> = None;
        let mut follower: Option<(f64, f64)> = None;
        for (&p, &v) in traffic.hdv_p.iter().zip(traffic.hdv_v) {
            let p = p + v * dt;
            if p > p_cav {
                if leader.is_none_or(|(q, _)| p < q) {
                    leader = Some((p, v));
                }
            } else if follower.is_none_or(|(q, _)| p > q) {
                follower = Some((p, v));
            }
        }
        let cav = (p_cav, v_cav);
        leader.is_none_or(|l| self.holds(cav, l)) && follower.is_none_or(|f| self.holds(f, cav))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clearance() -> Clearance {
        Clearance {
            reaction: 0.5,
            braking: 4.0,
            standstill: 2.0,
            length: 5.0,
        }
    }

    #[test]
    fn equal_speeds_need_the_reaction_distance_and_d0() {
        let c = clearance();
        assert!((c.required_gap(20.0, 20.0) - 12.0).abs() < 1e-12);
        // 5 m body + 12 m gap: exactly enough, a centimetre less is not.
        assert!(c.holds((0.0, 20.0), (17.0, 20.0)));
        assert!(!c.holds((0.0, 20.0), (16.99, 20.0)));
    }

    #[test]
    fn a_faster_rear_vehicle_needs_its_braking_distance_difference() {
        let c = clearance();
        // 30 m/s behind 20 m/s: 15 + (900 - 400) / 8 = 77.5, + 2.
        assert!((c.required_gap(30.0, 20.0) - 79.5).abs() < 1e-12);
        // A slower rear vehicle needs no more than d0 once its reaction distance is covered.
        assert!((c.required_gap(10.0, 30.0) - 2.0).abs() < 1e-12);
    }
}
