//! Open-loop studies: coverage per bound, re-splits, test error, the NGSIM study and the Fig. 2 view.

use std::path::Path;

use confmerge_baselines::evaluation::{
    joint_coverage, nonconformity_scores, split_studies, stream_coverage, Stream, STREAM_BLOCK,
};
use confmerge_baselines::{
    coverage, AdaptiveConformal, BoundKind, BoundTable, CalibrationTable, UncertaintyBound, ADAPTIVE_GAMMA,
};
use confmerge_predict::{masked_mse, train, ConstantVelocityPredictor, Dataset, LstmPredictor, Predictor, TrainConfig};

use crate::error::HarnessError;
use crate::output::{create_dir, write_csv, write_file};
use crate::tables::{
    coverage_bins, online_markdown, open_loop_markdown, CoverageRow, CoverageStepRow, JointRow, OnlineCurveRow,
    OnlineRow, ResampledRow, RESPLITS,
};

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
    let mut rows = Vec::new();
    for p in predictors {
        // The pool's scores, calibration then test, without a copy of the pool: each
        // trajectory is predicted on its own (the SIMD lanes never mix).
        let mut scores = nonconformity_scores(calibration, &p.predict_dataset(calibration)?);
        scores.extend(nonconformity_scores(test, &p.predict_dataset(test)?));
        let studies = split_studies(&scores, calibration.len(), test.len(), RESPLITS, eps_list, 23)?;
        for (&eps, study) in eps_list.iter().zip(studies) {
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
    let study = RecordingStudy {
        label: "ngsim",
        title: "NGSIM US-101",
        seed,
        by_episode: false,
        toolbox_files: false,
        open_loop_table: false,
        deployed: &[],
    };
    let inputs: Vec<&Path> = std::iter::once(path).chain(test_path).collect();
    study.check_files(&inputs, out)?;
    let data = confmerge_predict::ngsim::load_ngsim(path)?;
    let test = test_path.map(confmerge_predict::ngsim::load_ngsim).transpose()?;
    recording_study(&study, data, test, out, train_cfg, eps)
}

/// What [`recording_study`] is asked to do beside its own split.
#[derive(Clone, Copy, Debug)]
pub struct RecordingStudy<'a> {
    /// Prefix of the files written (`<label>_coverage.csv`, ...) and the `data` column.
    pub label: &'a str,
    /// The recording's name in figure titles.
    pub title: &'a str,
    /// Seed of the train / calibration / test split.
    pub seed: u64,
    /// Split by episode (the trajectories' `source`): train on every HDV of half the episodes,
    /// calibrate on one HDV (drawn by the seed) of each of a third, test on every HDV of the
    /// rest, so that calibration scores are independent draws, as in the simulator's splits.
    /// Otherwise trajectories are split one by one (real recordings have no episodes).
    pub by_episode: bool,
    /// Also write `model.json` and `calibration.bin`, which policies are built from
    /// ([`crate::Toolbox::load`]) for closed-loop runs on the recording's simulator.
    pub toolbox_files: bool,
    /// Also write `<label>_open_loop.md`: the open-loop table at the first `eps`
    /// ([`open_loop_markdown`]), deployed models and the split study included.
    pub open_loop_table: bool,
    /// Models made elsewhere, each with its calibration, whose coverage on this recording's
    /// test split is measured too (a shift across simulators): `(name, toolbox)`.
    pub deployed: &'a [(&'a str, &'a crate::Toolbox)],
}

/// The files [`recording_study`] writes with each label (`<label>_<name>`).
const RECORDING_FILES: &[&str] = &[
    "model.json",
    "online.csv",
    "coverage.csv",
    "coverage_per_step.csv",
    "coverage_by_time.csv",
    "coverage_vs_t.png",
    "test_mse.json",
    "coverage_resampled.csv",
    "open_loop.md",
];

impl RecordingStudy<'_> {
    /// Every file the study may write into `out` (to check that none replaces an input).
    pub fn outputs(&self, out: &Path) -> Vec<std::path::PathBuf> {
        let mut files: Vec<_> = RECORDING_FILES
            .iter()
            .map(|name| out.join(format!("{}_{name}", self.label)))
            .collect();
        if self.toolbox_files {
            files.extend(["model.json", "calibration.bin"].map(|name| out.join(name)));
        }
        files
    }

    /// Checks the study's label and that no file it writes into `out` replaces `inputs` (the
    /// data set and test files) and that the test file is not the training file (test
    /// vehicles are never seen in training).
    pub fn check_files(&self, inputs: &[&Path], out: &Path) -> Result<(), HarnessError> {
        crate::output::check_name("--label", self.label)?;
        crate::output::check_outputs_spare_inputs(inputs, &self.outputs(out))?;
        let Some((training, tests)) = inputs.split_first() else {
            return Ok(());
        };
        for test in tests {
            crate::output::check_outputs_spare_inputs(&[training], &[test.to_path_buf()]).map_err(|_| {
                HarnessError::Study(format!(
                    "--test {} is the training file: test vehicles must not be seen in training",
                    test.display()
                ))
            })?;
        }
        Ok(())
    }
}

/// Open-loop coverage on a recorded data set (NGSIM, another simulator's episodes): train the
/// paper's network on a seeded split of its trajectories, calibrate on another, and measure
/// coverage on the rest (or on `test`), with the split study when the test set is a split.
/// Writes `<label>_*.csv` and `<label>_coverage_vs_t.png` into `out`.
pub fn recording_study(
    study: &RecordingStudy<'_>,
    data: Dataset,
    test: Option<Dataset>,
    out: &Path,
    train_cfg: &TrainConfig,
    eps: &[f64],
) -> Result<(Vec<CoverageRow>, Vec<ResampledRow>), HarnessError> {
    let label = study.label;
    crate::output::check_name("--label", label)?;
    create_dir(out)?;
    let split_test = test.is_none();
    let (train_set, calibration, test) = if study.by_episode {
        split_by_episode(&data, test, study.seed)
    } else {
        let mut order: Vec<usize> = (0..data.len()).collect();
        confmerge_predict::train::shuffle(&mut order, &mut confmerge_env::EpisodeRng::new(study.seed, 5));
        let n = order.len();
        match test {
            Some(test) => {
                let cut = n * 3 / 5;
                (data.subset(&order[..cut]), data.subset(&order[cut..]), test)
            }
            None => {
                let (a, b) = (n / 2, n / 2 + n / 3);
                (
                    data.subset(&order[..a]),
                    data.subset(&order[a..b]),
                    data.subset(&order[b..]),
                )
            }
        }
    };
    if train_set.is_empty() || calibration.is_empty() || test.is_empty() {
        return Err(HarnessError::Study(format!(
            "{label}: too little data for a train / calibration / test split ({} trajectories)",
            data.len()
        )));
    }
    eprintln!(
        "{label}: {} train / {} calibration / {} test vehicles",
        train_set.len(),
        calibration.len(),
        test.len()
    );
    let (model, _) = train(&train_set, train_cfg)?;
    model.save(&out.join(format!("{label}_model.json")))?;
    if study.toolbox_files {
        model.save(&out.join("model.json"))?;
        let mut table = CalibrationTable::from_predictions(&calibration, &model.predict_dataset(&calibration)?)?;
        table.model = Some(model.fingerprint());
        write_file(&out.join("calibration.bin"), &table.to_compact())?;
    }
    let cv = ConstantVelocityPredictor::new(data.candidates.clone());
    let (mut rows, steps) = open_loop_study(label, &[&model, &cv], &calibration, &test, eps, 0)?;
    let mut online = Vec::new();
    for (name, tools) in study.deployed {
        let data_label = format!("{label}, {name} model");
        rows.extend(deployed_coverage(&data_label, tools, &test, eps)?);
        // The fixed bound against the online one over the test split as a stream: how much of
        // the shift the online level takes back without recalibration.
        let mut stream = OnlineStudy::new(&data_label, &tools.calibration, &eps[..1])?;
        stream.feed(&test, &tools.model.predict_dataset(&test)?);
        online.extend(stream.finish().0);
    }
    if !online.is_empty() {
        write_csv(&out.join(format!("{label}_online.csv")), &online)?;
    }
    write_csv(&out.join(format!("{label}_coverage.csv")), &rows)?;
    write_csv(&out.join(format!("{label}_coverage_per_step.csv")), &steps)?;
    write_csv(
        &out.join(format!("{label}_coverage_by_time.csv")),
        &coverage_bins(&steps, data.dt, 10.0),
    )?;
    crate::plots::coverage_vs_time(
        study.title,
        &steps,
        eps[0],
        data.dt,
        &out.join(format!("{label}_coverage_vs_t.png")),
    )?;
    let mse = test_mse(&test, &[&model, &cv], &out.join(format!("{label}_test_mse.json")))?;
    let mut resampled = Vec::new();
    if split_test {
        resampled = resampled_coverage(label, &[&model, &cv], &calibration, &test, eps)?;
        write_csv(&out.join(format!("{label}_coverage_resampled.csv")), &resampled)?;
    }
    if study.open_loop_table {
        let mut text = open_loop_markdown(&rows, &resampled, eps[0]);
        if !online.is_empty() {
            text.push_str(&format!(
                "\nThe deployed model's test split as a stream, fixed against online bound:\n\n{}",
                online_markdown(&online)
            ));
        }
        write_file(&out.join(format!("{label}_open_loop.md")), text.as_bytes())?;
    }
    for r in rows.iter().filter(|r| r.eps == eps[0]) {
        eprintln!(
            "{} coverage {} {} eps {}: {:.4} (nominal {:.2}), mean width {:.2} s",
            r.data, r.predictor, r.bound, r.eps, r.coverage, r.nominal, r.mean_width
        );
    }
    for (p, m) in mse {
        eprintln!("{label} test MSE {p}: {m:.3} s^2");
    }
    Ok((rows, resampled))
}

/// The episode split of [`RecordingStudy::by_episode`] (with `test` given, its episodes
/// split three to two between training and calibration).
fn split_by_episode(data: &Dataset, test: Option<Dataset>, seed: u64) -> (Dataset, Dataset, Dataset) {
    let mut episodes: Vec<u64> = data.trajectories.iter().map(|t| t.source).collect();
    episodes.sort_unstable();
    episodes.dedup();
    let mut rng = confmerge_env::EpisodeRng::new(seed, 5);
    confmerge_predict::train::shuffle(&mut episodes, &mut rng);
    let n = episodes.len();
    let (a, b) = match test {
        Some(_) => (n * 3 / 5, n),
        None => (n / 2, n / 2 + n / 3),
    };
    let of = |range: &[u64]| -> Vec<Vec<usize>> {
        range
            .iter()
            .map(|e| (0..data.len()).filter(|&i| data.trajectories[i].source == *e).collect())
            .collect()
    };
    let train: Vec<usize> = of(&episodes[..a]).concat();
    let calibration: Vec<usize> = of(&episodes[a..b])
        .into_iter()
        .map(|hdvs| hdvs[rng.int_inclusive(0, hdvs.len() - 1)])
        .collect();
    let test = test.unwrap_or_else(|| data.subset(&of(&episodes[b..]).concat()));
    (data.subset(&train), data.subset(&calibration), test)
}

/// Open-loop coverage on `test` of a model made elsewhere with its own calibration (a shift
/// study: nothing is recalibrated), for the conformal and Gaussian bounds at every `eps`.
pub fn deployed_coverage(
    data_label: &str,
    tools: &crate::Toolbox,
    test: &Dataset,
    eps_list: &[f64],
) -> Result<Vec<CoverageRow>, HarnessError> {
    let cfg = &tools.config;
    let candidates: Vec<f64> = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
    if test.candidates != candidates || test.dt != cfg.dt || test.num_candidates() != tools.model.num_candidates() {
        return Err(HarnessError::Study(format!(
            "the deployed model predicts at {candidates:?} m every {} s, the data are at {:?} m every {} s",
            cfg.dt, test.candidates, test.dt
        )));
    }
    let pred = tools.model.predict_dataset(test)?;
    let mut rows = Vec::new();
    for &eps in eps_list {
        for kind in [BoundKind::Conformal { eps }, BoundKind::Gaussian { eps }] {
            let bound = BoundTable::new(kind, &tools.calibration)?;
            let cov = coverage(test, &pred, &bound);
            rows.push(CoverageRow {
                data: data_label.into(),
                predictor: tools.model.name().into(),
                bound: kind.label(),
                eps,
                nominal: 1.0 - eps,
                coverage: cov.rate(),
                cells: cov.total,
                mean_width: cov.mean_width,
                infinite_cells: cov.infinite_cells,
            });
        }
    }
    Ok(rows)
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

/// The fixed conformal bound and the online one ([`AdaptiveConformal`]) run side by side over
/// one test stream, fed in batches ([`OnlineStudy::feed`]) so that a long stream of platoons
/// need not be held at once.
#[derive(Debug)]
pub struct OnlineStudy {
    study: String,
    runs: Vec<(f64, OnlineBound, Stream)>,
}

#[derive(Debug)]
enum OnlineBound {
    Fixed(BoundTable),
    Adaptive(AdaptiveConformal),
}

impl OnlineBound {
    fn as_bound(&mut self) -> &mut dyn UncertaintyBound {
        match self {
            OnlineBound::Fixed(b) => b,
            OnlineBound::Adaptive(b) => b,
        }
    }
}

/// Points per curve of [`OnlineStudy::finish`].
const CURVE_POINTS: usize = 200;

/// The step sizes the online study runs the adaptive bound at: the registry's
/// ([`ADAPTIVE_GAMMA`]) and a fifth and four times it, to show the trade between how fast the
/// level follows a shift and how far it swings after a burst of misses.
pub const ONLINE_GAMMAS: [f64; 3] = [ADAPTIVE_GAMMA / 5.0, ADAPTIVE_GAMMA, ADAPTIVE_GAMMA * 4.0];

impl OnlineStudy {
    /// The two bounds at every `eps` from `table`, for study `study` (a name for the tables).
    pub fn new(study: &str, table: &CalibrationTable, eps_list: &[f64]) -> Result<Self, HarnessError> {
        let mut runs = Vec::new();
        for &eps in eps_list {
            runs.push((
                eps,
                OnlineBound::Fixed(BoundTable::new(BoundKind::Conformal { eps }, table)?),
                Stream::default(),
            ));
            for gamma in ONLINE_GAMMAS {
                runs.push((
                    eps,
                    OnlineBound::Adaptive(AdaptiveConformal::new(eps, gamma, table)?),
                    Stream::default(),
                ));
            }
        }
        Ok(Self {
            study: study.into(),
            runs,
        })
    }

    /// The stream goes on with `data` (predicted as `predictions`).
    pub fn feed(&mut self, data: &Dataset, predictions: &[Vec<f32>]) {
        for (_, bound, stream) in &mut self.runs {
            stream_coverage(data, predictions, bound.as_bound(), stream);
        }
    }

    /// One row per (bound, eps), and each run's long-run coverage and coverage over the last
    /// twentieth of the stream at `CURVE_POINTS` points along it.
    pub fn finish(self) -> (Vec<OnlineRow>, Vec<OnlineCurveRow>) {
        let mut rows = Vec::new();
        let mut curves = Vec::new();
        for (eps, bound, stream) in self.runs {
            let (name, level, gamma) = match &bound {
                OnlineBound::Fixed(_) => ("conformal", None, None),
                OnlineBound::Adaptive(b) => ("adaptive", Some(b.level()), Some(b.gamma())),
            };
            let n = stream.labels;
            let coverage = stream.rate();
            rows.push(OnlineRow {
                study: self.study.clone(),
                bound: name.into(),
                gamma,
                eps,
                nominal: 1.0 - eps,
                labels: n,
                coverage,
                gap: coverage - (1.0 - eps),
                infinite_fraction: (n - stream.finite) as f64 / n.max(1) as f64,
                mean_width: stream.mean_width(),
                final_level: level,
            });
            // Curves of the fixed bound and of the registry's adaptive one, at the stream's
            // checkpoints (every STREAM_BLOCK labels; hits at 0 labels are 0).
            if gamma.is_some_and(|g| g != ADAPTIVE_GAMMA) {
                continue;
            }
            let blocks = stream.checkpoints.len();
            let hits = |b: usize| if b == 0 { 0 } else { stream.checkpoints[b - 1] };
            let window = (blocks / 20).max(1);
            let points = CURVE_POINTS.min(blocks);
            for k in 1..=points {
                let end = blocks * k / points;
                let start = end.saturating_sub(window);
                curves.push(OnlineCurveRow {
                    study: self.study.clone(),
                    bound: name.into(),
                    eps,
                    labels: end * STREAM_BLOCK,
                    fraction: end as f64 / blocks as f64,
                    long_run: hits(end) as f64 / (end * STREAM_BLOCK) as f64,
                    recent: (hits(end) - hits(start)) as f64 / ((end - start) * STREAM_BLOCK) as f64,
                });
            }
        }
        (rows, curves)
    }
}

/// Per-HDV and whole-platoon open-loop coverage of the bound kinds beyond the paper and the
/// paper's, on the test platoons (every HDV of the test episodes), so that the joint bound's
/// guarantee is read beside the per-HDV ones it is stronger than. Fed in batches of episodes.
#[derive(Debug)]
pub struct JointStudy {
    data: String,
    /// Per (eps, bound): covered and counted `(HDV, t, l)` cells, covered and counted
    /// `(episode, t, l)` cells.
    runs: Vec<(f64, BoundKind, BoundTable, [usize; 4])>,
}

impl JointStudy {
    /// Every kind at every `eps` from `table` (the joint bound only if it has platoons).
    pub fn new(data: &str, table: &CalibrationTable, eps_list: &[f64]) -> Result<Self, HarnessError> {
        let mut runs = Vec::new();
        for &eps in eps_list {
            for kind in [
                BoundKind::Conformal { eps },
                BoundKind::OneSided { eps },
                BoundKind::Joint { eps },
                BoundKind::Monotone { eps },
            ] {
                match BoundTable::new(kind, table) {
                    Err(confmerge_baselines::BoundError::NoPlatoons) => {}
                    b => runs.push((eps, kind, b?, [0; 4])),
                }
            }
        }
        Ok(Self {
            data: data.into(),
            runs,
        })
    }

    /// Counts the platoons of `data` (whole episodes, consecutive).
    pub fn feed(&mut self, data: &Dataset, predictions: &[Vec<f32>]) {
        for (_, _, bound, counts) in &mut self.runs {
            let per_hdv = coverage(data, predictions, bound);
            let (covered, cells) = joint_coverage(data, predictions, bound);
            for (c, add) in counts.iter_mut().zip([per_hdv.covered, per_hdv.total, covered, cells]) {
                *c += add;
            }
        }
    }

    /// One row per (eps, bound).
    pub fn finish(self) -> Vec<JointRow> {
        self.runs
            .into_iter()
            .map(|(eps, kind, _, [hc, hn, jc, jn])| JointRow {
                data: self.data.clone(),
                bound: kind.label(),
                eps,
                nominal: 1.0 - eps,
                hdv_coverage: hc as f64 / hn.max(1) as f64,
                hdv_cells: hn,
                joint_coverage: jc as f64 / jn.max(1) as f64,
                episode_cells: jn,
            })
            .collect()
    }
}

/// Test episodes whose platoons are held at once by [`platoon_studies`].
const TEST_PLATOON_BATCH: usize = 20;

/// The studies that need whole test platoons (every HDV of the test episodes of `sizes`,
/// `TEST_PLATOON_BATCH` episodes at a time): whole-platoon coverage of each bound kind, and
/// the online study (fixed against adaptive) over the platoons as one stream, episode by
/// episode, under study name `study`.
pub fn platoon_studies(
    study: &str,
    scenario: &confmerge_env::ScenarioConfig,
    sizes: &confmerge_predict::SplitSizes,
    model: &dyn Predictor,
    table: &CalibrationTable,
    eps: &[f64],
) -> Result<PlatoonStudies, HarnessError> {
    let mut joint = JointStudy::new(study, table, eps)?;
    let mut online = OnlineStudy::new(study, table, eps)?;
    for start in (0..sizes.test).step_by(TEST_PLATOON_BATCH) {
        let end = (start + TEST_PLATOON_BATCH).min(sizes.test);
        let platoons =
            confmerge_predict::collect_platoons(scenario, sizes, confmerge_predict::PlatoonSplit::Test, start..end)?;
        let predictions = model.predict_dataset(&platoons)?;
        // Two studies of the same batch, each with its own state: side by side.
        rayon::join(
            || joint.feed(&platoons, &predictions),
            || online.feed(&platoons, &predictions),
        );
    }
    let (online, online_curves) = online.finish();
    Ok(PlatoonStudies {
        joint: joint.finish(),
        online,
        online_curves,
    })
}

/// What [`platoon_studies`] measured.
#[derive(Clone, Debug, PartialEq)]
pub struct PlatoonStudies {
    /// Whole-platoon coverage per bound kind and eps.
    pub joint: Vec<JointRow>,
    /// The online study's rows.
    pub online: Vec<OnlineRow>,
    /// Its coverage curves.
    pub online_curves: Vec<OnlineCurveRow>,
}

/// How many NGSIM vehicles, the last by id, the shift study tests on.
pub const NGSIM_LATER_VEHICLES: usize = 60;

/// The NGSIM shift study: the paper's network trained on three fifths of the earlier vehicles
/// (all but the last [`NGSIM_LATER_VEHICLES`] by id), calibrated on the other two fifths, and
/// run over the later vehicles as a stream in id order (so in time order: later in the peak),
/// with the fixed and the adaptive bound.
pub fn ngsim_shift_study(
    path: &Path,
    seed: u64,
    train_cfg: &TrainConfig,
    eps: &[f64],
) -> Result<(Vec<OnlineRow>, Vec<OnlineCurveRow>), HarnessError> {
    let mut data = confmerge_predict::ngsim::load_ngsim(path)?;
    data.trajectories.sort_by_key(|t| t.vehicle);
    let n = data.len();
    if n <= NGSIM_LATER_VEHICLES * 2 {
        return Err(HarnessError::Study(format!(
            "the NGSIM shift study needs more than {} vehicles, {} has {n}",
            NGSIM_LATER_VEHICLES * 2,
            path.display()
        )));
    }
    let later = data.subset(&(n - NGSIM_LATER_VEHICLES..n).collect::<Vec<_>>());
    let mut earlier: Vec<usize> = (0..n - NGSIM_LATER_VEHICLES).collect();
    confmerge_predict::train::shuffle(&mut earlier, &mut confmerge_env::EpisodeRng::new(seed, 6));
    let cut = earlier.len() * 3 / 5;
    let (model, _) = train(&data.subset(&earlier[..cut]), train_cfg)?;
    let calibration = data.subset(&earlier[cut..]);
    let table = CalibrationTable::from_predictions(&calibration, &model.predict_dataset(&calibration)?)?;
    let mut online = OnlineStudy::new("ngsim: later vehicles", &table, eps)?;
    online.feed(&later, &model.predict_dataset(&later)?);
    Ok(online.finish())
}
