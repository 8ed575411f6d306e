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
    /// Steps on which the clearance gate postponed a planned lane change (0 without a gate).
    pub gate_postponements: usize,
    /// A collision the CAV caused ([`cav_at_fault`]): it struck the vehicle ahead, or was
    /// struck from behind within `delta` of its lane change (a cut-in).
    pub at_fault_collision: bool,
    /// The new follower's lowest acceleration from the step after the merge until the episode
    /// ended, m/s² (the braking the merge imposed on it; `NaN` without a merge or a follower).
    pub follower_min_accel: f64,
    /// `follower_min_accel` below [`HARD_BRAKE`]: the merge made the follower brake hard.
    pub follower_hard_brake: bool,
    /// Largest `|jerk|` of the CAV's applied acceleration, over [`JERK_WINDOW`] s, m/s³.
    pub max_abs_jerk: f64,
    /// Every step of the CAV within nuPlan's comfort bounds ([`COMFORT_ACCEL`], [`COMFORT_JERK`]).
    pub comfortable: bool,
    /// The episode's merge score in `[0, 1]` ([`merge_score`]): 0 without a merge, after an
    /// at-fault collision or an eq. (5) violation; else a weighted mean of efficiency,
    /// courtesy and comfort.
    pub merge_score: f64,
}

/// A follower's braking harder than this (m/s²) counts as imposed by the merge (INTERPRET's
/// courtesy term; 3 m/s² is beyond an IDM driver's comfortable deceleration).
pub const HARD_BRAKE: f64 = -3.0;

/// nuPlan's comfort bounds on the ego's longitudinal acceleration, m/s² (min, max).
pub const COMFORT_ACCEL: (f64, f64) = (-4.05, 2.40);

/// nuPlan's comfort bound on the ego's longitudinal jerk, m/s³.
pub const COMFORT_JERK: f64 = 4.13;

/// The span the jerk is taken over, s: the acceleration's change across it divided by it. A
/// planner's commands jump from step to step (a 0.1 s step turns one such jump into 65 m/s³),
/// so, as nuPlan differentiates a smoothed signal, the jerk is that of the acceleration
/// averaged over this span.
pub const JERK_WINDOW: f64 = 1.0;

/// Weights of the merge score's parts (efficiency, courtesy, comfort), in the proportions of
/// nuPlan's closed-loop score (progress 5, time to collision 5 and comfort 2, with courtesy in
/// the place of time to collision and weighted 3 so that efficiency leads).
pub const SCORE_WEIGHTS: (f64, f64, f64) = (5.0, 3.0, 2.0);

/// Whether the CAV caused `collision` (nuPlan's at-fault rules adapted to a merge): it struck
/// a vehicle ahead of it (`second` is the CAV: it was the one behind), or it was struck from
/// behind (`first` is the CAV) within `delta` s of its merge at `merge_time`, a cut-in into a
/// gap eq. (5) says is too short. Struck from behind later, it suffered the collision; two HDVs
/// colliding is no collision of the CAV's.
pub fn cav_at_fault(collision: &confmerge_env::Collision, merge_time: Option<f64>, delta: f64) -> bool {
    if collision.second == 0 {
        return true;
    }
    collision.first == 0 && merge_time.is_none_or(|t| collision.time - t <= delta + 1e-9)
}

/// [`cav_at_fault`] for a collision another simulator reported without saying who struck whom:
/// read from the view at the collision (`traffic`): the CAV struck the HDV nearest to it if that
/// HDV is ahead, or before it reached the highway lane; an HDV behind struck it, a cut-in while
/// within `delta` of the merge.
pub fn cav_at_fault_in_view(traffic: &Traffic<'_>, merge_time: Option<f64>) -> bool {
    let cav = traffic.cav;
    let nearest = traffic
        .hdv_p
        .iter()
        .copied()
        .min_by(|a, b| (a - cav.p).abs().total_cmp(&(b - cav.p).abs()));
    match (cav.lane, nearest) {
        (CavLane::Highway, Some(q)) if q <= cav.p => {
            let window = traffic.cfg.delta.max(traffic.cfg.dt);
            merge_time.is_none_or(|t| traffic.time - t <= window + 1e-9)
        }
        _ => true,
    }
}

/// The merge score of an episode: 0 unless it merged without an at-fault collision and without
/// an eq. (5) violation (nuPlan's gating metrics); else the [`SCORE_WEIGHTS`] mean of
/// efficiency `1 - merge_time / time_limit`, courtesy (1 unless the follower braked hard) and
/// comfort (1 if every step was comfortable).
pub fn merge_score(row: &EpisodeRow, time_limit: f64) -> f64 {
    if !row.merged || row.at_fault_collision || row.violation {
        return 0.0;
    }
    let (we, wc, wf) = SCORE_WEIGHTS;
    let efficiency = (1.0 - row.merge_time / time_limit).clamp(0.0, 1.0);
    let courtesy = if row.follower_hard_brake { 0.0 } else { 1.0 };
    let comfort = if row.comfortable { 1.0 } else { 0.0 };
    (we * efficiency + wc * courtesy + wf * comfort) / (we + wc + wf)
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
    courtesy: CourtesyMeter,
    comfort: ComfortMeter,
}

/// The new follower's braking after the merge, from its speeds step to step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CourtesyMeter {
    /// The follower's index and its speed at the last step.
    follower: Option<(usize, f64)>,
    /// Its lowest acceleration so far, m/s² (`NaN` before the first step after the merge).
    pub min_accel: f64,
}

impl Default for CourtesyMeter {
    fn default() -> Self {
        Self {
            follower: None,
            min_accel: f64::NAN,
        }
    }
}

impl CourtesyMeter {
    /// The step just taken, with the CAV in the highway lane (`merged`) ahead of HDV `slot` (the
    /// first HDV behind it; `>= hdv_v.len()`: none), HDV speeds `hdv_v` after it. The follower is
    /// the one behind the CAV at the merge step; from the next step on, its acceleration is its
    /// change of speed over the step.
    pub fn record(&mut self, merged: bool, slot: usize, hdv_v: &[f64], dt: f64) {
        if !merged {
            return;
        }
        match self.follower {
            None => {
                if let Some(&v) = hdv_v.get(slot) {
                    self.follower = Some((slot, v));
                } else {
                    self.follower = Some((usize::MAX, f64::NAN));
                }
            }
            Some((n, v_before)) if n != usize::MAX => {
                // Indices are stable within an episode; a view that lost the vehicle ends the count.
                let Some(&v) = hdv_v.get(n) else {
                    self.follower = Some((usize::MAX, f64::NAN));
                    return;
                };
                let a = (v - v_before) / dt;
                self.min_accel = if self.min_accel.is_nan() {
                    a
                } else {
                    self.min_accel.min(a)
                };
                self.follower = Some((n, v));
            }
            Some(_) => {}
        }
    }
}

/// Most steps [`JERK_WINDOW`] spans (a fine step is taken over this many).
const MAX_JERK_STEPS: usize = 64;

/// The CAV's comfort: its applied acceleration against [`COMFORT_ACCEL`] and its jerk over
/// [`JERK_WINDOW`] against [`COMFORT_JERK`]. Allocation-free (a ring of the last accelerations).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ComfortMeter {
    ring: [f64; MAX_JERK_STEPS],
    seen: usize,
    /// Largest `|jerk|` so far, m/s³.
    pub max_abs_jerk: f64,
    /// Every step so far within the bounds.
    pub comfortable: bool,
}

impl Default for ComfortMeter {
    fn default() -> Self {
        Self {
            ring: [0.0; MAX_JERK_STEPS],
            seen: 0,
            max_abs_jerk: 0.0,
            comfortable: true,
        }
    }
}

impl ComfortMeter {
    /// The CAV's applied acceleration `u` of a step of `dt` s.
    pub fn record(&mut self, u: f64, dt: f64) {
        let window = ((JERK_WINDOW / dt).round() as usize).clamp(1, MAX_JERK_STEPS - 1);
        if self.seen >= window {
            let earlier = self.ring[(self.seen - window) % MAX_JERK_STEPS];
            let jerk = (u - earlier) / (window as f64 * dt);
            self.max_abs_jerk = self.max_abs_jerk.max(jerk.abs());
            self.comfortable &= jerk.abs() <= COMFORT_JERK;
        }
        self.comfortable &= (COMFORT_ACCEL.0..=COMFORT_ACCEL.1).contains(&u);
        self.ring[self.seen % MAX_JERK_STEPS] = u;
        self.seen += 1;
    }
}

impl StepMeter {
    pub(crate) fn new() -> Self {
        Self {
            energy: 0.0,
            missed_candidates: 0,
            min_ttc: f64::NAN,
            courtesy: CourtesyMeter::default(),
            comfort: ComfortMeter::default(),
        }
    }

    /// The step just taken under `cmd`, from the CAV at `before` to the view `after`, with the
    /// merge record `merge` after it.
    pub(crate) fn record(&mut self, cmd: &Command, before: &CavState, after: &Traffic<'_>, merge: Option<MergeRecord>) {
        if before.lane == CavLane::Ramp {
            self.energy += after.cav.u.powi(2) * after.cfg.dt;
        }
        self.missed_candidates += missed_target(cmd, before, &after.cav, after.candidates, merge) as usize;
        let merged = after.cav.lane == CavLane::Highway;
        self.courtesy.record(merged, after.cav_slot, after.hdv_v, after.cfg.dt);
        if after.cav.lane != CavLane::Exited {
            // The acceleration the CAV's speed shows, not the command it applied: what another
            // simulator reports (speeds) gives it too, to the bit on our own world's states.
            self.comfort
                .record((after.cav.v - before.v) / after.cfg.dt, after.cfg.dt);
        }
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
    /// The collision was the CAV's doing ([`cav_at_fault`]).
    pub(crate) at_fault: bool,
    pub(crate) failed_merge: bool,
    pub(crate) truncated: bool,
}

impl Ending {
    /// How the episode in `world` ended (`truncated`: at the time limit).
    pub(crate) fn of(world: &World, truncated: bool) -> Self {
        let merge_time = world.merge_record().map(|r| r.time);
        Self {
            merge: world.merge_record(),
            collision: world.collision().is_some(),
            // At least one step: an overlap at the lane change is found at the step's end, after
            // the merge time interpolated within it.
            at_fault: world
                .collision()
                .is_some_and(|c| cav_at_fault(&c, merge_time, world.config().delta.max(world.config().dt))),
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
    let mut row = EpisodeRow {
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
        gate_postponements: diag.gate_postponements,
        at_fault_collision: ending.at_fault,
        follower_min_accel: meter.courtesy.min_accel,
        follower_hard_brake: meter.courtesy.min_accel < HARD_BRAKE,
        max_abs_jerk: meter.comfort.max_abs_jerk,
        comfortable: meter.comfort.comfortable,
        merge_score: 0.0,
    };
    row.merge_score = merge_score(&row, traffic.cfg.time_limit);
    row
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
