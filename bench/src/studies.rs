//! Open-loop studies: coverage per bound, re-splits, test error, the NGSIM study and the Fig. 2 view.

use std::path::Path;

use confmerge_baselines::evaluation::{nonconformity_scores, split_study};
use confmerge_baselines::{coverage, BoundKind, BoundTable, CalibrationTable, UncertaintyBound};
use confmerge_predict::{masked_mse, train, ConstantVelocityPredictor, Dataset, LstmPredictor, Predictor, TrainConfig};

use crate::error::HarnessError;
use crate::output::{create_dir, write_csv, write_file};
use crate::tables::{coverage_bins, CoverageRow, CoverageStepRow, ResampledRow, RESPLITS};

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
            // The joint bound is left out: it needs every HDV of the calibration episodes.
            for kind in [
                BoundKind::Conformal { eps },
                BoundKind::Gaussian { eps },
                BoundKind::OneSided { eps },
                BoundKind::Monotone { eps },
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
    crate::plots::coverage_vs_time(
        "NGSIM US-101",
        &steps,
        eps[0],
        data.dt,
        &out.join("ngsim_coverage_vs_t.png"),
    )?;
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

/// The Fig. 2 view for the longest test trajectory, candidates 1 and 6.
pub(crate) fn band_figure(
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
