//! The RSS clearance at the lane change (`Clearance`): properties over random states.

use confmerge_baselines::Clearance;
use confmerge_env::{CavLane, CavState, ScenarioConfig, Traffic};
use proptest::prelude::*;

fn clearance() -> Clearance {
    Clearance::from_config(&ScenarioConfig::default(), 0.5)
}

proptest! {
    /// `lane_change_clear` says yes exactly when the nearest HDV ahead and the nearest one at
    /// or behind (carried over one step) are each at least the RSS distance away.
    #[test]
    fn the_gate_passes_exactly_the_states_with_the_rss_distance(
        hdvs in prop::collection::vec((-100.0f64..300.0, 0.0f64..35.0), 0..10),
        p_cav in 0.0f64..250.0,
        v_cav in 5.0f64..35.0,
    ) {
        let cfg = ScenarioConfig::default();
        let c = clearance();
        let mut sorted = hdvs.clone();
        sorted.sort_by(|a, b| b.0.total_cmp(&a.0)); // front of the platoon first, as the world keeps them
        let (p, v): (Vec<f64>, Vec<f64>) = sorted.iter().copied().unzip();
        let arrivals = vec![f64::NAN; p.len() * cfg.num_candidates];
        let entry = vec![0u32; p.len()];
        let candidates: Vec<f64> = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
        let traffic = Traffic {
            cfg: &cfg,
            time: 0.0,
            step: 0,
            cav: CavState { p: p_cav, v: v_cav, u: 0.0, lane: CavLane::Ramp },
            cav_slot: 0,
            hdv_p: &p,
            hdv_v: &v,
            hdv_arrivals: &arrivals,
            hdv_entry: &entry,
            candidates: &candidates,
        };
        let moved: Vec<(f64, f64)> = sorted.iter().map(|&(p, v)| (p + v * cfg.dt, v)).collect();
        let need = |rear: f64, front: f64| (rear * 0.5 + (rear * rear - front * front) / (2.0 * c.braking)).max(0.0) + c.standstill;
        let leader = moved.iter().filter(|h| h.0 > p_cav).min_by(|a, b| a.0.total_cmp(&b.0));
        let follower = moved.iter().filter(|h| h.0 <= p_cav).max_by(|a, b| a.0.total_cmp(&b.0));
        let expected = leader.is_none_or(|l| l.0 - p_cav - c.length >= need(v_cav, l.1))
            && follower.is_none_or(|f| p_cav - f.0 - c.length >= need(f.1, v_cav));
        prop_assert_eq!(c.lane_change_clear(&traffic, p_cav, v_cav), expected);
        // And a lane change it passes never puts two bodies on top of each other.
        if expected {
            prop_assert!(moved.iter().all(|h| (h.0 - p_cav).abs() >= c.length));
        }
    }

    /// The required gap grows with the rear vehicle's speed and shrinks with the front one's.
    #[test]
    fn the_distance_is_monotone_in_the_speeds(v_rear in 0.0f64..40.0, v_front in 0.0f64..40.0, dv in 0.0f64..5.0) {
        let c = clearance();
        prop_assert!(c.required_gap(v_rear + dv, v_front) >= c.required_gap(v_rear, v_front));
        prop_assert!(c.required_gap(v_rear, v_front + dv) <= c.required_gap(v_rear, v_front));
        prop_assert!(c.required_gap(v_rear, v_front) >= c.standstill);
    }
}
