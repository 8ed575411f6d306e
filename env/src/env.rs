//! The Gym-shaped environment over [`World`].

use serde::Serialize;

use crate::config::ScenarioConfig;
use crate::error::{ActionError, EnvError};
use crate::world::{CavLane, StepEvents, World};

/// Features per row of the raw observation: presence, x, v, lane.
pub const OBS_FEATURES: usize = 4;
/// Features per row of the kinematics observation: presence, x, y, vx, vy.
pub const KINEMATICS_FEATURES: usize = 5;
/// Ranges the kinematics observation divides by (highway-env's `Kinematics` defaults for a
/// vehicle speed limit of 40 m/s): relative x within ±200 m, speeds within ±80 m/s; y within
/// two lanes of [`crate::render::LANE_WIDTH`].
pub const KINEMATICS_X_RANGE: f64 = 200.0;
/// See [`KINEMATICS_X_RANGE`].
pub const KINEMATICS_V_RANGE: f64 = 80.0;

/// What the observation holds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ObservationKind {
    /// Rows `(presence, x, v, lane)` in metres and m/s (the CAV's absolute position): the units
    /// the paper's predictor and planner reason in. The default.
    #[default]
    Raw,
    /// highway-env's `Kinematics`: rows `(presence, x, y, vx, vy)`, the HDVs relative to the
    /// CAV, scaled by fixed ranges and clipped to `[-1, 1]` (see the environment doc).
    Kinematics,
}

impl ObservationKind {
    /// The kind named `name` (`raw` or `kinematics`).
    pub fn parse(name: &str) -> Result<Self, EnvError> {
        match name {
            "raw" => Ok(Self::Raw),
            "kinematics" => Ok(Self::Kinematics),
            other => Err(EnvError::UnknownObservation(other.to_string())),
        }
    }

    /// Features per row.
    pub fn features(self) -> usize {
        match self {
            Self::Raw => OBS_FEATURES,
            Self::Kinematics => KINEMATICS_FEATURES,
        }
    }

    /// The symmetric bound of every component.
    pub fn bound(self) -> f64 {
        match self {
            Self::Raw => OBS_BOUND,
            Self::Kinematics => 1.0,
        }
    }
}

/// How the environment presents itself to an agent (the world is the same either way).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct EnvOptions {
    /// The observation's kind.
    pub observation: ObservationKind,
    /// Clip finite out-of-range action components to `[-1, 1]` (highway-env's convention; the
    /// default) instead of rejecting them. NaN and infinite components are errors either way.
    pub clip_actions: bool,
}

impl Default for EnvOptions {
    fn default() -> Self {
        Self {
            observation: ObservationKind::Raw,
            clip_actions: true,
        }
    }
}

/// The reward of one step by term (they add up to the step's reward).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RewardTerms {
    /// Time penalty, `REWARD_TIME_PER_SECOND dt`.
    pub time: f64,
    /// Acceleration penalty, `REWARD_ACCEL_PER_SECOND (u / max|u|)² dt`.
    pub acceleration: f64,
    /// `REWARD_MERGE` in the step the merge executes without a collision, else 0.
    pub merge: f64,
    /// `REWARD_VIOLATION` when the merge record settles with a violation, else 0.
    pub violation: f64,
    /// `REWARD_COLLISION` in the step of a collision, else 0.
    pub collision: f64,
    /// `REWARD_FAILED_MERGE` when the CAV passes the last candidate, else 0.
    pub failed_merge: f64,
}

impl RewardTerms {
    /// The terms' names, in the order of [`RewardTerms::values`].
    pub const NAMES: [&'static str; 6] = [
        "time",
        "acceleration",
        "merge",
        "violation",
        "collision",
        "failed_merge",
    ];

    /// The terms, in the order of [`RewardTerms::NAMES`].
    pub fn values(&self) -> [f64; 6] {
        [
            self.time,
            self.acceleration,
            self.merge,
            self.violation,
            self.collision,
            self.failed_merge,
        ]
    }
}
/// Every observation value lies within `±OBS_BOUND` (positions within 100 km of the start).
pub const OBS_BOUND: f64 = 1e5;
/// Components of the action: acceleration command and merge request.
pub const ACTION_DIM: usize = 2;

/// The throughput benchmarks' action (criterion's `env_step` and `confmerge env-speed`):
/// accelerate gently and request the merge throughout, so that every episode merges at the
/// first candidate (the lane change, the collision test and the settling of the merge record
/// are timed, not only the failed exit) and ends when the record settles or a collision ends it.
pub const BENCH_ACTION: [f64; ACTION_DIM] = [0.3, 1.0];

/// The throughput benchmarks' scenario: the `inflow` preset with a platoon of exactly 5 HDVs at
/// reset and more entering upstream; the benchmarks count the vehicles of every step.
pub fn bench_scenario() -> ScenarioConfig {
    ScenarioConfig {
        hdv_count_min: 5,
        hdv_count_max: 5,
        ..(crate::preset("inflow").expect("the inflow preset exists").build)()
    }
}

/// `t` rounded to nine decimals, far finer than any `dt` (>= 1 ms) and coarse enough to drop
/// the rounding of `step * dt` (13.600000000000001 becomes 13.6).
pub fn round_time(t: f64) -> f64 {
    (t * 1e9).round() / 1e9
}

/// Reward terms (see the environment's doc). Time penalty per simulated second, charged as
/// `dt` times this every step, so that a later merge costs more.
pub const REWARD_TIME_PER_SECOND: f64 = -0.1;
/// Acceleration penalty per second at the largest acceleration magnitude: every step adds
/// `dt (u / max|u|)²` times this.
pub const REWARD_ACCEL_PER_SECOND: f64 = -0.05;
/// Bonus in the step the merge executes, unless a collision happens in that step.
pub const REWARD_MERGE: f64 = 10.0;
/// Penalty when the merge record settles with `min_headway <= delta` (eq. (5) broken).
pub const REWARD_VIOLATION: f64 = -10.0;
/// Penalty in the step of the episode's first collision (which terminates it).
pub const REWARD_COLLISION: f64 = -100.0;
/// Penalty when the CAV passes the last candidate without merging (which terminates the episode).
pub const REWARD_FAILED_MERGE: f64 = -20.0;

/// A box space descriptor that the Python layer turns into `gymnasium.spaces.Box`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BoxSpace {
    /// Dimensions of one sample, e.g. `[1 + obs_vehicles, OBS_FEATURES]` for the observation.
    pub shape: Vec<usize>,
    /// Lower bound of every component.
    pub low: f64,
    /// Upper bound of every component.
    pub high: f64,
    /// NumPy dtype name of the components: `float32` or `float64`.
    pub dtype: &'static str,
}

/// Everything `info` reports; `NaN` / `-1` where a value does not exist yet.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Info {
    /// Simulated time since reset, s (rounded to nine decimals).
    pub time: f64,
    /// Steps taken since reset.
    pub step: usize,
    /// Whether the CAV has merged into the highway lane.
    pub merged: bool,
    /// Merge time `T_m`, s (interpolated within the step, rounded to nine decimals); `NaN`
    /// before the merge.
    pub merge_time: f64,
    /// Candidate the CAV merged at (0-based); -1 before the merge.
    pub merge_candidate: i64,
    /// Smallest `|T_m - tau_n|` at the merge candidate, s; `NaN` until the merge record settles.
    pub min_headway: f64,
    /// Whether the settled merge record breaks eq. (5) (`min_headway <= delta`); false until settled.
    pub violation: bool,
    /// Whether a collision has happened in this episode.
    pub collision: bool,
    /// Whether the CAV passed the last candidate without merging.
    pub failed_merge: bool,
    /// Whether the merge record is final (then `min_headway` and `violation` are set).
    pub settled: bool,
    /// CAV position along the road, m (0 at the ramp entry).
    pub cav_position: f64,
    /// CAV speed, m/s.
    pub cav_speed: f64,
    /// Acceleration applied to the CAV in the last step, after clipping, m/s².
    pub cav_accel: f64,
    /// HDVs in the world: the platoon drawn at reset and the inflow vehicles that have entered.
    pub num_hdvs: usize,
    /// The last step's reward by term (all zero after a reset).
    pub rewards: RewardTerms,
}

/// Result of one `step`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct StepOutcome {
    /// Reward of this step (see the Rewards section of [`MergeEnv`]).
    pub reward: f64,
    /// The episode ended on a collision, a failed merge or the settling of the merge record.
    pub terminated: bool,
    /// The episode reached the time limit without terminating.
    pub truncated: bool,
    /// The info of the state after the step.
    pub info: Info,
}

/// Checks an action and maps it to `(acceleration command, merge request)`.
pub fn decode_action(cfg: &ScenarioConfig, action: &[f64]) -> Result<(f64, bool), ActionError> {
    if action.len() != ACTION_DIM {
        return Err(ActionError::WrongLength {
            expected: ACTION_DIM,
            got: action.len(),
        });
    }
    for (index, &value) in action.iter().enumerate() {
        // One comparison on the valid path: NaN and the infinities fail the range test too.
        if !(-1.0..=1.0).contains(&value) {
            return Err(if value.is_finite() {
                ActionError::OutOfRange { index, value }
            } else {
                ActionError::NotFinite { index, value }
            });
        }
    }
    let u = cfg.cav_u_min + 0.5 * (action[0] + 1.0) * (cfg.cav_u_max - cfg.cav_u_min);
    Ok((u, action[1] > 0.0))
}

/// `action` with its finite components clipped to `[-1, 1]`; a wrong length or a NaN or
/// infinite component is an error, as in [`decode_action`].
pub fn clip_action(action: &[f64]) -> Result<[f64; ACTION_DIM], ActionError> {
    if action.len() != ACTION_DIM {
        return Err(ActionError::WrongLength {
            expected: ACTION_DIM,
            got: action.len(),
        });
    }
    let mut out = [0.0; ACTION_DIM];
    for (index, (&value, o)) in action.iter().zip(&mut out).enumerate() {
        if !value.is_finite() {
            return Err(ActionError::NotFinite { index, value });
        }
        *o = value.clamp(-1.0, 1.0);
    }
    Ok(out)
}

/// Inverse of [`decode_action`]'s acceleration map: the action component for acceleration `u`.
pub fn encode_accel(cfg: &ScenarioConfig, u: f64) -> f64 {
    let a = 2.0 * (u - cfg.cav_u_min) / (cfg.cav_u_max - cfg.cav_u_min) - 1.0;
    a.clamp(-1.0, 1.0)
}

/// The environment's documentation (Description, Action Space, Observation Space, Rewards,
/// Starting State, Episode End, Info, Arguments, Version History): the rustdoc of
/// [`MergeEnv`] and the docstring of the Python `RampMergeEnv`, from one file.
pub const ENV_DOC: &str = include_str!("ramp_merge.md");

/// Whether two actions are the same numbers to the bit (`-0.0` is not `0.0`, NaN is never an
/// encoded action).
fn same_bits(a: &[f64; ACTION_DIM], b: &[f64]) -> bool {
    a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// The action that asks the world for command `(u_cmd, merge)` in its current state: the
/// acceleration the world would apply ([`World::admissible_cav_accel`]) encoded in `[-1, 1]`,
/// and the merge request as `+1` / `-1`. Stepping with it equals [`MergeEnv::step_command`] up
/// to the rounding of the encoding (tested); [`MergeEnv::encode_command`] removes even that.
pub fn command_action(world: &World, u_cmd: f64, merge: bool) -> [f64; ACTION_DIM] {
    let u = world.admissible_cav_accel(world.cav().v, u_cmd);
    [encode_accel(world.config(), u), if merge { 1.0 } else { -1.0 }]
}

#[doc = include_str!("ramp_merge.md")]
#[derive(Clone, Debug)]
pub struct MergeEnv {
    world: World,
    options: EnvOptions,
    obs: Vec<f32>,
    /// HDV rows of `obs` with presence 1, the first ones (the others are all zero).
    rows_present: usize,
    done: bool,
    /// `1 / max |u|`, for the acceleration penalty.
    inv_u_scale: f64,
    max_steps: usize,
    /// The command a policy computed for the current state and the action it was encoded as
    /// ([`MergeEnv::encode_command`]); cleared by every step and reset.
    encoded: Option<EncodedCommand>,
}

/// A command of a policy and the action in `[-1, 1]` that encodes it. The encoding rounds (the
/// decoded acceleration can differ from the command in its last bits), so the env keeps the
/// command beside the action: stepping with that very action executes the command itself, and
/// a policy driven through actions (from Python, behind a shield, in `confmerge.evaluate`) runs
/// the harness's episode bit for bit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EncodedCommand {
    /// The action handed out.
    pub action: [f64; ACTION_DIM],
    /// The acceleration command it stands for, m/s² (before eqs. (2)-(3)).
    pub u_cmd: f64,
    /// The merge request.
    pub merge: bool,
    /// The candidate the policy heads for, if it said (the harness counts a missed one).
    pub target: Option<usize>,
}

impl MergeEnv {
    /// An environment for scenario `cfg` (validated) with the default [`EnvOptions`]; call
    /// [`Self::reset`] before the first step.
    pub fn new(cfg: ScenarioConfig) -> Result<Self, EnvError> {
        Self::with_options(cfg, EnvOptions::default())
    }

    /// An environment for scenario `cfg` presented as `options` say.
    pub fn with_options(cfg: ScenarioConfig, options: EnvOptions) -> Result<Self, EnvError> {
        let rows = 1 + cfg.obs_vehicles;
        let inv_u_scale = 1.0 / cfg.cav_u_max.max(-cfg.cav_u_min);
        let max_steps = cfg.max_steps();
        let world = World::new(cfg)?;
        let mut env = Self {
            world,
            options,
            obs: vec![0.0; rows * options.observation.features()],
            rows_present: 0,
            done: true,
            inv_u_scale,
            max_steps,
            encoded: None,
        };
        env.write_observation();
        Ok(env)
    }

    /// The scenario the environment runs.
    pub fn config(&self) -> &ScenarioConfig {
        self.world.config()
    }

    /// The simulator underneath, read-only (for policies, recording and the oracle).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The options the environment was made with.
    pub fn options(&self) -> EnvOptions {
        self.options
    }

    /// The observation space: `Box(-OBS_BOUND, OBS_BOUND, (1 + obs_vehicles, OBS_FEATURES),
    /// float32)` raw, `Box(-1, 1, (1 + obs_vehicles, KINEMATICS_FEATURES), float32)` kinematics.
    pub fn observation_space(&self) -> BoxSpace {
        let kind = self.options.observation;
        BoxSpace {
            shape: vec![1 + self.config().obs_vehicles, kind.features()],
            low: -kind.bound(),
            high: kind.bound(),
            dtype: "float32",
        }
    }

    /// The action space: `Box(-1, 1, (ACTION_DIM,), float32)`, acceleration command and merge
    /// request (float64 actions are taken too; the environment computes in float64).
    pub fn action_space(&self) -> BoxSpace {
        BoxSpace {
            shape: vec![ACTION_DIM],
            low: -1.0,
            high: 1.0,
            dtype: "float32",
        }
    }

    /// Starts an episode from `seed`; the observation is then in [`Self::observation`].
    pub fn reset(&mut self, seed: u64) -> Info {
        self.world.reset(seed);
        self.done = false;
        self.encoded = None;
        self.write_observation();
        self.info()
    }

    /// The current observation, row-major `(1 + obs_vehicles, features)`.
    pub fn observation(&self) -> &[f32] {
        &self.obs
    }

    /// Whether no episode is running (none started yet, or the last one ended): `step` then
    /// fails with [`ActionError::NeedsReset`].
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// One step; allocation-free. Errors leave the state unchanged.
    pub fn step(&mut self, action: &[f64]) -> Result<StepOutcome, ActionError> {
        if self.done {
            return Err(ActionError::NeedsReset);
        }
        let (u_cmd, merge) = self.decode(action)?;
        let events = self.world.step(u_cmd, merge);
        Ok(self.finish_step(events))
    }

    /// `action` as `(acceleration command, merge request)` under this environment's options:
    /// clipped first with `clip_actions`, else out-of-range components are errors.
    pub fn decode(&self, action: &[f64]) -> Result<(f64, bool), ActionError> {
        self.decode_command(action).map(|(u, merge, _)| (u, merge))
    }

    /// [`MergeEnv::decode`] with the candidate the command heads for: the command itself for
    /// the action [`MergeEnv::encode_command`] handed out for this state, else the decoded
    /// action (no candidate).
    pub fn decode_command(&self, action: &[f64]) -> Result<(f64, bool, Option<usize>), ActionError> {
        if let Some(e) = self
            .encoded
            .filter(|e| action.len() == ACTION_DIM && same_bits(&e.action, action))
        {
            return Ok((e.u_cmd, e.merge, e.target));
        }
        self.decode_plain(action).map(|(u, merge)| (u, merge, None))
    }

    /// The action that encodes command `u_cmd`, `merge` (heading for `target`) in this state
    /// ([`command_action`]), remembered with the command until the next step or reset, so that
    /// stepping with it executes the command exactly ([`EncodedCommand`]).
    pub fn encode_command(&mut self, u_cmd: f64, merge: bool, target: Option<usize>) -> [f64; ACTION_DIM] {
        let action = command_action(&self.world, u_cmd, merge);
        self.encoded = Some(EncodedCommand {
            action,
            u_cmd,
            merge,
            target,
        });
        action
    }

    fn decode_plain(&self, action: &[f64]) -> Result<(f64, bool), ActionError> {
        if self.options.clip_actions {
            decode_action(self.config(), &clip_action(action)?)
        } else {
            decode_action(self.config(), action)
        }
    }

    /// Throughput probe (the benchmarks' loop): `steps` steps with the constant `action`,
    /// resetting with `*seed + 1` whenever an episode ends. Returns the vehicle-steps simulated
    /// (each step moves the CAV and every HDV by `dt`).
    pub fn run_constant_action(&mut self, action: &[f64], seed: &mut u64, steps: u64) -> Result<u64, ActionError> {
        if self.done {
            self.reset(*seed);
        }
        let mut vehicle_steps = 0;
        for _ in 0..steps {
            let out = self.step(action)?;
            vehicle_steps += 1 + self.world.num_hdvs() as u64;
            if out.terminated || out.truncated {
                *seed += 1;
                self.reset(*seed);
            }
        }
        Ok(vehicle_steps)
    }

    /// Steps with an already decoded command (for built-in policies, which need no clipping
    /// of the `[-1, 1]` encoding). The state must not be done.
    pub fn step_command(&mut self, u_cmd: f64, merge: bool) -> Result<StepOutcome, ActionError> {
        if self.done {
            return Err(ActionError::NeedsReset);
        }
        if !u_cmd.is_finite() {
            return Err(ActionError::NotFinite { index: 0, value: u_cmd });
        }
        let events = self.world.step(u_cmd, merge);
        Ok(self.finish_step(events))
    }

    // Always inlined (two callers): the step's reward, flags and observation in one frame.
    #[inline(always)]
    fn finish_step(&mut self, events: StepEvents) -> StepOutcome {
        self.encoded = None;
        // First, so that nothing computed below has to be saved across it.
        self.write_observation();
        let cfg = self.world.config();
        let dt = cfg.dt;
        let u = self.world.cav().u * self.inv_u_scale;
        let mut info = self.info();
        let term = |on: bool, value: f64| if on { value } else { 0.0 };
        let terms = RewardTerms {
            time: REWARD_TIME_PER_SECOND * dt,
            acceleration: REWARD_ACCEL_PER_SECOND * u * u * dt,
            merge: term(events.merged && !events.collision, REWARD_MERGE),
            violation: term(events.settled && info.violation, REWARD_VIOLATION),
            collision: term(events.collision, REWARD_COLLISION),
            failed_merge: term(events.failed_merge, REWARD_FAILED_MERGE),
        };
        // Summed in the order the terms were added before they were reported one by one.
        let reward =
            terms.time + terms.acceleration + terms.merge + terms.violation + terms.collision + terms.failed_merge;
        info.rewards = terms;
        let terminated = info.collision || info.failed_merge || info.settled;
        let truncated = !terminated && self.world.step_index() >= self.max_steps;
        self.done = terminated || truncated;
        StepOutcome {
            reward,
            terminated,
            truncated,
            info,
        }
    }

    /// The info of the current state.
    pub fn info(&self) -> Info {
        let w = &self.world;
        let rec = w.merge_record();
        let cav = w.cav();
        let settled = rec.is_some_and(|r| r.settled);
        let min_headway = rec.map_or(f64::NAN, |r| r.min_headway);
        Info {
            // Rounded to the step for readers (13.6, not 13.600000000000001); the world keeps
            // its own `step * dt`.
            time: round_time(w.time()),
            step: w.step_index(),
            merged: rec.is_some(),
            // Rounded like `time` (22.8, not 22.800000000000004, for a merge at a step's end).
            merge_time: rec.map_or(f64::NAN, |r| round_time(r.time)),
            merge_candidate: rec.map_or(-1, |r| r.candidate as i64),
            min_headway,
            violation: settled && min_headway <= w.config().delta,
            collision: w.collision().is_some(),
            failed_merge: w.failed_merge(),
            settled,
            cav_position: cav.p,
            cav_speed: cav.v,
            cav_accel: cav.u,
            num_hdvs: self.world.num_hdvs(),
            rewards: RewardTerms::default(),
        }
    }

    #[inline(always)]
    fn write_observation(&mut self) {
        match self.options.observation {
            ObservationKind::Raw => self.write_raw_observation(),
            ObservationKind::Kinematics => self.write_kinematics_observation(),
        }
    }

    /// highway-env's `Kinematics` rows: the CAV first, `(1, x, y, vx, vy)` with `x` its position
    /// relative to the end of the merging section (so the row says how much ramp is left) and
    /// `y` its lateral offset below the highway lane; then the nearest HDVs relative to it; each
    /// component divided by its range and clipped to `[-1, 1]`; absent rows all zero.
    fn write_kinematics_observation(&mut self) {
        let traffic = self.world.traffic();
        let cav = traffic.cav;
        let cfg = traffic.cfg;
        let y_range = 2.0 * crate::render::LANE_WIDTH;
        let y_cav = if cav.lane == CavLane::Ramp {
            crate::render::LANE_WIDTH
        } else {
            0.0
        };
        let scale = |v: f64, range: f64| (v / range).clamp(-1.0, 1.0) as f32;
        let (lo, hi) = nearest_window(traffic.hdv_p, cav.p, cfg.obs_vehicles);
        let (cav_row, hdv_rows) = self.obs.split_at_mut(KINEMATICS_FEATURES);
        cav_row.copy_from_slice(&[
            1.0,
            scale(cav.p - cfg.merge_section_end(), KINEMATICS_X_RANGE),
            scale(y_cav, y_range),
            scale(cav.v, KINEMATICS_V_RANGE),
            0.0,
        ]);
        for (j, row) in hdv_rows.chunks_exact_mut(KINEMATICS_FEATURES).enumerate() {
            let i = lo + j;
            if i < hi {
                row.copy_from_slice(&[
                    1.0,
                    scale(traffic.hdv_p[i] - cav.p, KINEMATICS_X_RANGE),
                    scale(-y_cav, y_range),
                    scale(traffic.hdv_v[i] - cav.v, KINEMATICS_V_RANGE),
                    0.0,
                ]);
            } else {
                row.fill(0.0);
            }
        }
    }

    #[inline(always)]
    fn write_raw_observation(&mut self) {
        let traffic = self.world.traffic();
        let cav = traffic.cav;
        let (hdv_p, hdv_v) = (traffic.hdv_p, traffic.hdv_v);
        let (lo, hi) = nearest_window(hdv_p, cav.p, traffic.cfg.obs_vehicles);
        let lane_of_cav = match cav.lane {
            CavLane::Ramp => 0.0,
            _ => 1.0,
        };
        let (cav_row, hdv_rows) = self.obs.split_at_mut(OBS_FEATURES);
        cav_row.copy_from_slice(&[1.0, cav.p as f32, cav.v as f32, lane_of_cav]);
        let count = hi - lo;
        if count != self.rows_present {
            // The present rows changed (a new episode, another platoon size): set the constant
            // columns of every row, presence and lane 1 for an HDV row, all zero for an absent one.
            for (j, row) in hdv_rows.chunks_exact_mut(OBS_FEATURES).enumerate() {
                let flag = if j < count { 1.0 } else { 0.0 };
                row.copy_from_slice(&[flag, 0.0, 0.0, flag]);
            }
            self.rows_present = count;
        }
        // In the present rows only position and speed change from step to step.
        let rows = hdv_rows.chunks_exact_mut(OBS_FEATURES);
        for ((row, &p), &v) in rows.zip(&hdv_p[lo..hi]).zip(&hdv_v[lo..hi]) {
            row[1] = (p - cav.p) as f32;
            row[2] = v as f32;
        }
    }
}

/// The `[lo, hi)` range of the (at most) `k` HDVs nearest to position `x`, for HDV positions
/// stored front first: they form a contiguous window around `x`, all of the platoon when it
/// fits, otherwise grown one vehicle at a time towards the closer side.
fn nearest_window(hdv_p: &[f64], x: f64, k: usize) -> (usize, usize) {
    let n = hdv_p.len();
    if k >= n {
        return (0, n);
    }
    let ahead = hdv_p.iter().take_while(|&&p| p > x).count();
    let (mut lo, mut hi) = (ahead, ahead);
    while hi - lo < k {
        let take_front = if lo == 0 {
            false
        } else if hi == n {
            true
        } else {
            hdv_p[lo - 1] - x <= x - hdv_p[hi]
        };
        if take_front {
            lo -= 1;
        } else {
            hi += 1;
        }
    }
    (lo, hi)
}

#[cfg(test)]
mod tests {
    use super::nearest_window;
    use proptest::prelude::*;

    proptest! {
        /// The window holds `min(k, n)` vehicles and none outside it is nearer than one inside.
        #[test]
        fn nearest_window_holds_the_nearest(
            gaps in prop::collection::vec(0.0f64..50.0, 0..12),
            x in -300.0f64..50.0,
            k in 0usize..14,
        ) {
            // Positions front first (non-increasing), from 0 backwards.
            let hdv_p: Vec<f64> = gaps.iter().scan(0.0, |p, g| { *p -= g; Some(*p) }).collect();
            let (lo, hi) = nearest_window(&hdv_p, x, k);
            prop_assert!(lo <= hi && hi <= hdv_p.len());
            prop_assert_eq!(hi - lo, k.min(hdv_p.len()));
            let farthest_inside = hdv_p[lo..hi].iter().map(|p| (p - x).abs()).fold(0.0, f64::max);
            for (i, p) in hdv_p.iter().enumerate() {
                if i < lo || i >= hi {
                    prop_assert!((p - x).abs() >= farthest_inside, "{i} nearer than the window");
                }
            }
        }
    }
}
