//! The whole reproduction: simulate, train, calibrate, measure open-loop coverage, run the closed-loop sweep and write every table and figure to the output folder.

use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

use confmerge_baselines::{agent_policy_names, merge_policy_names};
use confmerge_env::{ScenarioConfig, ScenarioStamp};
use confmerge_predict::{collect_splits, train, ConstantVelocityPredictor, SplitSizes, TrainConfig};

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
    scenarios_markdown, shield_markdown, write_sweep_tables, JointRow, OnlineCurveRow, OnlineRow, ScenarioRow,
    StageTimes,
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
    let result = sweep_reporting(tools, policies, eps, seeds, out, &mut |cell: &Cell, done| {
        if done == 0 {
            bar.set_message(format!("{} eps {}", cell.policy, cell.eps));
        } else {
            bar.inc(done as u64);
        }
    });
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

/// The whole reproduction.
pub fn reproduce(cfg: &ReproduceConfig, scenario: &ScenarioConfig) -> Result<ReproduceOutput, HarnessError> {
    let out = &cfg.out;
    create_dir(out)?;
    let mut times = Vec::new();
    let mut stage = |name: &str, start: Instant| {
        let seconds = start.elapsed().as_secs_f64();
        let peak_rss_mb = crate::run_info::peak_rss_mb();
        eprintln!(
            "[{name}] {seconds:.2} s, peak RSS {:.0} MB",
            peak_rss_mb.unwrap_or(f64::NAN)
        );
        times.push(StageTimes {
            stage: name.into(),
            seconds,
            peak_rss_mb,
        });
    };
    let t = Instant::now();
    let splits = collect_splits(scenario, &cfg.splits)?;
    stage("simulate", t);

    let t = Instant::now();
    let (mut model, report) = train(&splits.train, &cfg.train)?;
    // Held no longer than needed: the peak memory of the later stages is what is left.
    let (calibration_data, test_data) = (splits.calibration, splits.test);
    drop(splits.train);
    model.scenario = Some(ScenarioStamp::of(scenario));
    model.save(&out.join("model.json"))?;
    let run = crate::output::run_dir(out);
    create_dir(&run)?;
    write_file(
        &run.join("train_report.json"),
        serde_json::to_string_pretty(&report).expect("serialises").as_bytes(),
    )?;
    stage("train", t);

    let t = Instant::now();
    let mut calibration = crate::calibrate::calibrate(scenario, &model, &calibration_data, &cfg.splits, cfg.pool_min)?;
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
        &[&model, &cv],
        &calibration_data,
        &test_data,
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
        &model,
        &calibration_data,
        &test_data,
        cfg.eps[0],
        scenario.dt,
        &out.join("prediction_band.png"),
    )?;
    let mse = test_mse(&test_data, &[&model, &cv], &out.join("test_mse.json"))?;
    let resampled = resampled_coverage("simulated", &[&model, &cv], &calibration_data, &test_data, &cfg.eps)?;
    write_csv(&out.join("coverage_resampled.csv"), &resampled)?;
    drop((calibration_data, test_data));
    let mut open_loop_rows = cov_rows.clone();
    let mut open_loop_resampled = resampled.clone();
    // Logged under their stage (before its timing line), not after the later ones.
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
    stage("calibrate+coverage", t);

    let t = Instant::now();
    let name = ScenarioStamp::of(scenario).name;
    let PlatoonStudies {
        joint,
        mut online,
        mut online_curves,
    } = platoon_studies(&name, scenario, &cfg.splits, &model, &calibration, &cfg.eps)?;
    stage("platoons+online", t);

    let t = Instant::now();
    let tools = Toolbox::trained(scenario.clone(), model, calibration);
    // The reproduction owns its folders: the last run's sweep settings are not a conflict.
    crate::sweep::forget_settings(out)?;
    let (mut episodes, mut timings) = sweep_with_bar(&tools, &cfg.policies, &cfg.eps, cfg.seeds, out)?;
    let sweep_seconds = t.elapsed().as_secs_f64();
    eprintln!(
        "sweep: {} episodes, {:.0} episodes/s",
        episodes.len(),
        episodes.len() as f64 / sweep_seconds.max(1e-9)
    );
    stage("sweep", t);
    let t = Instant::now();
    let seed_list: Vec<u64> = (0..cfg.seeds as u64).map(|s| SWEEP_SEED_BASE + s).collect();
    let crate::risk::RiskRun {
        summary,
        markdown,
        risk,
        online: online_risk,
        tests: risk_tests,
        ..
    } = crate::risk::write_risk_run(
        &tools,
        &cfg.eps,
        cfg.risk_episodes,
        &seed_list,
        out,
        &mut episodes,
        &mut timings,
    )?;
    let missed: usize = summary.iter().map(|r| r.missed_candidates).sum();
    eprintln!(
        "sweep: {missed} planned candidates missed in {} episodes",
        episodes.len()
    );
    stage("risk", t);
    let t = Instant::now();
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
    let mut recordings = Vec::new();
    for name in &cfg.policies {
        let mut policy = tools.policy(name, cfg.eps[0])?;
        let mut rec = confmerge_env::Recording::new(FIGURE_SEED);
        run_episode(scenario, policy.as_mut(), cfg.eps[0], FIGURE_SEED, &mut [&mut rec])?;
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
            let (rows, curves) = ngsim_shift_study(path, cfg.splits.seed, &cfg.train, &cfg.eps)?;
            online.extend(rows);
            online_curves.extend(curves);
            stage("ngsim", t);
        } else {
            eprintln!(
                "ngsim: {} not found; the real-data study is skipped (confmerge coverage --ngsim PATH --out DIR runs it)",
                path.display()
            );
        }
    }
    write_file(
        &out.join("open_loop.md"),
        open_loop_markdown(&open_loop_rows, &open_loop_resampled, cfg.eps[0]).as_bytes(),
    )?;
    write_online(out, &online, &online_curves)?;
    write_csv(&out.join("joint.csv"), &joint)?;
    write_csv(&run.join("timing_stages.csv"), &times)?;
    write_file(&run.join("RUN.md"), run_info(out).as_bytes())?;
    Ok(ReproduceOutput {
        summary,
        markdown,
        times,
        joint,
        online,
        online_curves,
        risk,
        online_risk,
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

/// The shift cases of the suite: (scenario the model and calibration are made for, scenario
/// they are deployed in).
pub const SHIFT_CASES: [(&str, &str); 2] = [("paper", "peak"), ("paper", "inflow")];

/// The whole benchmark: [`reproduce`] of `paper` into `cfg.out` (the NGSIM study included), of
/// every other preset into `OUT/scenarios/<name>/` (each with its own model and calibration,
/// the same seeds for every policy), the [`SHIFT_CASES`] (a preset's model and calibration
/// deployed in another, into `OUT/scenarios/<from>-in-<to>/`), and the table of them all
/// (`scenarios.csv`, `scenarios.md`).
pub fn reproduce_suite(cfg: &ReproduceConfig) -> Result<ReproduceOutput, HarnessError> {
    let mut rows = Vec::new();
    let mut times = Vec::new();
    let mut main = None;
    let (mut joint, mut online, mut online_curves) = (Vec::new(), Vec::new(), Vec::new());
    let mut risk = String::from(crate::risk::RISK_TABLE_HEADER);
    let mut online_risk = String::from(crate::risk::ONLINE_RISK_TABLE_HEADER);
    // Each scenario's risk choices, for the shift cases that deploy them elsewhere.
    let mut risk_choices: Vec<(&str, Vec<(f64, f64)>)> = Vec::new();
    for preset in confmerge_env::PRESETS {
        let scenario = (preset.build)();
        eprintln!("== scenario {}: {}", preset.name, preset.description);
        let output = if preset.name == "paper" {
            reproduce(cfg, &scenario)?
        } else {
            let sub = ReproduceConfig {
                out: scenario_dir(&cfg.out, preset.name),
                ngsim: None,
                ..cfg.clone()
            };
            reproduce(&sub, &scenario)?
        };
        rows.extend(
            output
                .summary
                .iter()
                .map(|r| ScenarioRow::of(preset.name, preset.name, r)),
        );
        times.extend(output.times.iter().map(|t| StageTimes {
            stage: format!("{}: {}", preset.name, t.stage),
            ..t.clone()
        }));
        joint.extend(output.joint.iter().cloned());
        risk.push_str(&output.risk);
        online_risk.push_str(&output.online_risk);
        risk_choices.push((preset.name, crate::risk::chosen_scales(&output.risk_tests)));
        online.extend(output.online.iter().cloned());
        online_curves.extend(output.online_curves.iter().cloned());
        if preset.name == "paper" {
            main = Some(output);
        }
    }
    for (from, to) in SHIFT_CASES {
        let start = Instant::now();
        eprintln!("== shift: {from}'s model and calibration in {to}");
        let model_dir = if from == "paper" {
            cfg.out.clone()
        } else {
            scenario_dir(&cfg.out, from)
        };
        let deployed = (confmerge_env::preset(to)?.build)();
        let tools = Toolbox::load_for(deployed.clone(), &model_dir, true)?;
        let out = scenario_dir(&cfg.out, &format!("{from}-in-{to}"));
        create_dir(&out)?;
        crate::sweep::forget_settings(&out)?;
        let (mut episodes, mut timings) = sweep_with_bar(&tools, &cfg.policies, &cfg.eps, cfg.seeds, &out)?;
        // The risk choices made in `from`, deployed in `to`: the fixed scales, and the online
        // rule starting from them.
        let choices = risk_choices
            .iter()
            .find(|(name, _)| *name == from)
            .map(|(_, c)| c.clone())
            .unwrap_or_default();
        let seed_list: Vec<u64> = (0..cfg.seeds as u64).map(|s| SWEEP_SEED_BASE + s).collect();
        let (rules, runs) = crate::risk::deploy_risk_choices(&tools, &choices, &seed_list)?;
        for (episode, timing) in runs {
            episodes.push(episode);
            timings.push(timing);
        }
        let (summary, _) = write_sweep_tables(
            &out,
            &episodes,
            &timings,
            &SummaryContext::from_config(&deployed),
            tools.shift.as_deref(),
        )?;
        rows.extend(summary.iter().map(|r| ScenarioRow::of(to, from, r)));
        write_csv(&out.join("risk_online.csv"), &rules)?;
        online_risk.push_str(&crate::risk::online_table_rows(
            &format!("{from} in {to}"),
            &rules,
            &summary,
        ));
        times.push(StageTimes {
            stage: format!("{from}-in-{to}: sweep"),
            seconds: start.elapsed().as_secs_f64(),
            peak_rss_mb: crate::run_info::peak_rss_mb(),
        });
        let start = Instant::now();
        let PlatoonStudies {
            online: shift_rows,
            online_curves: shift_curves,
            ..
        } = platoon_studies(
            &format!("{from} in {to}"),
            &deployed,
            &cfg.splits,
            &*tools.model,
            &tools.calibration,
            &cfg.eps,
        )?;
        write_online(&out, &shift_rows, &shift_curves)?;
        online.extend(shift_rows);
        online_curves.extend(shift_curves);
        times.push(StageTimes {
            stage: format!("{from}-in-{to}: online"),
            seconds: start.elapsed().as_secs_f64(),
            peak_rss_mb: crate::run_info::peak_rss_mb(),
        });
    }
    let start = Instant::now();
    eprintln!("== shield: stand-in agents without and with the conformal safety shield, in paper");
    let shield_out = scenario_dir(&cfg.out, "shield");
    create_dir(&shield_out)?;
    let tools = Toolbox::load((confmerge_env::preset("paper")?.build)(), &cfg.out)?;
    let agents: Vec<String> = agent_policy_names().iter().map(|s| s.to_string()).collect();
    crate::sweep::forget_settings(&shield_out)?;
    let (episodes, timings) = sweep_with_bar(&tools, &agents, &cfg.eps, cfg.seeds, &shield_out)?;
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
    )?;
    times.push(StageTimes {
        stage: "shield: sweep".to_string(),
        seconds: start.elapsed().as_secs_f64(),
        peak_rss_mb: crate::run_info::peak_rss_mb(),
    });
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
    let headline = |study: &str| study == "paper" || study.starts_with("ngsim") || study.contains(" in ");
    let rows_shown: Vec<OnlineRow> = online.into_iter().filter(|r| headline(&r.study)).collect();
    write_file(&cfg.out.join("online.md"), online_markdown(&rows_shown).as_bytes())?;
    let shown: Vec<OnlineCurveRow> = online_curves.into_iter().filter(|c| headline(&c.study)).collect();
    crate::plots::online_coverage(&shown, cfg.eps[0], &cfg.out.join("online_coverage.png"))?;
    let run = crate::output::run_dir(&cfg.out);
    create_dir(&run)?;
    write_csv(&run.join("timing_suite.csv"), &times)?;
    let total: f64 = times.iter().map(|t| t.seconds).sum();
    eprintln!("suite: {total:.1} s of stages");
    // Last: it lists every file written above.
    let manifest = crate::output::manifest(&cfg.out)?;
    write_file(&cfg.out.join(crate::output::MANIFEST), manifest.as_bytes())?;
    let mut main = main.expect("paper is a preset");
    main.markdown = format!("{}\n{}", main.markdown, scenarios_markdown(&rows));
    Ok(main)
}
