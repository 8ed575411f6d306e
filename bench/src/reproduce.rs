//! The whole reproduction: simulate, train, calibrate, measure open-loop coverage, run the
//! closed-loop sweep and write every table to the output folder.

use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use confmerge_baselines::evaluation::{nonconformity_scores, split_study};
use confmerge_baselines::*;
use confmerge_env::ScenarioConfig;
use confmerge_predict::*;

use crate::harness::*;

/// Sizes of a reproduction.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReproduceConfig {
    pub out: PathBuf,
    pub splits: SplitSizes,
    pub train: TrainConfig,
    pub policies: Vec<String>,
    pub eps: Vec<f64>,
    pub seeds: usize,
    /// The NGSIM file for the real-data study (skipped when absent).
    pub ngsim: Option<PathBuf>,
    /// Pool late calibration cells until they hold this many scores (0: no pooling, the paper's
    /// per-step table); see [`CalibrationTable::pool_min`].
    pub pool_min: usize,
}

impl ReproduceConfig {
    /// The paper's sizes: 3000 / 500 / 100 trajectories; 1000 seeds per sweep cell.
    pub fn full(out: PathBuf) -> Self {
        Self {
            out,
            splits: SplitSizes::default(),
            train: TrainConfig::default(),
            policies: policy_names().iter().map(|s| s.to_string()).collect(),
            eps: vec![0.1, 0.05, 0.01],
            seeds: 1000,
            ngsim: Some(PathBuf::from(DEFAULT_NGSIM)),
            pool_min: 0,
        }
    }

    /// A small version for tests and CI.
    pub fn quick(out: PathBuf) -> Self {
        Self {
            splits: SplitSizes {
                train: 400,
                calibration: 200,
                test: 50,
                seed: 0,
            },
            train: TrainConfig {
                max_epochs: 8,
                ..TrainConfig::default()
            },
            seeds: 40,
            ..Self::full(out)
        }
    }
}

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

/// Open-loop coverage of every (predictor, bound, eps) on `test`, calibrated on `calibration`.
pub fn open_loop_study(
    data_label: &str,
    predictors: &[&dyn Predictor],
    calibration: &Dataset,
    test: &Dataset,
    eps_list: &[f64],
    pool_min: usize,
) -> Result<(Vec<CoverageRow>, Vec<CoverageStepRow>), HarnessError> {
    let mut rows = Vec::new();
    let mut steps = Vec::new();
    for predictor in predictors {
        let table =
            CalibrationTable::from_predictions_pooled(calibration, &predictor.predict_dataset(calibration)?, pool_min)?;
        let test_pred = predictor.predict_dataset(test)?;
        for &eps in eps_list {
            for kind in [
                BoundKind::Conformal { eps },
                BoundKind::Gaussian { eps },
                BoundKind::None,
            ] {
                if matches!(kind, BoundKind::None) && eps != eps_list[0] {
                    continue;
                }
                let bound = BoundTable::new(kind, &table)?;
                let cov = coverage(test, &test_pred, &bound);
                let e = kind.eps().unwrap_or(f64::NAN);
                rows.push(CoverageRow {
                    data: data_label.into(),
                    predictor: predictor.name().into(),
                    bound: kind.label(),
                    eps: e,
                    nominal: 1.0 - e,
                    coverage: cov.rate(),
                    cells: cov.total,
                    mean_width: cov.mean_width,
                    infinite_cells: cov.infinite_cells,
                });
                for (t, &(c, n)) in cov.per_step.iter().enumerate() {
                    if n > 0 {
                        steps.push(CoverageStepRow {
                            data: data_label.into(),
                            predictor: predictor.name().into(),
                            bound: kind.label(),
                            eps: e,
                            step: t,
                            covered: c,
                            cells: n,
                        });
                    }
                }
            }
        }
    }
    Ok((rows, steps))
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

/// Number of random re-splits in [`resampled_coverage`].
pub const RESPLITS: usize = 200;

/// The conformal coverage of the split sizes used, over [`RESPLITS`] random re-splits of the
/// calibration and test trajectories pooled: the spread that one split's number comes from.
pub fn resampled_coverage(
    data_label: &str,
    predictors: &[&dyn Predictor],
    calibration: &Dataset,
    test: &Dataset,
    eps_list: &[f64],
) -> Result<Vec<ResampledRow>, HarnessError> {
    let mut pool = calibration.clone();
    pool.trajectories.extend(test.trajectories.iter().cloned());
    let mut rows = Vec::new();
    for p in predictors {
        let scores = nonconformity_scores(&pool, &p.predict_dataset(&pool)?);
        for &eps in eps_list {
            let study = split_study(&scores, calibration.len(), test.len(), RESPLITS, eps, 23)?;
            rows.push(ResampledRow {
                data: data_label.into(),
                predictor: p.name().into(),
                eps,
                nominal: 1.0 - eps,
                calibration: calibration.len(),
                test: test.len(),
                splits: RESPLITS,
                mean_coverage: study.mean(),
                q05: study.quantile(0.05),
                q95: study.quantile(0.95),
            });
        }
    }
    Ok(rows)
}

/// Masked test MSE of each predictor (s²), written to `path` as JSON.
pub fn test_mse(
    test: &Dataset,
    predictors: &[&dyn Predictor],
    path: &Path,
) -> Result<Vec<(String, f64)>, HarnessError> {
    let mut mse = Vec::new();
    for p in predictors {
        mse.push((p.name().to_string(), masked_mse(test, &p.predict_dataset(test)?)));
    }
    let json: Vec<_> = mse
        .iter()
        .map(|(p, m)| serde_json::json!({"predictor": p, "test_mse_s2": m}))
        .collect();
    write_file(
        path,
        serde_json::to_string_pretty(&json).expect("serialises").as_bytes(),
    )?;
    Ok(mse)
}

/// Wall time of each stage, s (reported, not part of the deterministic output).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StageTimes {
    pub stage: String,
    pub seconds: f64,
}

/// The file a finished sweep cell is cached in: under the toolbox's fingerprint (model,
/// calibration, scenario, code), named by the policy, eps, first seed and seed count, so a
/// cell is reused only for exactly the episodes it holds.
pub fn cell_path(out: &Path, fingerprint: &str, cell: &Cell, seeds: &[u64]) -> PathBuf {
    out.join("cells").join(fingerprint).join(format!(
        "{}_eps{}_s{}_n{}.csv",
        cell.policy,
        cell.eps,
        seeds.first().copied().unwrap_or(0),
        seeds.len()
    ))
}

/// Runs the closed-loop sweep, resuming from finished cells cached by [`cell_path`].
pub fn sweep(
    tools: &Toolbox,
    policies: &[String],
    eps: &[f64],
    seeds: usize,
    out: &Path,
) -> Result<(Vec<EpisodeRow>, Vec<TimingRow>), HarnessError> {
    for p in policies {
        policy_spec(p)?;
    }
    for &e in eps {
        check_eps(e)?;
    }
    let fingerprint = tools.fingerprint();
    create_dir(&out.join("cells").join(&fingerprint))?;
    let seed_list: Vec<u64> = (0..seeds as u64).map(|s| SWEEP_SEED_BASE + s).collect();
    let mut episodes = Vec::new();
    let mut timings = Vec::new();
    let all = cells(policies, eps);
    let bar = indicatif::ProgressBar::new((all.len() * seeds) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("sweep {bar:30} {pos}/{len} episodes {msg} [{elapsed}]")
            .expect("valid template"),
    );
    for cell in all {
        bar.set_message(format!("{} eps {}", cell.policy, cell.eps));
        let path = cell_path(out, &fingerprint, &cell, &seed_list);
        if let Some(rows) = read_cell(&path) {
            episodes.extend(rows);
            bar.inc(seeds as u64);
            continue;
        }
        let results = run_cell(tools, &cell, &seed_list)?;
        let (rows, times): (Vec<_>, Vec<_>) = results.into_iter().unzip();
        write_csv(&path, &rows)?;
        episodes.extend(rows);
        timings.extend(times);
        bar.inc(seeds as u64);
    }
    bar.finish_and_clear();
    Ok((episodes, timings))
}

fn read_cell(path: &Path) -> Option<Vec<EpisodeRow>> {
    let mut r = csv::Reader::from_path(path).ok()?;
    r.deserialize().collect::<Result<Vec<EpisodeRow>, _>>().ok()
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

/// Summary rows per (policy, eps) in sweep order.
pub fn summary_rows(episodes: &[EpisodeRow], ctx: &SummaryContext) -> Vec<SummaryRow> {
    cell_groups(episodes).iter().map(|rows| summarise(rows, ctx)).collect()
}

/// Policies every cell is compared with on the same seeds, where the sweep ran them.
pub const PAIRED_REFERENCES: [&str; 2] = ["naive", "oracle"];

/// Every cell against each reference in [`PAIRED_REFERENCES`] (but itself).
pub fn paired_rows(episodes: &[EpisodeRow]) -> Vec<PairedRow> {
    let groups = cell_groups(episodes);
    let mut out = Vec::new();
    for reference in PAIRED_REFERENCES {
        let Some(base) = groups.iter().find(|g| g[0].policy == reference) else {
            continue;
        };
        for g in groups.iter().filter(|g| g[0].policy != reference) {
            out.push(paired(g, base));
        }
    }
    out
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

/// Where the NGSIM US-101 sample lives relative to the repository (the shared data folder).
pub const DEFAULT_NGSIM: &str = "../shared/data/ngsim-us101/ngsim-us101-sample.csv";

/// The real-data coverage study: train the paper's network on a seeded split of the NGSIM
/// vehicles, calibrate on another, and measure open-loop coverage on the rest (or on the
/// vehicles of `test_path`). Writes `ngsim_*.csv` and `ngsim_coverage_vs_t.png` into `out`.
pub fn ngsim_study(
    path: &Path,
    test_path: Option<&Path>,
    out: &Path,
    seed: u64,
    train_cfg: &TrainConfig,
    eps: &[f64],
) -> Result<(Vec<CoverageRow>, Vec<ResampledRow>), HarnessError> {
    create_dir(out)?;
    let data = confmerge_predict::ngsim::load_ngsim(path)?;
    let mut order: Vec<usize> = (0..data.len()).collect();
    confmerge_predict::train::shuffle(&mut order, &mut confmerge_env::EpisodeRng::new(seed, 5));
    let n = order.len();
    let (train_set, calibration, test) = match test_path {
        Some(tp) => {
            let cut = n * 3 / 5;
            (
                data.subset(&order[..cut]),
                data.subset(&order[cut..]),
                confmerge_predict::ngsim::load_ngsim(tp)?,
            )
        }
        None => {
            let (a, b) = (n / 2, n / 2 + n / 3);
            (
                data.subset(&order[..a]),
                data.subset(&order[a..b]),
                data.subset(&order[b..]),
            )
        }
    };
    eprintln!(
        "ngsim: {} train / {} calibration / {} test vehicles",
        train_set.len(),
        calibration.len(),
        test.len()
    );
    let (model, _) = train(&train_set, train_cfg)?;
    model.save(&out.join("ngsim_model.json"))?;
    let cv = ConstantVelocityPredictor::new(data.candidates.clone());
    let (rows, steps) = open_loop_study("ngsim", &[&model, &cv], &calibration, &test, eps, 0)?;
    write_csv(&out.join("ngsim_coverage.csv"), &rows)?;
    write_csv(&out.join("ngsim_coverage_per_step.csv"), &steps)?;
    write_csv(
        &out.join("ngsim_coverage_by_time.csv"),
        &coverage_bins(&steps, data.dt, 10.0),
    )?;
    crate::plots::coverage_vs_time(&steps, eps[0], data.dt, &out.join("ngsim_coverage_vs_t.png"))?;
    let mse = test_mse(&test, &[&model, &cv], &out.join("ngsim_test_mse.json"))?;
    let mut resampled = Vec::new();
    if test_path.is_none() {
        resampled = resampled_coverage("ngsim", &[&model, &cv], &calibration, &test, eps)?;
        write_csv(&out.join("ngsim_coverage_resampled.csv"), &resampled)?;
    }
    for r in rows.iter().filter(|r| r.eps == eps[0]) {
        eprintln!(
            "ngsim coverage {} {} eps {}: {:.4} (nominal {:.2}), mean width {:.2} s",
            r.predictor, r.bound, r.eps, r.coverage, r.nominal, r.mean_width
        );
    }
    for (p, m) in mse {
        eprintln!("ngsim test MSE {p}: {m:.3} s^2");
    }
    Ok((rows, resampled))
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

/// The sweep's seeds are `SWEEP_SEED_BASE + i`, far from the data-collection episodes' seeds.
pub const SWEEP_SEED_BASE: u64 = 10_000_000;
/// Seed of the episode drawn in `trajectories.png` (the first seed of the sweep).
pub const FIGURE_SEED: u64 = SWEEP_SEED_BASE;

/// The Fig. 2 view for the longest test trajectory, candidates 1 and 6.
fn band_figure(
    model: &LstmPredictor,
    calibration: &Dataset,
    test: &Dataset,
    eps: f64,
    dt: f64,
    path: &Path,
) -> Result<(), HarnessError> {
    let table = CalibrationTable::from_predictions(calibration, &model.predict_dataset(calibration)?)?;
    let bound = BoundTable::new(BoundKind::Conformal { eps }, &table)?;
    let Some(traj) = test.trajectories.iter().max_by_key(|t| t.steps()) else {
        return Ok(());
    };
    let pred = model.predict(traj);
    let l_count = test.num_candidates();
    let series: Vec<crate::plots::BandSeries> = [0usize, 5.min(l_count - 1)]
        .iter()
        .map(|&l| {
            let mut points = Vec::new();
            let mut true_arrival = f64::NAN;
            for k in 0..traj.steps() {
                let y = traj.targets[k * l_count + l];
                if !y.is_nan() {
                    let now = k as f64 * dt;
                    true_arrival = now + y as f64;
                    points.push((now, now + pred[k * l_count + l] as f64, bound.margin(k, l)));
                }
            }
            crate::plots::BandSeries {
                candidate: l,
                points,
                true_arrival,
            }
        })
        .collect();
    crate::plots::prediction_band(&series, eps, path)
}

/// `RUN.md`: the command, the git revision and the machine of a run (metadata; not compared
/// between runs).
fn run_info(out: &Path) -> String {
    let command: Vec<String> = std::env::args().collect();
    let git = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map_or("unknown".to_string(), |o| {
            String::from_utf8_lossy(&o.stdout).trim().to_string()
        });
    let dirty = std::process::Command::new("git")
        .args(["status", "--porcelain", "--untracked-files=no", "--", "."])
        .arg(format!(":(exclude){}", out.display()))
        .output()
        .ok()
        .is_some_and(|o| !o.stdout.is_empty());
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let threads = rayon::current_num_threads();
    format!(
        "# How these results were made\n\n- command: `{}`\n- git revision: `{git}`{}\n- machine: {cpu}, {cores} cores, {threads} rayon threads, {} {}\n\nEvery CSV here is deterministic for this revision (timing_*.csv and train_report.json's epoch time aside).\n",
        command.join(" "),
        if dirty { " (with uncommitted changes)" } else { "" },
        std::env::consts::OS,
        std::env::consts::ARCH
    )
}

/// What a reproduction returns besides its files.
#[derive(Clone, Debug, PartialEq)]
pub struct ReproduceOutput {
    pub summary: Vec<SummaryRow>,
    /// `summary.md`'s text.
    pub markdown: String,
    pub times: Vec<StageTimes>,
}

/// The whole reproduction.
pub fn reproduce(cfg: &ReproduceConfig, scenario: &ScenarioConfig) -> Result<ReproduceOutput, HarnessError> {
    let out = &cfg.out;
    create_dir(out)?;
    let mut times = Vec::new();
    let mut stage = |name: &str, start: Instant| {
        let seconds = start.elapsed().as_secs_f64();
        eprintln!("[{name}] {seconds:.2} s");
        times.push(StageTimes {
            stage: name.into(),
            seconds,
        });
    };
    let t = Instant::now();
    let splits = collect_splits(scenario, &cfg.splits)?;
    stage("simulate", t);

    let t = Instant::now();
    let (model, report) = train(&splits.train, &cfg.train)?;
    model.save(&out.join("model.json"))?;
    write_file(
        &out.join("train_report.json"),
        serde_json::to_string_pretty(&report).expect("serialises").as_bytes(),
    )?;
    stage("train", t);

    let t = Instant::now();
    let calibration = CalibrationTable::from_predictions_pooled(
        &splits.calibration,
        &model.predict_dataset(&splits.calibration)?,
        cfg.pool_min,
    )?;
    write_file(
        &out.join("calibration.json"),
        serde_json::to_string(&calibration).expect("serialises").as_bytes(),
    )?;
    crate::plots::calibration_counts(
        &calibration.counts,
        calibration.steps,
        calibration.num_candidates,
        scenario.dt,
        &out.join("calibration_counts.png"),
    )?;
    let cv = ConstantVelocityPredictor::new(splits.test.candidates.clone());
    let (cov_rows, step_rows) = open_loop_study(
        "simulated",
        &[&model, &cv],
        &splits.calibration,
        &splits.test,
        &cfg.eps,
        cfg.pool_min,
    )?;
    write_csv(&out.join("coverage.csv"), &cov_rows)?;
    write_csv(&out.join("coverage_per_step.csv"), &step_rows)?;
    write_csv(
        &out.join("coverage_by_time.csv"),
        &coverage_bins(&step_rows, scenario.dt, 5.0),
    )?;
    crate::plots::coverage_vs_time(&step_rows, cfg.eps[0], scenario.dt, &out.join("coverage_vs_t.png"))?;
    band_figure(
        &model,
        &splits.calibration,
        &splits.test,
        cfg.eps[0],
        scenario.dt,
        &out.join("prediction_band.png"),
    )?;
    let mse = test_mse(&splits.test, &[&model, &cv], &out.join("test_mse.json"))?;
    let resampled = resampled_coverage("simulated", &[&model, &cv], &splits.calibration, &splits.test, &cfg.eps)?;
    write_csv(&out.join("coverage_resampled.csv"), &resampled)?;
    let mut open_loop_rows = cov_rows.clone();
    let mut open_loop_resampled = resampled.clone();
    stage("calibrate+coverage", t);

    let t = Instant::now();
    let tools = Toolbox {
        config: scenario.clone(),
        model: Arc::new(model),
        calibration: Arc::new(calibration),
    };
    let (episodes, timings) = sweep(&tools, &cfg.policies, &cfg.eps, cfg.seeds, out)?;
    let (summary, markdown) = write_sweep_tables(out, &episodes, &timings, &SummaryContext::from_config(scenario))?;
    let missed: usize = summary.iter().map(|r| r.missed_candidates).sum();
    eprintln!(
        "sweep: {missed} planned candidates missed in {} episodes",
        episodes.len()
    );
    let sweep_seconds = t.elapsed().as_secs_f64();
    stage("sweep", t);
    eprintln!(
        "sweep: {} episodes, {:.0} episodes/s",
        episodes.len(),
        episodes.len() as f64 / sweep_seconds.max(1e-9)
    );
    let t = Instant::now();
    crate::plots::violation_vs_merge_time(&summary, &out.join("violation_vs_merge_time.png"))?;
    let headways: Vec<(String, Vec<f64>)> = cell_groups(&episodes)
        .iter()
        .map(|g| {
            let label = match g[0].eps {
                e if e.is_nan() => g[0].policy.clone(),
                e => format!("{} eps {e}", g[0].policy),
            };
            (label, g.iter().filter_map(realised_headway).collect())
        })
        .collect();
    crate::plots::headway_histograms(&headways, scenario.delta, &out.join("headway_histogram.png"))?;
    let mut recordings = Vec::new();
    for name in &cfg.policies {
        let mut policy = tools.policy(name, cfg.eps[0])?;
        let mut rec = confmerge_env::Recording::new(FIGURE_SEED);
        run_episode(scenario, policy.as_mut(), cfg.eps[0], FIGURE_SEED, Some(&mut rec))?;
        recordings.push((name.clone(), rec));
    }
    crate::plots::trajectories(&recordings, &out.join("trajectories.png"))?;
    stage("figures", t);
    if let Some(path) = &cfg.ngsim {
        let t = Instant::now();
        if path.exists() {
            let (rows, resampled) = ngsim_study(path, None, out, cfg.splits.seed, &cfg.train, &cfg.eps)?;
            open_loop_rows.extend(rows);
            open_loop_resampled.extend(resampled);
            stage("ngsim", t);
        } else {
            eprintln!(
                "ngsim: {} not found; the real-data study is skipped (confmerge coverage --ngsim PATH runs it)",
                path.display()
            );
        }
    }
    write_file(
        &out.join("open_loop.md"),
        open_loop_markdown(&open_loop_rows, &open_loop_resampled, cfg.eps[0]).as_bytes(),
    )?;
    write_csv(&out.join("timing_stages.csv"), &times)?;
    write_file(&out.join("RUN.md"), run_info(out).as_bytes())?;
    for (p, m) in mse {
        eprintln!("test MSE {p}: {m:.4} s^2");
    }
    for r in &resampled {
        eprintln!(
            "conformal coverage over {} re-splits ({} / {}), {} eps {}: mean {:.4}, 90% of splits in [{:.4}, {:.4}]",
            r.splits, r.calibration, r.test, r.predictor, r.eps, r.mean_coverage, r.q05, r.q95
        );
    }
    for r in cov_rows.iter().filter(|r| r.eps == 0.1 || r.bound == "none") {
        eprintln!(
            "open-loop coverage {} {} eps {}: {:.4} (nominal {:.2}), mean width {:.3} s",
            r.predictor, r.bound, r.eps, r.coverage, r.nominal, r.mean_width
        );
    }
    Ok(ReproduceOutput {
        summary,
        markdown,
        times,
    })
}
