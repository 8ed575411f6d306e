//! Rows of the open-loop tables and the Markdown the README quotes.

use serde::Serialize;
use std::path::Path;

use crate::episode::{EpisodeRow, TimingRow};
use crate::error::HarnessError;
use crate::output::{write_csv, write_file};
use crate::summary::{
    cell_text, eps_text, merge_score_markdown, paired_rows, summary_markdown, summary_rows, SummaryContext, SummaryRow,
};

/// Number of random re-splits of the open-loop study (`resampled_coverage`).
pub const RESPLITS: usize = 200;

/// One row of the open-loop coverage table.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct CoverageRow {
    /// Data set: `simulated` or `ngsim`.
    pub data: String,
    /// Predictor: `lstm` or `constant-velocity`.
    pub predictor: String,
    /// Bound kind (registry name).
    pub bound: String,
    /// Miscoverage (`NaN` for the bound without one).
    pub eps: f64,
    /// `1 - eps`.
    pub nominal: f64,
    /// Fraction of test cells `(trajectory, t, l)` whose true arrival lies in `[mu - C, mu + C]`.
    pub coverage: f64,
    /// Test cells counted.
    pub cells: usize,
    /// Mean width `2C` over the finite cells, s.
    pub mean_width: f64,
    /// Test cells whose bound is `+inf`.
    pub infinite_cells: usize,
}

/// One row of the per-time-index coverage table.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CoverageStepRow {
    /// Data set: `simulated` or `ngsim`.
    pub data: String,
    /// Predictor: `lstm` or `constant-velocity`.
    pub predictor: String,
    /// Bound kind.
    pub bound: String,
    /// Miscoverage (`NaN` for the bound without one).
    pub eps: f64,
    /// Time index `t` (steps since the HDV was first observed).
    pub step: usize,
    /// Test cells at `t` whose interval held the truth.
    pub covered: usize,
    /// Test cells at `t`.
    pub cells: usize,
}

/// Coverage aggregated over 5-second bins of the time index (where a bound falls below nominal).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CoverageBinRow {
    /// Data set: `simulated` or `ngsim`.
    pub data: String,
    /// Predictor: `lstm` or `constant-velocity`.
    pub predictor: String,
    /// Bound kind.
    pub bound: String,
    /// Miscoverage.
    pub eps: f64,
    /// Start of the bin, s since first observed.
    pub from_s: f64,
    /// End of the bin, s.
    pub to_s: f64,
    /// Coverage of the test cells in the bin.
    pub coverage: f64,
    /// Test cells in the bin.
    pub cells: usize,
    /// Coverage more than two binomial standard errors below `1 - eps`.
    pub below_nominal: bool,
}

/// Per-step coverage rows pooled into bins of `bin_s` seconds (time step `dt`), per predictor,
/// bound and eps; the bound without a margin is left out.
pub fn coverage_bins(steps: &[CoverageStepRow], dt: f64, bin_s: f64) -> Vec<CoverageBinRow> {
    let mut out: Vec<CoverageBinRow> = Vec::new();
    let mut acc: Vec<(usize, usize)> = Vec::new();
    for r in steps.iter().filter(|r| r.bound != "none") {
        let from = (r.step as f64 * dt / bin_s).floor() * bin_s;
        let pos = out
            .iter()
            .position(|o| o.predictor == r.predictor && o.bound == r.bound && o.eps == r.eps && o.from_s == from);
        let i = pos.unwrap_or_else(|| {
            out.push(CoverageBinRow {
                data: r.data.clone(),
                predictor: r.predictor.clone(),
                bound: r.bound.clone(),
                eps: r.eps,
                from_s: from,
                to_s: from + bin_s,
                coverage: 0.0,
                cells: 0,
                below_nominal: false,
            });
            acc.push((0, 0));
            out.len() - 1
        });
        acc[i].0 += r.covered;
        acc[i].1 += r.cells;
    }
    for (o, (c, n)) in out.iter_mut().zip(acc) {
        o.cells = n;
        o.coverage = c as f64 / n.max(1) as f64;
        // Below nominal by more than two binomial standard errors.
        let se = (o.eps * (1.0 - o.eps) / n.max(1) as f64).sqrt();
        o.below_nominal = o.coverage < 1.0 - o.eps - 2.0 * se;
    }
    out
}

/// Coverage over random re-splits of the calibration and test trajectories together.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct ResampledRow {
    /// Data set: `simulated` or `ngsim`.
    pub data: String,
    /// Predictor: `lstm` or `constant-velocity`.
    pub predictor: String,
    /// Miscoverage.
    pub eps: f64,
    /// `1 - eps`.
    pub nominal: f64,
    /// Calibration trajectories per split.
    pub calibration: usize,
    /// Test trajectories per split.
    pub test: usize,
    /// Random re-splits.
    pub splits: usize,
    /// Mean coverage over the splits.
    pub mean_coverage: f64,
    /// 5% quantile of the per-split coverage.
    pub q05: f64,
    /// 95% quantile.
    pub q95: f64,
}

/// Wall time of each stage, s (reported, not part of the deterministic output).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StageTimes {
    /// Stage name (`simulate`, `train`, ...).
    pub stage: String,
    /// Wall time, s.
    pub seconds: f64,
    /// Peak resident memory of the process at the end of the stage, MB (`None` where the
    /// system does not say).
    pub peak_rss_mb: Option<f64>,
}

/// Writes a sweep's tables into `out`: `episodes.csv`, `summary.csv`, `paired.csv`,
/// `summary.md`, `merge_score.md` (the ranking metrics), and `run/timing_episodes.csv` (see [`crate::output::run_dir`]). Returns the summary rows and their Markdown.
/// A `note` (a shift study's label) heads `summary.md`.
pub fn write_sweep_tables(
    out: &Path,
    episodes: &[EpisodeRow],
    timings: &[TimingRow],
    ctx: &SummaryContext,
    note: Option<&str>,
) -> Result<(Vec<SummaryRow>, String), HarnessError> {
    let summary = summary_rows(episodes, ctx);
    let paired = paired_rows(episodes);
    let mut markdown = summary_markdown(&summary, &paired);
    if let Some(note) = note {
        markdown = format!("**{note}**\n\n{markdown}");
    }
    write_csv(&out.join("episodes.csv"), episodes)?;
    write_csv(&out.join("summary.csv"), &summary)?;
    write_csv(&out.join("paired.csv"), &paired)?;
    write_file(&out.join("summary.md"), markdown.as_bytes())?;
    write_file(&out.join("merge_score.md"), merge_score_markdown(&summary).as_bytes())?;
    let run = crate::output::run_dir(out);
    crate::output::create_dir(&run)?;
    write_csv(&run.join("timing_episodes.csv"), timings)?;
    Ok((summary, markdown))
}

/// The open-loop table at one `eps` as Markdown (`open_loop.md`, quoted by the README): per data
/// set, predictor and bound, the coverage of the split used, for conformal bounds the mean over
/// the random re-splits with its 5% and 95% quantiles, and the mean width.
pub fn open_loop_markdown(rows: &[CoverageRow], resampled: &[ResampledRow], eps: f64) -> String {
    let mut s = format!(
        "Open-loop coverage at `1 - eps = {}`:\n\n| data | predictor | bound | calibration / test trajectories | coverage of this split | mean over {RESPLITS} re-splits [5%, 95%] | mean width (s) | infinite cells |\n|---|---|---|---|---|---|---|---|\n",
        1.0 - eps
    );
    for r in rows.iter().filter(|r| r.eps == eps && r.bound != "none") {
        let re = resampled
            .iter()
            .find(|x| x.data == r.data && x.predictor == r.predictor && x.eps == eps && r.bound == "conformal");
        let sizes = resampled
            .iter()
            .find(|x| x.data == r.data)
            .map_or("-".to_string(), |x| format!("{} / {}", x.calibration, x.test));
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.3} | {} | {:.2} | {} |\n",
            r.data,
            r.predictor,
            r.bound,
            sizes,
            r.coverage,
            re.map_or("-".to_string(), |x| format!(
                "{:.3} [{:.3}, {:.3}]",
                x.mean_coverage, x.q05, x.q95
            )),
            r.mean_width,
            r.infinite_cells
        ));
    }
    s
}

/// One row of the online study: a bound run over a test stream with delayed labels.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct OnlineRow {
    /// Which stream: the data, and for a shift, what the model and calibration were made on.
    pub study: String,
    /// `conformal` (calibrated once) or `adaptive` (its level learnt online).
    pub bound: String,
    /// The adaptive bound's step size per label (empty for the fixed bound).
    pub gamma: Option<f64>,
    /// Target miscoverage.
    pub eps: f64,
    /// `1 - eps`.
    pub nominal: f64,
    /// Labelled predictions `(HDV, t, l)` in the stream.
    pub labels: usize,
    /// Long-run coverage: fraction of them whose window (as made) held the truth.
    pub coverage: f64,
    /// `coverage - nominal`.
    pub gap: f64,
    /// Fraction of the windows that were `+inf`.
    pub infinite_fraction: f64,
    /// Mean width of the finite windows, s.
    pub mean_width: f64,
    /// The adaptive bound's level at the end of the stream (empty for the fixed bound).
    pub final_level: Option<f64>,
}

/// One point of an online study's coverage curve.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct OnlineCurveRow {
    /// Which stream, as in [`OnlineRow::study`].
    pub study: String,
    /// `conformal` or `adaptive`.
    pub bound: String,
    /// Target miscoverage.
    pub eps: f64,
    /// Labels learnt so far.
    pub labels: usize,
    /// `labels` over the stream's length.
    pub fraction: f64,
    /// Coverage of every label so far.
    pub long_run: f64,
    /// Coverage of the last twentieth of the stream before this point.
    pub recent: f64,
}

/// One row of the whole-platoon coverage table (open loop, test platoons).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct JointRow {
    /// Data set (scenario name).
    pub data: String,
    /// Bound kind.
    pub bound: String,
    /// Miscoverage.
    pub eps: f64,
    /// `1 - eps`.
    pub nominal: f64,
    /// Coverage per `(HDV, t, l)`.
    pub hdv_coverage: f64,
    /// `(HDV, t, l)` cells counted.
    pub hdv_cells: usize,
    /// Coverage per `(episode, t, l)`: every HDV of the episode in the cell covered at once.
    pub joint_coverage: f64,
    /// `(episode, t, l)` cells counted.
    pub episode_cells: usize,
}

/// The online study's table (`online.md`): long-run coverage of the fixed and the adaptive
/// bound on each stream.
pub fn online_markdown(rows: &[OnlineRow]) -> String {
    let mut s = String::from(
        "| stream | bound | gamma | eps | labelled predictions | long-run coverage | minus nominal | infinite windows | mean finite width (s) | final level |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.4} | {:+.4} | {:.3} | {:.2} | {} |\n",
            r.study,
            r.bound,
            eps_text(r.gamma),
            r.eps,
            r.labels,
            r.coverage,
            r.gap,
            r.infinite_fraction,
            r.mean_width,
            cell_text(r.final_level, 4)
        ));
    }
    s
}

/// The whole-platoon table (`joint.md`).
pub fn joint_markdown(rows: &[JointRow]) -> String {
    let mut s = String::from(
        "| scenario | bound | eps | per-HDV coverage | per-episode (whole platoon) coverage | episode cells |\n|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {:.4} | {:.4} | {} |\n",
            r.data, r.bound, r.eps, r.hdv_coverage, r.joint_coverage, r.episode_cells
        ));
    }
    s
}

/// One row of the table of every scenario: a policy's headline figures in one scenario (or a
/// shift case: a scenario's model and calibration deployed in another).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct ScenarioRow {
    /// The scenario the episodes ran in.
    pub scenario: String,
    /// The scenario the model and calibration were made for (differs in a shift case).
    pub calibrated_on: String,
    /// Registry name of the policy.
    pub policy: String,
    /// Miscoverage (empty for policies without one).
    pub eps: Option<f64>,
    /// Episodes in the cell.
    pub episodes: usize,
    /// Merged without collision.
    pub success_rate: f64,
    /// Headway `<= delta` or a collision.
    pub violation_rate: f64,
    /// Wilson 95% interval of `violation_rate`, lower end.
    pub violation_lo: f64,
    /// Upper end.
    pub violation_hi: f64,
    /// Episodes with a collision.
    pub collision_rate: f64,
    /// Mean merge time over successful merges, s.
    pub mean_merge_time: Option<f64>,
    /// Mean merge time with failures at the time limit, s.
    pub mean_merge_time_all: f64,
    /// Coverage of the predictions that decided the merge (policies with a margin).
    pub decision_coverage: Option<f64>,
    /// Episodes in which every such prediction was covered (joint coverage at the decision).
    pub decision_joint_coverage: Option<f64>,
    /// Mean steps without a feasible plan per episode.
    pub mean_infeasible_steps: f64,
    /// Episodes whose margins were non-increasing in `t` throughout (Proposition 2's condition).
    pub monotone_fraction: f64,
    /// Of the merges, those behind the whole platoon.
    pub behind_platoon_rate: Option<f64>,
}

impl ScenarioRow {
    /// The headline of `row` in `scenario`, calibrated on `calibrated_on`.
    pub fn of(scenario: &str, calibrated_on: &str, row: &SummaryRow) -> Self {
        Self {
            scenario: scenario.into(),
            calibrated_on: calibrated_on.into(),
            policy: row.policy.clone(),
            eps: row.eps,
            episodes: row.episodes,
            success_rate: row.success_rate,
            violation_rate: row.violation_rate,
            violation_lo: row.violation_lo,
            violation_hi: row.violation_hi,
            collision_rate: row.collision_rate,
            mean_merge_time: row.mean_merge_time,
            mean_merge_time_all: row.mean_merge_time_all,
            decision_coverage: row.decision_coverage,
            decision_joint_coverage: row.decision_joint_coverage,
            mean_infeasible_steps: row.mean_infeasible_steps,
            monotone_fraction: row.monotone_fraction,
            behind_platoon_rate: row.behind_platoon_rate,
        }
    }
}

/// The bound comparison of every scenario as Markdown (`bounds.md`): the planner with each
/// bound kind (and the oracle for reference), with what the headline table leaves out:
/// coverage at the decision per prediction and per episode, infeasible steps, and how often
/// Proposition 2's condition held.
pub fn bounds_markdown(rows: &[ScenarioRow]) -> String {
    let planner_with_bound = |p: &str| {
        [
            "conformal",
            "gaussian",
            "one-sided",
            "joint",
            "monotone",
            "adaptive",
            "naive",
            "oracle",
        ]
        .contains(&p)
    };
    let mut s = String::from(
        "| scenario | calibrated on | policy | eps | violation (95% CI) | success | merge time s, successful | merge time s, all | coverage at decision | joint at decision | infeasible steps | monotone episodes | merges behind the platoon |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows.iter().filter(|r| planner_with_bound(&r.policy)) {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.3} [{:.3}, {:.3}] | {:.3} | {} | {:.2} | {} | {} | {:.1} | {:.3} | {} |\n",
            r.scenario,
            r.calibrated_on,
            r.policy,
            eps_text(r.eps),
            r.violation_rate,
            r.violation_lo,
            r.violation_hi,
            r.success_rate,
            cell_text(r.mean_merge_time, 2),
            r.mean_merge_time_all,
            cell_text(r.decision_coverage, 3),
            cell_text(r.decision_joint_coverage, 3),
            r.mean_infeasible_steps,
            r.monotone_fraction,
            cell_text(r.behind_platoon_rate, 3),
        ));
    }
    s
}

/// The table of every scenario as Markdown (`scenarios.md`, quoted by the README).
pub fn scenarios_markdown(rows: &[ScenarioRow]) -> String {
    let mut s = String::from(
        "| scenario | calibrated on | policy | eps | success | violation (95% CI) | collision | merge time s, successful | merge time s, all |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.3} | {:.3} [{:.3}, {:.3}] | {:.3} | {} | {:.2} |\n",
            r.scenario,
            r.calibrated_on,
            r.policy,
            eps_text(r.eps),
            r.success_rate,
            r.violation_rate,
            r.violation_lo,
            r.violation_hi,
            r.collision_rate,
            cell_text(r.mean_merge_time, 2),
            r.mean_merge_time_all,
        ));
    }
    s
}

/// The policies of the headline table, with the eps shown (`None`: a policy without one).
pub const HEADLINE_POLICIES: [(&str, Option<f64>); 4] = [
    ("naive", None),
    ("conformal", Some(0.1)),
    ("conformal-ltt", Some(0.1)),
    ("oracle", None),
];

/// `headline.md`, the README's one table: in every scenario with its own model and
/// calibration, the naive planner, the paper's planner and the space-safe planner with its
/// risk calibrated (eps 0.1), and the oracle: success, violations, collisions and the mean
/// merge time over every episode, also as a multiple of the oracle's.
pub fn headline_markdown(rows: &[ScenarioRow]) -> String {
    let mut s = String::from(
        "| scenario | policy | eps | success | violation (95% CI) | collision | merge time s, all | x oracle |\n|---|---|---|---|---|---|---|---|\n",
    );
    let own = |r: &&ScenarioRow| r.scenario == r.calibrated_on;
    let mut scenarios: Vec<&str> = Vec::new();
    for r in rows.iter().filter(own) {
        if !scenarios.contains(&r.scenario.as_str()) {
            scenarios.push(&r.scenario);
        }
    }
    for scenario in scenarios {
        let find = |policy: &str, eps: Option<f64>| {
            rows.iter()
                .filter(own)
                .find(|r| r.scenario == scenario && r.policy == policy && r.eps == eps)
        };
        let oracle = find("oracle", None).map(|r| r.mean_merge_time_all);
        for (policy, eps) in HEADLINE_POLICIES {
            let Some(r) = find(policy, eps) else { continue };
            let ratio = oracle.map_or("-".to_string(), |o| format!("{:.2}", r.mean_merge_time_all / o));
            s.push_str(&format!(
                "| {scenario} | {policy} | {} | {:.3} | {:.3} [{:.3}, {:.3}] | {:.3} | {:.2} | {ratio} |\n",
                eps_text(r.eps),
                r.success_rate,
                r.violation_rate,
                r.violation_lo,
                r.violation_hi,
                r.collision_rate,
                r.mean_merge_time_all,
            ));
        }
    }
    s
}

/// The shield study's table: each agent without and with the conformal safety shield, and how
/// often the shield acted (share of episodes with an intervention; interventions per episode).
pub fn shield_markdown(summary: &[SummaryRow], episodes: &[EpisodeRow]) -> String {
    let mut s = String::from(
        "| policy | eps | success | violation (95% CI) | collision | merge time s, successful | episodes the shield acted in | interventions per episode |\n|---|---|---|---|---|---|---|---|\n",
    );
    for r in summary {
        let cell: Vec<&EpisodeRow> = episodes
            .iter()
            .filter(|e| {
                e.policy == r.policy && (e.eps == r.eps.unwrap_or(f64::NAN) || (e.eps.is_nan() && r.eps.is_none()))
            })
            .collect();
        let n = cell.len().max(1) as f64;
        // In this table the agents with eps are the shielded ones (the shield's bound takes it).
        let (acted, per_episode) = if r.eps.is_some() {
            (
                format!(
                    "{:.3}",
                    cell.iter().filter(|e| e.shield_interventions > 0).count() as f64 / n
                ),
                format!(
                    "{:.1}",
                    cell.iter().map(|e| e.shield_interventions).sum::<usize>() as f64 / n
                ),
            )
        } else {
            ("-".to_string(), "-".to_string())
        };
        s.push_str(&format!(
            "| {} | {} | {:.3} | {:.3} [{:.3}, {:.3}] | {:.3} | {} | {acted} | {per_episode} |\n",
            r.policy,
            eps_text(r.eps),
            r.success_rate,
            r.violation_rate,
            r.violation_lo,
            r.violation_hi,
            r.collision_rate,
            cell_text(r.mean_merge_time, 2),
        ));
    }
    s
}

#[cfg(test)]
mod headline_tests {
    use super::*;

    fn row(scenario: &str, calibrated_on: &str, policy: &str, eps: Option<f64>, time: f64) -> ScenarioRow {
        ScenarioRow {
            scenario: scenario.into(),
            calibrated_on: calibrated_on.into(),
            policy: policy.into(),
            eps,
            episodes: 10,
            success_rate: 1.0,
            violation_rate: 0.0,
            violation_lo: 0.0,
            violation_hi: 0.3,
            collision_rate: 0.0,
            mean_merge_time: Some(time),
            mean_merge_time_all: time,
            decision_coverage: None,
            decision_joint_coverage: None,
            mean_infeasible_steps: 0.0,
            monotone_fraction: 1.0,
            behind_platoon_rate: None,
        }
    }

    #[test]
    fn the_headline_shows_each_own_scenario_in_the_policies_order_against_its_oracle() {
        let rows = vec![
            row("paper", "paper", "oracle", None, 8.0),
            row("paper", "paper", "conformal", Some(0.05), 99.0),
            row("paper", "paper", "conformal", Some(0.1), 16.0),
            row("paper", "paper", "naive", None, 10.0),
            row("peak", "paper", "conformal", Some(0.1), 50.0),
            row("peak", "peak", "conformal", Some(0.1), 12.0),
        ];
        let text = headline_markdown(&rows);
        let lines: Vec<&str> = text.lines().skip(2).collect();
        assert_eq!(lines.len(), 4, "{text}");
        assert!(
            lines[0].starts_with("| paper | naive | - |") && lines[0].ends_with("| 10.00 | 1.25 |"),
            "{}",
            lines[0]
        );
        assert!(lines[1].starts_with("| paper | conformal | 0.1 |") && lines[1].ends_with("| 2.00 |"));
        assert!(lines[2].starts_with("| paper | oracle |"));
        assert!(
            lines[3].starts_with("| peak | conformal | 0.1 |") && lines[3].ends_with("| - |"),
            "no oracle in peak here"
        );
    }

    /// The committed suite's rows give the committed headline (what command 1 wrote).
    #[test]
    fn the_committed_headline_is_made_from_the_committed_scenarios() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
        let Ok(headline) = std::fs::read_to_string(root.join("results/headline.md")) else {
            panic!("results/headline.md: run command 1");
        };
        let mut reader = csv::Reader::from_path(root.join("results/scenarios.csv")).unwrap();
        let rows: Vec<ScenarioRow> = reader.deserialize().collect::<Result<_, _>>().unwrap();
        assert_eq!(headline_markdown(&rows), headline);
    }
}
