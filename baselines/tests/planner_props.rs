//! Property tests of the planner against an independent brute force over a fine grid of merge
//! times and merge speeds.

use confmerge_baselines::planner::{
    cubic, latest_cubic_arrival, plan, terminal_speed_range, PlanRequest, PlannerLimits,
};
use confmerge_baselines::Margin;
use confmerge_env::{EpisodeRng, ScenarioConfig};
use proptest::prelude::*;

fn limits() -> PlannerLimits {
    PlannerLimits {
        horizon: 30.0,
        ..PlannerLimits::from_config(&ScenarioConfig::default())
    }
}

/// Whether the cubic through `(p, v)` reaching `dist` after `t` at speed `v + w` keeps the
/// limits at every tenth of a step (with a small safety margin).
fn kinematics_ok(lim: &PlannerLimits, v: f64, dist: f64, t: f64, w: f64, margin: f64) -> bool {
    let [a, b, c, _] = cubic(0.0, v, dist, t, w);
    let n = ((t / lim.dt) * 10.0).round() as usize;
    (0..=n).all(|i| {
        let s = t * i as f64 / n as f64;
        let u = 6.0 * a * s + 2.0 * b;
        let vel = 3.0 * a * s * s + 2.0 * b * s + c;
        u >= lim.u_min + margin && u <= lim.u_max - margin && vel >= lim.v_min + margin && vel <= lim.v_max - margin
    })
}

fn headway_ok(lim: &PlannerLimits, req: &PlanRequest<'_>, l: usize, t_abs: f64) -> bool {
    let l_count = req.candidates.len();
    (0..req.arrivals.len() / l_count).all(|n| {
        let i = n * l_count + l;
        // Ahead of the HDV by its early margin, or behind it by its late one.
        let (mu, m) = (req.arrivals[i], req.margins[i]);
        t_abs <= mu - lim.delta - m.early || t_abs >= mu + lim.delta + m.late
    })
}

/// Smallest merge time on the dt grid over every candidate and a grid of 301 merge speeds.
fn brute_force(req: &PlanRequest<'_>, lim: &PlannerLimits) -> Option<f64> {
    brute_force_where(req, lim, &|l, t_abs| headway_ok(lim, req, l, t_abs))
}

/// [`brute_force`] over the merge times `free(candidate, t_abs)` allows.
fn brute_force_where(req: &PlanRequest<'_>, lim: &PlannerLimits, free: &dyn Fn(usize, f64) -> bool) -> Option<f64> {
    let max_k = (lim.horizon / lim.dt).floor() as usize;
    for k in 1..=max_k {
        let t = k as f64 * lim.dt;
        let t_abs = req.now + t;
        for (l, &c) in req.candidates.iter().enumerate() {
            let dist = c - req.p;
            if dist <= 0.0 || !free(l, t_abs) {
                continue;
            }
            for j in 0..=300 {
                let vm = lim.v_min + (lim.v_max - lim.v_min) * j as f64 / 300.0;
                if kinematics_ok(lim, req.v, dist, t, vm - req.v, 1e-6) {
                    return Some(t_abs);
                }
            }
        }
    }
    None
}

prop_compose! {
    fn scenario()(
        p in 0.0f64..190.0,
        v in 5.0f64..35.0,
        n in 0usize..8,
        seed in any::<u64>(),
    ) -> (f64, f64, Vec<f64>, Vec<Margin>) {
        let mut rng = EpisodeRng::new(seed, 0);
        let l_count = 10;
        let mut arrivals = Vec::new();
        let mut margins = Vec::new();
        for i in 0..n {
            // HDVs ordered front first: later HDVs arrive later at every candidate.
            let base = 2.0 * i as f64 + rng.range(0.0, 6.0);
            for l in 0..l_count {
                arrivals.push(base + 0.8 * l as f64);
                // Symmetric or one-sided (the sides drawn apart).
                let side = |rng: &mut EpisodeRng| if rng.bernoulli(0.2) { 0.0 } else { rng.range(0.0, 2.0) };
                let early = side(&mut rng);
                let late = if rng.bernoulli(0.5) { early } else { side(&mut rng) };
                margins.push(Margin { early, late });
            }
        }
        (p, v, arrivals, margins)
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn plans_are_feasible_minimal_and_infeasible_only_when_nothing_exists((p, v, arrivals, margins) in scenario()) {
        let given = limits();
        let cands: Vec<f64> = (0..10).map(|l| 200.0 + 20.0 * l as f64).collect();
        let req = PlanRequest { now: 0.0, p, v, candidates: &cands, arrivals: &arrivals, margins: &margins };
        let got = plan(&req, &given).unwrap();
        // The planner's speed limits contain the current speed (the tracking margin of
        // `from_config` may exclude it); the brute force plans within the same limits.
        let lim = PlannerLimits { v_min: given.v_min.min(v), v_max: given.v_max.max(v), ..given };
        let brute = brute_force(&req, &lim);
        match got {
            Some(pl) => {
                let t = pl.steps as f64 * lim.dt;
                prop_assert!((pl.merge_time - t).abs() < 1e-9);
                // Reaches the candidate at the planned speed.
                prop_assert!((pl.position(t) - cands[pl.candidate]).abs() < 1e-6);
                prop_assert!((pl.speed(t) - pl.merge_speed).abs() < 1e-6);
                // Limits at every grid step (and every tenth of one).
                prop_assert!(kinematics_ok(&lim, v, cands[pl.candidate] - p, t, pl.merge_speed - v, -1e-7));
                prop_assert!(headway_ok(&lim, &req, pl.candidate, pl.merge_time));
                // Minimal: no brute-force plan is earlier.
                if let Some(b) = brute {
                    prop_assert!(pl.merge_time <= b + 1e-9, "planner {} later than brute force {}", pl.merge_time, b);
                }
            }
            None => prop_assert!(brute.is_none(), "planner found nothing, brute force found {:?}", brute),
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// With a smallest slot headway, the plan is the brute force's earliest over the merge times
    /// that keep eq. (5) and lie in no closed slot: none between HDVs `i` and `i + 1` measured
    /// less than the headway apart (front to front over the follower's speed), that is inside
    /// the hull of their two windows (the generator's arrivals put a follower's window wholly
    /// before its leader's now and then). With headway 0 it is `plan`.
    #[test]
    fn plans_merge_only_into_slots_wide_enough_now(
        (p, v, arrivals, margins) in scenario(),
        seed in any::<u64>(),
        min_slot_headway in prop_oneof![Just(0.0f64), 0.5f64..4.0],
    ) {
        use confmerge_baselines::planner::{plan_with_clearance, ClearanceCheck};
        let given = limits();
        let cands: Vec<f64> = (0..10).map(|l| 200.0 + 20.0 * l as f64).collect();
        let req = PlanRequest { now: 0.0, p, v, candidates: &cands, arrivals: &arrivals, margins: &margins };
        let n = arrivals.len() / cands.len();
        let mut rng = EpisodeRng::new(seed, 1);
        let speeds: Vec<f64> = (0..n).map(|_| rng.range(0.0, 35.0)).collect();
        let mut positions = Vec::with_capacity(n);
        let mut x = 300.0;
        for _ in 0..n {
            positions.push(x);
            x -= rng.range(5.0, 90.0);
        }
        let check = ClearanceCheck { clearance: None, speeds: &speeds, positions: &positions, min_slot_headway, merge_speed_margin: 0.0 };
        let got = plan_with_clearance(&req, &given, Some(&check)).unwrap();
        if min_slot_headway == 0.0 {
            prop_assert_eq!(got.map(|p| (p.candidate, p.steps)), plan(&req, &given).unwrap().map(|p| (p.candidate, p.steps)));
        }
        let lim = PlannerLimits { v_min: given.v_min.min(v), v_max: given.v_max.max(v), ..given };
        let l_count = cands.len();
        let start = |i: usize, l: usize| arrivals[i * l_count + l] - lim.delta - margins[i * l_count + l].early;
        let end = |i: usize, l: usize| arrivals[i * l_count + l] + lim.delta + margins[i * l_count + l].late;
        let closed = |i: usize| positions[i] - positions[i + 1] < min_slot_headway * speeds[i + 1].max(1.0);
        let in_hull = |i: usize, l: usize, t: f64| {
            t > start(i, l).min(start(i + 1, l)) && t < end(i, l).max(end(i + 1, l))
        };
        let free = |l: usize, t: f64| {
            headway_ok(&lim, &req, l, t) && !(0..n.saturating_sub(1)).any(|i| closed(i) && in_hull(i, l, t))
        };
        let brute = brute_force_where(&req, &lim, &free);
        match got {
            Some(pl) => {
                prop_assert!(free(pl.candidate, pl.merge_time), "merges into a closed slot at {}", pl.merge_time);
                if let Some(b) = brute {
                    prop_assert!(pl.merge_time <= b + 1e-9, "planner {} later than brute force {}", pl.merge_time, b);
                }
            }
            None => prop_assert!(brute.is_none(), "planner found nothing, brute force found {:?}", brute),
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    /// From `v0 >= v_min` (as in the planner, whose limits contain the current speed) no cubic
    /// plan merges after [`latest_cubic_arrival`]: past it `terminal_speed_range` finds no merge
    /// speed, and the brute force of this file none either (tightness: the next test).
    #[test]
    fn no_cubic_plan_merges_after_the_latest_cubic_arrival(
        v0 in 5.05f64..34.95,
        dist in 1.0f64..600.0,
        beyond in 1.0f64..3.0,
    ) {
        let lim = limits();
        let latest = latest_cubic_arrival(&lim, dist, v0);
        let t = latest * beyond + 1e-9;
        prop_assert!(terminal_speed_range(&lim, t, dist, v0).is_none(), "feasible at {t} > {latest}");
        let w_steps = 400;
        let brute_feasible = (0..=w_steps).any(|i| {
            let w = (lim.v_min - v0) + (lim.v_max - lim.v_min) * i as f64 / w_steps as f64;
            kinematics_ok(&lim, v0, dist, t, w, 0.0)
        });
        prop_assert!(!brute_feasible, "the brute force found a plan at {} > {}", t, latest);
    }
}

/// The bound is the mean speed of the quadratic profile that touches `v_min` at `2T/3`: with
/// acceleration limits out of the way that profile is a plan, so no later merge time is lost.
#[test]
fn the_latest_cubic_arrival_is_reached_without_acceleration_limits() {
    let lim = PlannerLimits {
        u_min: -1e3,
        u_max: 1e3,
        ..limits()
    };
    for (v0, dist) in [(25.0, 200.0), (10.0, 50.0), (33.0, 480.0)] {
        let latest = latest_cubic_arrival(&lim, dist, v0);
        assert!(
            terminal_speed_range(&lim, latest * (1.0 - 1e-6), dist, v0).is_some(),
            "{v0} {dist}"
        );
        assert!(
            terminal_speed_range(&lim, latest * (1.0 + 1e-6), dist, v0).is_none(),
            "{v0} {dist}"
        );
    }
    // From below `v_min` the mean-speed argument fails (the CAV may speed up at any pace): no
    // bound. (Neither is `terminal_speed_range` meant for a speed outside the limits: the
    // planner widens its limits to contain the current speed.)
    assert_eq!(latest_cubic_arrival(&limits(), 100.0, 0.0), f64::INFINITY);
}

/// An HDV whose arrival and early margin are both `+inf` has a NaN window start (`inf - inf`):
/// a window that contains no time. It forbids nothing, and it does not hide the others from the
/// search (the windows are walked by start, and a NaN one never starts).
#[test]
fn a_window_with_a_nan_start_forbids_nothing_and_hides_nothing() {
    let lim = limits();
    let cands: Vec<f64> = (0..10).map(|l| 200.0 + 20.0 * l as f64).collect();
    let one = |mu: f64, early: f64| {
        (
            cands.iter().map(|_| mu).collect::<Vec<f64>>(),
            vec![Margin { early, late: 0.3 }; 10],
        )
    };
    let (never, never_m) = one(f64::INFINITY, f64::INFINITY);
    let (soon, soon_m) = one(8.0, 2.0);
    let with = |first: bool| {
        let (mut arrivals, mut margins) = if first {
            (never.clone(), never_m.clone())
        } else {
            (Vec::new(), Vec::new())
        };
        arrivals.extend(&soon);
        margins.extend(&soon_m);
        (arrivals, margins)
    };
    let (a2, m2) = with(true);
    let (a1, m1) = with(false);
    let req = |arrivals: &'_ [f64], margins: &'_ [Margin]| -> Option<(usize, usize)> {
        let r = PlanRequest {
            now: 0.0,
            p: 0.0,
            v: 20.0,
            candidates: &cands,
            arrivals,
            margins,
        };
        plan(&r, &lim).unwrap().map(|p| (p.candidate, p.steps))
    };
    let both = req(&a2, &m2).expect("a plan exists");
    assert_eq!(Some(both), req(&a1, &m1));
    // The finite HDV's window binds: without it the CAV would merge earlier.
    let alone = req(&never, &never_m).expect("a plan exists");
    assert!(alone.1 < both.1 || alone.0 != both.0, "{alone:?} {both:?}");
    let r = PlanRequest {
        now: 0.0,
        p: 0.0,
        v: 20.0,
        candidates: &cands,
        arrivals: &a2,
        margins: &m2,
    };
    assert!(confmerge_baselines::slot_is_free(&r, &lim, both.0, both.1 as f64 * lim.dt).unwrap());
}

#[test]
fn unbounded_hdv_rules_out_the_slots_next_to_it() {
    let lim = limits();
    let cands = [200.0];
    // HDV 0 arrives at 5 s (C = 0.2), HDV 1 unbounded, HDV 2 at 15 s (C = 0.2).
    let arrivals = [5.0, 10.0, 15.0];
    let margins = [0.2, f64::INFINITY, 0.2].map(Margin::symmetric);
    let req = PlanRequest {
        now: 0.0,
        p: 0.0,
        v: 20.0,
        candidates: &cands,
        arrivals: &arrivals,
        margins: &margins,
    };
    let pl = plan(&req, &lim).unwrap().unwrap();
    // Not between HDV 0 and HDV 2: either before HDV 0's window or after HDV 2's.
    assert!(
        pl.merge_time <= 5.0 - 1.2 + 1e-9 || pl.merge_time >= 15.0 + 1.2 - 1e-9,
        "{}",
        pl.merge_time
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    /// A merge speed margin moves only the merge speed: the plan merges at the same candidate at
    /// the same time as without it, within the acceleration and speed limits, at a speed that
    /// keeps the clearance ([`ClearanceCheck::merge_speeds`]): the energy-optimal one clamped
    /// `margin` inside that range (a side no neighbour bounds keeps no margin; the middle where
    /// the range is narrower than `2 margin`), then into what the limits allow.
    #[test]
    fn a_merge_speed_margin_moves_only_the_merge_speed(
        (p, v, arrivals, margins) in scenario(),
        seed in any::<u64>(),
        margin in 0.25f64..6.0,
    ) {
        use confmerge_baselines::planner::{plan_with_clearance, ClearanceCheck};
        use confmerge_baselines::Clearance;
        let given = limits();
        let cands: Vec<f64> = (0..10).map(|l| 200.0 + 20.0 * l as f64).collect();
        let req = PlanRequest { now: 0.0, p, v, candidates: &cands, arrivals: &arrivals, margins: &margins };
        let n = arrivals.len() / cands.len();
        let mut rng = EpisodeRng::new(seed, 2);
        let speeds: Vec<f64> = (0..n).map(|_| rng.range(15.0, 35.0)).collect();
        let mut positions = Vec::with_capacity(n);
        let mut x = rng.range(150.0, 400.0);
        for _ in 0..n {
            positions.push(x);
            x -= rng.range(20.0, 90.0);
        }
        let clearance = Clearance::from_config(&ScenarioConfig::default(), 0.5);
        let check = |merge_speed_margin: f64| ClearanceCheck {
            clearance: Some(clearance),
            speeds: &speeds,
            positions: &positions,
            min_slot_headway: 0.0,
            merge_speed_margin,
        };
        let (plain, robust) = (check(0.0), check(margin));
        let without = plan_with_clearance(&req, &given, Some(&plain)).unwrap();
        let with = plan_with_clearance(&req, &given, Some(&robust)).unwrap();
        prop_assert_eq!(with.as_ref().map(|p| (p.candidate, p.steps)), without.as_ref().map(|p| (p.candidate, p.steps)));
        let Some(pl) = with else { return Ok(()) };
        let lim = PlannerLimits { v_min: given.v_min.min(v), v_max: given.v_max.max(v), ..given };
        let (t, dist) = (pl.steps as f64 * lim.dt, cands[pl.candidate] - p);
        prop_assert!(kinematics_ok(&lim, v, dist, t, pl.merge_speed - v, -1e-7));
        let (v_lo, v_hi) = robust.merge_speeds(&clearance, &req, pl.candidate, pl.merge_time).unwrap();
        prop_assert!(pl.merge_speed >= v_lo - 1e-9 && pl.merge_speed <= v_hi + 1e-9);
        // The speed written out: energy-optimal, into the margin's range, into the limits.
        let (w_lo, w_hi) = terminal_speed_range(&lim, t, dist, v).unwrap();
        let a = if v_lo > 0.0 { v_lo + margin } else { f64::NEG_INFINITY };
        let b = if v_hi.is_finite() { v_hi - margin } else { f64::INFINITY };
        let (a, b) = if a <= b { (a, b) } else { (0.5 * (v_lo + v_hi), 0.5 * (v_lo + v_hi)) };
        let energy_optimal = v + 1.5 * (dist - v * t) / t;
        let expected = energy_optimal.clamp(a, b).clamp((v + w_lo).max(v_lo), (v + w_hi).min(v_hi));
        prop_assert!((pl.merge_speed - expected).abs() < 1e-9, "merge speed {} against {}", pl.merge_speed, expected);
        let unmargined = energy_optimal.clamp((v + w_lo).max(v_lo), (v + w_hi).min(v_hi));
        prop_assert!((without.unwrap().merge_speed - unmargined).abs() < 1e-9);
    }
}
