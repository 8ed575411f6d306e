//! Closed-loop episodes and sweeps.

use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;

use confmerge_baselines::*;
use confmerge_env::{MergeEnv, Recording, ScenarioConfig};
use confmerge_predict::LstmPredictor;

use crate::stats::{bootstrap_mean, wilson};

/// Errors of the harness.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    #[error("unknown policy `{0}` (known: conformal, naive, gaussian, oracle, gap-acceptance)")]
    UnknownPolicy(String),
    #[error(transparent)]
    Bound(#[from] BoundError),
    #[error(transparent)]
    Env(#[from] confmerge_env::EnvError),
    #[error(transparent)]
    Predict(#[from] confmerge_predict::PredictError),
    #[error("cannot write {path}: {reason}")]
    Write { path: String, reason: String },
    #[error("{path}: {reason}")]
    Calibration { path: String, reason: String },
}

/// Policy names the harness can build.
pub const POLICY_NAMES: [&str; 5] = ["conformal", "naive", "gaussian", "oracle", "gap-acceptance"];

/// What policies are built from: the trained model and its calibration scores.
#[derive(Clone, Debug)]
pub struct Toolbox {
    pub config: ScenarioConfig,
    pub model: Arc<LstmPredictor>,
    pub calibration: Arc<CalibrationTable>,
}

impl Toolbox {
    /// Loads `model.json` and `calibration.json` from `dir` (as written by `reproduce`).
    pub fn load(config: ScenarioConfig, dir: &std::path::Path) -> Result<Self, HarnessError> {
        let model = LstmPredictor::load(&dir.join("model.json"))?;
        let path = dir.join("calibration.json");
        let bad = |reason: String| HarnessError::Calibration {
            path: path.display().to_string(),
            reason,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| bad(e.to_string()))?;
        let calibration: CalibrationTable =
            serde_json::from_str(&text).map_err(|e| bad(format!("not a valid calibration file: {e}")))?;
        if calibration.scores.len() != calibration.steps * calibration.num_candidates
            || calibration
                .scores
                .iter()
                .any(|s| s.iter().any(|v| !v.is_finite() || *v < 0.0) || s.windows(2).any(|w| w[0] > w[1]))
        {
            return Err(bad("calibration table is inconsistent or holds invalid scores".into()));
        }
        if calibration.num_candidates != model.layout.num_candidates
            || calibration.num_candidates != config.num_candidates
        {
            return Err(bad(format!(
                "calibration has {} candidates, the model {} and the scenario {}",
                calibration.num_candidates, model.layout.num_candidates, config.num_candidates
            )));
        }
        Ok(Self {
            config,
            model: Arc::new(model),
            calibration: Arc::new(calibration),
        })
    }

    /// Builds policy `name` at miscoverage `eps` (ignored by policies without a bound).
    pub fn policy(&self, name: &str, eps: f64) -> Result<Box<dyn MergePolicy>, HarnessError> {
        let limits = PlannerLimits::from_config(&self.config);
        let bound = |kind| BoundTable::new(kind, &self.calibration).map(Arc::new);
        Ok(match name {
            "conformal" => Box::new(PlannerPolicy::new(
                name,
                &*self.model,
                bound(BoundKind::Conformal { eps })?,
                limits,
            )),
            "gaussian" => Box::new(PlannerPolicy::new(
                name,
                &*self.model,
                bound(BoundKind::Gaussian { eps })?,
                limits,
            )),
            "naive" => Box::new(PlannerPolicy::new(name, &*self.model, bound(BoundKind::None)?, limits)),
            "oracle" => Box::new(OraclePolicy::new(limits)),
            "gap-acceptance" => {
                let cands = (0..self.config.num_candidates)
                    .map(|l| self.config.candidate_position(l))
                    .collect();
                Box::new(GapAcceptancePolicy::new(cands, self.config.delta + 0.5))
            }
            other => return Err(HarnessError::UnknownPolicy(other.to_string())),
        })
    }

    /// A fingerprint of the model, calibration and scenario, so that cached sweep cells are
    /// reused only for exactly these inputs.
    pub fn fingerprint(&self) -> String {
        let text = format!(
            "{}{}{}",
            self.model.to_json(),
            serde_json::to_string(&*self.calibration).expect("serialises"),
            serde_json::to_string(&self.config).expect("serialises")
        );
        confmerge_env::fnv1a_hex(text.into_bytes())
    }

    /// Whether a policy uses `eps` (the others are run once).
    pub fn uses_eps(name: &str) -> bool {
        matches!(name, "conformal" | "gaussian")
    }
}

/// One closed-loop episode's row (deterministic).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct EpisodeRow {
    pub policy: String,
    pub eps: f64,
    pub seed: u64,
    pub merged: bool,
    pub merge_time: f64,
    pub candidate: i64,
    pub min_headway: f64,
    pub violation: bool,
    pub collision: bool,
    pub failed_merge: bool,
    pub truncated: bool,
    pub energy: f64,
    pub infeasible_steps: usize,
    pub predictions: usize,
    pub covered: usize,
    pub coverage: f64,
    pub bounds_monotone: bool,
}

/// Timing of one episode (not deterministic; kept apart).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TimingRow {
    pub policy: String,
    pub eps: f64,
    pub seed: u64,
    pub planner_calls: usize,
    pub planner_us_per_call: f64,
    pub episode_ms: f64,
}

/// Runs one episode of `policy` on `seed`; with `recording`, records every step.
pub fn run_episode(
    cfg: &ScenarioConfig,
    policy: &mut dyn MergePolicy,
    eps: f64,
    seed: u64,
    mut recording: Option<&mut Recording>,
) -> Result<(EpisodeRow, TimingRow), HarnessError> {
    let start = std::time::Instant::now();
    let mut env = MergeEnv::new(cfg.clone())?;
    env.reset(seed);
    policy.reset(&env.world().traffic());
    if let Some(r) = recording.as_deref_mut() {
        r.capture(env.world());
    }
    let mut energy = 0.0;
    let out = loop {
        let world = env.world();
        let traffic = world.traffic();
        let cmd = policy.act(&traffic, policy.privileged().then_some(world));
        let on_ramp = world.cav().lane == confmerge_env::CavLane::Ramp;
        let out = env.step_command(cmd.accel, cmd.merge).expect("episode not done");
        if on_ramp {
            energy += env.world().cav().u.powi(2) * cfg.dt;
        }
        if let Some(r) = recording.as_deref_mut() {
            r.capture(env.world());
        }
        if out.terminated || out.truncated {
            break out;
        }
    };
    let diag = policy.diagnostics();
    if let Some(r) = recording {
        r.plans = diag.plans.clone();
    }
    // Closed-loop coverage: the true arrival (observed by the end) inside [mu - C, mu + C].
    let traffic = env.world().traffic();
    let (mut total, mut covered) = (0usize, 0usize);
    for p in &diag.predictions {
        if let Some(tau) = traffic.arrival(p.hdv as usize, p.candidate as usize) {
            total += 1;
            covered += ((tau - p.arrival).abs() <= p.margin) as usize;
        }
    }
    let info = out.info;
    let row = EpisodeRow {
        policy: policy.name(),
        eps,
        seed,
        merged: info.merged,
        merge_time: info.merge_time,
        candidate: info.merge_candidate,
        min_headway: info.min_headway,
        violation: info.violation,
        collision: info.collision,
        failed_merge: info.failed_merge,
        truncated: out.truncated,
        energy,
        infeasible_steps: diag.infeasible_steps,
        predictions: total,
        covered,
        coverage: if total > 0 {
            covered as f64 / total as f64
        } else {
            f64::NAN
        },
        bounds_monotone: diag.bounds_monotone,
    };
    let timing = TimingRow {
        policy: policy.name(),
        eps,
        seed,
        planner_calls: diag.planner_calls,
        planner_us_per_call: 1e6 * diag.planner_seconds / diag.planner_calls.max(1) as f64,
        episode_ms: 1e3 * start.elapsed().as_secs_f64(),
    };
    Ok((row, timing))
}

/// One cell of a sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    pub policy: String,
    pub eps: f64,
}

/// The cells for `policies x eps` (policies without a bound once, with `eps = NaN`).
pub fn cells(policies: &[String], eps: &[f64]) -> Vec<Cell> {
    let mut out = Vec::new();
    for p in policies {
        if Toolbox::uses_eps(p) {
            for &e in eps {
                out.push(Cell {
                    policy: p.clone(),
                    eps: e,
                });
            }
        } else {
            out.push(Cell {
                policy: p.clone(),
                eps: f64::NAN,
            });
        }
    }
    out
}

/// Runs `seeds` episodes of one cell in parallel (same seeds for every policy).
pub fn run_cell(tools: &Toolbox, cell: &Cell, seeds: &[u64]) -> Result<Vec<(EpisodeRow, TimingRow)>, HarnessError> {
    let eps = if cell.eps.is_nan() { 0.1 } else { cell.eps };
    tools.policy(&cell.policy, eps)?; // fail fast on a bad name or eps
    seeds
        .par_iter()
        .map_init(
            || tools.policy(&cell.policy, eps).expect("checked above"),
            |policy, &seed| run_episode(&tools.config, policy.as_mut(), cell.eps, seed, None),
        )
        .collect()
}

/// Summary of one cell.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SummaryRow {
    pub policy: String,
    pub eps: f64,
    pub episodes: usize,
    pub success_rate: f64,
    pub success_lo: f64,
    pub success_hi: f64,
    pub violation_rate: f64,
    pub violation_lo: f64,
    pub violation_hi: f64,
    pub collision_rate: f64,
    pub collision_lo: f64,
    pub collision_hi: f64,
    pub mean_merge_time: f64,
    pub merge_time_lo: f64,
    pub merge_time_hi: f64,
    pub mean_energy: f64,
    pub closed_loop_coverage: f64,
    pub mean_infeasible_steps: f64,
    pub monotone_fraction: f64,
}

pub fn summarise(rows: &[EpisodeRow]) -> SummaryRow {
    let n = rows.len();
    let count = |f: &dyn Fn(&EpisodeRow) -> bool| rows.iter().filter(|r| f(r)).count();
    let success = count(&|r| r.merged && !r.collision);
    let violation = count(&|r| r.violation || r.collision);
    let collision = count(&|r| r.collision);
    let merge_times: Vec<f64> = rows.iter().filter(|r| r.merged).map(|r| r.merge_time).collect();
    let energies: Vec<f64> = rows.iter().map(|r| r.energy).collect();
    let mt = merge_times.iter().sum::<f64>() / merge_times.len().max(1) as f64;
    let (mt_lo, mt_hi) = bootstrap_mean(&merge_times, 11);
    let (covered, total) = rows.iter().fold((0, 0), |(c, t), r| (c + r.covered, t + r.predictions));
    let (s_lo, s_hi) = wilson(success, n);
    let (v_lo, v_hi) = wilson(violation, n);
    let (c_lo, c_hi) = wilson(collision, n);
    SummaryRow {
        policy: rows.first().map_or(String::new(), |r| r.policy.clone()),
        eps: rows.first().map_or(f64::NAN, |r| r.eps),
        episodes: n,
        success_rate: success as f64 / n.max(1) as f64,
        success_lo: s_lo,
        success_hi: s_hi,
        violation_rate: violation as f64 / n.max(1) as f64,
        violation_lo: v_lo,
        violation_hi: v_hi,
        collision_rate: collision as f64 / n.max(1) as f64,
        collision_lo: c_lo,
        collision_hi: c_hi,
        mean_merge_time: mt,
        merge_time_lo: mt_lo,
        merge_time_hi: mt_hi,
        mean_energy: energies.iter().sum::<f64>() / n.max(1) as f64,
        closed_loop_coverage: if total > 0 {
            covered as f64 / total as f64
        } else {
            f64::NAN
        },
        mean_infeasible_steps: rows.iter().map(|r| r.infeasible_steps as f64).sum::<f64>() / n.max(1) as f64,
        monotone_fraction: rows.iter().filter(|r| r.bounds_monotone).count() as f64 / n.max(1) as f64,
    }
}

/// Rows as CSV with a header row.
pub fn to_csv<T: Serialize>(rows: &[T]) -> Result<Vec<u8>, csv::Error> {
    let mut w = csv::Writer::from_writer(Vec::new());
    for r in rows {
        w.serialize(r)?;
    }
    w.into_inner().map_err(|e| e.into_error().into())
}

/// Writes CSV rows atomically.
pub fn write_csv<T: Serialize>(path: &std::path::Path, rows: &[T]) -> Result<(), HarnessError> {
    let bytes = to_csv(rows).map_err(|e| HarnessError::Write {
        path: path.display().to_string(),
        reason: e.to_string(),
    })?;
    write_file(path, &bytes)
}

/// Creates an output folder (and its parents).
pub fn create_dir(path: &std::path::Path) -> Result<(), HarnessError> {
    std::fs::create_dir_all(path).map_err(|e| HarnessError::Write {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
}

pub fn write_file(path: &std::path::Path, bytes: &[u8]) -> Result<(), HarnessError> {
    confmerge_env::write_atomic(path, bytes).map_err(|e| HarnessError::Write {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
}
