//! A conformal safety shield around any policy, and two stand-ins for learned agents.
//!
//! The shield runs the conformal planner beside the agent every step (its predictions, bounds
//! and plan). The agent's command passes when the planner would still stand behind it:
//! - a merge it asks for in this step (the CAV crosses a candidate) goes ahead only if the slot
//!   it lands in keeps eq. (5) against every HDV's bound at that instant ([`slot_is_free`]);
//! - any other command passes only if Problem 2 still has a feasible plan from the state it
//!   leads to (same predictions and bounds, one step later) that merges no later than the
//!   planner's own plan of this step.
//!
//! The plan from the next state is looked for within [`SHIELD_RESERVE`] less of the acceleration
//! range than the guard's own plans use, so when the guard's plan needs more than the reduced
//! range (hard braking to let a platoon pass, say) only commands with the planner's own effect
//! pass: the shield then drives, which is why it acts in most steps of an agent that knows
//! nothing of the traffic.
//!
//! The second half of that rule keeps the planner's liveness: a shield that only asked for
//! *some* feasible plan let a greedy agent race until the one plan left was a slow crawl to the
//! last candidate, which the next step's bounds no longer allowed (traced on seed 10000002: 116
//! interventions, then a failed merge at the end of the ramp).
//!
//! Otherwise the planner's own command replaces it, and the step is counted in
//! [`Diagnostics::shield_interventions`]. Safety rests on the same guarantee as the planner's:
//! from any state the shield lets the CAV reach, a plan that keeps eq. (5) under the bounds
//! exists, and the planner executes it when the agent strays.

use confmerge_env::{crossing_time, reaches, CavLane, EpisodeRng, Traffic, World};

use crate::planner::{plan, slot_is_free, PlanRequest, PlannerLimits};
use crate::policies::{next_candidate_on_ramp, Command, Diagnostics, EpisodeClock, MergePolicy, PlannerPolicy};

/// The share of eq. (2)'s acceleration range the shield keeps in reserve: an agent's command
/// passes only if a plan exists from the state it leads to within the range shrunk by this
/// share, so the planner keeps the rest to absorb how predictions change from step to step.
pub const SHIELD_RESERVE: f64 = 0.5;

/// Accelerations closer than this share of eq. (2)'s range are one command: an agent that
/// drives through float32 actions gets the planner's command back to about 1e-7 of it.
const SAME_COMMAND_TOLERANCE: f64 = 1e-6;

/// Whether commands `a` and `b` make the world do the same: the same applied acceleration (after
/// eqs. (2)-(3)), to [`SAME_COMMAND_TOLERANCE`] of the range, and the same merge, where a merge
/// request counts only in a step that crosses a candidate.
fn same_effect(traffic: &Traffic<'_>, a: &Command, b: &Command) -> bool {
    let cfg = traffic.cfg;
    let (ua, ub) = (traffic.cav_accel_for(a.accel), traffic.cav_accel_for(b.accel));
    if !ua.is_finite() || (ua - ub).abs() > SAME_COMMAND_TOLERANCE * (cfg.cav_u_max - cfg.cav_u_min) {
        return false;
    }
    let crosses = |u_cmd: f64| {
        let next = traffic.cav_position_after(u_cmd);
        traffic
            .candidates
            .iter()
            .any(|&c| !reaches(traffic.cav.p, c) && reaches(next, c))
    };
    (a.merge && crosses(a.accel)) == (b.merge && crosses(b.accel))
}

/// The shield's check and fallback: a planner policy (`guard`) advanced every step.
#[derive(Debug)]
pub struct Shield {
    guard: PlannerPolicy,
    /// The guard's limits with [`SHIELD_RESERVE`] of the acceleration range held back.
    check: PlannerLimits,
}

impl Shield {
    /// A shield whose checks and fallback are `guard`'s (the conformal planner, typically).
    pub fn new(guard: PlannerPolicy) -> Self {
        let check = PlannerLimits {
            u_min: guard.limits.u_min * (1.0 - SHIELD_RESERVE),
            u_max: guard.limits.u_max * (1.0 - SHIELD_RESERVE),
            ..guard.limits
        };
        Self { guard, check }
    }

    /// Starts an episode (call with the first step's traffic).
    pub fn reset(&mut self, traffic: &Traffic<'_>) {
        self.guard.reset(traffic);
    }

    /// The command to execute for `proposed`, and whether the shield replaced it. Call once per
    /// step, every step (the guard's predictor advances with it).
    pub fn filter(&mut self, traffic: &Traffic<'_>, proposed: Command) -> (Command, bool) {
        let own = self.guard.act(traffic, None);
        // The planner's own command (its plan's step, or its fallback when it has no plan) is
        // never overruled: replacing it by what the world would do anyway is no intervention.
        if traffic.cav.lane != CavLane::Ramp || same_effect(traffic, &proposed, &own) || self.admits(traffic, &proposed)
        {
            return (proposed, false);
        }
        self.guard.diag.shield_interventions += 1;
        (own, true)
    }

    /// The guard's diagnostics (its plans, decisions, infeasible steps) with the interventions.
    pub fn diagnostics(&self) -> &Diagnostics {
        &self.guard.diag
    }

    /// Whether the guard's bound learns across episodes.
    pub fn learns(&self) -> bool {
        self.guard.learns()
    }

    /// Whether the planner stands behind `cmd` from this step's state (see the module doc),
    /// on the predictions and bounds the guard just computed.
    fn admits(&self, traffic: &Traffic<'_>, cmd: &Command) -> bool {
        if !cmd.accel.is_finite() {
            return false;
        }
        let (cav, dt) = (traffic.cav, traffic.cfg.dt);
        let u = traffic.cav_accel_for(cmd.accel);
        let p_next = traffic.cav_position_after(cmd.accel);
        let request = |now: f64, p: f64, v: f64| PlanRequest {
            now,
            p,
            v,
            candidates: traffic.candidates,
            arrivals: &self.guard.arrivals,
            margins: &self.guard.margins,
        };
        // The world merges at the first candidate crossed in the step, if asked to.
        let crossed = traffic
            .candidates
            .iter()
            .position(|&c| !reaches(cav.p, c) && reaches(p_next, c));
        if let (true, Some(l)) = (cmd.merge, crossed) {
            let t = crossing_time(traffic.time, dt, traffic.candidates[l], cav.p, p_next);
            return slot_is_free(&request(traffic.time, cav.p, cav.v), &self.guard.limits, l, t).unwrap_or(false);
        }
        let next = request(traffic.time + dt, p_next, cav.v + u * dt);
        let Ok(Some(theirs)) = plan(&next, &self.check) else {
            return false;
        };
        // The guard's own plan of this step (just recorded by its `act`), if it found one.
        let own = self
            .guard
            .diag
            .plans
            .last()
            .filter(|e| e.step == traffic.step && e.feasible)
            .map(|e| e.merge_time);
        own.is_none_or(|t| theirs.merge_time <= t + 1e-9)
    }
}

/// Policy `agent` behind a [`Shield`]: the agent proposes, the shield disposes.
#[derive(Debug)]
pub struct Shielded<P> {
    agent: P,
    shield: Shield,
    label: String,
}

impl<P: MergePolicy> Shielded<P> {
    /// `agent` guarded by `shield`, named `label` in result tables.
    pub fn new(agent: P, shield: Shield, label: impl Into<String>) -> Self {
        Self {
            agent,
            shield,
            label: label.into(),
        }
    }
}

impl<P: MergePolicy> MergePolicy for Shielded<P> {
    fn name(&self) -> String {
        self.label.clone()
    }

    fn reset(&mut self, traffic: &Traffic<'_>) {
        self.agent.reset(traffic);
        self.shield.reset(traffic);
    }

    fn act(&mut self, traffic: &Traffic<'_>, world: Option<&World>) -> Command {
        let proposed = self.agent.act(traffic, world.filter(|_| self.agent.privileged()));
        self.shield.filter(traffic, proposed).0
    }

    /// The shield's: its plans, decisions and interventions (the agent records nothing of note).
    fn diagnostics(&self) -> &Diagnostics {
        self.shield.diagnostics()
    }

    fn privileged(&self) -> bool {
        self.agent.privileged()
    }

    fn learns(&self) -> bool {
        self.agent.learns() || self.shield.learns()
    }
}

/// An impatient merger: full acceleration, and a merge at the first candidate where no HDV's
/// body overlaps the CAV's (any gap at all). What an unconstrained learned policy often becomes.
#[derive(Debug, Default)]
pub struct GreedyPolicy {
    clock: EpisodeClock,
    diag: Diagnostics,
}

impl MergePolicy for GreedyPolicy {
    fn name(&self) -> String {
        "greedy".into()
    }

    fn reset(&mut self, _traffic: &Traffic<'_>) {
        self.clock = EpisodeClock::default();
        self.diag = Diagnostics::fresh(false);
    }

    fn act(&mut self, traffic: &Traffic<'_>, _world: Option<&World>) -> Command {
        if self.clock.new_episode(traffic.step) {
            self.reset(traffic);
        }
        let Some(l) = next_candidate_on_ramp(traffic) else {
            return Command::IDLE;
        };
        let accel = traffic.cfg.cav_u_max;
        let p_next = traffic.cav_position_after(accel);
        let len = traffic.cfg.vehicle_length;
        let gap = traffic.hdv_p.iter().all(|&q| (q - p_next).abs() >= len);
        Command {
            accel,
            merge: reaches(p_next, traffic.candidates[l]) && gap,
            target: None,
        }
    }

    fn diagnostics(&self) -> &Diagnostics {
        &self.diag
    }
}

/// A random agent: acceleration uniform in eq. (2)'s range and a merge request with
/// probability 1/2, every step. Its stream is seeded from the episode's first state, so an
/// episode's draws do not depend on which thread or in what order episodes run.
#[derive(Debug)]
pub struct RandomPolicy {
    clock: EpisodeClock,
    rng: EpisodeRng,
    diag: Diagnostics,
}

impl Default for RandomPolicy {
    fn default() -> Self {
        Self {
            clock: EpisodeClock::default(),
            rng: EpisodeRng::new(0, RANDOM_AGENT_STREAM),
            diag: Diagnostics::default(),
        }
    }
}

/// The random agent's stream index (apart from the world's streams 0-4).
const RANDOM_AGENT_STREAM: u64 = 7;

impl MergePolicy for RandomPolicy {
    fn name(&self) -> String {
        "random".into()
    }

    fn reset(&mut self, traffic: &Traffic<'_>) {
        self.clock = EpisodeClock::default();
        self.diag = Diagnostics::fresh(false);
        let state = traffic.hdv_p.iter().chain(traffic.hdv_v).chain([&traffic.cav.v]);
        let seed = confmerge_env::fnv1a(state.flat_map(|x| x.to_bits().to_le_bytes()));
        self.rng = EpisodeRng::new(seed, RANDOM_AGENT_STREAM);
    }

    fn act(&mut self, traffic: &Traffic<'_>, _world: Option<&World>) -> Command {
        if self.clock.new_episode(traffic.step) {
            self.reset(traffic);
        }
        if traffic.cav.lane != CavLane::Ramp {
            return Command::IDLE;
        }
        let cfg = traffic.cfg;
        Command {
            accel: self.rng.range(cfg.cav_u_min, cfg.cav_u_max),
            merge: self.rng.bernoulli(0.5),
            target: None,
        }
    }

    fn diagnostics(&self) -> &Diagnostics {
        &self.diag
    }
}
