//! A policy and a predictor of one's own on the confmerge benchmark, from a crate outside the
//! workspace: the harness's evaluation (`run_policy_episodes`, the rows of `confmerge sweep`),
//! its split-conformal calibration (`calibrate_on_scenario`, the code of `calibration.bin`) and
//! its summary and paired tables (`summary_markdown`, the layout of `results/summary.md`).
//!
//! Run from the repository root: `cargo run --release --manifest-path examples/own-policy/Cargo.toml`

use confmerge_baselines::{planner, Command, Diagnostics, MergePolicy, PolicyInputs};
use confmerge_bench::{
    calibrate_on_scenario, paired, run_policy_episodes, summary_markdown, summary_rows, EpisodeRow, HarnessError,
    SummaryContext, Toolbox, SWEEP_SEED_BASE,
};
use confmerge_env::{reaches, ScenarioConfig, Traffic, World, HDV_OBS_DIM};
use confmerge_predict::{Predictor, PredictorStream, SplitSizes, Trajectory};

/// A rule-based merger: cruise at the highway's speed and merge at the first candidate where
/// no HDV is within `gap` metres of the CAV.
#[derive(Debug)]
struct GapRule {
    gap: f64,
    diagnostics: Diagnostics,
}

impl MergePolicy for GapRule {
    fn name(&self) -> String {
        "gap-rule".into()
    }

    fn reset(&mut self, _traffic: &Traffic<'_>) {
        self.diagnostics = Diagnostics::fresh(false);
    }

    fn act(&mut self, traffic: &Traffic<'_>, _world: Option<&World>) -> Command {
        let cfg = traffic.cfg;
        // Towards 25 m/s, within the CAV's limits.
        let accel = ((25.0 - traffic.cav.v) / 2.0).clamp(cfg.cav_u_min, cfg.cav_u_max);
        let p_next = traffic.cav_position_after(accel);
        let clear = traffic.hdv_p.iter().all(|&q| (q - p_next).abs() >= self.gap);
        let at_candidate = traffic
            .candidates
            .iter()
            .any(|&c| !reaches(traffic.cav.p, c) && reaches(p_next, c));
        Command {
            accel,
            merge: at_candidate && clear,
            target: None,
        }
    }

    fn diagnostics(&self) -> &Diagnostics {
        &self.diagnostics
    }
}

/// A predictor of one's own: each HDV keeps its speed, slowed by `slowdown` (a pessimist's
/// constant velocity). It predicts the time until each HDV reaches each candidate.
#[derive(Clone, Debug)]
struct DamperPredictor {
    candidates: Vec<f64>,
    slowdown: f64,
}

impl DamperPredictor {
    fn time_to(&self, l: usize, p: f64, v: f64) -> f64 {
        ((self.candidates[l] - p) / (v * self.slowdown).max(0.1)).max(0.0)
    }
}

impl Predictor for DamperPredictor {
    fn name(&self) -> &str {
        "damper"
    }

    fn num_candidates(&self) -> usize {
        self.candidates.len()
    }

    fn predict(&self, trajectory: &Trajectory) -> Vec<f32> {
        // o_n(t) = [.., .., position, speed, ..]: the same features the LSTM reads.
        let mut out = Vec::with_capacity(trajectory.steps() * self.candidates.len());
        for o in &trajectory.obs {
            for l in 0..self.candidates.len() {
                out.push(self.time_to(l, o[2] as f64, o[3] as f64) as f32);
            }
        }
        out
    }

    fn stream(&self) -> Box<dyn PredictorStream> {
        Box::new(DamperStream(self.clone()))
    }
}

/// The closed-loop form: no state, one prediction per HDV and candidate each step.
struct DamperStream(DamperPredictor);

impl PredictorStream for DamperStream {
    fn reset(&mut self, _num_hdvs: usize) {}

    fn step(&mut self, obs: &[[f64; HDV_OBS_DIM]], out: &mut [f64]) {
        let count = self.0.candidates.len();
        for (n, o) in obs.iter().enumerate() {
            for l in 0..count {
                out[n * count + l] = self.0.time_to(l, o[2], o[3]);
            }
        }
    }
}

fn rows(results: Vec<(EpisodeRow, confmerge_bench::TimingRow)>) -> Vec<EpisodeRow> {
    results.into_iter().map(|(row, _)| row).collect()
}

fn main() -> Result<(), HarnessError> {
    let cfg = ScenarioConfig::default();
    let seeds: Vec<u64> = (0..200).map(|i| SWEEP_SEED_BASE + i).collect();
    let eps = 0.1;

    // 1. A policy of one's own, on the benchmark's seeds (the rows `confmerge sweep` writes).
    let own = rows(run_policy_episodes(&cfg, f64::NAN, &seeds, &|| {
        Ok(Box::new(GapRule {
            gap: 12.0,
            diagnostics: Diagnostics::fresh(false),
        }))
    })?);

    // 2. A predictor of one's own, calibrated by the harness's split-conformal code on the
    //    calibration split's episodes (disjoint from the test seeds above) ...
    let predictor = DamperPredictor {
        candidates: (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect(),
        slowdown: 0.9,
    };
    let sizes = SplitSizes {
        calibration: 300,
        ..SplitSizes::default()
    };
    let calibration = calibrate_on_scenario(&cfg, &predictor, &sizes, 0)?;
    // ... driving the paper's planner with the conformal bound (eq. (5) under its bounds).
    let planned = rows(run_policy_episodes(&cfg, eps, &seeds, &|| {
        let inputs = PolicyInputs {
            config: &cfg,
            predictor: &predictor,
            calibration: &calibration,
            eps: Some(eps),
            params: &[],
        };
        Ok(Box::new(planner(
            "conformal-damper",
            "conformal",
            "conformal",
            &inputs,
        )?))
    })?);

    // 3. Beside the reference rows: the registry's naive planner and the paper's planner with
    //    the shipped LSTM, from the reference model of command 1 (results/).
    let tools = Toolbox::load(cfg.clone(), std::path::Path::new("results"))?;
    let reference = |name: &str, e: f64| -> Result<Vec<EpisodeRow>, HarnessError> {
        let eps = confmerge_bench::Toolbox::uses_eps(name).then_some(e);
        Ok(rows(run_policy_episodes(
            &cfg,
            eps.unwrap_or(f64::NAN),
            &seeds,
            &|| tools.policy_with(name, eps, &[]),
        )?))
    };
    let naive = reference("naive", eps)?;
    let conformal = reference("conformal", eps)?;

    // What a CI run checks: every seed has its row, and the planner on the predictor of one's
    // own keeps eq. (5) at least as often as the naive planner does.
    for rows in [&own, &planned, &naive, &conformal] {
        assert_eq!(rows.len(), seeds.len(), "one row per seed");
    }
    let violations = |rows: &[EpisodeRow]| rows.iter().filter(|r| r.violation || r.collision).count();
    assert!(
        violations(&planned) <= violations(&naive),
        "the planner on the damper predictor keeps its bound"
    );

    let mut all = conformal.clone();
    all.extend(naive.iter().cloned());
    all.extend(own.iter().cloned());
    all.extend(planned.iter().cloned());
    let ctx = SummaryContext::from_config(&cfg);
    let pairs = [
        paired(&own, &naive),
        paired(&planned, &naive),
        paired(&planned, &conformal),
    ];
    println!("{}", summary_markdown(&summary_rows(&all, &ctx), &pairs));
    println!(
        "calibration: {} trajectories scored with predictor `{}`",
        calibration.trajectories(),
        predictor.name()
    );
    Ok(())
}
