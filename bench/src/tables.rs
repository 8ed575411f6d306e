//! Rows of the open-loop tables and the Markdown the README quotes.

use serde::Serialize;
use std::path::Path;

use crate::episode::{EpisodeRow, TimingRow};
use crate::error::HarnessError;
use crate::output::{write_csv, write_file};
use crate::summary::{paired_rows, summary_rows, PairedRow, SummaryContext, SummaryRow};

/// Number of random re-splits of the open-loop study (`resampled_coverage`).
pub const RESPLITS: usize = 200;

/// One row of the open-loop coverage table.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CoverageRow {
    pub data: String,
    pub predictor: String,
    pub bound: String,
    pub eps: f64,
    pub nominal: f64,
    pub coverage: f64,
    pub cells: usize,
    pub mean_width: f64,
    pub infinite_cells: usize,
}

/// One row of the per-time-index coverage table.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CoverageStepRow {
    pub data: String,
    pub predictor: String,
    pub bound: String,
    pub eps: f64,
    pub step: usize,
    pub covered: usize,
    pub cells: usize,
}

/// Coverage aggregated over 5-second bins of the time index (where a bound falls below nominal).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CoverageBinRow {
    pub data: String,
    pub predictor: String,
    pub bound: String,
    pub eps: f64,
    pub from_s: f64,
    pub to_s: f64,
    pub coverage: f64,
    pub cells: usize,
    pub below_nominal: bool,
}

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
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ResampledRow {
    pub data: String,
    pub predictor: String,
    pub eps: f64,
    pub nominal: f64,
    pub calibration: usize,
    pub test: usize,
    pub splits: usize,
    pub mean_coverage: f64,
    pub q05: f64,
    pub q95: f64,
}

/// Wall time of each stage, s (reported, not part of the deterministic output).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StageTimes {
    pub stage: String,
    pub seconds: f64,
}

/// A number for a reader: `-` where there is none, `inf` for an unbounded one.
fn cell_text(x: Option<f64>, decimals: usize) -> String {
    match x {
        None => "-".into(),
        Some(v) if v.is_nan() => "-".into(),
        Some(v) if v.is_infinite() => if v > 0.0 { "inf" } else { "-inf" }.into(),
        Some(v) => format!("{v:.decimals$}"),
    }
}

fn eps_text(eps: Option<f64>) -> String {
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

/// Writes a sweep's tables into `out`: `episodes.csv`, `summary.csv`, `paired.csv`,
/// `summary.md` and `timing_episodes.csv`. Returns the summary rows and their Markdown.
pub fn write_sweep_tables(
    out: &Path,
    episodes: &[EpisodeRow],
    timings: &[TimingRow],
    ctx: &SummaryContext,
) -> Result<(Vec<SummaryRow>, String), HarnessError> {
    let summary = summary_rows(episodes, ctx);
    let paired = paired_rows(episodes);
    let markdown = summary_markdown(&summary, &paired);
    write_csv(&out.join("episodes.csv"), episodes)?;
    write_csv(&out.join("summary.csv"), &summary)?;
    write_csv(&out.join("paired.csv"), &paired)?;
    write_file(&out.join("summary.md"), markdown.as_bytes())?;
    write_csv(&out.join("timing_episodes.csv"), timings)?;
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
