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

proptest! {
    /// The closed-form speeds invert the distance: the fastest rear speed behind a gap needs
    /// exactly that gap (or `d0`, when even standing still would do), the slowest front speed
    /// needs at most it, and a gap below `d0` admits no speed.
    #[test]
    fn the_speed_limits_invert_the_rss_distance(gap in 0.0f64..200.0, v in 0.0f64..40.0) {
        let c = clearance();
        match c.max_rear_speed(gap, v) {
            Some(rear) => {
                prop_assert!(rear >= 0.0);
                prop_assert!((c.required_gap(rear, v) - gap).abs() <= 1e-7 * gap.max(1.0));
                prop_assert!(c.required_gap(rear + 0.01, v) > gap);
            }
            None => prop_assert!(gap < c.standstill),
        }
        match c.min_front_speed(gap, v) {
            Some(front) => {
                prop_assert!(c.required_gap(v, front) <= gap + 1e-7 * gap.max(1.0));
                if front > 0.01 {
                    prop_assert!(c.required_gap(v, front - 0.01) > gap);
                }
            }
            None => prop_assert!(gap < c.standstill),
        }
        prop_assert!(c.max_rear_speed(f64::NAN, v).is_none() && c.min_front_speed(f64::NAN, v).is_none());
    }

    /// `time_at_full_accel` is the root of `d = v t + a t² / 2`, never later than at constant
    /// speed.
    #[test]
    fn full_acceleration_covers_the_distance_in_the_time_given(
        d in 0.0f64..500.0,
        v in 0.0f64..40.0,
        a in 0.1f64..5.0,
    ) {
        let t = confmerge_baselines::planner::time_at_full_accel(d, v, a);
        prop_assert!(t >= 0.0);
        prop_assert!((v * t + 0.5 * a * t * t - d).abs() <= 1e-9 * d.max(1.0));
        if v > 0.0 {
            prop_assert!(t <= d / v + 1e-12);
        }
    }

    /// `floor_arrival_from`, which skips the floor where it cannot bind, is `floor_arrival` with
    /// the floor `now + time_at_full_accel(...)` bit for bit: over windows starting anywhere,
    /// within 1 ms of the floor, within 1e-8 s of it, where the skip's test decides, and a few
    /// representable numbers from it (HDVs at rest, at the candidate or past it included).
    #[test]
    fn the_floor_skipped_where_it_cannot_bind_changes_no_bit(
        now in 0.0f64..60.0,
        dist in prop_oneof![Just(0.0f64), Just(-0.01), 0.0f64..1e-6, 0.0f64..400.0],
        v0 in prop_oneof![Just(0.0f64), 0.0f64..1e-6, 0.0f64..40.0],
        accel in 0.1f64..5.0,
        (early, late) in (0.0f64..5.0, 0.0f64..5.0),
        start in 0usize..4,
        ulps in -4i64..5,
        offset in -1e-6f64..1e-6,
        anywhere in -10.0f64..80.0,
    ) {
        use confmerge_baselines::planner::{floor_arrival, floor_arrival_from, time_at_full_accel};
        use confmerge_baselines::Margin;
        let m = Margin { early, late };
        let floor = now + time_at_full_accel(dist, v0, accel);
        let lo = match start {
            0 => floor + 1e3 * offset,
            1 => floor + 1e-2 * offset,
            2 if floor.is_finite() && floor > 0.0 => f64::from_bits((floor.to_bits() as i64 + ulps) as u64),
            _ => anywhere,
        };
        let mu = lo + early;
        let (a, ma) = floor_arrival_from(now, mu, m, dist, v0, accel);
        let (b, mb) = floor_arrival(mu, m, floor);
        prop_assert_eq!(
            (a.to_bits(), ma.early.to_bits(), ma.late.to_bits()),
            (b.to_bits(), mb.early.to_bits(), mb.late.to_bits())
        );
    }

    /// The arrival floor keeps coverage: every arrival at or after the floor that lay in the
    /// window lies in the floored one; the floored window starts at or after the floor, holds
    /// its arrival, and equals the window when that already started after the floor.
    #[test]
    fn the_arrival_floor_keeps_every_arrival_the_window_covered(
        mu in -10.0f64..60.0,
        early in 0.0f64..5.0,
        late in 0.0f64..5.0,
        floor in -10.0f64..60.0,
        at in 0.0f64..1.0,
    ) {
        use confmerge_baselines::{planner::floor_arrival, Margin};
        let m = Margin { early, late };
        let (mu2, m2) = floor_arrival(mu, m, floor);
        let (lo, hi) = (mu - early, mu + late);
        let (lo2, hi2) = (mu2 - m2.early, mu2 + m2.late);
        prop_assert!(m2.early >= 0.0 && m2.late >= 0.0);
        prop_assert!(lo2 >= floor.min(lo) - 1e-9);
        if lo >= floor {
            prop_assert_eq!((mu2, m2), (mu, m));
        } else {
            prop_assert!((lo2 - floor).abs() <= 1e-9);
        }
        let truth = lo + at * (hi - lo);
        if truth >= floor {
            prop_assert!(truth >= lo2 - 1e-9 && truth <= hi2 + 1e-9, "{truth} not in [{lo2}, {hi2}]");
        }
        if hi < floor {
            prop_assert!((hi2 - lo2 - (hi - lo)).abs() <= 1e-9, "a window wholly before the floor keeps its width");
        }
    }
}
