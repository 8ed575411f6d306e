//! Every closed-loop metric against a small case computed by hand.

use confmerge_baselines::{Decision, SlotNeighbour};
use confmerge_bench::*;

fn row(policy: &str, seed: u64) -> EpisodeRow {
    EpisodeRow {
        policy: policy.into(),
        eps: if policy == "conformal" { 0.1 } else { f64::NAN },
        seed,
        merged: true,
        merge_time: 10.0,
        candidate: 0,
        min_headway: 2.0,
        violation: false,
        collision: false,
        failed_merge: false,
        truncated: false,
        missed_candidates: 0,
        min_ttc: 5.0,
        energy: 1.0,
        infeasible_steps: 0,
        decision_predictions: 0,
        decision_covered: 0,
        decision_unobserved: 0,
        decision_infinite: 0,
        bounds_monotone: true,
        hdvs_behind: 2,
        shield_interventions: 0,
        gate_postponements: 0,
        at_fault_collision: false,
        follower_min_accel: -1.0,
        follower_hard_brake: false,
        max_abs_jerk: 1.0,
        comfortable: true,
        merge_score: 0.0,
    }
}

/// Four episodes: a clean merge, a merge with a short headway, a failed merge, a collision.
fn four(policy: &str) -> Vec<EpisodeRow> {
    let clean = EpisodeRow {
        decision_predictions: 4,
        decision_covered: 3,
        decision_unobserved: 1,
        infeasible_steps: 2,
        bounds_monotone: false,
        hdvs_behind: 0,
        shield_interventions: 0,
        gate_postponements: 0,
        ..row(policy, 1)
    };
    let short = EpisodeRow {
        merge_time: 12.0,
        min_headway: 0.4,
        violation: true,
        min_ttc: 1.0,
        energy: 3.0,
        decision_predictions: 2,
        decision_covered: 2,
        decision_infinite: 1,
        ..row(policy, 2)
    };
    let failed = EpisodeRow {
        merged: false,
        merge_time: f64::NAN,
        candidate: -1,
        min_headway: f64::NAN,
        failed_merge: true,
        min_ttc: f64::NAN,
        energy: 2.0,
        infeasible_steps: 10,
        missed_candidates: 1,
        ..row(policy, 3)
    };
    let crash = EpisodeRow {
        merge_time: 8.0,
        min_headway: f64::NAN,
        collision: true,
        min_ttc: 0.0,
        energy: 2.0,
        decision_predictions: 2,
        ..row(policy, 4)
    };
    vec![clean, short, failed, crash]
}

const CTX: SummaryContext = SummaryContext {
    delta: 1.0,
    time_limit: 60.0,
};

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

#[test]
fn summarise_a_hand_computed_cell() {
    let s = summarise(&four("conformal"), &CTX);
    assert_eq!((s.policy.as_str(), s.eps, s.episodes), ("conformal", Some(0.1), 4));
    assert_eq!(s.success_rate, 0.5, "the clean and the short merge");
    assert_eq!(s.violation_rate, 0.5, "the short headway and the collision");
    assert_eq!(s.headway_below_delta_rate, 0.25);
    assert_eq!(s.headway_below_half_delta_rate, 0.25, "0.4 < 0.5");
    assert_eq!(s.collision_rate, 0.25);
    // Realised headways 2.0, 0.4 and 0 (the collision): numpy's quantiles.
    assert!(close(s.headway_p01.unwrap(), 0.008));
    assert!(close(s.headway_p05.unwrap(), 0.04));
    assert!(close(s.headway_p50.unwrap(), 0.4));
    // TTCs 5, 1, 0.
    assert!(close(s.min_ttc_p05.unwrap(), 0.1));
    assert!(close(s.min_ttc_p50.unwrap(), 1.0));
    assert!(close(s.mean_merge_time.unwrap(), 11.0), "successful merges only");
    assert!(
        close(s.mean_merge_time_all, (10.0 + 12.0 + 60.0 + 60.0) / 4.0),
        "failures at the limit"
    );
    assert!(s.merge_time_all_lo <= s.mean_merge_time_all && s.mean_merge_time_all <= s.merge_time_all_hi);
    assert!(close(s.mean_energy, 2.0));
    assert_eq!(s.missed_candidates, 1);
    assert!(close(s.mean_infeasible_steps, 3.0));
    assert!(close(s.monotone_fraction, 0.75));
    // Three merges (the failed one is not), one of them behind the whole platoon.
    assert!(close(s.behind_platoon_rate.unwrap(), 1.0 / 3.0));
    assert_eq!(s.decision_predictions, 8);
    assert!(close(s.decision_coverage.unwrap(), 5.0 / 8.0));
    assert_eq!((s.decision_unobserved, s.decision_infinite), (1, 1));
    // Every prediction covered in one of the three episodes with predictions (the short merge).
    assert!(close(s.decision_joint_coverage.unwrap(), 1.0 / 3.0));
    // Wilson intervals bracket the rates.
    assert!(s.violation_lo < 0.5 && s.violation_hi > 0.5);
}

#[test]
fn a_policy_without_a_bound_has_no_coverage_and_an_empty_cell_has_no_percentiles() {
    let s = summarise(&four("naive"), &CTX);
    assert_eq!(s.eps, None);
    assert_eq!(
        s.decision_coverage, None,
        "naive keeps no margin: coverage means nothing"
    );
    assert_eq!(s.decision_joint_coverage, None);
    let failed_only = vec![four("oracle")[2].clone()];
    let s = summarise(&failed_only, &CTX);
    assert_eq!((s.headway_p50, s.min_ttc_p05, s.mean_merge_time), (None, None, None));
    assert_eq!(s.mean_merge_time_all, 60.0);
    let csv = String::from_utf8(to_csv(&[s]).unwrap()).unwrap();
    assert!(!csv.contains("NaN"), "empty cells, not NaN text: {csv}");
}

fn neighbour(hdv: u8, arrival: f64, margin: f64, observed: bool) -> Option<SlotNeighbour> {
    Some(SlotNeighbour {
        hdv,
        arrival,
        margin: confmerge_baselines::Margin::symmetric(margin),
        observed,
    })
}

fn decision(step: u32, candidate: u8, leader: Option<SlotNeighbour>, follower: Option<SlotNeighbour>) -> Decision {
    Decision {
        step,
        candidate,
        merge_time: 12.0,
        leader,
        follower,
    }
}

#[test]
fn coverage_at_the_decision_counts_the_final_plan_only() {
    let decisions = [
        // An earlier plan at another slot: not the final plan.
        decision(0, 1, neighbour(0, 5.0, 0.1, false), neighbour(1, 20.0, 0.1, false)),
        decision(1, 2, neighbour(1, 10.0, 0.5, false), neighbour(2, 14.0, 1.0, false)),
        decision(2, 2, neighbour(1, 10.1, 0.5, false), neighbour(2, 14.0, 1.0, false)),
        // The leader has arrived (no prediction), the follower's bound is infinite.
        decision(
            3,
            2,
            neighbour(1, 10.3, 0.0, true),
            neighbour(2, 14.0, f64::INFINITY, false),
        ),
    ];
    // HDV 1 reached candidate 2 at 10.3 s; HDV 2 never did.
    let truth = |tau1: f64| move |n: usize, l: usize| (n == 1 && l == 2).then_some(tau1);
    let c = decision_coverage(&decisions, Some(2), truth(10.3));
    assert_eq!(
        c,
        DecisionCoverage {
            predictions: 2,
            covered: 2,
            unobserved: 2,
            infinite: 1
        }
    );
    // 10.55 lies outside [10.0 - 0.5, 10.0 + 0.5] but inside [10.1 - 0.5, 10.1 + 0.5].
    assert_eq!(decision_coverage(&decisions, Some(2), truth(10.55)).covered, 1);
    // A one-sided window [mu - 0.1, mu + 1.0]: 10.9 s is inside, 9.5 s is not.
    let one_sided = [decision(
        0,
        2,
        Some(SlotNeighbour {
            hdv: 1,
            arrival: 10.0,
            margin: confmerge_baselines::Margin { early: 0.1, late: 1.0 },
            observed: false,
        }),
        None,
    )];
    assert_eq!(decision_coverage(&one_sided, Some(2), truth(10.9)).covered, 1);
    assert_eq!(decision_coverage(&one_sided, Some(2), truth(9.5)).covered, 0);
    // No merge, or a merge elsewhere than the last plan: nothing to count.
    assert_eq!(
        decision_coverage(&decisions, None, truth(10.3)),
        DecisionCoverage::default()
    );
    assert_eq!(
        decision_coverage(&decisions, Some(1), truth(10.3)),
        DecisionCoverage::default()
    );
}

#[test]
fn paired_comparison_on_shared_seeds() {
    let mut policy = four("conformal");
    policy[1].violation = true;
    let reference: Vec<EpisodeRow> = (1..=5)
        .map(|seed| EpisodeRow {
            merge_time: [8.0, 11.0, 7.0, 9.0, 1.0][seed as usize - 1],
            violation: seed <= 2,
            min_headway: if seed <= 2 { 0.5 } else { 2.0 },
            ..row("naive", seed)
        })
        .collect();
    let p = paired(&policy, &reference);
    assert_eq!(
        (p.seeds, p.both_merged),
        (4, 2),
        "seed 5 unshared; seed 3 failed, seed 4 collided"
    );
    assert!(close(p.merge_time_diff.unwrap(), ((10.0 - 8.0) + (12.0 - 11.0)) / 2.0));
    // Violations: policy seeds 2 and 4 (collision); reference seeds 1 and 2.
    assert_eq!((p.only_policy_violated, p.only_reference_violated), (1, 1));
    assert!(close(p.violation_diff, 0.0));
    assert_eq!(p.mcnemar_p, 1.0);
    assert!(p.violation_diff_lo <= 0.0 && p.violation_diff_hi >= 0.0);
}

#[test]
fn fault_follows_who_struck_whom_and_when() {
    use confmerge_env::Collision;
    let delta = 1.0;
    // The CAV (id 0) behind: it struck the HDV ahead of it.
    assert!(cav_at_fault(
        &Collision {
            time: 30.0,
            first: 3,
            second: 0
        },
        Some(10.0),
        delta
    ));
    // Struck from behind within delta of the merge: a cut-in.
    assert!(cav_at_fault(
        &Collision {
            time: 10.6,
            first: 0,
            second: 4
        },
        Some(10.0),
        delta
    ));
    assert!(cav_at_fault(
        &Collision {
            time: 11.0,
            first: 0,
            second: 4
        },
        Some(10.0),
        delta
    ));
    // Struck from behind later: suffered.
    assert!(!cav_at_fault(
        &Collision {
            time: 11.2,
            first: 0,
            second: 4
        },
        Some(10.0),
        delta
    ));
    // Two HDVs: not the CAV's collision.
    assert!(!cav_at_fault(
        &Collision {
            time: 11.2,
            first: 2,
            second: 3
        },
        Some(10.0),
        delta
    ));
}

#[test]
fn the_follower_brake_is_its_lowest_acceleration_after_the_merge() {
    let mut m = CourtesyMeter::default();
    let dt = 0.1;
    m.record(false, 0, &[20.0, 20.0], dt); // on the ramp: nothing
    assert!(m.min_accel.is_nan());
    m.record(true, 1, &[20.0, 20.0], dt); // the merge step: HDV 1 is the follower
    assert!(m.min_accel.is_nan());
    m.record(true, 1, &[20.0, 19.8], dt); // -2 m/s²
    m.record(true, 1, &[20.0, 19.4], dt); // -4 m/s²
    m.record(true, 1, &[10.0, 19.5], dt); // +1 (and the HDV ahead is not the follower)
    assert!((m.min_accel + 4.0).abs() < 1e-9, "{}", m.min_accel);
    // A merge behind the whole platoon has no follower.
    let mut alone = CourtesyMeter::default();
    alone.record(true, 2, &[20.0, 20.0], dt);
    alone.record(true, 2, &[19.0, 19.0], dt);
    assert!(alone.min_accel.is_nan());
}

#[test]
fn comfort_takes_the_jerk_over_a_second_and_nuplans_bounds() {
    let dt = 0.1;
    let mut smooth = ComfortMeter::default();
    for k in 0..50 {
        smooth.record(-2.0 + 0.03 * k as f64, dt); // 0.3 m/s³
    }
    assert!(
        smooth.comfortable && (smooth.max_abs_jerk - 0.3).abs() < 1e-9,
        "{}",
        smooth.max_abs_jerk
    );
    // One jump of 6.5 m/s² in a step: 6.5 m/s³ over the second after it.
    let mut jump = ComfortMeter::default();
    for k in 0..30 {
        jump.record(if k < 15 { -4.0 } else { 2.4 }, dt);
    }
    assert!(
        !jump.comfortable && (jump.max_abs_jerk - 6.4).abs() < 1e-9,
        "{}",
        jump.max_abs_jerk
    );
    // Full throttle beyond 2.40 m/s² is uncomfortable at any jerk.
    let mut throttle = ComfortMeter::default();
    throttle.record(2.5, dt);
    assert!(!throttle.comfortable);
}

#[test]
fn the_merge_score_is_gated_and_weighted() {
    let limit = 60.0;
    let clean = EpisodeRow {
        merge_time: 12.0,
        ..row("naive", 1)
    };
    // (5 * (1 - 12/60) + 3 * 1 + 2 * 1) / 10 = 0.9
    assert!((merge_score(&clean, limit) - 0.9).abs() < 1e-12);
    let braked = EpisodeRow {
        follower_hard_brake: true,
        comfortable: false,
        ..clean.clone()
    };
    assert!((merge_score(&braked, limit) - 0.4).abs() < 1e-12);
    for gated in [
        EpisodeRow {
            violation: true,
            ..clean.clone()
        },
        EpisodeRow {
            at_fault_collision: true,
            collision: true,
            ..clean.clone()
        },
        EpisodeRow {
            merged: false,
            merge_time: f64::NAN,
            ..clean.clone()
        },
    ] {
        assert_eq!(merge_score(&gated, limit), 0.0);
    }
    // Suffered, not caused: the collision does not gate the score.
    let suffered = EpisodeRow {
        collision: true,
        ..clean.clone()
    };
    assert!(merge_score(&suffered, limit) > 0.0);
}

#[test]
fn the_summary_splits_collisions_by_fault_and_averages_the_score() {
    let ctx = SummaryContext {
        delta: 1.0,
        time_limit: 60.0,
    };
    let mut rows = vec![
        EpisodeRow {
            merge_score: 0.9,
            ..row("naive", 1)
        },
        EpisodeRow {
            collision: true,
            at_fault_collision: true,
            follower_hard_brake: true,
            follower_min_accel: -5.0,
            ..row("naive", 2)
        },
        EpisodeRow {
            collision: true,
            merge_score: 0.5,
            comfortable: false,
            ..row("naive", 3)
        },
        EpisodeRow {
            merged: false,
            follower_min_accel: f64::NAN,
            ..row("naive", 4)
        },
    ];
    rows[3].merge_score = 0.0;
    let s = summarise(&rows, &ctx);
    assert_eq!(s.collision_rate, 0.5);
    assert_eq!(s.at_fault_collision_rate, 0.25);
    assert_eq!(s.hard_brake_rate, Some(1.0 / 3.0));
    assert_eq!(s.comfort_rate, 0.75);
    assert!((s.mean_merge_score - 0.35).abs() < 1e-12);
    assert!(s.merge_score_lo <= s.mean_merge_score && s.mean_merge_score <= s.merge_score_hi);
    let md = merge_score_markdown(&[s]);
    assert!(
        md.contains("| naive | - | 0.350 [") && md.contains("| 0.250 / 0.250 |"),
        "{md}"
    );
}
