//! The whole reproduction: simulate, train, calibrate, measure open-loop coverage, run the closed-loop sweep and write every table and figure to the output folder.

use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

use confmerge_baselines::{agent_policy_names, merge_policy_names, CalibrationTable};
use confmerge_env::{ScenarioConfig, ScenarioStamp};
use confmerge_predict::{
    collect_splits, train, ConstantVelocityPredictor, LstmPredictor, Predictor, SimulatedSplits, SplitSizes,
    TrainConfig,
};

use crate::episode::run_episode;
use crate::episode::{EpisodeRow, TimingRow};
use crate::error::HarnessError;
use crate::output::{create_dir, write_csv, write_file};
use crate::run_info::run_info;
use crate::studies::{
    band_figure, ngsim_shift_study, ngsim_study, open_loop_study, platoon_studies, resampled_coverage, test_mse,
    PlatoonStudies, DEFAULT_NGSIM,
};
use crate::summary::{cell_groups, realised_headway, SummaryContext, SummaryRow};
use crate::sweep::{sweep_reporting, Cell, SWEEP_SEED_BASE};
use crate::tables::{
    bounds_markdown, coverage_bins, headline_markdown, joint_markdown, online_markdown, open_loop_markdown,
    scenarios_markdown, shield_markdown, write_sweep_tables, CoverageRow, JointRow, OnlineCurveRow, OnlineRow,
    ResampledRow, ScenarioRow, StageTimes,
};
use crate::toolbox::Toolbox;

/// Sizes of a reproduction.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReproduceConfig {
    /// Output folder.
    pub out: PathBuf,
    /// Trajectories simulated for training, calibration and test.
    pub splits: SplitSizes,
    /// Training settings.
    pub train: TrainConfig,
    /// Policies of the closed-loop sweep (registry names).
    pub policies: Vec<String>,
    /// Miscoverages of the sweep and the open-loop study (the first one for the figures).
    pub eps: Vec<f64>,
    /// Seeds per sweep cell.
    pub seeds: usize,
    /// The NGSIM file for the real-data study (skipped when absent).
    pub ngsim: Option<PathBuf>,
    /// Pool late calibration cells until they hold this many scores (0: no pooling, the paper's
    /// per-step table); see [`confmerge_baselines::CalibrationTable::pool_min`].
    pub pool_min: usize,
    /// Calibration episodes per setting of the risk calibration ([`crate::risk::risk_study`]).
    pub risk_episodes: usize,
}

impl ReproduceConfig {
    /// The paper's sizes: 3000 / 500 / 100 trajectories; 1000 seeds per sweep cell.
    pub fn full(out: PathBuf) -> Self {
        Self {
            out,
            splits: SplitSizes::default(),
            train: TrainConfig::default(),
            policies: merge_policy_names().iter().map(|s| s.to_string()).collect(),
            eps: vec![0.1, 0.05, 0.01],
            seeds: 1000,
            ngsim: Some(PathBuf::from(DEFAULT_NGSIM)),
            pool_min: 0,
            risk_episodes: crate::risk::DEFAULT_RISK_EPISODES,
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
            risk_episodes: 50,
            ..Self::full(out)
        }
    }
}

/// Seed of the episode drawn in `trajectories.png` (the first seed of the sweep).
pub const FIGURE_SEED: u64 = SWEEP_SEED_BASE;

/// [`crate::sweep::sweep`] with a progress bar on the terminal.
pub fn sweep_with_bar(
    tools: &Toolbox,
    policies: &[String],
    eps: &[f64],
    first_seed: u64,
    seeds: usize,
    out: &std::path::Path,
) -> Result<(Vec<EpisodeRow>, Vec<TimingRow>), HarnessError> {
    crate::sweep::check_sweep(policies, eps, seeds)?;
    let total = crate::sweep::cells(policies, eps).len() * seeds;
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("sweep {bar:30} {pos}/{len} episodes {msg} [{elapsed}]")
            .expect("valid template"),
    );
    let result = sweep_reporting(
        tools,
        policies,
        eps,
        first_seed,
        seeds,
        out,
        &mut |cell: &Cell, done| {
            if done == 0 {
                bar.set_message(format!("{} eps {}", cell.policy, cell.eps));
            } else {
                bar.inc(done as u64);
            }
        },
    );
    bar.finish_and_clear();
    result
}

/// What a reproduction returns besides its files.
#[derive(Clone, Debug, PartialEq)]
pub struct ReproduceOutput {
    /// Summary rows of the sweep.
    pub summary: Vec<SummaryRow>,
    /// `summary.md`'s text.
    pub markdown: String,
    /// Wall time of each stage.
    pub times: Vec<StageTimes>,
    /// Whole-platoon coverage of each bound kind on the test platoons.
    pub joint: Vec<JointRow>,
    /// The online study's rows (the test platoons as a stream; NGSIM's later vehicles).
    pub online: Vec<OnlineRow>,
    /// Its coverage curves.
    pub online_curves: Vec<OnlineCurveRow>,
    /// The risk calibration's rows of `risk.md` (without the header).
    pub risk: String,
    /// The online rule's rows of `risk.md` (without the header).
    pub online_risk: String,
    /// The risk calibration's settings tested (rows of `risk.csv`).
    pub risk_tests: Vec<crate::risk::RiskTest>,
}

/// One stage of a scenario's reproduction: what it reads (the files of the stages before it,
/// in the scenario's folder) and what it writes there. [`reproduce`] runs them in order, each
/// timed with its memory peak; `reproduce --stage NAME` runs one alone from the files an earlier
/// run left. A new study is one more entry.
pub struct Stage {
    /// Name, as `--stage` takes it and `timing_stages.csv` records it.
    pub name: &'static str,
    /// What it reads.
    pub reads: &'static str,
    /// What it writes.
    pub writes: &'static str,
    run: fn(&mut ScenarioRun<'_>) -> Result<(), HarnessError>,
}

impl std::fmt::Debug for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Stage").field("name", &self.name).finish()
    }
}

/// The stages of one scenario, in order.
pub const STAGES: &[Stage] = &[
    Stage {
        name: "simulate",
        reads: "the scenario",
        writes: "nothing: the training, calibration and test trajectories stay in memory (a stage run alone simulates them again: seeded, a fraction of a second)",
        run: stage_simulate,
    },
    Stage {
        name: "train",
        reads: "the training trajectories",
        writes: "model.json, run/train_report.json",
        run: stage_train,
    },
    Stage {
        name: "calibrate+coverage",
        reads: "model.json, the calibration and test trajectories",
        writes: "calibration.bin, calibration_counts.png, coverage.csv, coverage_per_step.csv, coverage_by_time.csv, coverage_vs_t.png, prediction_band.png, test_mse.json, coverage_resampled.csv, open_loop.md",
        run: stage_calibrate,
    },
    Stage {
        name: "platoons+online",
        reads: "model.json, calibration.bin",
        writes: "joint.csv, online.csv, online_curves.csv",
        run: stage_platoons,
    },
    Stage {
        name: "sweep",
        reads: "model.json, calibration.bin",
        writes: "cells/ (every policy x eps cell, resumable)",
        run: stage_sweep,
    },
    Stage {
        name: "risk",
        reads: "model.json, calibration.bin, cells/",
        writes: "episodes.csv, summary.csv, summary.md, paired.csv, merge_score.md, risk.csv, risk_online.csv, risk.md, run/timing_episodes.csv",
        run: stage_risk,
    },
    Stage {
        name: "figures",
        reads: "episodes.csv, summary.csv, risk.csv, model.json, calibration.bin",
        writes: "violation_vs_merge_time.png, headway_histogram.png, trajectories.png",
        run: stage_figures,
    },
    Stage {
        name: "ngsim",
        reads: "the NGSIM recording (paper only; skipped when absent), coverage.csv, coverage_resampled.csv, online.csv, online_curves.csv",
        writes: "ngsim_model.json, ngsim_coverage*.csv, ngsim_coverage_vs_t.png, ngsim_test_mse.json, and open_loop.md, online.csv, online_curves.csv with the NGSIM rows",
        run: stage_ngsim,
    },
];

/// The stage named `name`, of the scenario's ([`STAGES`]) or of the suite's ([`SUITE_STAGES`]).
pub fn stage_names() -> Vec<&'static str> {
    STAGES
        .iter()
        .map(|s| s.name)
        .chain(SUITE_STAGES.iter().map(|s| s.name))
        .collect()
}

/// What a scenario's stages hand on in memory. A stage takes what it needs from here, or, run
/// alone, from the files its predecessors wrote (model.json and calibration.bin read back are
/// bit for bit what was written: JSON floats round-trip, the calibration is lossless).
pub struct ScenarioRun<'a> {
    cfg: &'a ReproduceConfig,
    scenario: &'a ScenarioConfig,
    splits: Option<SimulatedSplits>,
    model: Option<LstmPredictor>,
    calibration: Option<CalibrationTable>,
    tools: Option<Toolbox>,
    swept: Option<(Vec<EpisodeRow>, Vec<TimingRow>)>,
    times: Vec<StageTimes>,
}

impl std::fmt::Debug for ScenarioRun<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ScenarioRun")
            .field("out", &self.cfg.out)
            .field("times", &self.times)
            .finish()
    }
}

impl<'a> ScenarioRun<'a> {
    /// A run of `scenario` into `cfg.out` with nothing in memory yet.
    pub fn new(cfg: &'a ReproduceConfig, scenario: &'a ScenarioConfig) -> Self {
        Self {
            cfg,
            scenario,
            splits: None,
            model: None,
            calibration: None,
            tools: None,
            swept: None,
            times: Vec::new(),
        }
    }

    fn out(&self) -> &'a std::path::Path {
        &self.cfg.out
    }

    /// Runs `stage`, timed, its memory peak recorded.
    pub fn run(&mut self, stage: &Stage) -> Result<(), HarnessError> {
        let start = Instant::now();
        (stage.run)(self)?;
        self.times.push(timed(stage.name, start));
        Ok(())
    }

    fn splits(&mut self) -> Result<&mut SimulatedSplits, HarnessError> {
        if self.splits.is_none() {
            self.splits = Some(collect_splits(self.scenario, &self.cfg.splits)?);
        }
        Ok(self.splits.as_mut().expect("filled"))
    }

    fn model(&mut self) -> Result<&LstmPredictor, HarnessError> {
        if self.model.is_none() {
            self.model = Some(LstmPredictor::load(&self.out().join("model.json"))?);
        }
        Ok(self.model.as_ref().expect("filled"))
    }

    fn calibration(&mut self) -> Result<&CalibrationTable, HarnessError> {
        if self.calibration.is_none() {
            self.calibration = Some(crate::toolbox::read_calibration(&self.out().join("calibration.bin"))?);
        }
        Ok(self.calibration.as_ref().expect("filled"))
    }

    /// The tools of the closed-loop stages: the model and calibration handed over (not
    /// copied: the calibration is the run's largest allocation).
    fn tools(&mut self) -> Result<&Toolbox, HarnessError> {
        if self.tools.is_none() {
            self.model()?;
            self.calibration()?;
            let (model, calibration) = (self.model.take().expect("read"), self.calibration.take().expect("read"));
            self.tools = Some(Toolbox::trained(self.scenario.clone(), model, calibration));
        }
        Ok(self.tools.as_ref().expect("filled"))
    }

    /// The model and calibration, wherever they are now (before or after the tools took them).
    fn model_and_calibration(&mut self) -> Result<(&dyn Predictor, &CalibrationTable), HarnessError> {
        if self.tools.is_none() {
            self.model()?;
            self.calibration()?;
            return Ok((
                self.model.as_ref().expect("read"),
                self.calibration.as_ref().expect("read"),
            ));
        }
        let tools = self.tools.as_ref().expect("checked");
        Ok((&*tools.model, &tools.calibration))
    }
}

fn timed(stage: &str, start: Instant) -> StageTimes {
    let seconds = start.elapsed().as_secs_f64();
    let peak_rss_mb = crate::run_info::peak_rss_mb();
    eprintln!(
        "[{stage}] {seconds:.2} s, peak RSS {:.0} MB",
        peak_rss_mb.unwrap_or(f64::NAN)
    );
    StageTimes {
        stage: stage.into(),
        seconds,
        peak_rss_mb,
    }
}

fn stage_simulate(run: &mut ScenarioRun<'_>) -> Result<(), HarnessError> {
    run.splits()?;
    Ok(())
}

fn stage_train(run: &mut ScenarioRun<'_>) -> Result<(), HarnessError> {
    let (cfg, scenario, out) = (run.cfg, run.scenario, run.out());
    let splits = run.splits()?;
    let (mut model, report) = train(&splits.train, &cfg.train)?;
    // Held no longer than needed: the peak memory of the later stages is what is left.
    splits.train.trajectories = Vec::new();
    model.scenario = Some(ScenarioStamp::of(scenario));
    model.save(&out.join("model.json"))?;
    let dir = crate::output::run_dir(out);
    create_dir(&dir)?;
    write_file(
        &dir.join("train_report.json"),
        serde_json::to_string_pretty(&report).expect("serialises").as_bytes(),
    )?;
    run.model = Some(model);
    Ok(())
}

fn stage_calibrate(run: &mut ScenarioRun<'_>) -> Result<(), HarnessError> {
    let (cfg, scenario, out) = (run.cfg, run.scenario, run.out());
    run.model()?;
    run.splits()?;
    let model = run.model.as_ref().expect("read");
    let splits = run.splits.as_ref().expect("simulated");
    let (calibration_data, test_data) = (&splits.calibration, &splits.test);
    let mut calibration = crate::calibrate::calibrate(scenario, model, calibration_data, &cfg.splits, cfg.pool_min)?;
    calibration.model = Some(model.fingerprint());
    // Compact and lossless; the Python wheel embeds the reference one.
    write_file(&out.join("calibration.bin"), &calibration.to_compact())?;
    crate::plots::calibration_counts(
        &calibration.absolute().counts(),
        calibration.steps,
        calibration.num_candidates,
        scenario.dt,
        &out.join("calibration_counts.png"),
    )?;
    let cv = ConstantVelocityPredictor::new(test_data.candidates.clone());
    let (cov_rows, step_rows) = open_loop_study(
        "simulated",
        &[model, &cv],
        calibration_data,
        test_data,
        &cfg.eps,
        cfg.pool_min,
    )?;
    write_csv(&out.join("coverage.csv"), &cov_rows)?;
    write_csv(&out.join("coverage_per_step.csv"), &step_rows)?;
    write_csv(
        &out.join("coverage_by_time.csv"),
        &coverage_bins(&step_rows, scenario.dt, 5.0),
    )?;
    crate::plots::coverage_vs_time(
        "simulated",
        &step_rows,
        cfg.eps[0],
        scenario.dt,
        &out.join("coverage_vs_t.png"),
    )?;
    band_figure(
        model,
        calibration_data,
        test_data,
        cfg.eps[0],
        scenario.dt,
        &out.join("prediction_band.png"),
    )?;
    let mse = test_mse(test_data, &[model, &cv], &out.join("test_mse.json"))?;
    let resampled = resampled_coverage("simulated", &[model, &cv], calibration_data, test_data, &cfg.eps)?;
    write_csv(&out.join("coverage_resampled.csv"), &resampled)?;
    // The NGSIM stage rewrites it with its rows added.
    write_file(
        &out.join("open_loop.md"),
        open_loop_markdown(&cov_rows, &resampled, cfg.eps[0]).as_bytes(),
    )?;
    for (p, m) in &mse {
        eprintln!("test MSE {p}: {m:.4} s^2");
    }
    for r in &resampled {
        eprintln!(
            "conformal coverage over {} re-splits ({} / {}), {} eps {}: mean {:.4}, 90% of splits in [{:.4}, {:.4}]",
            r.splits, r.calibration, r.test, r.predictor, r.eps, r.mean_coverage, r.q05, r.q95
        );
    }
    // The bound without a margin has no eps and no nominal coverage: not a line to read.
    for r in cov_rows.iter().filter(|r| r.eps == cfg.eps[0] && r.bound != "none") {
        eprintln!(
            "open-loop coverage {} {} eps {}: {:.4} (nominal {:.2}), mean width {:.3} s",
            r.predictor, r.bound, r.eps, r.coverage, r.nominal, r.mean_width
        );
    }
    // The trajectories are not needed after this stage.
    run.splits = None;
    run.calibration = Some(calibration);
    Ok(())
}

fn stage_platoons(run: &mut ScenarioRun<'_>) -> Result<(), HarnessError> {
    let (cfg, scenario, out) = (run.cfg, run.scenario, run.out());
    let name = ScenarioStamp::of(scenario).name;
    let (model, calibration) = run.model_and_calibration()?;
    let PlatoonStudies {
        joint,
        online,
        online_curves,
    } = platoon_studies(&name, scenario, &cfg.splits, model, calibration, &cfg.eps)?;
    write_csv(&out.join("joint.csv"), &joint)?;
    // The NGSIM stage rewrites them with its rows added.
    write_online(out, &online, &online_curves)
}

fn stage_sweep(run: &mut ScenarioRun<'_>) -> Result<(), HarnessError> {
    let (cfg, out) = (run.cfg, run.out());
    let start = Instant::now();
    let tools = run.tools()?;
    // The reproduction owns its folders: the last run's sweep settings are not a conflict.
    crate::sweep::forget_settings(out)?;
    let swept = sweep_with_bar(tools, &cfg.policies, &cfg.eps, SWEEP_SEED_BASE, cfg.seeds, out)?;
    eprintln!(
        "sweep: {} episodes, {:.0} episodes/s",
        swept.0.len(),
        swept.0.len() as f64 / start.elapsed().as_secs_f64().max(1e-9)
    );
    run.swept = Some(swept);
    Ok(())
}

fn stage_risk(run: &mut ScenarioRun<'_>) -> Result<(), HarnessError> {
    let (cfg, out) = (run.cfg, run.out());
    run.tools()?;
    let (mut episodes, mut timings) = match run.swept.take() {
        Some(swept) => swept,
        // Run alone: the sweep's cells, read back from its cache.
        None => sweep_with_bar(
            run.tools.as_ref().expect("built"),
            &cfg.policies,
            &cfg.eps,
            SWEEP_SEED_BASE,
            cfg.seeds,
            out,
        )?,
    };
    let tools = run.tools.as_ref().expect("built");
    let seed_list: Vec<u64> = crate::sweep::seed_range(SWEEP_SEED_BASE, cfg.seeds as u64)?.collect();
    let risk = crate::risk::write_risk_run(
        tools,
        &crate::risk::RiskPlanner::default(),
        &cfg.eps,
        cfg.risk_episodes,
        &seed_list,
        out,
        &mut episodes,
        &mut timings,
    )?;
    let missed: usize = risk.summary.iter().map(|r| r.missed_candidates).sum();
    eprintln!(
        "sweep: {missed} planned candidates missed in {} episodes",
        episodes.len()
    );
    Ok(())
}

fn stage_figures(run: &mut ScenarioRun<'_>) -> Result<(), HarnessError> {
    let (cfg, scenario, out) = (run.cfg, run.scenario, run.out());
    let episodes: Vec<EpisodeRow> = read_rows(&out.join("episodes.csv"))?;
    let summary: Vec<SummaryRow> = read_rows(&out.join("summary.csv"))?;
    let risk_tests: Vec<crate::risk::RiskTest> = read_rows(&out.join("risk.csv"))?;
    crate::plots::violation_vs_merge_time(&summary, &risk_tests, &out.join("violation_vs_merge_time.png"))?;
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
    let tools = run.tools()?;
    let mut recordings = Vec::new();
    for name in &cfg.policies {
        let mut policy = tools.policy(name, cfg.eps[0])?;
        let mut rec = confmerge_env::Recording::new(FIGURE_SEED);
        run_episode(scenario, policy.as_mut(), cfg.eps[0], FIGURE_SEED, &mut [&mut rec])?;
        recordings.push((name.clone(), rec));
    }
    crate::plots::trajectories(&recordings, &out.join("trajectories.png"))
}

/// The study name prefix of the NGSIM rows in `online.csv` (the stage replaces its own rows).
const NGSIM_STUDY: &str = "ngsim";

fn stage_ngsim(run: &mut ScenarioRun<'_>) -> Result<(), HarnessError> {
    let (cfg, out) = (run.cfg, run.out());
    let Some(path) = &cfg.ngsim else {
        return Ok(());
    };
    if !path.exists() {
        eprintln!(
            "ngsim: {} not found; the real-data study is skipped (confmerge coverage --ngsim PATH --out DIR runs it)",
            path.display()
        );
        return Ok(());
    }
    let (rows, resampled) = ngsim_study(path, None, out, cfg.splits.seed, &cfg.train, &cfg.eps)?;
    let mut open_loop: Vec<CoverageRow> = read_rows(&out.join("coverage.csv"))?;
    let mut open_loop_resampled: Vec<ResampledRow> = read_rows(&out.join("coverage_resampled.csv"))?;
    open_loop.extend(rows);
    open_loop_resampled.extend(resampled);
    write_file(
        &out.join("open_loop.md"),
        open_loop_markdown(&open_loop, &open_loop_resampled, cfg.eps[0]).as_bytes(),
    )?;
    let (rows, curves) = ngsim_shift_study(path, cfg.splits.seed, &cfg.train, &cfg.eps)?;
    let mut online: Vec<OnlineRow> = read_rows(&out.join("online.csv"))?;
    let mut online_curves: Vec<OnlineCurveRow> = read_rows(&out.join("online_curves.csv"))?;
    online.retain(|r| !r.study.starts_with(NGSIM_STUDY));
    online_curves.retain(|c| !c.study.starts_with(NGSIM_STUDY));
    online.extend(rows);
    online_curves.extend(curves);
    write_online(out, &online, &online_curves)
}

/// Rows of a CSV file the harness wrote (`write_csv`); a missing or damaged file is an error
/// naming it (a stage run alone before the stage that writes it, say).
fn read_rows<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> Result<Vec<T>, HarnessError> {
    let bytes = std::fs::read(path)
        .map_err(|e| HarnessError::Study(format!("{}: {e} (run the stage that writes it first)", path.display())))?;
    crate::output::from_csv(&bytes).map_err(|e| HarnessError::Study(format!("{}: {e}", path.display())))
}

/// The whole reproduction of one scenario: every stage of [`STAGES`] in order, then what it
/// made, read back from its files.
pub fn reproduce(cfg: &ReproduceConfig, scenario: &ScenarioConfig) -> Result<ReproduceOutput, HarnessError> {
    create_dir(&cfg.out)?;
    let mut run = ScenarioRun::new(cfg, scenario);
    for stage in STAGES {
        run.run(stage)?;
    }
    let dir = crate::output::run_dir(&cfg.out);
    create_dir(&dir)?;
    write_csv(&dir.join("timing_stages.csv"), &run.times)?;
    write_file(&dir.join("RUN.md"), run_info(&cfg.out).as_bytes())?;
    let times = run.times;
    Ok(ReproduceOutput {
        times,
        ..scenario_output(&cfg.out, scenario)?
    })
}

/// Runs the stage `name` of `scenario` alone, in `cfg.out`, from the files the stages before it
/// wrote there; a suite stage ([`SUITE_STAGES`]) runs in the suite's folder `cfg.out`.
pub fn reproduce_stage(cfg: &ReproduceConfig, scenario: &ScenarioConfig, name: &str) -> Result<(), HarnessError> {
    create_dir(&cfg.out)?;
    if let Some(stage) = STAGES.iter().find(|s| s.name == name) {
        return ScenarioRun::new(cfg, scenario).run(stage);
    }
    if let Some(stage) = SUITE_STAGES.iter().find(|s| s.name == name) {
        let start = Instant::now();
        (stage.run)(cfg)?;
        timed(stage.name, start);
        return Ok(());
    }
    Err(HarnessError::Study(format!(
        "no stage `{name}` (stages: {})",
        stage_names().join(", ")
    )))
}

/// What a scenario's run made, read back from its folder: the summary (`summary.csv`),
/// `summary.md`, the platoon and online studies' rows, and the risk calibration's.
fn scenario_output(out: &std::path::Path, scenario: &ScenarioConfig) -> Result<ReproduceOutput, HarnessError> {
    let name = ScenarioStamp::of(scenario).name;
    let summary: Vec<SummaryRow> = read_rows(&out.join("summary.csv"))?;
    let risk_tests: Vec<crate::risk::RiskTest> = read_rows(&out.join("risk.csv"))?;
    let rules: Vec<crate::risk::OnlineRisk> = read_rows(&out.join("risk_online.csv"))?;
    let markdown = std::fs::read_to_string(out.join("summary.md"))
        .map_err(|e| HarnessError::Study(format!("{}: {e}", out.join("summary.md").display())))?;
    Ok(ReproduceOutput {
        risk: crate::risk::risk_table_rows(&name, &risk_tests, &summary),
        online_risk: crate::risk::online_table_rows(&name, &rules, &summary),
        summary,
        markdown,
        times: Vec::new(),
        joint: read_rows(&out.join("joint.csv"))?,
        online: read_rows(&out.join("online.csv"))?,
        online_curves: read_rows(&out.join("online_curves.csv"))?,
        risk_tests,
    })
}

/// The online study's files in `out`: `online.csv` and `online_curves.csv`.
fn write_online(out: &std::path::Path, rows: &[OnlineRow], curves: &[OnlineCurveRow]) -> Result<(), HarnessError> {
    write_csv(&out.join("online.csv"), rows)?;
    write_csv(&out.join("online_curves.csv"), curves)
}

/// Where the suite writes the runs of the other scenarios: `OUT/scenarios/<name>/`.
pub fn scenario_dir(out: &std::path::Path, name: &str) -> PathBuf {
    out.join("scenarios").join(name)
}

/// The folder of a scenario's run in the suite: `OUT` for `paper`, `OUT/scenarios/<name>` else.
pub fn suite_dir(out: &std::path::Path, name: &str) -> PathBuf {
    if name == "paper" {
        out.to_path_buf()
    } else {
        scenario_dir(out, name)
    }
}

/// The shift cases of the suite: (scenario the model and calibration are made for, scenario
/// they are deployed in).
pub const SHIFT_CASES: [(&str, &str); 2] = [("paper", "peak"), ("paper", "inflow")];

/// One stage of the suite, after every scenario's [`STAGES`]: reads the scenarios' folders,
/// writes its own.
pub struct SuiteStage {
    /// Name, as `--stage` takes it.
    pub name: &'static str,
    /// What it reads.
    pub reads: &'static str,
    /// What it writes.
    pub writes: &'static str,
    run: fn(&ReproduceConfig) -> Result<(), HarnessError>,
}

impl std::fmt::Debug for SuiteStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SuiteStage").field("name", &self.name).finish()
    }
}

/// The suite's stages, in order.
pub const SUITE_STAGES: &[SuiteStage] = &[
    SuiteStage {
        name: "shift",
        reads: "each shift case's model.json, calibration.bin and risk.csv (the scenario it was made for)",
        writes: "scenarios/<from>-in-<to>/: the sweep's tables, risk_online.csv, online.csv, online_curves.csv",
        run: suite_shift,
    },
    SuiteStage {
        name: "shield",
        reads: "paper's model.json, calibration.bin",
        writes: "scenarios/shield/: the stand-in agents' sweep tables; shield.md",
        run: suite_shield,
    },
    SuiteStage {
        name: "tables",
        reads: "every scenario's and shift case's summary.csv, summary.md, risk.csv, risk_online.csv, joint.csv, online.csv, online_curves.csv",
        writes: "scenarios.csv, scenarios.md, headline.md, bounds.md, risk_scenarios.md, joint.md, online.md, online_coverage.png, MANIFEST.md",
        run: suite_tables,
    },
];

/// The shift case `(from, to)`'s folder.
fn shift_dir(out: &std::path::Path, (from, to): (&str, &str)) -> PathBuf {
    scenario_dir(out, &format!("{from}-in-{to}"))
}

fn suite_shift(cfg: &ReproduceConfig) -> Result<(), HarnessError> {
    for (from, to) in SHIFT_CASES {
        eprintln!("== shift: {from}'s model and calibration in {to}");
        let deployed = (confmerge_env::preset(to)?.build)();
        let tools = Toolbox::load_for(deployed.clone(), &suite_dir(&cfg.out, from), true)?;
        let out = shift_dir(&cfg.out, (from, to));
        create_dir(&out)?;
        crate::sweep::forget_settings(&out)?;
        let (mut episodes, mut timings) =
            sweep_with_bar(&tools, &cfg.policies, &cfg.eps, SWEEP_SEED_BASE, cfg.seeds, &out)?;
        // The risk choices made in `from`, deployed in `to`: the fixed scales, and the online
        // rule starting from them.
        let made: Vec<crate::risk::RiskTest> = read_rows(&suite_dir(&cfg.out, from).join("risk.csv"))?;
        let seed_list: Vec<u64> = crate::sweep::seed_range(SWEEP_SEED_BASE, cfg.seeds as u64)?.collect();
        let (rules, runs) = crate::risk::deploy_risk_choices(
            &tools,
            &crate::risk::RiskPlanner::default(),
            &crate::risk::chosen_scales(&made),
            &seed_list,
        )?;
        for (episode, timing) in runs {
            episodes.push(episode);
            timings.push(timing);
        }
        write_sweep_tables(
            &out,
            &episodes,
            &timings,
            &SummaryContext::from_config(&deployed),
            tools.shift.as_deref(),
        )?;
        write_csv(&out.join("risk_online.csv"), &rules)?;
        let PlatoonStudies {
            online, online_curves, ..
        } = platoon_studies(
            &format!("{from} in {to}"),
            &deployed,
            &cfg.splits,
            &*tools.model,
            &tools.calibration,
            &cfg.eps,
        )?;
        write_online(&out, &online, &online_curves)?;
    }
    Ok(())
}

fn suite_shield(cfg: &ReproduceConfig) -> Result<(), HarnessError> {
    eprintln!("== shield: stand-in agents without and with the conformal safety shield, in paper");
    let shield_out = scenario_dir(&cfg.out, "shield");
    create_dir(&shield_out)?;
    let tools = Toolbox::load((confmerge_env::preset("paper")?.build)(), &cfg.out)?;
    let agents: Vec<String> = agent_policy_names().iter().map(|s| s.to_string()).collect();
    crate::sweep::forget_settings(&shield_out)?;
    let (episodes, timings) = sweep_with_bar(&tools, &agents, &cfg.eps, SWEEP_SEED_BASE, cfg.seeds, &shield_out)?;
    let (summary, _) = write_sweep_tables(
        &shield_out,
        &episodes,
        &timings,
        &SummaryContext::from_config(&tools.config),
        None,
    )?;
    write_file(
        &cfg.out.join("shield.md"),
        shield_markdown(&summary, &episodes).as_bytes(),
    )
}

/// The suite's tables from its folders: every scenario's own run, then the shift cases.
fn suite_tables(cfg: &ReproduceConfig) -> Result<(), HarnessError> {
    let mut rows = Vec::new();
    let (mut joint, mut online, mut online_curves) = (Vec::new(), Vec::new(), Vec::new());
    let mut risk = String::from(crate::risk::RISK_TABLE_HEADER);
    let mut online_risk = String::from(crate::risk::ONLINE_RISK_TABLE_HEADER);
    for preset in confmerge_env::PRESETS {
        let output = scenario_output(&suite_dir(&cfg.out, preset.name), &(preset.build)())?;
        rows.extend(
            output
                .summary
                .iter()
                .map(|r| ScenarioRow::of(preset.name, preset.name, r)),
        );
        joint.extend(output.joint);
        risk.push_str(&output.risk);
        online_risk.push_str(&output.online_risk);
        online.extend(output.online);
        online_curves.extend(output.online_curves);
    }
    for (from, to) in SHIFT_CASES {
        let out = shift_dir(&cfg.out, (from, to));
        let summary: Vec<SummaryRow> = read_rows(&out.join("summary.csv"))?;
        rows.extend(summary.iter().map(|r| ScenarioRow::of(to, from, r)));
        let rules: Vec<crate::risk::OnlineRisk> = read_rows(&out.join("risk_online.csv"))?;
        online_risk.push_str(&crate::risk::online_table_rows(
            &format!("{from} in {to}"),
            &rules,
            &summary,
        ));
        online.extend(read_rows::<OnlineRow>(&out.join("online.csv"))?);
        online_curves.extend(read_rows::<OnlineCurveRow>(&out.join("online_curves.csv"))?);
    }
    write_csv(&cfg.out.join("scenarios.csv"), &rows)?;
    write_file(&cfg.out.join("scenarios.md"), scenarios_markdown(&rows).as_bytes())?;
    write_file(&cfg.out.join("headline.md"), headline_markdown(&rows).as_bytes())?;
    write_file(&cfg.out.join("bounds.md"), bounds_markdown(&rows).as_bytes())?;
    write_file(
        &cfg.out.join("risk_scenarios.md"),
        format!("{risk}\nThe online rule (conformal decision theory), on the test seeds in order:\n\n{online_risk}")
            .as_bytes(),
    )?;
    write_file(&cfg.out.join("joint.md"), joint_markdown(&joint).as_bytes())?;
    // The streams under shift, and the default scenario's own as the reference (every
    // scenario's own stream is in its `online.csv`).
    let headline = |study: &str| study == "paper" || study.starts_with(NGSIM_STUDY) || study.contains(" in ");
    let rows_shown: Vec<OnlineRow> = online.into_iter().filter(|r| headline(&r.study)).collect();
    write_file(&cfg.out.join("online.md"), online_markdown(&rows_shown).as_bytes())?;
    let shown: Vec<OnlineCurveRow> = online_curves.into_iter().filter(|c| headline(&c.study)).collect();
    crate::plots::online_coverage(&shown, cfg.eps[0], &cfg.out.join("online_coverage.png"))?;
    // Last: it lists every file written above.
    let manifest = crate::output::manifest(&cfg.out)?;
    write_file(&cfg.out.join(crate::output::MANIFEST), manifest.as_bytes())
}

/// The whole benchmark: [`reproduce`] of every preset, `paper` into `cfg.out` (the NGSIM study
/// included) and the others into `OUT/scenarios/<name>/` (each with its own model and
/// calibration, the same seeds for every policy), then the [`SUITE_STAGES`]: the
/// [`SHIFT_CASES`] (a preset's model and calibration deployed in another, into
/// `OUT/scenarios/<from>-in-<to>/`), the shield study and the tables of them all.
pub fn reproduce_suite(cfg: &ReproduceConfig) -> Result<ReproduceOutput, HarnessError> {
    let mut times = Vec::new();
    let mut main = None;
    for preset in confmerge_env::PRESETS {
        let scenario = (preset.build)();
        eprintln!("== scenario {}: {}", preset.name, preset.description);
        let sub = ReproduceConfig {
            out: suite_dir(&cfg.out, preset.name),
            ngsim: if preset.name == "paper" {
                cfg.ngsim.clone()
            } else {
                None
            },
            ..cfg.clone()
        };
        let output = reproduce(&sub, &scenario)?;
        times.extend(output.times.iter().map(|t| StageTimes {
            stage: format!("{}: {}", preset.name, t.stage),
            ..t.clone()
        }));
        if preset.name == "paper" {
            main = Some(output);
        }
    }
    for stage in SUITE_STAGES {
        let start = Instant::now();
        (stage.run)(cfg)?;
        times.push(timed(&format!("suite: {}", stage.name), start));
    }
    let run = crate::output::run_dir(&cfg.out);
    create_dir(&run)?;
    write_csv(&run.join("timing_suite.csv"), &times)?;
    let total: f64 = times.iter().map(|t| t.seconds).sum();
    eprintln!("suite: {total:.1} s of stages");
    let rows: Vec<ScenarioRow> = read_rows(&cfg.out.join("scenarios.csv"))?;
    let mut main = main.expect("paper is a preset");
    main.markdown = format!("{}\n{}", main.markdown, scenarios_markdown(&rows));
    Ok(main)
}
