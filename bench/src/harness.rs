//! Closed-loop episodes and sweeps.

use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;

use confmerge_baselines::*;
use confmerge_env::{CavLane, MergeEnv, Recording, ScenarioConfig};
use confmerge_predict::LstmPredictor;

use crate::stats::{bootstrap_mean, mcnemar_exact, quantile, wilson};

/// Errors of the harness.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Bound(#[from] BoundError),
    #[error(transparent)]
    Env(#[from] confmerge_env::EnvError),
    #[error(transparent)]
    Predict(#[from] confmerge_predict::PredictError),
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot make {path}: {reason}")]
    Render { path: String, reason: String },
    #[error("cannot read the calibration {path}: {source}")]
    CalibrationRead {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a valid calibration file: {source}")]
    CalibrationParse {
        path: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {reason}")]
    Calibration { path: String, reason: String },
}

/// The code an episode's result depends on: the crate version and a hash of the source of
/// every crate of the pipeline and of `Cargo.lock` (made by `build.rs`).
pub const CODE_VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), "+", env!("CONFMERGE_CODE_HASH"));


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
        let text = std::fs::read_to_string(&path).map_err(|source| HarnessError::CalibrationRead {
            path: path.display().to_string(),
            source,
        })?;
        let calibration: CalibrationTable =
            serde_json::from_str(&text).map_err(|source| HarnessError::CalibrationParse {
                path: path.display().to_string(),
                source,
            })?;
        if calibration.scores.len() != calibration.steps * calibration.num_candidates
            || calibration.counts.len() != calibration.scores.len()
            || calibration.pooled_from.len() != calibration.scores.len()
            || calibration
                .counts
                .iter()
                .zip(&calibration.scores)
                .any(|(&k, s)| k != s.len())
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

    /// Builds policy `name` of the registry ([`POLICIES`]) at miscoverage `eps` (given only to
    /// policies that use it; ignored by the others), with its default parameters.
    pub fn policy(&self, name: &str, eps: f64) -> Result<Box<dyn MergePolicy>, HarnessError> {
        self.policy_with(name, Some(eps), &[])
    }

    /// Builds policy `name` with `eps` (`None` for policies without one) and parameters
    /// `params` (`name = value` pairs over the defaults of its [`PolicySpec`]).
    pub fn policy_with(
        &self,
        name: &str,
        eps: Option<f64>,
        params: &[(String, f64)],
    ) -> Result<Box<dyn MergePolicy>, HarnessError> {
        let spec = policy_spec(name)?;
        let eps = if spec.uses_eps {
            Some(check_eps(eps.ok_or_else(|| PolicyError::MissingEps(name.into()))?)?)
        } else {
            None
        };
        let values = spec.param_values(params)?;
        let inputs = PolicyInputs {
            config: &self.config,
            predictor: &*self.model,
            calibration: &self.calibration,
            eps,
            params: &values,
        };
        Ok((spec.build)(&inputs)?)
    }

    /// A fingerprint of everything a sweep cell depends on besides its policy and seeds: the
    /// model, the calibration, the scenario and the code ([`CODE_VERSION`]), so that cached
    /// cells are reused only for exactly these inputs.
    pub fn fingerprint(&self) -> String {
        self.fingerprint_with_code(CODE_VERSION)
    }

    /// [`Toolbox::fingerprint`] for code version `code`.
    pub fn fingerprint_with_code(&self, code: &str) -> String {
        let text = format!(
            "{}{}{}{code}",
            self.model.to_json(),
            serde_json::to_string(&*self.calibration).expect("serialises"),
            serde_json::to_string(&self.config).expect("serialises")
        );
        confmerge_env::fnv1a_hex(text.into_bytes())
    }

    /// Whether a policy uses `eps` (the others are run once); unknown names do not.
    pub fn uses_eps(name: &str) -> bool {
        policy_spec(name).is_ok_and(|s| s.uses_eps)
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
    /// Realised smallest `|T_m - tau_n|` at the merge candidate, s (`NaN` without a settled merge).
    pub min_headway: f64,
    pub violation: bool,
    pub collision: bool,
    pub failed_merge: bool,
    pub truncated: bool,
    /// Steps that crossed the candidate the command headed for without merging there (a plan
    /// not executed as planned).
    pub missed_candidates: usize,
    /// Smallest time to collision between the merged CAV and its neighbours until the merge
    /// record settled, s (`inf` if they never closed in, `NaN` without a merge).
    pub min_ttc: f64,
    pub energy: f64,
    pub infeasible_steps: usize,
    /// Predictions of the two HDVs next to the slot over the steps of the final plan, with a
    /// finite margin and an observed truth; `decision_covered` of them held the truth.
    pub decision_predictions: usize,
    pub decision_covered: usize,
    /// Such predictions whose truth was never observed (the HDV had not reached the candidate
    /// when the episode ended).
    pub decision_unobserved: usize,
    /// Such predictions with an infinite margin (always "covered"; counted apart).
    pub decision_infinite: usize,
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

/// Coverage of the predictions that decided the merge (see [`EpisodeRow`]'s `decision_*`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DecisionCoverage {
    pub predictions: usize,
    pub covered: usize,
    pub unobserved: usize,
    pub infinite: usize,
}

/// Coverage at the decision: over the final plan (the trailing run of decisions at the merge
/// candidate with the same two neighbours), each neighbour's predicted arrival against the
/// truth in `arrival(hdv, candidate)` (`None` when never observed). Observed arrivals were no
/// predictions and are left out.
pub fn decision_coverage(
    decisions: &[Decision],
    merge_candidate: Option<usize>,
    arrival: impl Fn(usize, usize) -> Option<f64>,
) -> DecisionCoverage {
    let mut out = DecisionCoverage::default();
    let (Some(l), Some(last)) = (merge_candidate, decisions.last()) else {
        return out;
    };
    let slot = |d: &Decision| (d.candidate, d.leader.map(|n| n.hdv), d.follower.map(|n| n.hdv));
    if last.candidate as usize != l {
        return out;
    }
    for d in decisions.iter().rev().take_while(|d| slot(d) == slot(last)) {
        for n in [d.leader, d.follower].into_iter().flatten().filter(|n| !n.observed) {
            if n.margin.is_infinite() {
                out.infinite += 1;
            } else if let Some(tau) = arrival(n.hdv as usize, l) {
                out.predictions += 1;
                out.covered += ((tau - n.arrival).abs() <= n.margin) as usize;
            } else {
                out.unobserved += 1;
            }
        }
    }
    out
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
    let mut missed_candidates = 0;
    let mut min_ttc = f64::NAN;
    let out = loop {
        let world = env.world();
        let traffic = world.traffic();
        let cmd = policy.act(&traffic, policy.privileged().then_some(world));
        let before = world.cav();
        let out = env.step_command(cmd.accel, cmd.merge).expect("episode not done");
        let world = env.world();
        if before.lane == CavLane::Ramp {
            energy += world.cav().u.powi(2) * cfg.dt;
        }
        missed_candidates += missed_target(&cmd, &before, world) as usize;
        // After the merge until the record settles (the episode ends there).
        if let Some(ttc) = world.traffic().cav_time_to_collision() {
            min_ttc = if min_ttc.is_nan() { ttc } else { min_ttc.min(ttc) };
        }
        if let Some(r) = recording.as_deref_mut() {
            r.capture(world);
        }
        if out.terminated || out.truncated {
            break out;
        }
    };
    let diag = policy.diagnostics();
    if let Some(r) = recording {
        r.plans = diag.plans.clone();
    }
    let traffic = env.world().traffic();
    let info = out.info;
    let decisions = decision_coverage(
        &diag.decisions,
        info.merged.then_some(info.merge_candidate as usize),
        |n, l| traffic.arrival(n, l),
    );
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
        missed_candidates,
        min_ttc,
        energy,
        infeasible_steps: diag.infeasible_steps,
        decision_predictions: decisions.predictions,
        decision_covered: decisions.covered,
        decision_unobserved: decisions.unobserved,
        decision_infinite: decisions.infinite,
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
    let eps = (!cell.eps.is_nan()).then_some(cell.eps);
    tools.policy_with(&cell.policy, eps, &[])?; // fail fast on a bad name or eps
    seeds
        .par_iter()
        .map_init(
            || tools.policy_with(&cell.policy, eps, &[]).expect("checked above"),
            |policy, &seed| run_episode(&tools.config, policy.as_mut(), cell.eps, seed, None),
        )
        .collect()
}

/// What a summary needs of the scenario.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SummaryContext {
    /// Headway threshold of eq. (5), s.
    pub delta: f64,
    /// Episode length, s: a failed merge counts as merging at this time in `mean_merge_time_all`.
    pub time_limit: f64,
}

impl SummaryContext {
    pub fn from_config(cfg: &ScenarioConfig) -> Self {
        Self {
            delta: cfg.delta,
            time_limit: cfg.time_limit,
        }
    }
}

/// Summary of one cell. Empty (`None`) where a statistic has no data or no meaning (coverage
/// for a policy without a bound, headways without a merge).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SummaryRow {
    pub policy: String,
    pub eps: Option<f64>,
    pub episodes: usize,
    /// Merged without collision.
    pub success_rate: f64,
    pub success_lo: f64,
    pub success_hi: f64,
    /// Headway `<= delta` or a collision (eq. (5) broken).
    pub violation_rate: f64,
    pub violation_lo: f64,
    pub violation_hi: f64,
    /// Settled headway `<= delta`, collisions aside.
    pub headway_below_delta_rate: f64,
    /// Settled headway `< delta / 2`, collisions aside.
    pub headway_below_half_delta_rate: f64,
    pub collision_rate: f64,
    pub collision_lo: f64,
    pub collision_hi: f64,
    /// Percentiles of the realised minimum merge headway over merged episodes (a collision
    /// counts as 0), s.
    pub headway_p01: Option<f64>,
    pub headway_p05: Option<f64>,
    pub headway_p50: Option<f64>,
    /// Percentiles of the minimum time to collision after the merge, s.
    pub min_ttc_p05: Option<f64>,
    pub min_ttc_p50: Option<f64>,
    /// Mean merge time over successful merges, s, with its bootstrap 95% interval.
    pub mean_merge_time: Option<f64>,
    pub merge_time_lo: Option<f64>,
    pub merge_time_hi: Option<f64>,
    /// Mean merge time over every episode, an episode without a successful merge counted at
    /// the time limit, s: the figure failures cannot flatter.
    pub mean_merge_time_all: f64,
    pub merge_time_all_lo: f64,
    pub merge_time_all_hi: f64,
    pub mean_energy: f64,
    pub missed_candidates: usize,
    pub mean_infeasible_steps: f64,
    pub monotone_fraction: f64,
    /// Coverage of the predictions that decided the merge (finite margins, observed truths).
    pub decision_coverage: Option<f64>,
    pub decision_predictions: usize,
    pub decision_unobserved: usize,
    pub decision_infinite: usize,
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

fn violated(r: &EpisodeRow) -> bool {
    r.violation || r.collision
}

/// Merge time with failures counted at the time limit.
fn merge_time_or_limit(r: &EpisodeRow, ctx: &SummaryContext) -> f64 {
    if success(r) {
        r.merge_time
    } else {
        ctx.time_limit
    }
}

pub fn summarise(rows: &[EpisodeRow], ctx: &SummaryContext) -> SummaryRow {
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
    let (mt_lo, mt_hi) = bootstrap_mean(&merge_times, BOOTSTRAP_SEED);
    let (all_lo, all_hi) = bootstrap_mean(&all_times, BOOTSTRAP_SEED);
    let total = |f: fn(&EpisodeRow) -> usize| rows.iter().map(f).sum::<usize>();
    let decisions = total(|r| r.decision_predictions);
    let bounded = rows
        .first()
        .is_some_and(|r| policy_spec(&r.policy).is_ok_and(|s| s.keeps_margin));
    let (s_lo, s_hi) = wilson(successes, n);
    let (v_lo, v_hi) = wilson(violations, n);
    let (c_lo, c_hi) = wilson(collisions, n);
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
        decision_coverage: some_if(
            bounded && decisions > 0,
            total(|r| r.decision_covered) as f64 / decisions.max(1) as f64,
        ),
        decision_predictions: decisions,
        decision_unobserved: total(|r| r.decision_unobserved),
        decision_infinite: total(|r| r.decision_infinite),
    }
}

/// One policy against a reference policy on the same seeds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PairedRow {
    pub policy: String,
    pub eps: Option<f64>,
    pub reference: String,
    /// Seeds both ran.
    pub seeds: usize,
    /// Seeds on which both merged successfully.
    pub both_merged: usize,
    /// Mean of (policy - reference) merge time over `both_merged`, s, with its bootstrap 95%
    /// interval.
    pub merge_time_diff: Option<f64>,
    pub merge_time_diff_lo: Option<f64>,
    pub merge_time_diff_hi: Option<f64>,
    /// Violation rate of the policy minus the reference's, with its paired bootstrap 95% interval.
    pub violation_diff: f64,
    pub violation_diff_lo: f64,
    pub violation_diff_hi: f64,
    /// Discordant seeds: only the policy violated / only the reference did.
    pub only_policy_violated: usize,
    pub only_reference_violated: usize,
    /// Exact McNemar two-sided p-value of equal violation rates.
    pub mcnemar_p: f64,
}

/// `policy` against `reference` on the seeds they share.
pub fn paired(policy: &[EpisodeRow], reference: &[EpisodeRow]) -> PairedRow {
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
    let (t_lo, t_hi) = bootstrap_mean(&time_diffs, BOOTSTRAP_SEED);
    let (v_lo, v_hi) = bootstrap_mean(&viol_diffs, BOOTSTRAP_SEED);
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
        source: e.into(),
    })?;
    write_file(path, &bytes)
}

/// Creates an output folder (and its parents).
pub fn create_dir(path: &std::path::Path) -> Result<(), HarnessError> {
    std::fs::create_dir_all(path).map_err(|source| HarnessError::Write {
        path: path.display().to_string(),
        source,
    })
}

pub fn write_file(path: &std::path::Path, bytes: &[u8]) -> Result<(), HarnessError> {
    confmerge_env::write_atomic(path, bytes).map_err(|source| HarnessError::Write {
        path: path.display().to_string(),
        source,
    })
}
