//! One closed-loop episode and what it measures.

use serde::Serialize;

use confmerge_baselines::{missed_target, Decision, Diagnostics, MergePolicy};
use confmerge_env::{CavLane, MergeEnv, Recording, ScenarioConfig, World};

use crate::error::HarnessError;

/// One closed-loop episode's row (deterministic).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct EpisodeRow {
    /// Registry name of the policy.
    pub policy: String,
    /// Miscoverage of the policy's bound (`NaN` for policies without one).
    pub eps: f64,
    /// Episode seed (the world's random streams).
    pub seed: u64,
    /// The CAV changed into the highway lane.
    pub merged: bool,
    /// Merge time `T_m`, s (interpolated within the step; `NaN` without a merge).
    pub merge_time: f64,
    /// Merge candidate, 0-based (`-1` without a merge).
    pub candidate: i64,
    /// Realised smallest `|T_m - tau_n|` at the merge candidate, s (`NaN` without a settled merge).
    pub min_headway: f64,
    /// The settled headway was `<= delta` (eq. (5) broken).
    pub violation: bool,
    /// Two bodies overlapped in the highway lane.
    pub collision: bool,
    /// The CAV passed the last candidate without merging.
    pub failed_merge: bool,
    /// The episode hit the time limit.
    pub truncated: bool,
    /// Steps that crossed the candidate the command headed for without merging there (a plan
    /// not executed as planned).
    pub missed_candidates: usize,
    /// Smallest time to collision between the merged CAV and its neighbours until the merge
    /// record settled, s (`inf` if they never closed in, `NaN` without a merge).
    pub min_ttc: f64,
    /// `sum u² dt` of the CAV while on the ramp, m²/s³.
    pub energy: f64,
    /// Steps at which the policy found no plan (or no gap) and fell back.
    pub infeasible_steps: usize,
    /// Predictions of the two HDVs next to the slot over the steps of the final plan, with a
    /// finite margin and an observed truth; `decision_covered` of them held the truth.
    pub decision_predictions: usize,
    /// Of `decision_predictions`, those whose interval held the true arrival.
    pub decision_covered: usize,
    /// Such predictions whose truth was never observed (the HDV had not reached the candidate
    /// when the episode ended).
    pub decision_unobserved: usize,
    /// Such predictions with an infinite margin (always "covered"; counted apart).
    pub decision_infinite: usize,
    /// Whether every margin used was non-increasing in `t` (Proposition 2's condition).
    pub bounds_monotone: bool,
    /// HDVs that reached the merge candidate after the CAV merged there, or had not reached it
    /// when the episode ended (0 without a merge): 0 after a merge means the CAV merged behind
    /// the whole platoon rather than between HDVs.
    pub hdvs_behind: usize,
    /// Steps on which the safety shield replaced the agent's command (0 without a shield).
    pub shield_interventions: usize,
}

/// Timing of one episode (not deterministic; kept apart).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct TimingRow {
    /// Registry name of the policy.
    pub policy: String,
    /// Miscoverage (`NaN` for policies without one).
    pub eps: f64,
    /// Episode seed.
    pub seed: u64,
    /// Calls of the planner (or of the oracle's search) in the episode.
    pub planner_calls: usize,
    /// Mean wall time per planner call, µs.
    pub planner_us_per_call: f64,
    /// Wall time of the whole episode, ms.
    pub episode_ms: f64,
    /// Read back with a cached cell (measured by the run that computed it).
    #[serde(default)]
    pub from_cache: bool,
}

/// Coverage of the predictions that decided the merge (see [`EpisodeRow`]'s `decision_*`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DecisionCoverage {
    /// Predictions with a finite margin whose truth was observed.
    pub predictions: usize,
    /// Of those, the ones whose interval held the truth.
    pub covered: usize,
    /// Predictions whose truth was never observed.
    pub unobserved: usize,
    /// Predictions with an infinite margin.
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
            if n.margin.early.is_infinite() || n.margin.late.is_infinite() {
                out.infinite += 1;
            } else if let Some(tau) = arrival(n.hdv as usize, l) {
                out.predictions += 1;
                out.covered += n.margin.covers(n.arrival, tau) as usize;
            } else {
                out.unobserved += 1;
            }
        }
    }
    out
}

/// What watches an episode step by step: a [`Recording`], a video.
pub trait EpisodeObserver {
    /// Called after the reset and after every step, with what the policy recorded so far.
    fn observe(&mut self, world: &World, diagnostics: &Diagnostics) -> Result<(), HarnessError>;
    /// Called once after the last step's [`EpisodeObserver::observe`].
    fn finish(&mut self, _world: &World, _diagnostics: &Diagnostics) -> Result<(), HarnessError> {
        Ok(())
    }
}

impl EpisodeObserver for Recording {
    fn observe(&mut self, world: &World, _diagnostics: &Diagnostics) -> Result<(), HarnessError> {
        self.capture(world);
        Ok(())
    }

    fn finish(&mut self, _world: &World, diagnostics: &Diagnostics) -> Result<(), HarnessError> {
        self.plans = diagnostics.plans.clone();
        Ok(())
    }
}

/// Runs one episode of `policy` on `seed`; every observer sees every step.
pub fn run_episode(
    cfg: &ScenarioConfig,
    policy: &mut dyn MergePolicy,
    eps: f64,
    seed: u64,
    observers: &mut [&mut dyn EpisodeObserver],
) -> Result<(EpisodeRow, TimingRow), HarnessError> {
    let start = std::time::Instant::now();
    let mut env = MergeEnv::new(cfg.clone())?;
    env.reset(seed);
    policy.reset(&env.world().traffic());
    for o in observers.iter_mut() {
        o.observe(env.world(), policy.diagnostics())?;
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
        for o in observers.iter_mut() {
            o.observe(world, policy.diagnostics())?;
        }
        if out.terminated || out.truncated {
            break out;
        }
    };
    let diag = policy.diagnostics();
    for o in observers.iter_mut() {
        o.finish(env.world(), diag)?;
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
        hdvs_behind: if info.merged {
            let l = info.merge_candidate as usize;
            (0..traffic.num_hdvs())
                .filter(|&n| traffic.arrival(n, l).is_none_or(|tau| tau > info.merge_time))
                .count()
        } else {
            0
        },
        shield_interventions: diag.shield_interventions,
    };
    let timing = TimingRow {
        policy: policy.name(),
        eps,
        seed,
        planner_calls: diag.planner_calls,
        planner_us_per_call: 1e6 * diag.planner_seconds / diag.planner_calls.max(1) as f64,
        episode_ms: 1e3 * start.elapsed().as_secs_f64(),
        from_cache: false,
    };
    Ok((row, timing))
}
