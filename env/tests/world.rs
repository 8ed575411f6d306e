//! Behavioural tests of the merge world: they fail if the driver model, the dynamics, the
//! collision and safety bookkeeping or the determinism were wrong.

use confmerge_env::*;
use proptest::prelude::*;

fn quiet_config() -> ScenarioConfig {
    ScenarioConfig::noise_free(3)
}

fn driver(v0: f64, altruism: f64) -> DriverParams {
    DriverParams::typical(v0, altruism)
}

#[test]
fn free_road_driver_converges_to_desired_speed() {
    let mut w = World::new(quiet_config()).unwrap();
    w.reset(1);
    w.set_state((-5000.0, 20.0), &[(0.0, 15.0)]);
    w.set_drivers(&[driver(28.0, 0.0)], DriverMode::Attentive);
    for _ in 0..1500 {
        w.step(0.0, false);
    }
    let v = w.traffic().hdv_v[0];
    assert!((v - 28.0).abs() < 0.05, "speed {v}");
}

#[test]
fn platoon_settles_at_idm_equilibrium_gap() {
    let mut w = World::new(quiet_config()).unwrap();
    w.reset(2);
    // Leader wants 20 m/s; the followers want 30 m/s and so end up following at 20 m/s.
    w.set_state((-90_000.0, 5.0), &[(0.0, 20.0), (-60.0, 20.0), (-120.0, 20.0)]);
    let drivers = [driver(20.0, 0.0), driver(30.0, 0.0), driver(30.0, 0.0)];
    w.set_drivers(&drivers, DriverMode::Attentive);
    for _ in 0..3000 {
        w.step(0.0, false);
    }
    let t = w.traffic();
    let v = t.hdv_v[0];
    assert!((v - 20.0).abs() < 0.01, "leader speed {v}");
    for (i, d) in drivers.iter().enumerate().skip(1) {
        let gap = t.hdv_p[i - 1] - t.hdv_p[i] - 5.0;
        let expected = d.equilibrium_gap(v);
        assert!(
            (gap - expected).abs() < 0.05,
            "follower {i}: gap {gap}, equilibrium {expected}"
        );
        assert!((t.hdv_v[i] - v).abs() < 0.01);
    }
}

fn speed_after_cav_alongside(altruism: f64) -> f64 {
    let mut w = World::new(quiet_config()).unwrap();
    w.reset(3);
    w.set_state((100.0, 25.0), &[(105.0, 25.0)]);
    w.set_drivers(&[driver(25.0, altruism)], DriverMode::Attentive);
    for _ in 0..10 {
        w.step(0.0, false);
    }
    w.traffic().hdv_v[0]
}

#[test]
fn yielding_driver_slows_near_cav_and_selfish_does_not() {
    let yielding = speed_after_cav_alongside(3.0);
    let selfish = speed_after_cav_alongside(0.0);
    assert!(yielding < 24.0, "yielding driver kept {yielding}");
    assert!((selfish - 25.0).abs() < 1e-6, "selfish driver changed to {selfish}");
}

#[test]
fn inattentive_driver_ignores_cav() {
    let mut w = World::new(quiet_config()).unwrap();
    w.reset(3);
    w.set_state((100.0, 25.0), &[(105.0, 25.0)]);
    w.set_drivers(&[driver(25.0, 3.0)], DriverMode::Inattentive);
    for _ in 0..10 {
        w.step(0.0, false);
    }
    assert!((w.traffic().hdv_v[0] - 25.0).abs() < 1e-6);
}

#[test]
fn merging_onto_an_hdv_is_a_collision() {
    let mut w = World::new(quiet_config()).unwrap();
    w.reset(4);
    // CAV just before candidate 0 (200 m) with an HDV alongside.
    w.set_state((199.0, 20.0), &[(500.0, 20.0), (201.0, 20.0)]);
    let events = w.step(0.0, true);
    assert!(events.merged);
    assert!(events.collision, "overlap at the lane change must collide");
    assert_eq!(w.collision().unwrap().first, 0);
}

#[test]
fn safe_merge_in_a_gap_has_no_collision_and_a_true_headway() {
    let mut w = World::new(quiet_config()).unwrap();
    w.reset(5);
    w.set_state((199.0, 20.0), &[(260.0, 20.0), (140.0, 20.0)]);
    let drivers = [driver(20.0, 0.0), driver(20.0, 0.0)];
    w.set_drivers(&drivers, DriverMode::Attentive);
    let mut merged = false;
    for _ in 0..200 {
        let ev = w.step(0.0, !merged);
        merged |= ev.merged;
        assert!(!ev.collision);
        if ev.settled {
            break;
        }
    }
    let rec = w.merge_record().unwrap();
    assert!(rec.settled && rec.all_arrivals_known);
    assert_eq!(rec.candidate, 0);
    // The HDV behind was 59 m back at 20 m/s: about 2.95 s later (it brakes a little behind the CAV).
    assert!(
        rec.min_headway > 2.5 && rec.min_headway < 4.0,
        "headway {}",
        rec.min_headway
    );
}

#[test]
fn rear_end_in_the_highway_lane_is_detected() {
    let mut w = World::new(quiet_config()).unwrap();
    w.reset(6);
    w.set_state((-9000.0, 20.0), &[(100.0, 0.0), (96.0, 20.0)]);
    let ev = w.step(0.0, false);
    assert!(ev.collision);
    assert_eq!(w.collision().unwrap().first, 1);
}

#[test]
fn passing_the_last_candidate_without_merging_fails() {
    let cfg = quiet_config();
    let end = cfg.merge_section_end();
    let mut env = MergeEnv::new(cfg).unwrap();
    env.reset(7);
    let mut last = None;
    for _ in 0..600 {
        let out = env.step(&[1.0, -1.0]).unwrap();
        if out.terminated || out.truncated {
            last = Some(out);
            break;
        }
    }
    let out = last.expect("episode must end");
    assert!(out.terminated && out.info.failed_merge, "{out:?}");
    assert!(out.info.cav_position > end);
    assert!(matches!(env.step(&[0.0, 0.0]), Err(ActionError::NeedsReset)));
}

#[test]
fn bad_actions_are_typed_errors_and_change_nothing() {
    let strict = confmerge_env::EnvOptions {
        clip_actions: false,
        ..confmerge_env::EnvOptions::default()
    };
    let mut env = MergeEnv::with_options(ScenarioConfig::default(), strict).unwrap();
    env.reset(8);
    let before = env.observation().to_vec();
    assert!(matches!(
        env.step(&[f64::NAN, 0.0]),
        Err(ActionError::NotFinite { index: 0, .. })
    ));
    assert!(matches!(
        env.step(&[0.0, 1.5]),
        Err(ActionError::OutOfRange { index: 1, .. })
    ));
    assert!(matches!(
        env.step(&[0.0]),
        Err(ActionError::WrongLength { expected: 2, got: 1 })
    ));
    assert_eq!(env.observation(), &before[..]);
    let msg = env.step(&[f64::INFINITY, 0.0]).unwrap_err().to_string();
    assert!(msg.contains("finite"), "{msg}");
}

#[test]
fn invalid_config_is_rejected_by_the_environment() {
    let cfg = ScenarioConfig {
        cav_v_min: -1.0,
        ..ScenarioConfig::default()
    };
    let err = MergeEnv::new(cfg).unwrap_err();
    assert!(err.to_string().contains("cav_v_min"), "{err}");
}

fn record_episode(seed: u64) -> Vec<u8> {
    let mut w = World::new(ScenarioConfig::default()).unwrap();
    w.reset(seed);
    let mut rec = Recording::new(seed);
    rec.capture(&w);
    for k in 0..300 {
        let u = if k % 20 < 10 { 1.0 } else { -1.0 };
        w.step(u, k > 80);
        rec.capture(&w);
    }
    rec.to_csv().unwrap()
}

#[test]
fn same_seed_same_csv_different_seed_different_csv() {
    let a = record_episode(11);
    let b = record_episode(11);
    let c = record_episode(12);
    assert_eq!(a, b);
    assert_ne!(a, c);
    let text = String::from_utf8(a).unwrap();
    assert!(text.starts_with("step,time,vehicle,kind,lane,position,speed,accel,mode,altruism\n"));
}

#[test]
fn an_episode_does_not_depend_on_the_one_before() {
    // Reset and step with seed 123 in a fresh env and after episodes with other platoon sizes
    // (3 to 8 HDVs): every observation, reward and flag must be the same.
    let run = |env: &mut MergeEnv| {
        env.reset(123);
        let mut trace = env.observation().to_vec();
        for _ in 0..50 {
            let out = env.step(&[0.2, 0.5]).unwrap();
            trace.extend_from_slice(env.observation());
            trace.push(out.reward as f32);
            if out.terminated || out.truncated {
                break;
            }
        }
        trace
    };
    let fresh = run(&mut MergeEnv::new(ScenarioConfig::default()).unwrap());
    let mut env = MergeEnv::new(ScenarioConfig::default()).unwrap();
    for seed in 0..40 {
        env.reset(seed);
        for _ in 0..30 {
            if env.step(&[0.0, -1.0]).unwrap().terminated {
                break;
            }
        }
        let again = run(&mut env);
        assert!(
            fresh.iter().zip(&again).all(|(a, b)| a.to_bits() == b.to_bits()) && fresh.len() == again.len(),
            "seed 123 after seed {seed} differs"
        );
    }
}

#[test]
fn parallel_recording_is_identical_on_one_and_two_threads() {
    use rayon::prelude::*;
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| (0..16u64).into_par_iter().map(record_episode).collect::<Vec<_>>())
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn observation_has_documented_shape_and_rows() {
    let mut env = MergeEnv::new(ScenarioConfig::default()).unwrap();
    env.reset(9);
    let space = env.observation_space();
    assert_eq!(space.shape, vec![9, 4]);
    let obs = env.observation();
    assert_eq!(obs.len(), 36);
    assert_eq!(&obs[..4], &[1.0, 0.0, env.world().cav().v as f32, 0.0]);
    let n = env.world().num_hdvs();
    for row in 1..9 {
        let present = obs[row * 4];
        assert_eq!(present, if row <= n { 1.0 } else { 0.0 });
    }
    // Front first: relative positions decrease down the rows.
    for row in 2..=n.min(8) {
        assert!(obs[row * 4 + 1] < obs[(row - 1) * 4 + 1]);
    }
}

#[test]
fn hdv_observation_uses_missing_neighbour_convention() {
    let mut w = World::new(quiet_config()).unwrap();
    w.reset(10);
    w.set_state((50.0, 20.0), &[(300.0, 25.0), (250.0, 24.0)]);
    let t = w.traffic();
    let o0 = t.hdv_observation(0);
    assert_eq!(
        o0,
        [
            300.0 + MISSING_NEIGHBOUR_GAP,
            25.0,
            300.0,
            25.0,
            250.0,
            24.0,
            50.0,
            20.0
        ]
    );
    let o1 = t.hdv_observation(1);
    assert_eq!(
        o1,
        [
            300.0,
            25.0,
            250.0,
            24.0,
            250.0 - MISSING_NEIGHBOUR_GAP,
            24.0,
            50.0,
            20.0
        ]
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Whatever the actions, the CAV stays within eqs. (2)-(3), HDVs within their physical
    /// limits, and nobody drives backwards.
    #[test]
    fn kinematic_limits_always_hold(seed in 0u64..10_000, actions in prop::collection::vec((-1.0f64..=1.0, -1.0f64..=1.0), 1..400)) {
        let cfg = ScenarioConfig::default();
        let mut env = MergeEnv::new(cfg.clone()).unwrap();
        env.reset(seed);
        for (a, m) in actions {
            let before = env.world().cav();
            let out = env.step(&[a, m]).unwrap();
            let w = env.world();
            let cav = w.cav();
            if before.lane == CavLane::Ramp {
                prop_assert!(cav.u >= cfg.cav_u_min - 1e-12 && cav.u <= cfg.cav_u_max + 1e-12);
                prop_assert!(cav.v >= cfg.cav_v_min - 1e-9 && cav.v <= cfg.cav_v_max + 1e-9, "v {}", cav.v);
            }
            for n in 0..w.num_hdvs() {
                prop_assert!(w.traffic().hdv_v[n] >= 0.0);
                let a = w.hdv_accel(n);
                prop_assert!(a >= -cfg.hard_brake - 1e-12 && a <= cfg.hdv_accel_limit + 1e-12);
            }
            if out.terminated || out.truncated {
                break;
            }
        }
    }
}

/// The hidden mode is the Markov chain of paper eq. (4): an attentive driver becomes
/// inattentive with probability 0.01 per step and back with 0.05 (the defaults), whatever the
/// traffic does. Counted over 40 episodes of 600 steps with 8 drivers, within 5 standard errors.
#[test]
fn hidden_modes_switch_with_the_configured_probabilities() {
    let cfg = ScenarioConfig {
        hdv_count_min: 8,
        hdv_count_max: 8,
        ..ScenarioConfig::default()
    };
    let mut w = World::new(cfg.clone()).unwrap();
    // (steps spent in the mode, switches out of it) for attentive and inattentive.
    let mut counts = [(0u64, 0u64); 2];
    for_each_mode_step(&mut w, 0..40, 600, |s| {
        let k = (s.before == DriverMode::Inattentive) as usize;
        counts[k].0 += 1;
        counts[k].1 += (s.after != s.before) as u64;
    });
    assert_switch_rates(&counts, &[cfg.p_become_inattentive, cfg.p_become_attentive]);
}

/// One driver in one step, as the mode tests see it: the state at the start of the step and
/// the mode before and after it.
struct ModeStep {
    step: u64,
    hdv: usize,
    p: f64,
    v: f64,
    /// The leader's speed at the start of the step (none for the front HDV).
    leader_v: Option<f64>,
    cav: CavState,
    before: DriverMode,
    after: DriverMode,
}

/// Runs `w` (no CAV command) for `steps` steps of each seed and shows `visit` every driver's
/// every step.
fn for_each_mode_step(w: &mut World, seeds: std::ops::Range<u64>, steps: u64, mut visit: impl FnMut(&ModeStep)) {
    for seed in seeds {
        w.reset(seed);
        for step in 0..steps {
            let t = w.traffic();
            let (p, v, cav) = (t.hdv_p.to_vec(), t.hdv_v.to_vec(), t.cav);
            let before: Vec<DriverMode> = (0..p.len()).map(|n| w.driver_mode(n)).collect();
            w.step(0.0, false);
            for (hdv, &m) in before.iter().enumerate() {
                visit(&ModeStep {
                    step,
                    hdv,
                    p: p[hdv],
                    v: v[hdv],
                    leader_v: (hdv > 0).then(|| v[hdv - 1]),
                    cav,
                    before: m,
                    after: w.driver_mode(hdv),
                });
            }
        }
    }
}

/// Each regime's `(steps, switches)` against its expected per-step switch probability, within
/// 5 standard errors.
fn assert_switch_rates(counts: &[(u64, u64)], expected: &[f64]) {
    for (&(steps, switches), &p) in counts.iter().zip(expected) {
        assert!(steps > 2000, "too few steps ({steps}) in a regime");
        let rate = switches as f64 / steps as f64;
        let se = (p * (1.0 - p) / steps as f64).sqrt();
        assert!(
            (rate - p).abs() < 5.0 * se,
            "switch rate {rate} over {steps} steps, expected {p}"
        );
    }
}

/// Eq. (2) holds for every command and speed, even a speed outside eq. (3) (set by hand), and
/// within eq. (3) the speed stays there after the step.
#[test]
fn cav_acceleration_respects_both_limits_from_any_speed() {
    let cfg = ScenarioConfig::default();
    let w = World::new(cfg.clone()).unwrap();
    for v in [0.0, 2.0, cfg.cav_v_min, 20.0, cfg.cav_v_max, 40.0, 80.0] {
        for u_cmd in [-100.0, cfg.cav_u_min, -1.0, 0.0, 1.0, cfg.cav_u_max, 100.0] {
            let u = w.admissible_cav_accel(v, u_cmd);
            assert!(
                (cfg.cav_u_min..=cfg.cav_u_max).contains(&u),
                "v {v}, command {u_cmd}: {u}"
            );
            let v_next = v + u * cfg.dt;
            if (cfg.cav_v_min..=cfg.cav_v_max).contains(&v) {
                assert!(
                    v_next >= cfg.cav_v_min - 1e-9 && v_next <= cfg.cav_v_max + 1e-9,
                    "v {v} -> {v_next}"
                );
            } else {
                assert!((v_next - v) * (20.0 - v) >= 0.0, "v {v} heads back: {v_next}");
            }
        }
    }
}

#[test]
fn a_merge_record_settles_after_the_settle_horizon_when_an_hdv_never_arrives() {
    let cfg = quiet_config();
    let mut w = World::new(cfg.clone()).unwrap();
    w.reset(2);
    // One HDV 700 m behind the first candidate: it needs 35 s to get there.
    w.set_state((195.0, 20.0), &[(-500.0, 20.0)]);
    w.set_drivers(&[driver(20.0, 0.0)], DriverMode::Attentive);
    // 195 -> 197 -> 199 -> 201: the CAV crosses candidate 0 (200 m) half way through step 3.
    let mut settled_at = None;
    for k in 0..200 {
        let ev = w.step(0.0, true);
        if ev.settled {
            settled_at = Some(k + 1);
            break;
        }
    }
    let rec = w.merge_record().expect("merged");
    assert!((rec.time - 0.25).abs() < 1e-9, "merge at {}", rec.time);
    // The first step whose end is at least settle_horizon (5 s) after the merge: 5.3 s.
    assert_eq!(settled_at, Some(53));
    assert!(rec.settled && !rec.all_arrivals_known);
    // No arrival known: the headway is the time waited, 5.3 - 0.25.
    assert!((rec.min_headway - 5.05).abs() < 1e-9, "{}", rec.min_headway);
}

#[test]
fn rewards_are_the_documented_terms() {
    let cfg = ScenarioConfig::default();
    let mut env = MergeEnv::new(cfg.clone()).unwrap();
    env.reset(5);
    // a[0] = 0 is u = (u_min + u_max) / 2 = -0.75 m/s^2; max |u| = 4, so per step
    // -0.1 dt - 0.05 (0.75 / 4)^2 dt.
    let per_step = -0.1 * 0.1 - 0.05 * (0.75f64 / 4.0).powi(2) * 0.1;
    let mut merged_seen = false;
    loop {
        let speed_before = env.world().cav().v;
        let out = env.step(&[0.0, 1.0]).unwrap();
        let info = out.info;
        let mut expected = if speed_before + -0.75 * cfg.dt >= cfg.cav_v_min && !merged_seen {
            per_step
        } else {
            let u = info.cav_accel / 4.0;
            -0.1 * 0.1 - 0.05 * u * u * 0.1
        };
        if info.merged && !merged_seen {
            expected += 10.0;
            merged_seen = true;
        }
        if info.settled && info.violation {
            expected -= 10.0;
        }
        if info.collision {
            expected -= 100.0;
        }
        if info.failed_merge {
            expected -= 20.0;
        }
        assert!(
            (out.reward - expected).abs() < 1e-12,
            "step {}: {} vs {expected}",
            info.step,
            out.reward
        );
        if out.terminated || out.truncated {
            break;
        }
    }
    assert!(
        merged_seen,
        "merge requested at every step: merged at the first candidate"
    );
    // A failed merge: never request it.
    env.reset(5);
    let last = loop {
        let out = env.step(&[1.0, -1.0]).unwrap();
        if out.terminated || out.truncated {
            break out;
        }
    };
    assert!(last.info.failed_merge);
    let u = last.info.cav_accel / 4.0;
    assert!((last.reward - (-0.1 * 0.1 - 0.05 * u * u * 0.1 - 20.0)).abs() < 1e-12);
}

/// Observation-dependent modes (eq. (4) with `o(t+1)`): an inattentive driver alerted by the CAV
/// alongside or a closing gap becomes attentive at `1 - (1 - p_attentive)(1 - p_alert)` per
/// step; unalerted ones at `p_attentive`; attentive ones still at `p_inattentive`. Each regime's
/// rate within 5 standard errors, counted from the state at the start of each step.
#[test]
fn alerted_drivers_become_attentive_at_the_configured_rate() {
    let cfg = ScenarioConfig {
        hdv_count_min: 8,
        hdv_count_max: 8,
        alert_switch_probability: 0.2,
        alert_distance: 40.0,
        p_start_inattentive: 0.6,
        ..ScenarioConfig::default()
    };
    let mut w = World::new(cfg.clone()).unwrap();
    // (steps, switches) for attentive, inattentive unalerted, inattentive alerted.
    let mut counts = [(0u64, 0u64); 3];
    for_each_mode_step(&mut w, 0..200, 400, |s| {
        let close = s.cav.lane == CavLane::Ramp && (s.p - s.cav.p).abs() < cfg.alert_distance;
        let closing = s.leader_v.is_some_and(|lv| s.v - lv > cfg.alert_closing_speed);
        let k = match s.before {
            DriverMode::Attentive => 0,
            DriverMode::Inattentive if close || closing => 2,
            DriverMode::Inattentive => 1,
        };
        counts[k].0 += 1;
        counts[k].1 += (s.after != s.before) as u64;
    });
    let alerted = 1.0 - (1.0 - cfg.p_become_attentive) * (1.0 - cfg.alert_switch_probability);
    assert_switch_rates(&counts, &[cfg.p_become_inattentive, cfg.p_become_attentive, alerted]);
}

/// The hidden mode's sojourns have the chain's length, `1 / p` steps on average in each mode:
/// drawing a sojourn one step too long (or short) moves the mean by 1, 100 standard errors.
#[test]
fn hidden_mode_sojourns_last_one_over_p_steps() {
    let cfg = ScenarioConfig {
        hdv_count_min: 8,
        hdv_count_max: 8,
        p_become_inattentive: 0.2,
        p_become_attentive: 0.25,
        p_start_inattentive: 0.5,
        ..ScenarioConfig::default()
    };
    let mut w = World::new(cfg.clone()).unwrap();
    // Per mode: (sum of completed sojourn lengths, number of them).
    let mut sums = [(0u64, 0u64); 2];
    let mut since: Vec<Option<u64>> = vec![None; 8];
    for_each_mode_step(&mut w, 0..100, 600, |s| {
        if s.step == 0 {
            since[s.hdv] = None; // a new episode
        }
        if s.after != s.before {
            // Only sojourns whose start was seen (not the one running at reset).
            if let Some(start) = since[s.hdv] {
                let k = (s.before == DriverMode::Inattentive) as usize;
                sums[k].0 += s.step + 1 - start;
                sums[k].1 += 1;
            }
            since[s.hdv] = Some(s.step + 1);
        }
    });
    for ((total, count), p) in sums.into_iter().zip([cfg.p_become_inattentive, cfg.p_become_attentive]) {
        let mean = total as f64 / count as f64;
        let se = ((1.0 - p).sqrt() / p) / (count as f64).sqrt();
        assert!(
            (mean - 1.0 / p).abs() < 5.0 * se,
            "mean sojourn {mean} over {count}, expected {}",
            1.0 / p
        );
    }
}

/// With alerts on, the dynamics stream (every impulse) does not depend on when drivers were
/// alerted: two worlds whose CAV drives differently (so different drivers are alerted at
/// different times) draw the same impulses. Checked on drivers that never yield (altruism 0),
/// whose accelerations then differ only through the leader and the mode.
#[test]
fn alerts_leave_the_impulse_stream_alone() {
    let cfg = ScenarioConfig {
        alert_switch_probability: 0.3,
        p_start_inattentive: 0.6,
        selfish_fraction: 1.0,
        inattentive_impulse_scale: 1.0,
        hdv_count_min: 1,
        hdv_count_max: 1,
        ..ScenarioConfig::default()
    };
    // One HDV: its acceleration is IDM on a free road plus its impulse, the same in either mode
    // (no yielding, the same impulse scale), so its trajectory is its impulse stream.
    for seed in 0..20 {
        let (mut a, mut b) = (World::new(cfg.clone()).unwrap(), World::new(cfg.clone()).unwrap());
        a.reset(seed);
        b.reset(seed);
        for _ in 0..300 {
            a.step(2.5, false); // races alongside: alerts
            b.step(-4.0, false); // falls behind: other alerts
            assert_eq!(a.traffic().hdv_p, b.traffic().hdv_p, "seed {seed}");
        }
    }
}
