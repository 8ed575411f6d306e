//! One closed-loop episode and what it measures.

use serde::Serialize;

use confmerge_baselines::{missed_target, Command, Decision, Diagnostics, MergePolicy};
use confmerge_env::{round_time, CavLane, CavState, MergeEnv, MergeRecord, Recording, ScenarioConfig, Traffic, World};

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

/// What an episode measures step by step beside the merge record: the CAV's ramp energy, the
/// missed candidates and the smallest time to collision after the merge.
#[derive(Clone, Copy, Debug)]
pub(crate) struct StepMeter {
    energy: f64,
    missed_candidates: usize,
    min_ttc: f64,
}

impl StepMeter {
    pub(crate) fn new() -> Self {
        Self {
            energy: 0.0,
            missed_candidates: 0,
            min_ttc: f64::NAN,
        }
    }

    /// The step just taken under `cmd`, from the CAV at `before` to the view `after`, with the
    /// merge record `merge` after it.
    pub(crate) fn record(&mut self, cmd: &Command, before: &CavState, after: &Traffic<'_>, merge: Option<MergeRecord>) {
        if before.lane == CavLane::Ramp {
            self.energy += after.cav.u.powi(2) * after.cfg.dt;
        }
        self.missed_candidates += missed_target(cmd, before, &after.cav, after.candidates, merge) as usize;
        // After the merge until the record settles (the episode ends there).
        if let Some(ttc) = after.cav_time_to_collision() {
            self.min_ttc = if self.min_ttc.is_nan() {
                ttc
            } else {
                self.min_ttc.min(ttc)
            };
        }
    }
}

/// How an episode ended, in the world's or another simulator's terms.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Ending {
    pub(crate) merge: Option<MergeRecord>,
    pub(crate) collision: bool,
    pub(crate) failed_merge: bool,
    pub(crate) truncated: bool,
}

impl Ending {
    /// How the episode in `world` ended (`truncated`: at the time limit).
    pub(crate) fn of(world: &World, truncated: bool) -> Self {
        Self {
            merge: world.merge_record(),
            collision: world.collision().is_some(),
            failed_merge: world.failed_merge(),
            truncated,
        }
    }
}

/// Who drove an episode (the row's author), as its row records it: the name, what it recorded of itself
/// ([`Diagnostics`]: empty for an outside agent), its eps and the episode seed.
pub(crate) struct Author<'a> {
    pub(crate) name: String,
    pub(crate) diagnostics: &'a Diagnostics,
    pub(crate) eps: f64,
    pub(crate) seed: u64,
}

impl<'a> Author<'a> {
    /// A policy of the harness (its own name and diagnostics).
    pub(crate) fn policy(policy: &'a dyn MergePolicy, eps: f64, seed: u64) -> Self {
        Self {
            name: policy.name(),
            diagnostics: policy.diagnostics(),
            eps,
            seed,
        }
    }
}

/// The row of an episode that ended as `ending`, with the final view `traffic`.
pub(crate) fn episode_row(author: Author<'_>, ending: &Ending, meter: &StepMeter, traffic: &Traffic<'_>) -> EpisodeRow {
    let Author {
        name,
        diagnostics: diag,
        eps,
        seed,
    } = author;
    let rec = ending.merge;
    let settled = rec.is_some_and(|r| r.settled);
    let min_headway = rec.map_or(f64::NAN, |r| r.min_headway);
    // Rounded as the env's info rounds it (22.8, not 22.800000000000004).
    let merge_time = rec.map_or(f64::NAN, |r| round_time(r.time));
    let decisions = decision_coverage(&diag.decisions, rec.map(|r| r.candidate), |n, l| traffic.arrival(n, l));
    EpisodeRow {
        policy: name,
        eps,
        seed,
        merged: rec.is_some(),
        merge_time,
        candidate: rec.map_or(-1, |r| r.candidate as i64),
        min_headway,
        violation: settled && min_headway <= traffic.cfg.delta,
        collision: ending.collision,
        failed_merge: ending.failed_merge,
        truncated: ending.truncated,
        missed_candidates: meter.missed_candidates,
        min_ttc: meter.min_ttc,
        energy: meter.energy,
        infeasible_steps: diag.infeasible_steps,
        decision_predictions: decisions.predictions,
        decision_covered: decisions.covered,
        decision_unobserved: decisions.unobserved,
        decision_infinite: decisions.infinite,
        bounds_monotone: diag.bounds_monotone,
        hdvs_behind: match rec {
            Some(r) => (0..traffic.num_hdvs())
                .filter(|&n| traffic.arrival(n, r.candidate).is_none_or(|tau| tau > merge_time))
                .count(),
            None => 0,
        },
        shield_interventions: diag.shield_interventions,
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
    let mut meter = StepMeter::new();
    let out = loop {
        let world = env.world();
        let traffic = world.traffic();
        let cmd = policy.act(&traffic, policy.privileged().then_some(world));
        let before = world.cav();
        let out = env.step_command(cmd.accel, cmd.merge).expect("episode not done");
        let world = env.world();
        meter.record(&cmd, &before, &world.traffic(), world.merge_record());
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
    let world = env.world();
    let ending = Ending::of(world, out.truncated);
    let row = episode_row(Author::policy(&*policy, eps, seed), &ending, &meter, &world.traffic());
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
