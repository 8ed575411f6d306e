//! Merge policies behind one trait. Every policy but the oracle sees only the coordinator's
//! view ([`Traffic`]); the oracle's type ([`OraclePolicy`]) says that it reads the world.

use serde::Serialize;

use confmerge_env::{
    reaches, CavLane, NeighbourWindow, PlanEvent, PlanOverlay, Traffic, World, HDV_OBS_DIM, MAX_CANDIDATES, MAX_HDVS,
};
use confmerge_predict::{constant_velocity_time_to, ConstantVelocityPredictor, Predictor, PredictorStream};

use crate::bounds::{Label, Margin, UncertaintyBound};
use crate::clearance::Clearance;
use crate::planner::{floor_arrival_from, plan, plan_with_clearance, ClearanceCheck, Plan, PlanRequest, PlannerLimits};

/// What a policy asks the CAV to do.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Command {
    /// Acceleration over the step while on the ramp, m/s² (the world clips it to eqs. (2)–(3)).
    pub accel: f64,
    /// Merge at the candidate the CAV crosses during this step (no effect if it crosses none).
    pub merge: bool,
    /// The candidate the command heads for (the plan's or the accepted gap's), if any. A step
    /// that crosses it without merging there is a missed candidate: the plan was not executed.
    pub target: Option<usize>,
}

impl Command {
    /// No acceleration, no merge, no target (after the merge, or with nothing to do).
    pub const IDLE: Command = Command {
        accel: 0.0,
        merge: false,
        target: None,
    };
}

/// Whether the step just taken missed the command's target: the CAV, on the ramp at `before`,
/// crossed the candidate `cmd` headed for without merging there. `after` is its state after
/// the step and `merge` the merge record then (the world's, or [`confmerge_env::ObservedTraffic`]'s).
/// A policy that executes its plans never misses; this is how the harness checks it.
pub fn missed_target(
    cmd: &Command,
    before: &confmerge_env::CavState,
    after: &confmerge_env::CavState,
    candidates: &[f64],
    merge: Option<confmerge_env::MergeRecord>,
) -> bool {
    let Some(l) = cmd.target else {
        return false;
    };
    let c = candidates[l];
    let merged_there = merge.is_some_and(|m| m.candidate == l);
    before.lane == CavLane::Ramp && !reaches(before.p, c) && reaches(after.p, c) && !merged_there
}

/// Notices a new episode from the step indices `act` sees: within an episode they increase, so
/// a step that does not follow the last one starts another episode (a caller that forgot
/// `reset`). `reset` itself is still the way to start one.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct EpisodeClock {
    last: Option<usize>,
}

impl EpisodeClock {
    /// Records `step`; true when it cannot belong to the episode of the last one.
    pub(crate) fn new_episode(&mut self, step: usize) -> bool {
        let fresh = self.last.is_some_and(|last| step <= last);
        self.last = Some(step);
        fresh
    }
}

/// The arrival of one HDV next to the planned slot as the planner used it at one step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SlotNeighbour {
    /// Index of the HDV in the platoon, front first.
    pub hdv: u8,
    /// Absolute arrival time at the planned candidate, s: predicted, or observed if `observed`.
    pub arrival: f64,
    /// Margins the planner kept around it, s (0 for an observed arrival).
    pub margin: Margin,
    /// The HDV had already reached the candidate (no prediction was involved).
    pub observed: bool,
}

/// The predictions that decided one step's plan: the HDVs just ahead of and just behind the
/// planned slot at the planned candidate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Decision {
    /// Step index the plan was made at.
    pub step: u32,
    /// Index of the planned candidate.
    pub candidate: u8,
    /// Planned absolute merge time, s.
    pub merge_time: f64,
    /// The last HDV planned to pass the candidate before the CAV.
    pub leader: Option<SlotNeighbour>,
    /// The first HDV planned to pass it after the CAV.
    pub follower: Option<SlotNeighbour>,
}

/// What a policy records during an episode.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Diagnostics {
    /// Steps with no feasible plan (or no accepted gap) on which the CAV fell back to slowing down.
    pub infeasible_steps: usize,
    /// One event per planning step of a planning policy, feasible or not.
    pub plans: Vec<PlanEvent>,
    /// One per feasible plan of a policy that predicts arrivals.
    pub decisions: Vec<Decision>,
    /// Whether the policy keeps an uncertainty margin (coverage means something only then).
    pub bounded: bool,
    /// Whether every `C^l(t)` used was non-increasing in `t` (Proposition 2's condition).
    pub bounds_monotone: bool,
    /// Steps on which a safety shield replaced the agent's command (0 without a shield).
    pub shield_interventions: usize,
    /// Steps on which the clearance gate postponed a planned lane change (0 without a gate).
    pub gate_postponements: usize,
    /// Wall time spent planning, s (not deterministic).
    pub planner_seconds: f64,
    /// Planning steps timed in `planner_seconds`.
    pub planner_calls: usize,
}

impl Diagnostics {
    /// Empty diagnostics for a new episode.
    pub fn fresh(bounded: bool) -> Self {
        Self {
            bounds_monotone: true,
            bounded,
            ..Self::default()
        }
    }

    /// The last planning step's plan for drawing ([`confmerge_env::render_rgb`]): its candidate
    /// and merge time, and the bound of each predicted neighbour of the slot as a window of
    /// arrival times (an observed neighbour has none). `None` before the first planning step.
    pub fn overlay(&self) -> Option<PlanOverlay> {
        let event = self.plans.last()?;
        let decision = self.decisions.last().filter(|d| d.step as usize == event.step);
        let window = |n: Option<SlotNeighbour>| {
            n.filter(|n| !n.observed).map(|n| NeighbourWindow {
                hdv: n.hdv as usize,
                earliest: n.arrival - n.margin.early,
                latest: n.arrival + n.margin.late,
            })
        };
        Some(PlanOverlay {
            made_at: event.time,
            plan: event.feasible.then_some((event.candidate as usize, event.merge_time)),
            leader: window(decision.and_then(|d| d.leader)),
            follower: window(decision.and_then(|d| d.follower)),
        })
    }

    /// Records one planning step: the plan (or its absence) and the time it took.
    fn record_plan(&mut self, traffic: &Traffic<'_>, plan: Option<&Plan>, started: std::time::Instant) {
        self.planner_seconds += started.elapsed().as_secs_f64();
        self.planner_calls += 1;
        self.plans.push(plan_event(traffic, plan));
        self.infeasible_steps += plan.is_none() as usize;
    }
}

/// A merge policy.
pub trait MergePolicy: Send {
    /// The name result rows record for the policy (its registry name, or the planner's label).
    fn name(&self) -> String;
    /// Starts an episode (the traffic at its first step): called before the first
    /// [`MergePolicy::act`]; clears the diagnostics and any per-episode state.
    fn reset(&mut self, traffic: &Traffic<'_>);
    /// The command for the current state, called once per step until the episode ends.
    /// `world` is given only to privileged policies (those whose [`MergePolicy::privileged`] is true).
    fn act(&mut self, traffic: &Traffic<'_>, world: Option<&World>) -> Command;
    /// What the policy recorded since the last reset; the harness reads it after the episode.
    fn diagnostics(&self) -> &Diagnostics;
    /// Whether the policy reads the simulator's state: the harness then passes the world to
    /// [`MergePolicy::act`]. False unless a policy says otherwise (only the oracle does).
    fn privileged(&self) -> bool {
        false
    }
    /// Whether the policy carries what it learnt from one episode into the next (an online
    /// bound's level): the harness then runs its episodes one after another in seed order, so
    /// that results do not depend on how episodes are spread over threads.
    fn learns(&self) -> bool {
        false
    }
}

/// A policy under another name in result rows (a registry policy with parameters chosen by a
/// study, say); everything else is the inner policy's.
pub struct Labelled {
    inner: Box<dyn MergePolicy>,
    label: String,
}

impl std::fmt::Debug for Labelled {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Labelled").field("label", &self.label).finish()
    }
}

impl Labelled {
    /// `inner`, named `label` in result rows.
    pub fn new(inner: Box<dyn MergePolicy>, label: impl Into<String>) -> Self {
        Self {
            inner,
            label: label.into(),
        }
    }
}

impl MergePolicy for Labelled {
    fn name(&self) -> String {
        self.label.clone()
    }
    fn reset(&mut self, traffic: &Traffic<'_>) {
        self.inner.reset(traffic)
    }
    fn act(&mut self, traffic: &Traffic<'_>, world: Option<&World>) -> Command {
        self.inner.act(traffic, world)
    }
    fn diagnostics(&self) -> &Diagnostics {
        self.inner.diagnostics()
    }
    fn privileged(&self) -> bool {
        self.inner.privileged()
    }
    fn learns(&self) -> bool {
        self.inner.learns()
    }
}

/// The paper's fallback when no plan exists: slow down (half the braking limit, not below
/// `v_min`) and let HDVs pass.
fn fallback(traffic: &Traffic<'_>) -> Command {
    let cfg = traffic.cfg;
    let u = (0.5 * cfg.cav_u_min).max((cfg.cav_v_min - traffic.cav.v) / cfg.dt);
    Command {
        accel: u,
        merge: false,
        target: None,
    }
}

/// The command for step `k` of plan `p` (made `k` steps ago): the acceleration that lands on
/// the plan ([`Plan::tracking_accel`]) and the merge request, decided on the position the world
/// will compute for that command.
pub fn execute(traffic: &Traffic<'_>, p: &Plan, k: usize) -> Command {
    let accel = p.tracking_accel(k, traffic.cav.p, traffic.cav.v, traffic.cfg.dt);
    Command {
        accel,
        merge: reaches(traffic.cav_position_after(accel), traffic.candidates[p.candidate]),
        target: Some(p.candidate),
    }
}

fn plan_event(traffic: &Traffic<'_>, p: Option<&Plan>) -> PlanEvent {
    PlanEvent {
        step: traffic.step,
        time: traffic.time,
        feasible: p.is_some(),
        candidate: p.map_or(-1, |p| p.candidate as i64),
        merge_time: p.map_or(f64::NAN, |p| p.merge_time),
        merge_speed: p.map_or(f64::NAN, |p| p.merge_speed),
    }
}

/// Predictor + bound + planner, re-solved every step (receding horizon).
pub struct PlannerPolicy {
    label: String,
    stream: Box<dyn PredictorStream>,
    bound: Box<dyn UncertaintyBound>,
    /// Whether the bound keeps a nonzero margin (recorded in the diagnostics).
    keeps_margin: bool,
    /// For a bound that learns: the predictions `(t, arrival, window)` of every (HDV, candidate)
    /// whose arrival is not yet known (row `n * L + l`), reported as labels when it becomes known.
    pending: Vec<Vec<(usize, f64, Margin)>>,
    /// Whether the arrival of (HDV, candidate) `n * L + l` was already reported.
    reported: Vec<bool>,
    clock: EpisodeClock,
    pub(crate) limits: PlannerLimits,
    obs: Vec<[f64; HDV_OBS_DIM]>,
    mu: Vec<f64>,
    /// The last step's arrivals and margins as the planner used them (row `n * L + l`).
    pub(crate) arrivals: Vec<f64>,
    pub(crate) margins: Vec<Margin>,
    last_margin: [Margin; MAX_CANDIDATES],
    /// The clearance a lane change must have on measured states ([`PlannerPolicy::with_gate`]).
    gate: Option<Clearance>,
    /// The factor on every margin the bound gives ([`PlannerPolicy::with_margin_scale`]).
    margin_scale: f64,
    /// The time before a predicted arrival within which its margin shrinks in proportion, s
    /// ([`PlannerPolicy::with_margin_taper`]; 0: no taper).
    margin_taper: f64,
    /// How near a candidate, in seconds at its current speed, an HDV must be for its window
    /// there to be stretched to hold its constant-speed arrival
    /// ([`PlannerPolicy::with_kinematic_horizon`]; 0: never).
    kinematic_horizon: f64,
    /// The clearance plans keep at their lane change ([`PlannerPolicy::with_plan_clearance`]).
    plan_clearance: Option<Clearance>,
    /// The HDVs' acceleration limit the arrivals are floored with
    /// ([`PlannerPolicy::with_arrival_floor`]), m/s².
    arrival_floor: Option<f64>,
    /// The measured headway a slot's HDVs need, in units of `2 delta`
    /// ([`PlannerPolicy::with_slot_headway`]; 0: every slot).
    slot_headway: f64,
    /// How far inside the clearance's merge speeds plans merge, m/s
    /// ([`PlannerPolicy::with_merge_speed_margin`]; 0: at the energy-optimal one).
    merge_speed_margin: f64,
    pub(crate) diag: Diagnostics,
}

impl std::fmt::Debug for PlannerPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlannerPolicy").field("label", &self.label).finish()
    }
}

impl PlannerPolicy {
    /// The planner with `predictor`'s arrivals and `bound`'s margins (`keeps_margin`: whether
    /// they are ever nonzero, as [`crate::BoundSpec::keeps_margin`] says).
    pub fn new(
        label: impl Into<String>,
        predictor: &dyn Predictor,
        bound: Box<dyn UncertaintyBound>,
        keeps_margin: bool,
        limits: PlannerLimits,
    ) -> Self {
        Self {
            label: label.into(),
            stream: predictor.stream(),
            bound,
            keeps_margin,
            pending: Vec::new(),
            reported: Vec::new(),
            clock: EpisodeClock::default(),
            limits,
            obs: Vec::with_capacity(MAX_HDVS),
            mu: vec![0.0; MAX_HDVS * MAX_CANDIDATES],
            arrivals: Vec::with_capacity(MAX_HDVS * MAX_CANDIDATES),
            margins: Vec::with_capacity(MAX_HDVS * MAX_CANDIDATES),
            last_margin: [Margin::symmetric(f64::INFINITY); MAX_CANDIDATES],
            gate: None,
            margin_scale: 1.0,
            margin_taper: 0.0,
            kinematic_horizon: 0.0,
            plan_clearance: None,
            arrival_floor: None,
            slot_headway: 0.0,
            merge_speed_margin: 0.0,
            diag: Diagnostics::default(),
        }
    }

    /// The planner behind a clearance gate: a planned lane change starts only where the
    /// CAV has `clearance` to its new leader and follower on measured states
    /// ([`Clearance::lane_change_clear`]); else it is postponed: the CAV slows down as when no
    /// plan exists and re-plans next step (counted in [`Diagnostics::gate_postponements`]).
    /// The CAV is then about to cross the candidate, so the merge moves to a later one; refused
    /// at the last candidate, the episode ends without a merge.
    pub fn with_gate(mut self, clearance: Clearance) -> Self {
        self.gate = Some(clearance);
        self
    }

    /// The planner with every margin of its bound times `scale` (finite, `>= 0`;
    /// [`Margin::scaled`]): the knob a risk calibration turns (`confmerge_bench::learn_then_test`).
    /// Learning bounds still learn from their own, unscaled, windows. A negative, NaN or infinite
    /// scale is refused ([`PolicyError::ParamRange`]): `inf * 0` would make a zero margin NaN.
    pub fn with_margin_scale(mut self, scale: f64) -> Result<Self, PolicyError> {
        self.margin_scale = self.checked(
            "margin_scale",
            scale,
            "a finite factor >= 0",
            scale.is_finite() && scale >= 0.0,
        )?;
        Ok(self)
    }

    /// The planner whose margins shrink, for an arrival predicted less than `taper` seconds
    /// ahead, in proportion to how far ahead it is ([`Margin::tapered`]; finite, `>= 0`; 0: no
    /// taper). A calibration cell's quantile is that of every prediction in it, most of them for
    /// HDVs far from the candidate; the margins that decide a merge are those of the HDVs beside
    /// the CAV, about to arrive. The per-prediction guarantee does not hold for the tapered
    /// margins: it is the episode risk of the whole family (scale times taper) that
    /// Learn-then-Test certifies (`docs/safe-in-space.md`).
    pub fn with_margin_taper(mut self, taper: f64) -> Result<Self, PolicyError> {
        let valid = taper.is_finite() && taper >= 0.0;
        self.margin_taper = self.checked("margin_taper", taper, "a finite time >= 0 s", valid)?;
        Ok(self)
    }

    /// The planner whose window for an HDV that reaches a candidate within `horizon` seconds at
    /// its current speed also holds that constant-speed arrival ([`Margin::stretched_to`];
    /// finite, `>= 0`; 0: the bound's windows as they are). At such horizons constant speed is
    /// close to the truth, and the LSTM is not: in `inflow` every eq. (5) violation of
    /// `conformal-rss` at eps 0.01 and margin scale 0.05 on its 500 calibration episodes was an
    /// HDV 10-26 m behind the CAV at its lane change, arriving 0.47-0.97 s after it. At the
    /// planner's last step before, the LSTM had predicted it 0.23-1.31 s later than it came, and
    /// its constant-speed arrival was within 0.03 s of the truth (`docs/safe-in-space.md`). The
    /// stretch only widens windows, so it can cost slots but never admits one the bound forbids.
    pub fn with_kinematic_horizon(mut self, horizon: f64) -> Result<Self, PolicyError> {
        let valid = horizon.is_finite() && horizon >= 0.0;
        self.kinematic_horizon = self.checked("kinematic_horizon", horizon, "a finite time >= 0 s", valid)?;
        Ok(self)
    }

    /// `value` of parameter `param` where `valid`, else [`PolicyError::ParamRange`] saying what
    /// was `expected`.
    fn checked(&self, param: &str, value: f64, expected: &'static str, valid: bool) -> Result<f64, PolicyError> {
        if valid {
            return Ok(value);
        }
        Err(PolicyError::ParamRange {
            policy: self.label.clone(),
            param: param.to_string(),
            value,
            expected,
        })
    }

    /// The planner whose plans keep `clearance` at their lane change, with the HDVs placed at
    /// the merge time from their bounds at the candidate and their measured speeds
    /// ([`crate::planner::plan_with_clearance`]): the plan itself respects space, not only the
    /// gate that checks it at the last step.
    pub fn with_plan_clearance(mut self, clearance: Clearance) -> Self {
        self.plan_clearance = Some(clearance);
        self
    }

    /// The planner with no arrival earlier than the HDV can physically reach the candidate, at
    /// its current speed and at most `accel_limit` (the scenario's `hdv_accel_limit`): each
    /// window is cut, or moved, to start there ([`crate::planner::floor_arrival`]). The learned
    /// predictor's errors are largest in relative terms for HDVs about to reach a candidate
    /// (traced: paper seed 10000031, an HDV 9 m short of candidate 0 at 25 m/s predicted to
    /// arrive in 0.04 s, not 0.36 s, so its window slid forward with time and the plan with it);
    /// the floor removes that bias where it is provable, and only there.
    pub fn with_arrival_floor(mut self, accel_limit: f64) -> Result<Self, PolicyError> {
        let valid = accel_limit.is_finite() && accel_limit > 0.0;
        self.arrival_floor = Some(self.checked(
            "arrival_floor",
            accel_limit,
            "an HDV acceleration limit > 0 m/s²",
            valid,
        )?);
        Ok(self)
    }

    /// The planner that merges only into slots whose HDVs are, now, at least `factor` times
    /// `2 delta` apart (front to front over the follower's speed;
    /// [`crate::planner::ClearanceCheck::min_slot_headway`]). Eq. (5) needs `2 delta` between
    /// them at the merge; traced in `dense` (seed 10000003, `conformal-rss` at margin scale 0),
    /// the LSTM forecast 2 s between two HDVs 1.7 s apart whose follower did not yield, and the
    /// CAV followed that slot from candidate 4 to 8 until no plan was left. `factor` finite and
    /// `>= 0` (0: every slot).
    pub fn with_slot_headway(mut self, factor: f64) -> Result<Self, PolicyError> {
        let valid = factor.is_finite() && factor >= 0.0;
        self.slot_headway = self.checked("slot_headway", factor, "a finite factor >= 0 on 2 delta", valid)?;
        Ok(self)
    }

    /// The planner whose plans merge `margin` m/s inside the merge speeds that keep the plan's
    /// clearance ([`crate::planner::ClearanceCheck::merge_speed_margin`]), where they can: a
    /// merge speed at the edge of that range keeps the clearance only if the neighbours are
    /// where their bounds put them. `margin` finite and `>= 0`.
    pub fn with_merge_speed_margin(mut self, margin: f64) -> Result<Self, PolicyError> {
        let valid = margin.is_finite() && margin >= 0.0;
        self.merge_speed_margin = self.checked("merge_speed_margin", margin, "a finite speed >= 0 m/s", valid)?;
        Ok(self)
    }

    /// `cmd` (a planned step), or the postponement if it starts a lane change the gate refuses.
    fn gated(&mut self, traffic: &Traffic<'_>, cmd: Command) -> Command {
        let Some(gate) = self.gate.filter(|_| cmd.merge) else {
            return cmd;
        };
        let u = traffic.cav_accel_for(cmd.accel);
        let (p, v) = (
            traffic.cav_position_after(cmd.accel),
            traffic.cav.v + u * traffic.cfg.dt,
        );
        if gate.lane_change_clear(traffic, p, v) {
            return cmd;
        }
        self.diag.gate_postponements += 1;
        fallback(traffic)
    }
}

impl PlannerPolicy {
    /// Sizes the per-(HDV, candidate) bookkeeping for every HDV in view: at reset, and when an
    /// inflow vehicle has come into view (rows are appended; the others keep theirs).
    fn make_room(&mut self, traffic: &Traffic<'_>) {
        let cells = traffic.num_hdvs() * traffic.candidates.len();
        self.reported.resize(cells, false);
        if self.bound.learns() && self.pending.len() < cells {
            // Room for a prediction per step, so that `act` does not allocate between entries.
            let steps = traffic.cfg.max_steps();
            self.pending.resize_with(cells, || Vec::with_capacity(steps));
        }
    }

    /// Tells a bound that learns of every arrival that became known since the last step, with
    /// each prediction made of it, and records this step's predictions for it. A bound that does
    /// not learn is told nothing (the loop over every HDV and candidate was about a sixth of
    /// a fixed-bound planner's `act`, for nothing).
    fn report_labels(&mut self, traffic: &Traffic<'_>) {
        if !self.bound.learns() {
            return;
        }
        let l_count = traffic.candidates.len();
        for cell in 0..traffic.num_hdvs() * l_count {
            let (hdv, candidate) = (cell / l_count, cell % l_count);
            match traffic.arrival(hdv, candidate) {
                Some(truth) if !self.reported[cell] => {
                    self.reported[cell] = true;
                    for &(t, predicted, margin) in &self.pending[cell] {
                        self.bound.observe(&Label {
                            t,
                            candidate,
                            hdv,
                            predicted,
                            truth,
                            margin,
                        });
                    }
                    self.pending[cell].clear();
                }
                None => {
                    let t = traffic.observed_steps(hdv);
                    let window = self.bound.window(t, candidate);
                    self.pending[cell].push((t, traffic.time + self.mu[cell], window));
                }
                _ => {}
            }
        }
    }
}

impl MergePolicy for PlannerPolicy {
    fn name(&self) -> String {
        self.label.clone()
    }

    fn reset(&mut self, traffic: &Traffic<'_>) {
        self.clock = EpisodeClock::default();
        self.stream.reset(traffic.num_hdvs());
        self.diag = Diagnostics::fresh(self.keeps_margin);
        self.last_margin = [Margin::symmetric(f64::INFINITY); MAX_CANDIDATES];
        self.bound.start_episode();
        self.reported.clear();
        for p in &mut self.pending {
            p.clear();
        }
        self.make_room(traffic);
    }

    fn act(&mut self, traffic: &Traffic<'_>, _world: Option<&World>) -> Command {
        let n = traffic.num_hdvs();
        let l_count = traffic.candidates.len();
        // Called without `reset` for this episode (a caller's mistake, from Python say): start
        // the episode here rather than index state sized for, or left by, another one.
        if self.clock.new_episode(traffic.step) || self.reported.len() > n * l_count {
            self.reset(traffic);
        } else if self.reported.len() < n * l_count {
            self.make_room(traffic);
        }
        // After the merge the CAV idles to the episode's end (the merge record settles up to
        // `settle_horizon` later): a bound that does not learn needs no more predictions. One that
        // learns goes on predicting every step, as in training, since its labels' predictions move
        // its level for the episodes after this one.
        let merged = traffic.cav.lane != CavLane::Ramp;
        if merged && !self.bound.learns() {
            return Command::IDLE;
        }
        self.obs.clear();
        for i in 0..n {
            self.obs.push(traffic.hdv_observation(i));
        }
        // HDVs in front that have passed every candidate need no more predictions.
        let cleared = (0..n)
            .take_while(|&i| traffic.arrival(i, l_count - 1).is_some())
            .count();
        self.stream.retire(cleared);
        // The hidden state advances every step it is needed, like in training.
        self.stream.step(&self.obs, &mut self.mu[..n * l_count]);
        self.report_labels(traffic);
        if merged {
            return Command::IDLE;
        }
        self.arrivals.clear();
        self.margins.clear();
        let mut row = [Margin::symmetric(0.0); MAX_CANDIDATES];
        let row = &mut row[..l_count];
        self.bound.window_row(traffic.step, row);
        for (l, &c) in row.iter().enumerate() {
            let last = self.last_margin[l];
            if c.early > last.early + 1e-12 || c.late > last.late + 1e-12 {
                self.diag.bounds_monotone = false;
            }
            self.last_margin[l] = c;
        }
        let mut row_steps = traffic.step;
        for i in 0..n {
            // Indexed like the calibration data: steps since the HDV came into view. HDVs in
            // view equally long (the platoon at the start, typically) share a row, which the
            // bound fills once (3% of a `dense-inflow` sweep's instructions, callgrind).
            let steps = traffic.observed_steps(i);
            if steps != row_steps {
                self.bound.window_row(steps, row);
                row_steps = steps;
            }
            for l in 0..l_count {
                match traffic.arrival(i, l) {
                    Some(tau) => {
                        self.arrivals.push(tau);
                        self.margins.push(Margin::symmetric(0.0));
                    }
                    None => {
                        let ahead = self.mu[i * l_count + l];
                        let mut arrival = traffic.time + ahead;
                        let mut margin = row[l].scaled(self.margin_scale).tapered(ahead, self.margin_taper);
                        if let Some(accel) = self.arrival_floor {
                            let dist = traffic.candidates[l] - traffic.hdv_p[i];
                            let v0 = traffic.hdv_v[i].max(0.0);
                            (arrival, margin) = floor_arrival_from(traffic.time, arrival, margin, dist, v0, accel);
                        }
                        if self.kinematic_horizon > 0.0 {
                            let dist = traffic.candidates[l] - traffic.hdv_p[i];
                            let to_go = constant_velocity_time_to(dist, traffic.hdv_v[i]);
                            if dist > 0.0 && to_go <= self.kinematic_horizon {
                                margin = margin.stretched_to(arrival, traffic.time + to_go);
                            }
                        }
                        self.arrivals.push(arrival);
                        self.margins.push(margin);
                    }
                }
            }
        }
        let req = PlanRequest {
            now: traffic.time,
            p: traffic.cav.p,
            v: traffic.cav.v,
            candidates: traffic.candidates,
            arrivals: &self.arrivals,
            margins: &self.margins,
        };
        let start = std::time::Instant::now();
        // A request the planner rejects (say, a NaN prediction) is treated like an infeasible one:
        // the CAV falls back to slowing down, the conservative choice, and the step is counted.
        let check = (self.plan_clearance.is_some() || self.slot_headway > 0.0).then_some(ClearanceCheck {
            clearance: self.plan_clearance,
            speeds: traffic.hdv_v,
            positions: traffic.hdv_p,
            min_slot_headway: self.slot_headway * 2.0 * self.limits.delta,
            merge_speed_margin: self.merge_speed_margin,
        });
        let result = plan_with_clearance(&req, &self.limits, check.as_ref()).unwrap_or(None);
        self.diag.record_plan(traffic, result.as_ref(), start);
        match result {
            Some(p) => {
                self.diag
                    .decisions
                    .push(decision(traffic, &p, &self.arrivals, &self.margins));
                let cmd = execute(traffic, &p, 0);
                self.gated(traffic, cmd)
            }
            None => fallback(traffic),
        }
    }

    fn diagnostics(&self) -> &Diagnostics {
        &self.diag
    }

    fn learns(&self) -> bool {
        self.bound.learns()
    }
}

/// The HDVs on either side of plan `p`'s slot, from the arrivals and margins it was planned on
/// (row `n` = HDV `n`).
fn decision(traffic: &Traffic<'_>, p: &Plan, arrivals: &[f64], margins: &[Margin]) -> Decision {
    let l_count = traffic.candidates.len();
    let neighbour = |i: usize| SlotNeighbour {
        hdv: i as u8,
        arrival: arrivals[i * l_count + p.candidate],
        margin: margins[i * l_count + p.candidate],
        observed: traffic.arrival(i, p.candidate).is_some(),
    };
    let mut leader: Option<SlotNeighbour> = None;
    let mut follower: Option<SlotNeighbour> = None;
    for i in 0..traffic.num_hdvs() {
        let n = neighbour(i);
        if n.arrival < p.merge_time {
            if leader.is_none_or(|b| n.arrival > b.arrival) {
                leader = Some(n);
            }
        } else if follower.is_none_or(|b| n.arrival < b.arrival) {
            follower = Some(n);
        }
    }
    Decision {
        step: traffic.step as u32,
        candidate: p.candidate as u8,
        merge_time: p.merge_time,
        leader,
        follower,
    }
}

/// Privileged upper bound: predicts the true arrival times by rolling a copy of the world (its
/// random streams included) forward under each candidate plan, with `C = 0`, and commits to the
/// first plan whose rollout merges with every headway above `delta` and no collision. The world
/// is deterministic given its streams, so the committed plan then happens exactly.
#[derive(Debug)]
pub struct OraclePolicy {
    limits: PlannerLimits,
    clock: EpisodeClock,
    committed: Vec<Command>,
    cursor: usize,
    diag: Diagnostics,
}

/// Fixed-point iterations of the oracle's plan/rollout search per step.
const ORACLE_ITERATIONS: usize = 8;

impl OraclePolicy {
    /// The oracle planning within `limits`.
    pub fn new(limits: PlannerLimits) -> Self {
        Self {
            limits,
            clock: EpisodeClock::default(),
            committed: Vec::new(),
            cursor: 0,
            diag: Diagnostics::default(),
        }
    }

    /// Rolls `world` forward executing the plan step by step as [`execute`] does (then
    /// holding the speed) and returns the commands and whether the merge was safe; `arrivals`
    /// receives the rollout's true arrival times.
    fn rollout(&self, world: &World, p: Option<&Plan>, arrivals: &mut Vec<f64>) -> (Vec<Command>, bool) {
        let mut w = world.clone();
        let mut controls = Vec::new();
        let max = w.config().max_steps();
        let mut k = 0usize;
        // Until every HDV in view now has passed every candidate and the CAV has left the ramp
        // (a platoon that cleared before the merge leaves the rollout a free road to merge on;
        // inflow vehicles that enter during the rollout are simulated, not waited for).
        let in_view = w.num_hdvs();
        while w.step_index() < max && !(w.hdvs_cleared(in_view) && w.cav().lane != CavLane::Ramp) {
            let cmd = match (p, w.cav().lane) {
                (Some(p), CavLane::Ramp) if k < p.steps => execute(&w.traffic(), p, k),
                _ => Command::IDLE,
            };
            controls.push(cmd);
            w.step(cmd.accel, cmd.merge);
            k += 1;
            if w.collision().is_some() {
                break;
            }
        }
        arrivals.clear();
        arrivals.extend_from_slice(w.traffic().hdv_arrivals);
        let safe = match (p, w.merge_record()) {
            (Some(p), Some(rec)) => {
                rec.candidate == p.candidate && w.collision().is_none() && {
                    let l_count = w.candidates().len();
                    (0..w.num_hdvs()).all(|i| {
                        let tau = arrivals[i * l_count + rec.candidate];
                        tau.is_nan() || (tau - rec.time).abs() > self.limits.delta
                    })
                }
            }
            _ => false,
        };
        (controls, safe)
    }
}

impl MergePolicy for OraclePolicy {
    fn name(&self) -> String {
        "oracle".into()
    }

    fn privileged(&self) -> bool {
        true
    }

    fn reset(&mut self, _traffic: &Traffic<'_>) {
        self.clock = EpisodeClock::default();
        self.committed.clear();
        self.cursor = 0;
        self.diag = Diagnostics::fresh(false);
    }

    fn act(&mut self, traffic: &Traffic<'_>, world: Option<&World>) -> Command {
        if self.clock.new_episode(traffic.step) {
            self.reset(traffic); // a plan committed in another episode is not replayed
        }
        if traffic.cav.lane != CavLane::Ramp {
            return Command::IDLE;
        }
        if self.cursor < self.committed.len() {
            self.cursor += 1;
            return self.committed[self.cursor - 1];
        }
        let world = world.expect("the oracle needs the world");
        let start = std::time::Instant::now();
        let mut arrivals = Vec::new();
        self.rollout(world, None, &mut arrivals);
        let margins = vec![Margin::symmetric(0.0); arrivals.len()];
        let mut found = None;
        for _ in 0..ORACLE_ITERATIONS {
            // HDVs that never reach a candidate in the rollout arrive after the time limit.
            let known: Vec<f64> = arrivals
                .iter()
                .map(|&t| if t.is_nan() { f64::MAX } else { t })
                .collect();
            let req = PlanRequest {
                now: traffic.time,
                p: traffic.cav.p,
                v: traffic.cav.v,
                candidates: traffic.candidates,
                arrivals: &known,
                margins: &margins,
            };
            let Some(p) = plan(&req, &self.limits).unwrap_or(None) else {
                break;
            };
            let (controls, safe) = self.rollout(world, Some(&p), &mut arrivals);
            if safe {
                found = Some((p, controls));
                break;
            }
        }
        self.diag.record_plan(traffic, found.as_ref().map(|f| &f.0), start);
        match found {
            Some((_, controls)) => {
                self.committed = controls;
                self.cursor = 1;
                self.committed[0]
            }
            None => fallback(traffic),
        }
    }

    fn diagnostics(&self) -> &Diagnostics {
        &self.diag
    }
}

/// The first candidate the CAV has not reached while it is on the ramp (`None` after the merge
/// or past the last candidate): what the rule-based policies decide about.
pub(crate) fn next_candidate_on_ramp(traffic: &Traffic<'_>) -> Option<usize> {
    let cav = traffic.cav;
    if cav.lane != CavLane::Ramp {
        return None;
    }
    traffic.candidates.iter().position(|&c| !reaches(cav.p, c))
}

/// Keep the speed and merge at candidate `l` in the step that reaches it (on the position the
/// world will compute): a rule-based policy that has accepted the gap at `l`.
fn coast_into(traffic: &Traffic<'_>, l: usize) -> Command {
    Command {
        accel: 0.0,
        merge: reaches(traffic.cav_position_after(0.0), traffic.candidates[l]),
        target: Some(l),
    }
}

/// The rule a traffic engineer would write: constant-velocity predictions; approaching each
/// candidate, merge there if the predicted time headways to every HDV exceed `critical_gap`,
/// otherwise keep the speed when the gap may still open or slow down to let HDVs pass.
#[derive(Debug)]
pub struct GapAcceptancePolicy {
    cv: ConstantVelocityPredictor,
    clock: EpisodeClock,
    /// Smallest accepted time headway, s.
    pub critical_gap: f64,
    diag: Diagnostics,
}

impl GapAcceptancePolicy {
    /// The rule for candidates at `candidates`, m, accepting time headways above `critical_gap`, s.
    pub fn new(candidates: Vec<f64>, critical_gap: f64) -> Self {
        Self {
            cv: ConstantVelocityPredictor::new(candidates),
            clock: EpisodeClock::default(),
            critical_gap,
            diag: Diagnostics::default(),
        }
    }
}

impl MergePolicy for GapAcceptancePolicy {
    fn name(&self) -> String {
        "gap-acceptance".into()
    }

    fn reset(&mut self, _traffic: &Traffic<'_>) {
        self.clock = EpisodeClock::default();
        self.diag = Diagnostics::fresh(false);
    }

    fn act(&mut self, traffic: &Traffic<'_>, _world: Option<&World>) -> Command {
        if self.clock.new_episode(traffic.step) {
            self.reset(traffic); // diagnostics of one episode at a time, even without `reset`
        }
        let Some(l) = next_candidate_on_ramp(traffic) else {
            return Command::IDLE;
        };
        let cav = traffic.cav;
        let c = self.cv.candidates[l];
        let t_cav = traffic.time + (c - cav.p) / cav.v.max(0.1);
        let accepted = (0..traffic.num_hdvs()).all(|i| {
            let tau = traffic
                .arrival(i, l)
                .unwrap_or(traffic.time + (c - traffic.hdv_p[i]).max(0.0) / traffic.hdv_v[i].max(0.1));
            (tau - t_cav).abs() > self.critical_gap
        });
        if accepted {
            coast_into(traffic, l)
        } else {
            self.diag.infeasible_steps += 1;
            fallback(traffic)
        }
    }

    fn diagnostics(&self) -> &Diagnostics {
        &self.diag
    }
}

/// The rule of a driver in dense traffic: merge into the gap alongside once its *observed* time
/// headways, the CAV's behind the leader and the follower's behind the CAV (a bumper-to-bumper
/// gap over the rear vehicle's speed), both reach `min_gap / 2`; until then slow down and let
/// HDVs pass (speeding up to race a follower ran the CAV off the ramp in traces). No
/// predictions: it only looks.
#[derive(Debug)]
pub struct HeadwayPolicy {
    /// Smallest accepted gap: the two time headways together, s.
    pub min_gap: f64,
    clock: EpisodeClock,
    diag: Diagnostics,
}

impl HeadwayPolicy {
    /// The rule accepting a gap once both observed time headways reach `min_gap / 2`, s.
    pub fn new(min_gap: f64) -> Self {
        Self {
            min_gap,
            clock: EpisodeClock::default(),
            diag: Diagnostics::default(),
        }
    }
}

impl MergePolicy for HeadwayPolicy {
    fn name(&self) -> String {
        "headway".into()
    }

    fn reset(&mut self, _traffic: &Traffic<'_>) {
        self.clock = EpisodeClock::default();
        self.diag = Diagnostics::fresh(false);
    }

    fn act(&mut self, traffic: &Traffic<'_>, _world: Option<&World>) -> Command {
        if self.clock.new_episode(traffic.step) {
            self.reset(traffic); // diagnostics of one episode at a time, even without `reset`
        }
        let Some(l) = next_candidate_on_ramp(traffic) else {
            return Command::IDLE;
        };
        let cav = traffic.cav;
        let len = traffic.cfg.vehicle_length;
        let ahead = (0..traffic.num_hdvs()).rev().find(|&i| traffic.hdv_p[i] >= cav.p);
        let behind = (0..traffic.num_hdvs()).find(|&i| traffic.hdv_p[i] < cav.p);
        let headway = |gap: f64, speed: f64| if gap <= 0.0 { 0.0 } else { gap / speed.max(0.1) };
        let to_leader = ahead.map_or(f64::INFINITY, |i| headway(traffic.hdv_p[i] - cav.p - len, cav.v));
        let to_follower = behind.map_or(f64::INFINITY, |i| {
            headway(cav.p - traffic.hdv_p[i] - len, traffic.hdv_v[i])
        });
        if to_leader >= 0.5 * self.min_gap && to_follower >= 0.5 * self.min_gap {
            return coast_into(traffic, l);
        }
        self.diag.infeasible_steps += 1;
        fallback(traffic)
    }

    fn diagnostics(&self) -> &Diagnostics {
        &self.diag
    }
}

/// Why a policy cannot be built.
#[derive(Clone, Debug, thiserror::Error, PartialEq)]
pub enum PolicyError {
    /// No policy of this name is in the registry.
    #[error("unknown policy `{name}` (known: {known})")]
    Unknown {
        /// The name asked for.
        name: String,
        /// The registry's names, comma separated.
        known: String,
    },
    /// A parameter override names a parameter the policy does not have.
    #[error("policy `{policy}` has no parameter `{param}` (its parameters: {known})")]
    UnknownParam {
        /// The policy's name.
        policy: String,
        /// The parameter name given.
        param: String,
        /// The policy's parameter names, comma separated.
        known: String,
    },
    /// A parameter override's value is NaN or infinite.
    #[error("parameter `{param}` of `{policy}` must be finite, got {value}")]
    BadParam {
        /// The policy's name.
        policy: String,
        /// The parameter's name.
        param: String,
        /// The value given.
        value: f64,
    },
    /// A parameter override's value is outside the parameter's range.
    #[error("parameter `{param}` of `{policy}` must be {expected}, got {value}")]
    ParamRange {
        /// The policy's name.
        policy: String,
        /// The parameter's name.
        param: String,
        /// The value given.
        value: f64,
        /// What the parameter takes.
        expected: &'static str,
    },
    /// The same parameter is given twice (which one would win is a guess, not a choice).
    #[error("parameter `{param}` of `{policy}` is given twice")]
    RepeatedParam {
        /// The policy's name.
        policy: String,
        /// The parameter's name.
        param: String,
    },
    /// A policy that takes `eps` was built without one; holds its name.
    #[error("policy `{0}` takes eps; none given")]
    MissingEps(String),
    /// The policy's uncertainty bound could not be built (an invalid `eps`, say).
    #[error(transparent)]
    Bound(#[from] crate::bounds::BoundError),
}
