//! Summaries of sweep cells and paired comparisons between policies on the same seeds.

use serde::Serialize;

use confmerge_baselines::policy_spec;
use confmerge_env::ScenarioConfig;

use crate::episode::EpisodeRow;
use crate::stats::{mcnemar_exact, quantile, wilson, Bootstrap};

/// What a summary needs of the scenario.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SummaryContext {
    /// Headway threshold of eq. (5), s.
    pub delta: f64,
    /// Episode length, s: a failed merge counts as merging at this time in `mean_merge_time_all`.
    pub time_limit: f64,
}

impl SummaryContext {
    /// The scenario's `delta` and `time_limit`.
    pub fn from_config(cfg: &ScenarioConfig) -> Self {
        Self {
            delta: cfg.delta,
            time_limit: cfg.time_limit,
        }
    }
}

/// Summary of one cell. Empty (`None`) where a statistic has no data or no meaning (coverage
/// for a policy without a bound, headways without a merge).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct SummaryRow {
    /// Registry name of the policy.
    pub policy: String,
    /// Miscoverage (empty for policies without one).
    pub eps: Option<f64>,
    /// Episodes in the cell.
    pub episodes: usize,
    /// Merged without collision.
    pub success_rate: f64,
    /// Wilson 95% interval of `success_rate`, lower end.
    pub success_lo: f64,
    /// Upper end.
    pub success_hi: f64,
    /// Headway `<= delta` or a collision (eq. (5) broken).
    pub violation_rate: f64,
    /// Wilson 95% interval of `violation_rate`, lower end.
    pub violation_lo: f64,
    /// Upper end.
    pub violation_hi: f64,
    /// Settled headway `<= delta`, collisions aside.
    pub headway_below_delta_rate: f64,
    /// Settled headway `< delta / 2`, collisions aside.
    pub headway_below_half_delta_rate: f64,
    /// Episodes with a collision.
    pub collision_rate: f64,
    /// Wilson 95% interval of `collision_rate`, lower end.
    pub collision_lo: f64,
    /// Upper end.
    pub collision_hi: f64,
    /// Percentiles of the realised minimum merge headway over merged episodes (a collision
    /// counts as 0), s.
    pub headway_p01: Option<f64>,
    /// 5th percentile, s.
    pub headway_p05: Option<f64>,
    /// Median, s.
    pub headway_p50: Option<f64>,
    /// Percentiles of the minimum time to collision after the merge, s.
    pub min_ttc_p05: Option<f64>,
    /// Median, s.
    pub min_ttc_p50: Option<f64>,
    /// Mean merge time over successful merges, s, with its bootstrap 95% interval.
    pub mean_merge_time: Option<f64>,
    /// Bootstrap 95% interval of `mean_merge_time`, lower end, s.
    pub merge_time_lo: Option<f64>,
    /// Upper end, s.
    pub merge_time_hi: Option<f64>,
    /// Mean merge time over every episode, an episode without a successful merge counted at
    /// the time limit, s: the figure failures cannot flatter.
    pub mean_merge_time_all: f64,
    /// Bootstrap 95% interval of `mean_merge_time_all`, lower end, s.
    pub merge_time_all_lo: f64,
    /// Upper end, s.
    pub merge_time_all_hi: f64,
    /// Mean `sum u² dt` of the CAV on the ramp, m²/s³.
    pub mean_energy: f64,
    /// Planned candidates crossed without merging, summed over the episodes.
    pub missed_candidates: usize,
    /// Mean number of steps without a plan per episode.
    pub mean_infeasible_steps: f64,
    /// Episodes whose margins were non-increasing in `t` throughout.
    pub monotone_fraction: f64,
    /// Of the merges, those behind the whole platoon (no HDV behind the CAV at its candidate);
    /// empty without merges.
    pub behind_platoon_rate: Option<f64>,
    /// Coverage of the predictions that decided the merge (finite margins, observed truths).
    pub decision_coverage: Option<f64>,
    /// Episodes in which every prediction that decided the merge was covered, of those with
    /// such predictions (joint coverage at the decision; the per-prediction figure is above).
    pub decision_joint_coverage: Option<f64>,
    /// The predictions that coverage counts (finite margin, observed truth).
    pub decision_predictions: usize,
    /// Predictions at the decision whose truth was never observed.
    pub decision_unobserved: usize,
    /// Predictions at the decision with an infinite margin.
    pub decision_infinite: usize,
    /// Episodes with a collision the CAV caused ([`crate::cav_at_fault`]), with its Wilson 95%
    /// interval; the rest of `collision_rate` the CAV suffered.
    pub at_fault_collision_rate: f64,
    /// Lower end.
    pub at_fault_collision_lo: f64,
    /// Upper end.
    pub at_fault_collision_hi: f64,
    /// Of the merges with a follower, those where it braked harder than [`crate::HARD_BRAKE`]
    /// (empty without such merges).
    pub hard_brake_rate: Option<f64>,
    /// 5th percentile of the follower's lowest acceleration after the merge, m/s².
    pub follower_min_accel_p05: Option<f64>,
    /// Episodes whose every step kept nuPlan's comfort bounds.
    pub comfort_rate: f64,
    /// Mean merge score ([`crate::merge_score`]), with its bootstrap 95% interval.
    pub mean_merge_score: f64,
    /// Lower end.
    pub merge_score_lo: f64,
    /// Upper end.
    pub merge_score_hi: f64,
}

/// Seed of the bootstrap resampling of every summary (fixed, so summaries are deterministic).
const BOOTSTRAP_SEED: u64 = 11;

/// The realised headway an episode counts in the percentiles: 0 for a collision, the settled
/// headway otherwise, `None` without a merge (or a merge that never settled).
pub fn realised_headway(r: &EpisodeRow) -> Option<f64> {
    if r.collision && r.merged {
        Some(0.0)
    } else if r.merged && !r.min_headway.is_nan() {
        Some(r.min_headway)
    } else {
        None
    }
}

fn success(r: &EpisodeRow) -> bool {
    r.merged && !r.collision
}

/// An episode's loss: eq. (5) violated or a collision (the summary's violation, and what the
/// risk calibration counts).
pub fn violated(r: &EpisodeRow) -> bool {
    r.violation || r.collision
}

/// Merge time with failures counted at the time limit.
pub fn merge_time_or_limit(r: &EpisodeRow, ctx: &SummaryContext) -> f64 {
    if success(r) {
        r.merge_time
    } else {
        ctx.time_limit
    }
}

/// The summary of one cell's episodes (all of one policy and eps).
pub fn summarise(rows: &[EpisodeRow], ctx: &SummaryContext) -> SummaryRow {
    summarise_with(rows, ctx, &Bootstrap::new(BOOTSTRAP_SEED, 0))
}

/// [`summarise`] with the bootstraps of `boot` (its seed [`BOOTSTRAP_SEED`]).
fn summarise_with(rows: &[EpisodeRow], ctx: &SummaryContext, boot: &Bootstrap) -> SummaryRow {
    let n = rows.len();
    let rate = |k: usize| k as f64 / n.max(1) as f64;
    let count = |f: &dyn Fn(&EpisodeRow) -> bool| rows.iter().filter(|r| f(r)).count();
    let successes = count(&success);
    let violations = count(&violated);
    let collisions = count(&|r| r.collision);
    let settled_headway = |r: &EpisodeRow| (!r.collision && r.merged).then_some(r.min_headway);
    let below_delta = count(&|r| settled_headway(r).is_some_and(|h| h <= ctx.delta));
    let below_half = count(&|r| settled_headway(r).is_some_and(|h| h < 0.5 * ctx.delta));
    let merge_times: Vec<f64> = rows.iter().filter(|r| success(r)).map(|r| r.merge_time).collect();
    let all_times: Vec<f64> = rows.iter().map(|r| merge_time_or_limit(r, ctx)).collect();
    let headways: Vec<f64> = rows.iter().filter_map(realised_headway).collect();
    let ttcs: Vec<f64> = rows.iter().map(|r| r.min_ttc).filter(|t| !t.is_nan()).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let percentile = |v: &[f64], q: f64| (!v.is_empty()).then(|| quantile(v, q));
    let (mt_lo, mt_hi) = boot.mean_interval(&merge_times);
    let (all_lo, all_hi) = boot.mean_interval(&all_times);
    let total = |f: fn(&EpisodeRow) -> usize| rows.iter().map(f).sum::<usize>();
    let decisions = total(|r| r.decision_predictions);
    let bounded = rows
        .first()
        // A policy of one's own (not in the registry) keeps a margin if it recorded decisions.
        .is_some_and(|r| policy_spec(&r.policy).map_or(decisions > 0, |s| s.keeps_margin));
    let (s_lo, s_hi) = wilson(successes, n);
    let (v_lo, v_hi) = wilson(violations, n);
    let (c_lo, c_hi) = wilson(collisions, n);
    let at_fault = count(&|r| r.at_fault_collision);
    let (f_lo, f_hi) = wilson(at_fault, n);
    let follower_brakes: Vec<f64> = rows
        .iter()
        .map(|r| r.follower_min_accel)
        .filter(|a| !a.is_nan())
        .collect();
    let scores: Vec<f64> = rows.iter().map(|r| r.merge_score).collect();
    let (score_lo, score_hi) = boot.mean_interval(&scores);
    let some_if = |ok: bool, x: f64| ok.then_some(x);
    SummaryRow {
        policy: rows.first().map_or(String::new(), |r| r.policy.clone()),
        eps: rows.first().map(|r| r.eps).filter(|e| !e.is_nan()),
        episodes: n,
        success_rate: rate(successes),
        success_lo: s_lo,
        success_hi: s_hi,
        violation_rate: rate(violations),
        violation_lo: v_lo,
        violation_hi: v_hi,
        headway_below_delta_rate: rate(below_delta),
        headway_below_half_delta_rate: rate(below_half),
        collision_rate: rate(collisions),
        collision_lo: c_lo,
        collision_hi: c_hi,
        headway_p01: percentile(&headways, 0.01),
        headway_p05: percentile(&headways, 0.05),
        headway_p50: percentile(&headways, 0.5),
        min_ttc_p05: percentile(&ttcs, 0.05),
        min_ttc_p50: percentile(&ttcs, 0.5),
        mean_merge_time: some_if(!merge_times.is_empty(), mean(&merge_times)),
        merge_time_lo: some_if(!merge_times.is_empty(), mt_lo),
        merge_time_hi: some_if(!merge_times.is_empty(), mt_hi),
        mean_merge_time_all: mean(&all_times),
        merge_time_all_lo: all_lo,
        merge_time_all_hi: all_hi,
        mean_energy: mean(&rows.iter().map(|r| r.energy).collect::<Vec<_>>()),
        missed_candidates: total(|r| r.missed_candidates),
        mean_infeasible_steps: mean(&rows.iter().map(|r| r.infeasible_steps as f64).collect::<Vec<_>>()),
        monotone_fraction: rate(count(&|r| r.bounds_monotone)),
        behind_platoon_rate: {
            let merged = count(&|r| r.merged);
            some_if(
                merged > 0,
                count(&|r| r.merged && r.hdvs_behind == 0) as f64 / merged.max(1) as f64,
            )
        },
        decision_coverage: some_if(
            bounded && decisions > 0,
            total(|r| r.decision_covered) as f64 / decisions.max(1) as f64,
        ),
        decision_joint_coverage: {
            let judged = count(&|r| r.decision_predictions > 0);
            some_if(
                bounded && judged > 0,
                count(&|r| r.decision_predictions > 0 && r.decision_covered == r.decision_predictions) as f64
                    / judged.max(1) as f64,
            )
        },
        decision_predictions: decisions,
        decision_unobserved: total(|r| r.decision_unobserved),
        decision_infinite: total(|r| r.decision_infinite),
        at_fault_collision_rate: rate(at_fault),
        at_fault_collision_lo: f_lo,
        at_fault_collision_hi: f_hi,
        hard_brake_rate: some_if(
            !follower_brakes.is_empty(),
            count(&|r| r.follower_hard_brake) as f64 / follower_brakes.len().max(1) as f64,
        ),
        follower_min_accel_p05: percentile(&follower_brakes, 0.05),
        comfort_rate: rate(count(&|r| r.comfortable)),
        mean_merge_score: mean(&scores),
        merge_score_lo: if scores.is_empty() { 0.0 } else { score_lo },
        merge_score_hi: if scores.is_empty() { 0.0 } else { score_hi },
    }
}

/// The metrics a learned agent is ranked by, per cell, as Markdown: the merge score with its
/// interval and its parts beside it (`results/merge_score.md`).
pub fn merge_score_markdown(rows: &[SummaryRow]) -> String {
    // The threshold named from the constant the episodes are scored with.
    let mut s = format!(
        "| policy | eps | merge score (95% CI) | success | eq. (5) violation | collision: at fault / suffered | follower brakes > {} m/s² | follower min accel p05 m/s² | comfortable | merge time s, all |\n|---|---|---|---|---|---|---|---|---|---|\n",
        -crate::episode::HARD_BRAKE
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {:.3} [{:.3}, {:.3}] | {:.3} | {:.3} | {:.3} / {:.3} | {} | {} | {:.3} | {:.2} |\n",
            r.policy,
            eps_text(r.eps),
            r.mean_merge_score,
            r.merge_score_lo,
            r.merge_score_hi,
            r.success_rate,
            r.violation_rate,
            r.at_fault_collision_rate,
            r.collision_rate - r.at_fault_collision_rate,
            cell_text(r.hard_brake_rate, 3),
            cell_text(r.follower_min_accel_p05, 2),
            r.comfort_rate,
            r.mean_merge_time_all,
        ));
    }
    s
}

/// One policy against a reference policy on the same seeds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PairedRow {
    /// Registry name of the policy.
    pub policy: String,
    /// Its miscoverage (empty for policies without one).
    pub eps: Option<f64>,
    /// The policy it is compared with.
    pub reference: String,
    /// Seeds both ran.
    pub seeds: usize,
    /// Seeds on which both merged successfully.
    pub both_merged: usize,
    /// Mean of (policy - reference) merge time over `both_merged`, s, with its bootstrap 95%
    /// interval.
    pub merge_time_diff: Option<f64>,
    /// Lower end of the interval, s.
    pub merge_time_diff_lo: Option<f64>,
    /// Upper end, s.
    pub merge_time_diff_hi: Option<f64>,
    /// Violation rate of the policy minus the reference's, with its paired bootstrap 95% interval.
    pub violation_diff: f64,
    /// Lower end of the interval.
    pub violation_diff_lo: f64,
    /// Upper end.
    pub violation_diff_hi: f64,
    /// Discordant seeds: only the policy violated / only the reference did.
    pub only_policy_violated: usize,
    /// Seeds on which only the reference violated.
    pub only_reference_violated: usize,
    /// Exact McNemar two-sided p-value of equal violation rates.
    pub mcnemar_p: f64,
}

/// `policy` against `reference` on the seeds they share.
pub fn paired(policy: &[EpisodeRow], reference: &[EpisodeRow]) -> PairedRow {
    paired_with(policy, reference, &Bootstrap::new(BOOTSTRAP_SEED, 0))
}

/// [`paired`] with the bootstraps of `boot` (its seed [`BOOTSTRAP_SEED`]).
fn paired_with(policy: &[EpisodeRow], reference: &[EpisodeRow], boot: &Bootstrap) -> PairedRow {
    let by_seed: std::collections::HashMap<u64, &EpisodeRow> = reference.iter().map(|r| (r.seed, r)).collect();
    let pairs: Vec<(&EpisodeRow, &EpisodeRow)> = policy
        .iter()
        .filter_map(|p| by_seed.get(&p.seed).map(|r| (p, *r)))
        .collect();
    let time_diffs: Vec<f64> = pairs
        .iter()
        .filter(|(p, r)| success(p) && success(r))
        .map(|(p, r)| p.merge_time - r.merge_time)
        .collect();
    let viol_diffs: Vec<f64> = pairs
        .iter()
        .map(|(p, r)| violated(p) as u8 as f64 - violated(r) as u8 as f64)
        .collect();
    let only_policy = viol_diffs.iter().filter(|&&d| d > 0.0).count();
    let only_reference = viol_diffs.iter().filter(|&&d| d < 0.0).count();
    let (t_lo, t_hi) = boot.mean_interval(&time_diffs);
    let (v_lo, v_hi) = boot.mean_interval(&viol_diffs);
    let has_times = !time_diffs.is_empty();
    PairedRow {
        policy: policy.first().map_or(String::new(), |r| r.policy.clone()),
        eps: policy.first().map(|r| r.eps).filter(|e| !e.is_nan()),
        reference: reference.first().map_or(String::new(), |r| r.policy.clone()),
        seeds: pairs.len(),
        both_merged: time_diffs.len(),
        merge_time_diff: has_times.then(|| time_diffs.iter().sum::<f64>() / time_diffs.len() as f64),
        merge_time_diff_lo: has_times.then_some(t_lo),
        merge_time_diff_hi: has_times.then_some(t_hi),
        violation_diff: viol_diffs.iter().sum::<f64>() / viol_diffs.len().max(1) as f64,
        violation_diff_lo: if pairs.is_empty() { 0.0 } else { v_lo },
        violation_diff_hi: if pairs.is_empty() { 0.0 } else { v_hi },
        only_policy_violated: only_policy,
        only_reference_violated: only_reference,
        mcnemar_p: mcnemar_exact(only_policy, only_reference),
    }
}

/// The episodes of each (policy, eps) cell, in sweep order.
pub fn cell_groups(episodes: &[EpisodeRow]) -> Vec<Vec<EpisodeRow>> {
    let mut keys: Vec<(String, u64)> = Vec::new();
    for e in episodes {
        let k = (e.policy.clone(), e.eps.to_bits());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    keys.iter()
        .map(|(p, e)| {
            episodes
                .iter()
                .filter(|r| &r.policy == p && r.eps.to_bits() == *e)
                .cloned()
                .collect()
        })
        .collect()
}

/// Summary rows per (policy, eps) in sweep order. The cells are summarised in parallel: their
/// bootstrap intervals (2000 resamples each) ran on one core before, and each starts a fresh generator from the same fixed seed, so the rows do not depend
/// on the number of threads.
pub fn summary_rows(episodes: &[EpisodeRow], ctx: &SummaryContext) -> Vec<SummaryRow> {
    use rayon::prelude::*;
    let groups = cell_groups(episodes);
    let boot = common_bootstrap(&groups);
    groups.par_iter().map(|rows| summarise_with(rows, ctx, &boot)).collect()
}

/// Policies every cell is compared with on the same seeds, where the sweep ran them.
pub const PAIRED_REFERENCES: [&str; 2] = ["naive", "oracle"];

/// Every cell against each reference in [`PAIRED_REFERENCES`] (but itself), in parallel as
/// [`summary_rows`].
pub fn paired_rows(episodes: &[EpisodeRow]) -> Vec<PairedRow> {
    use rayon::prelude::*;
    let groups = cell_groups(episodes);
    let mut pairs = Vec::new();
    for reference in PAIRED_REFERENCES {
        let Some(base) = groups.iter().find(|g| g[0].policy == reference) else {
            continue;
        };
        pairs.extend(groups.iter().filter(|g| g[0].policy != reference).map(|g| (g, base)));
    }
    let boot = common_bootstrap(&groups);
    pairs.par_iter().map(|(g, base)| paired_with(g, base, &boot)).collect()
}

/// The bootstraps of a table's cells, with the resamples of the length most cells have (every
/// cell of a sweep runs the same seeds) drawn once for all.
fn common_bootstrap(groups: &[Vec<EpisodeRow>]) -> Bootstrap {
    let mut lengths: Vec<usize> = groups.iter().map(Vec::len).collect();
    lengths.sort_unstable();
    let common = lengths
        .chunk_by(|a, b| a == b)
        .max_by_key(|run| run.len())
        .map_or(0, |run| run[0]);
    Bootstrap::new(BOOTSTRAP_SEED, common)
}

/// A number for a reader: `-` where there is none, `inf` for an unbounded one.
pub(crate) fn cell_text(x: Option<f64>, decimals: usize) -> String {
    match x {
        None => "-".into(),
        Some(v) if v.is_nan() => "-".into(),
        Some(v) if v.is_infinite() => if v > 0.0 { "inf" } else { "-inf" }.into(),
        Some(v) => format!("{v:.decimals$}"),
    }
}

pub(crate) fn eps_text(eps: Option<f64>) -> String {
    eps.map_or("-".into(), |e| format!("{e}"))
}

/// The summary as Markdown: the closed-loop table, then the paired comparisons.
pub fn summary_markdown(rows: &[SummaryRow], paired: &[PairedRow]) -> String {
    let mut s = String::from(
        "| policy | eps | success | violation (95% CI) | headway < delta/2 | collision | headway p01 / p05 / p50 s | min TTC p05 s | merge time s, successful (95% CI) | merge time s, all (95% CI) | coverage at decision | infeasible steps | missed candidates |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {:.3} | {:.3} [{:.3}, {:.3}] | {:.3} | {:.3} | {} / {} / {} | {} | {} [{}, {}] | {:.2} [{:.2}, {:.2}] | {} | {:.1} | {} |\n",
            r.policy,
            eps_text(r.eps),
            r.success_rate,
            r.violation_rate,
            r.violation_lo,
            r.violation_hi,
            r.headway_below_half_delta_rate,
            r.collision_rate,
            cell_text(r.headway_p01, 2),
            cell_text(r.headway_p05, 2),
            cell_text(r.headway_p50, 2),
            cell_text(r.min_ttc_p05, 2),
            cell_text(r.mean_merge_time, 2),
            cell_text(r.merge_time_lo, 2),
            cell_text(r.merge_time_hi, 2),
            r.mean_merge_time_all,
            r.merge_time_all_lo,
            r.merge_time_all_hi,
            cell_text(r.decision_coverage, 3),
            r.mean_infeasible_steps,
            r.missed_candidates,
        ));
    }
    if !paired.is_empty() {
        s.push_str(
            "\n| policy | eps | against | seeds both merged | merge time difference s (95% CI) | violation difference (95% CI) | only this / only reference violated | McNemar p |\n|---|---|---|---|---|---|---|---|\n",
        );
        for r in paired {
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} [{}, {}] | {:+.3} [{:+.3}, {:+.3}] | {} / {} | {} |\n",
                r.policy,
                eps_text(r.eps),
                r.reference,
                r.both_merged,
                cell_text(r.merge_time_diff, 2),
                cell_text(r.merge_time_diff_lo, 2),
                cell_text(r.merge_time_diff_hi, 2),
                r.violation_diff,
                r.violation_diff_lo,
                r.violation_diff_hi,
                r.only_policy_violated,
                r.only_reference_violated,
                if r.mcnemar_p < 1e-3 {
                    format!("{:.1e}", r.mcnemar_p)
                } else {
                    format!("{:.3}", r.mcnemar_p)
                },
            ));
        }
    }
    s
}
