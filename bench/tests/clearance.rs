//! Safe in space: the clearance gate and the plan's clearance in the closed loop, on the
//! committed `dense` model (results/scenarios/dense), where eq. (5) alone lets bodies overlap,
//! and the margin taper and the kinematic hull on the committed `inflow` model.

use confmerge_baselines::{Clearance, MergePolicy, DEFAULT_GATE_REACTION};
use confmerge_bench::{run_episode, EpisodeRow, Toolbox, SWEEP_SEED_BASE};
use confmerge_env::{CavLane, World};

/// `dense` with command 1's committed model and a calibration made here by
/// `calibrate_on_scenario` (the per-scenario `calibration.bin` files are not committed; this one
/// is not bit for bit command 1's, so the collision test asserts that the paper's planner still
/// collides on each listed seed), built once for the tests of this file.
fn dense() -> &'static Toolbox {
    static TOOLS: std::sync::OnceLock<Toolbox> = std::sync::OnceLock::new();
    TOOLS.get_or_init(|| trained("dense"))
}

/// `inflow`, built as [`dense`] is.
fn inflow() -> &'static Toolbox {
    static TOOLS: std::sync::OnceLock<Toolbox> = std::sync::OnceLock::new();
    TOOLS.get_or_init(|| trained("inflow"))
}

/// Preset `scenario` with command 1's committed model and a calibration made here.
fn trained(scenario: &str) -> Toolbox {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let cfg = (confmerge_env::preset(scenario).unwrap().build)();
    let model_file = root.join(format!("results/scenarios/{scenario}/model.json"));
    let model = confmerge_predict::LstmPredictor::load(&model_file).unwrap();
    let sizes = confmerge_predict::SplitSizes::default();
    let calibration = confmerge_bench::calibrate_on_scenario(&cfg, &model, &sizes, 0).unwrap();
    Toolbox::trained(cfg, model, calibration)
}

/// The margin taper off: the rescues below were measured before it (at margin scale 0 it changes
/// nothing; the open-side rescue at 0.3 passes with it too, checked when the taper came).
const UNTAPERED: (&str, f64) = ("margin_taper", 0.0);

/// The kinematic hull off: every test below but the last was measured before it.
const NO_HULL: (&str, f64) = ("kinematic_horizon", 0.0);

/// The RSS condition written out independently of `Clearance::lane_change_clear`: every HDV,
/// carried over the step, sorted by position; the nearest one strictly ahead of the CAV's
/// position after the step and the nearest one at or behind it.
fn clearance_holds(c: &Clearance, hdv: &[(f64, f64)], dt: f64, cav: (f64, f64)) -> bool {
    let mut moved: Vec<(f64, f64)> = hdv.iter().map(|&(p, v)| (p + v * dt, v)).collect();
    moved.sort_by(|a, b| a.0.total_cmp(&b.0));
    let gap_needed = |v_rear: f64, v_front: f64| {
        (v_rear * c.reaction + (v_rear * v_rear - v_front * v_front) / (2.0 * c.braking)).max(0.0) + c.standstill
    };
    let leader = moved.iter().find(|h| h.0 > cav.0);
    let follower = moved.iter().rev().find(|h| h.0 <= cav.0);
    leader.is_none_or(|l| l.0 - cav.0 - c.length >= gap_needed(cav.1, l.1))
        && follower.is_none_or(|f| cav.0 - f.0 - c.length >= gap_needed(f.1, cav.1))
}

/// The episodes in which the paper's planner collides in `dense` (1000 seeds, eps 0.1 and 0.05,
/// `confmerge sweep --scenario dense` on command 1's run; under the calibration made here too). Traced (10000010): eq. (5) held, a yielding HDV being
/// predicted to arrive seconds later, while it was 2 m behind the CAV at its lane change.
const DENSE_COLLISIONS: &[(f64, &[u64])] = &[
    (
        0.1,
        &[
            10_000_010, 10_000_153, 10_000_182, 10_000_283, 10_000_380, 10_000_383, 10_000_385, 10_000_476, 10_000_512,
            10_000_618, 10_000_626, 10_000_635, 10_000_638, 10_000_732, 10_000_777, 10_000_803, 10_000_824,
        ],
    ),
    (
        0.05,
        &[10_000_153, 10_000_189, 10_000_294, 10_000_618, 10_000_753, 10_000_838],
    ),
];

#[test]
fn the_dense_collisions_of_the_paper_planner_are_gone_with_the_clearance() {
    let tools = dense();
    for &(eps, seeds) in DENSE_COLLISIONS {
        for &seed in seeds {
            let mut old = tools.policy("conformal", eps).unwrap();
            let (row, _) = run_episode(&tools.config, old.as_mut(), eps, seed, &mut []).unwrap();
            assert!(
                row.collision,
                "seed {seed}: the paper's planner no longer collides; trace it again"
            );
            for name in ["conformal-gated", "conformal-rss"] {
                let mut new = tools.policy(name, eps).unwrap();
                let (row, _) = run_episode(&tools.config, new.as_mut(), eps, seed, &mut []).unwrap();
                assert!(!row.collision, "{name}, eps {eps}, seed {seed}: {row:?}");
            }
        }
    }
}

#[test]
fn no_lane_change_starts_without_the_clearance_in_the_closed_loop() {
    // Every step on which the world executes a gated planner's lane change, the states before
    // the step meet the RSS distance at the CAV's position after it.
    let tools = dense();
    let gate = Clearance::from_config(&tools.config, DEFAULT_GATE_REACTION);
    let mut world = World::new(tools.config.clone()).unwrap();
    let mut merges = 0;
    for name in ["conformal-gated", "conformal-rss"] {
        let mut policy: Box<dyn MergePolicy> = tools.policy(name, 0.1).unwrap();
        for seed in (0..60).map(|i| SWEEP_SEED_BASE + i) {
            world.reset(seed);
            policy.reset(&world.traffic());
            while world.cav().lane == CavLane::Ramp && world.step_index() < tools.config.max_steps() {
                let traffic = world.traffic();
                let cmd = policy.act(&traffic, None);
                let hdv: Vec<(f64, f64)> = traffic
                    .hdv_p
                    .iter()
                    .copied()
                    .zip(traffic.hdv_v.iter().copied())
                    .collect();
                let u = traffic.cav_accel_for(cmd.accel);
                let cav = (
                    traffic.cav_position_after(cmd.accel),
                    traffic.cav.v + u * tools.config.dt,
                );
                if world.step(cmd.accel, cmd.merge).merged {
                    merges += 1;
                    assert!(
                        clearance_holds(&gate, &hdv, tools.config.dt, cav),
                        "{name}, seed {seed}"
                    );
                }
            }
        }
    }
    assert!(merges > 100, "only {merges} merges checked");
}

/// The 30 first `dense` test seeds on which `conformal-ltt` failed to merge at eps 0.1 in command
/// 1's run before the slot headway (it ran `conformal-rss` at margin scale 0, so the calibration,
/// which scale 0 ignores, does not matter). Traced on one of them (10000003): the LSTM forecast
/// 2 s between HDVs 3 and 4 where 1.7 s kept them apart (a selfish follower), and the CAV followed
/// that slot from candidate 4 to 8 until no plan was left; on most of the others the last plan
/// was lost with the CAV beside a gap of 37-53 m (read from their recordings, not traced).
const DENSE_SLOT_FAILURES: &[u64] = &[
    10_000_003, 10_000_007, 10_000_013, 10_000_031, 10_000_038, 10_000_064, 10_000_067, 10_000_070, 10_000_071,
    10_000_074, 10_000_079, 10_000_081, 10_000_090, 10_000_100, 10_000_102, 10_000_117, 10_000_119, 10_000_123,
    10_000_155, 10_000_173, 10_000_176, 10_000_183, 10_000_199, 10_000_203, 10_000_206, 10_000_213, 10_000_231,
    10_000_238, 10_000_243, 10_000_253,
];

/// One episode of `conformal-rss` in `dense` at `eps`, with `params` over its defaults.
fn run_space_safe(eps: f64, seed: u64, params: &[(&str, f64)]) -> EpisodeRow {
    run_on(dense(), eps, seed, params)
}

/// One episode of `conformal-rss` at `eps` with `params` over its defaults in `tools`' scenario.
fn run_on(tools: &Toolbox, eps: f64, seed: u64, params: &[(&str, f64)]) -> EpisodeRow {
    let params: Vec<(String, f64)> = params.iter().map(|&(k, v)| (k.to_string(), v)).collect();
    let mut policy = tools.policy_with("conformal-rss", Some(eps), &params).unwrap();
    run_episode(&tools.config, policy.as_mut(), eps, seed, &mut [])
        .unwrap()
        .0
}

/// Runs [`run_space_safe`] on each of `seeds`: none collides. Returns how many merge and how
/// many of those violate eq. (5).
fn merges(eps: f64, seeds: &[u64], params: &[(&str, f64)]) -> (usize, usize) {
    merges_on(dense(), eps, seeds, params)
}

/// [`merges`] in `tools`' scenario.
fn merges_on(tools: &Toolbox, eps: f64, seeds: &[u64], params: &[(&str, f64)]) -> (usize, usize) {
    let (mut merged, mut lossy) = (0, 0);
    for &seed in seeds {
        let row = run_on(tools, eps, seed, params);
        assert!(!row.collision, "seed {seed}: {row:?}");
        merged += usize::from(row.merged);
        lossy += usize::from(row.violation);
    }
    (merged, lossy)
}

/// Runs `conformal-rss` at margin scale 0 (eps 0.1) on each of `seeds` with `before` and with
/// `after` over its defaults: every episode fails to merge with `before` (else `what` has
/// changed and the seed needs tracing again), none collides with `after`. Returns how many merge
/// with `after` and how many of those violate eq. (5).
fn rescued(seeds: &[u64], before: &[(&str, f64)], after: &[(&str, f64)], what: &str) -> (usize, usize) {
    fn at_scale_0<'a>(over: &[(&'a str, f64)]) -> Vec<(&'a str, f64)> {
        [("margin_scale", 0.0), UNTAPERED, NO_HULL]
            .into_iter()
            .chain(over.iter().copied())
            .collect()
    }
    let before = at_scale_0(before);
    for &seed in seeds {
        let old = run_space_safe(0.1, seed, &before);
        assert!(!old.merged, "seed {seed}: merges without {what}; trace it again");
    }
    merges(0.1, seeds, &at_scale_0(after))
}

#[test]
fn slots_wide_enough_now_rescue_the_traced_dense_failures() {
    // The slot headway and the merge speed margin as when this was measured (1, none).
    let (rescued, lossy) = rescued(
        DENSE_SLOT_FAILURES,
        &[("slot_headway", 0.0), ("merge_speed_margin", 0.0)],
        &[("slot_headway", 1.0), ("merge_speed_margin", 0.0)],
        "the slot headway",
    );
    // Measured when written: 25 of the 30 merge, 5 of them with an eq. (5) violation.
    assert!(
        rescued >= 20 && rescued - lossy >= 15,
        "{rescued} merged, {lossy} with a violation"
    );
}

/// The `dense` test seeds on which `conformal-ltt` failed to merge at eps 0.1 (margin scale 0,
/// its choice there) before the merge speed margin (`confmerge risk --scenario dense` on command
/// 1's run of 2026-12-25). Traced (10000168): at 8.0 s the plan merges at candidate 0 at 8.8 s
/// at 19.1 m/s, the floor the follower's clearance sets (HDV 2 at 23.7 m/s, 42 m behind); half a
/// second later that floor is out of reach, the plan moves to candidates 2, 1, 3, ... until none
/// is left at 13 s. Planned 1 m/s inside, the CAV accelerates from 8.0 s, loses candidate 0 at
/// 9.0 s too, and merges at candidate 1 at 9.8 s at 21 m/s.
const DENSE_SPEED_FAILURES: &[u64] = &[
    10_000_007, 10_000_067, 10_000_074, 10_000_083, 10_000_093, 10_000_137, 10_000_154, 10_000_159, 10_000_168,
    10_000_173, 10_000_184, 10_000_201, 10_000_206, 10_000_302, 10_000_320, 10_000_412, 10_000_463, 10_000_489,
    10_000_518, 10_000_522, 10_000_551, 10_000_572, 10_000_588, 10_000_612, 10_000_649, 10_000_684, 10_000_766,
    10_000_791, 10_000_816, 10_000_833, 10_000_878, 10_000_879, 10_000_885, 10_000_897, 10_000_904, 10_000_922,
    10_000_944, 10_000_986, 10_000_996,
];

#[test]
fn a_merge_speed_inside_the_clearance_rescues_dense_failures() {
    // With the registry's default margin, at the slot headway this was measured with (1).
    let (rescued, lossy) = rescued(
        DENSE_SPEED_FAILURES,
        &[("slot_headway", 1.0), ("merge_speed_margin", 0.0)],
        &[("slot_headway", 1.0)],
        "the merge speed margin",
    );
    // Measured when written: 16 of the 39 merge, 1 of them with an eq. (5) violation.
    assert!(
        rescued >= 12 && rescued - lossy >= 10,
        "{rescued} merged, {lossy} with a violation"
    );
}

/// The first 27 of the 75 `dense` test seeds on which `conformal-ltt` failed to merge at eps 0.01
/// (margin scale 0.3, its choice there) in command 1's run before each side of a margin became
/// its own bound. Traced (10000027): the CAV waits behind HDVs that yield to it, then at 21 s
/// plans the gap behind HDV 7, at candidate 4 from 23.3 s; at 23.5 s the bounds of HDVs 8-11
/// at candidate 4 become infinite (calibration cells with fewer scores than eps 0.01 needs, cut
/// by the arrival floor to finite early margins, 2.2-2.8 s, and infinite late ones), the windows,
/// taking such an HDV as unbounded on both sides, closed every slot after HDV 7's, and the plan
/// moved on to candidates 5 to 9 until at 28.2 s the bounds of HDVs 8-11 at candidate 9 were
/// infinite too: no plan, and the CAV left the ramp at 29.4 s. With the early margins kept, it
/// keeps candidate 4 and merges there at 24.9 s.
/// (Measured with command 1's calibration: 61 of the 75 merge, 24 of these 27, none with a
/// violation; with the windows of before, none of the 27.)
const DENSE_OPEN_SIDE_FAILURES: &[u64] = &[
    10_000_027, 10_000_039, 10_000_049, 10_000_052, 10_000_054, 10_000_072, 10_000_077, 10_000_107, 10_000_117,
    10_000_124, 10_000_131, 10_000_209, 10_000_220, 10_000_221, 10_000_225, 10_000_230, 10_000_252, 10_000_283,
    10_000_285, 10_000_288, 10_000_294, 10_000_302, 10_000_370, 10_000_383, 10_000_385, 10_000_396, 10_000_402,
];

#[test]
fn an_infinite_late_margin_keeps_the_slot_in_front_of_its_hdv() {
    let (merged, lossy) = merges(
        0.01,
        DENSE_OPEN_SIDE_FAILURES,
        &[("margin_scale", 0.3), UNTAPERED, NO_HULL],
    );
    // Measured when written (this file's calibration): 24 of the 27 merge, none with a violation.
    assert!(merged >= 18 && lossy <= 2, "{merged} merged, {lossy} with a violation");
}

/// Calibration seeds 20000000 onwards of `inflow` on which `conformal-rss` at eps 0.01 and margin
/// scale 0.2 (Learn-then-Test's choice there, without the taper and with it) fails to merge
/// without the margin taper; the first is the traced one (with command 1's calibration). At 9.2 s
/// HDVs 3 and 4 are 3.3 s apart at candidate 1; untapered, their margins (0.63 s each, the
/// cell's) and `delta` leave [14.06, 14.10] s, too little for the clearance, and the CAV crawls
/// at 5 m/s to the ramp's end; tapered (3.2 and 6.5 s ahead) they are 0.17 and 0.34 s, and the
/// CAV merges at candidate 2 at 14.6 s. (Measured when written, with this file's calibration:
/// all six fail untapered, all six merge tapered, none with a violation.)
const INFLOW_WIDE_MARGIN_FAILURES: &[u64] = &[20_000_001, 20_000_004, 20_000_016, 20_000_019, 20_000_020, 20_000_021];

#[test]
fn a_taper_opens_the_slots_beside_the_cav_in_inflow() {
    for &seed in INFLOW_WIDE_MARGIN_FAILURES {
        let old = run_on(inflow(), 0.01, seed, &[("margin_scale", 0.2), UNTAPERED, NO_HULL]);
        assert!(!old.merged, "seed {seed}: merges without the taper; trace it again");
    }
    let (merged, lossy) = merges_on(
        inflow(),
        0.01,
        INFLOW_WIDE_MARGIN_FAILURES,
        &[("margin_scale", 0.2), NO_HULL],
    );
    eprintln!(
        "{merged} of {} merged, {lossy} with a violation",
        INFLOW_WIDE_MARGIN_FAILURES.len()
    );
    assert!(merged >= 4 && lossy == 0, "{merged} merged, {lossy} with a violation");
}

/// The 500 calibration seeds of `inflow` (as in Learn-then-Test), where `conformal-rss` at eps
/// 0.01 and margin scale 0.05 merges in about 98% of episodes. Traced with command 1's calibration (500 seeds,
/// `simulate`): every one of its five eq. (5) violations was an HDV 10-26 m behind the CAV at the
/// lane change, slower than it, arriving 0.47-0.97 s after it; at the step before, the LSTM put
/// that arrival 0.23-1.31 s later than it came (seed 20000114: 11.04 s predicted, 9.92 s true,
/// 0.73 s at its speed), and its constant-speed arrival was within 0.03 s of the truth.
/// (Measured when written, with this file's calibration: 492 merge either way, 5 of them with a
/// violation without the hull, none with it.)
#[test]
fn the_kinematic_hull_keeps_the_cav_off_followers_about_to_arrive() {
    let seeds: Vec<u64> = (20_000_000..20_000_500).collect();
    let thin = ("margin_scale", 0.05);
    let (merged_before, lossy_before) = merges_on(inflow(), 0.01, &seeds, &[thin, NO_HULL]);
    let (merged, lossy) = merges_on(inflow(), 0.01, &seeds, &[thin]);
    eprintln!("without the hull {merged_before} merged, {lossy_before} with a violation; with it {merged}, {lossy}");
    assert!(
        lossy_before >= 3,
        "{lossy_before} violations without the hull: trace them again"
    );
    assert!(
        lossy * 3 <= lossy_before && merged + 6 >= merged_before,
        "with the hull {merged} merged, {lossy} with a violation; without {merged_before}, {lossy_before}"
    );
}
