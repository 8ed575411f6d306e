//! The merge world: one CAV on the on-ramp and a platoon of HDVs on the highway lane, on one
//! longitudinal coordinate (paper §II, DESIGN.md §3).
//!
//! The world is the simulator only; the Gym-shaped reward, termination and observation live in
//! [`crate::MergeEnv`]. Policies read the world through [`Traffic`], the coordinator's view
//! (positions and speeds of every vehicle, never the drivers' parameters, modes or noise).

use serde::Serialize;

use crate::config::ScenarioConfig;
use crate::driver::{hdv_acceleration, DriverConstants, DriverMode, DriverParams, FREE_ROAD};
use crate::error::ConfigError;
use crate::rng::{
    counter_uniform, geometric_from_uniform, EpisodeRng, DYNAMICS_STREAM, ENTRANT_STREAM_BASE, INFLOW_STREAM,
    SCENARIO_STREAM,
};

/// Where the CAV is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum CavLane {
    /// On the on-ramp (merging lane), before the merge.
    Ramp,
    /// On the highway lane, after the merge.
    Highway,
    /// Left the merging section without merging (failed merge); it no longer interacts.
    Exited,
}

impl CavLane {
    /// The lane's name in recordings: `ramp`, `highway` or `exited`.
    pub fn as_str(self) -> &'static str {
        match self {
            CavLane::Ramp => "ramp",
            CavLane::Highway => "highway",
            CavLane::Exited => "exited",
        }
    }
}

/// Position, speed and last applied acceleration of the CAV.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CavState {
    /// Position along the road, m (0 at the ramp entry; the axis the candidates and HDVs share).
    pub p: f64,
    /// Speed, m/s.
    pub v: f64,
    /// Acceleration applied in the last step, m/s² (0 after reset).
    pub u: f64,
    /// The lane the CAV is in.
    pub lane: CavLane,
}

/// The merge and its safety record (paper eq. (5)).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MergeRecord {
    /// Merge time `T_m`, s (the instant the CAV crossed the candidate, interpolated in the step).
    pub time: f64,
    /// Candidate index `l` (0-based).
    pub candidate: usize,
    /// Smallest `|T_m - tau_n(p_l)|` over the HDVs whose arrival is known; `NaN` until settled.
    pub min_headway: f64,
    /// Whether every HDV's arrival at `p_l` was known when the record settled (otherwise the
    /// missing ones arrive at least `settle_horizon` after the merge).
    pub all_arrivals_known: bool,
    /// Whether the record is final.
    pub settled: bool,
}

impl MergeRecord {
    /// A record of a merge at candidate `candidate` at time `time`, not settled yet.
    fn new(time: f64, candidate: usize) -> Self {
        Self {
            time,
            candidate,
            min_headway: f64::NAN,
            all_arrivals_known: false,
            settled: false,
        }
    }

    /// Settles the record at time `now` once every HDV's arrival at its candidate is known
    /// (`arrivals`: row `n`, `stride` candidates per row), or `settle_horizon` after the merge,
    /// when the missing arrivals are known to lie at least that far after it. Returns whether
    /// it settled in this call. The world and [`crate::ObservedTraffic`] settle by this one rule.
    pub(crate) fn try_settle(&mut self, arrivals: &[f64], stride: usize, now: f64, settle_horizon: f64) -> bool {
        if self.settled {
            return false;
        }
        let mut min_headway = f64::INFINITY;
        let mut all_known = true;
        for &tau in arrivals.iter().skip(self.candidate).step_by(stride) {
            if tau.is_nan() {
                all_known = false;
            } else if tau.is_finite() {
                min_headway = min_headway.min((self.time - tau).abs());
            }
        }
        let waited = now - self.time;
        if !(all_known || waited >= settle_horizon) {
            return false;
        }
        if !all_known {
            min_headway = min_headway.min(waited);
        }
        self.min_headway = min_headway;
        self.all_arrivals_known = all_known;
        self.settled = true;
        true
    }
}

/// What a step on the ramp did to the CAV's merge ([`ramp_progress`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum RampProgress {
    /// Still on the ramp.
    OnRamp,
    /// Merged at the first candidate crossed in the step.
    Merged(MergeRecord),
    /// Passed the last candidate without merging.
    Exited,
}

/// The CAV's candidate bookkeeping for one step on the ramp from `p_old` (at `t0`) to `p_new`
/// (at `t0 + dt`): `next` moves past every candidate reached ([`reaches`]); with
/// `merge_request` the CAV merges at the first of them, at its [`crossing_time`]. The world and
/// [`crate::ObservedTraffic`] decide merges by this one rule.
pub(crate) fn ramp_progress(
    candidates: &[f64],
    next: &mut usize,
    (t0, dt): (f64, f64),
    (p_old, p_new): (f64, f64),
    merge_request: bool,
) -> RampProgress {
    let crossed = *next;
    while candidates.get(*next).is_some_and(|&c| reaches(p_new, c)) {
        *next += 1;
    }
    if merge_request && *next > crossed {
        // Within the crossing tolerance the CAV may stop a hair short of `c`: the merge then
        // happens at the end of the step.
        let time = crossing_time(t0, dt, candidates[crossed], p_old, p_new);
        RampProgress::Merged(MergeRecord::new(time, crossed))
    } else if p_new > *candidates.last().expect("L >= 1") {
        RampProgress::Exited
    } else {
        RampProgress::OnRamp
    }
}

/// Two bodies overlapped in the same lane.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Collision {
    /// Time at the end of the step in which the overlap was found, s.
    pub time: f64,
    /// Vehicle ids: 0 is the CAV, `1 + n` is HDV `n`.
    pub first: usize,
    /// Id of the other vehicle: `first` is the one ahead in a highway-lane overlap, the CAV in an
    /// overlap at the lane change.
    pub second: usize,
}

/// Offset of a missing neighbour in an HDV observation: a virtual vehicle this far away
/// (ahead for a missing leader or CAV, behind for a missing follower) at the HDV's own speed,
/// which exerts no influence in any car-following sense.
pub const MISSING_NEIGHBOUR_GAP: f64 = 250.0;

/// How far short of a candidate a vehicle may end a step and still count as having reached it,
/// m. One micrometre: far below anything physical, far above the rounding of a controller that
/// aims exactly at the candidate (`p + v dt + u dt²/2` rounds to either side of it).
pub const CROSSING_TOLERANCE: f64 = 1e-6;

/// Whether a CAV at `p` has reached candidate position `candidate` (within
/// [`CROSSING_TOLERANCE`]). The world's lane-change test and every policy's merge request use
/// this one rule.
#[inline]
pub fn reaches(p: f64, candidate: f64) -> bool {
    p >= candidate - CROSSING_TOLERANCE
}

/// When a vehicle going from `p_old` (at `t0`) to `p_new` (one step `dt` later) crosses `c`:
/// linear within the step, and the end of the step for a crossing within the tolerance of
/// [`reaches`] (the CAV may stop a hair short of `c`). The merge time of the world's record.
#[inline]
pub fn crossing_time(t0: f64, dt: f64, c: f64, p_old: f64, p_new: f64) -> f64 {
    t0 + dt * ((c - p_old) / (p_new - p_old)).min(1.0)
}

/// Paper eq. (1): the position after one step `dt` at constant acceleration `u`.
#[inline]
pub fn cav_position_after(p: f64, v: f64, u: f64, dt: f64) -> f64 {
    p + (v * dt + u * (0.5 * dt * dt))
}

/// The acceleration the CAV really gets for command `u_cmd` at speed `v`: clipped to eq. (2)
/// and so that the speed stays within eq. (3) at the end of the step (`inv_dt = 1 / dt`).
/// Should `v` lie outside eq. (3), eq. (2) still holds and the speed heads back as fast as it
/// allows.
#[inline]
pub fn admissible_cav_accel(cfg: &ScenarioConfig, inv_dt: f64, v: f64, u_cmd: f64) -> f64 {
    // Plain comparisons: `clamp`'s NaN handling and bounds assertion cost in the hot path.
    let within = |x: f64, lo: f64, hi: f64| {
        let x = if x > lo { x } else { lo };
        if x < hi {
            x
        } else {
            hi
        }
    };
    // Eq. (3) at the end of the step as acceleration bounds inside eq. (2); monotone in the
    // speed limit, so `lowest <= highest` always.
    let lowest = within((cfg.cav_v_min - v) * inv_dt, cfg.cav_u_min, cfg.cav_u_max);
    let highest = within((cfg.cav_v_max - v) * inv_dt, cfg.cav_u_min, cfg.cav_u_max);
    within(u_cmd, lowest, highest)
}

/// Width of an HDV observation `o_n(t)`: (leader p, v, own p, v, follower p, v, CAV p, v).
pub const HDV_OBS_DIM: usize = 8;

/// The coordinator's view of the traffic: everything the paper's CAV may observe.
#[derive(Clone, Copy, Debug)]
pub struct Traffic<'a> {
    /// The scenario being simulated.
    pub cfg: &'a ScenarioConfig,
    /// Current time, s.
    pub time: f64,
    /// Current step index.
    pub step: usize,
    /// The CAV's state.
    pub cav: CavState,
    /// Number of HDVs ahead of the CAV in the highway lane (meaningful once merged).
    pub cav_slot: usize,
    /// HDV positions, front of the platoon first, m.
    pub hdv_p: &'a [f64],
    /// HDV speeds, m/s.
    pub hdv_v: &'a [f64],
    /// Observed arrival times `tau_n^l` (row `n`, column `l`), `NaN` while not yet reached.
    pub hdv_arrivals: &'a [f64],
    /// Step at which each HDV came into view: 0 for the platoon drawn at reset, the step of
    /// its entry for an inflow vehicle. HDV indices never change within an episode (inflow
    /// vehicles are appended behind the platoon), so they identify vehicles.
    pub hdv_entry: &'a [u32],
    /// Candidate positions, m.
    pub candidates: &'a [f64],
}

impl Traffic<'_> {
    /// Number of HDVs in the platoon.
    pub fn num_hdvs(&self) -> usize {
        self.hdv_p.len()
    }

    /// Steps HDV `n` has been observed for: the time index of its predictions and of the
    /// conformal table (the trajectories of the data sets start where the HDV came into view).
    #[inline]
    pub fn observed_steps(&self, n: usize) -> usize {
        self.step - self.hdv_entry[n] as usize
    }

    /// Observed arrival of HDV `n` at candidate `l`, if it has reached it.
    #[inline]
    pub fn arrival(&self, n: usize, l: usize) -> Option<f64> {
        let t = self.hdv_arrivals[n * self.candidates.len() + l];
        (!t.is_nan()).then_some(t)
    }

    /// The acceleration the world applies to the CAV for command `u_cmd` in this state (see
    /// [`admissible_cav_accel`]).
    #[inline]
    pub fn cav_accel_for(&self, u_cmd: f64) -> f64 {
        admissible_cav_accel(self.cfg, 1.0 / self.cfg.dt, self.cav.v, u_cmd)
    }

    /// Where the CAV will be after one step under command `u_cmd`: the world's own arithmetic
    /// (the same bits), so a policy decides its merge request on the state the world computes.
    #[inline]
    pub fn cav_position_after(&self, u_cmd: f64) -> f64 {
        cav_position_after(self.cav.p, self.cav.v, self.cav_accel_for(u_cmd), self.cfg.dt)
    }

    /// Time to collision of the merged CAV with its leader or its follower, whichever is
    /// smaller, s: the bumper-to-bumper gap over the closing speed, `+inf` when neither closes
    /// in, 0 when bodies overlap. `None` while the CAV is not in the highway lane.
    pub fn cav_time_to_collision(&self) -> Option<f64> {
        if self.cav.lane != CavLane::Highway {
            return None;
        }
        let len = self.cfg.vehicle_length;
        let ttc = |gap: f64, closing: f64| {
            if gap <= 0.0 {
                0.0
            } else if closing > 0.0 {
                gap / closing
            } else {
                f64::INFINITY
            }
        };
        let slot = self.cav_slot;
        let ahead = (slot > 0).then(|| {
            ttc(
                self.hdv_p[slot - 1] - self.cav.p - len,
                self.cav.v - self.hdv_v[slot - 1],
            )
        });
        let behind =
            (slot < self.hdv_p.len()).then(|| ttc(self.cav.p - self.hdv_p[slot] - len, self.hdv_v[slot] - self.cav.v));
        Some(ahead.unwrap_or(f64::INFINITY).min(behind.unwrap_or(f64::INFINITY)))
    }

    /// The paper's observation `o_n(t) = (x_{n-1}, x_n, x_{n+1}, x_c)` of HDV `n`, with `x = (p, v)`,
    /// leader and follower taken in the highway lane (the CAV once it has merged). A missing
    /// neighbour is a virtual vehicle [`MISSING_NEIGHBOUR_GAP`] away at the HDV's own speed; the
    /// CAV is missing once it has exited without merging.
    #[inline]
    pub fn hdv_observation(&self, n: usize) -> [f64; HDV_OBS_DIM] {
        let (p, v) = (self.hdv_p[n], self.hdv_v[n]);
        let merged = self.cav.lane == CavLane::Highway;
        let leader = if merged && self.cav_slot == n {
            (self.cav.p, self.cav.v)
        } else if n > 0 {
            (self.hdv_p[n - 1], self.hdv_v[n - 1])
        } else {
            (p + MISSING_NEIGHBOUR_GAP, v)
        };
        let follower = if merged && self.cav_slot == n + 1 {
            (self.cav.p, self.cav.v)
        } else if n + 1 < self.hdv_p.len() {
            (self.hdv_p[n + 1], self.hdv_v[n + 1])
        } else {
            (p - MISSING_NEIGHBOUR_GAP, v)
        };
        let cav = if self.cav.lane == CavLane::Exited {
            (p + MISSING_NEIGHBOUR_GAP, v)
        } else {
            (self.cav.p, self.cav.v)
        };
        [leader.0, leader.1, p, v, follower.0, follower.1, cav.0, cav.1]
    }
}

/// What one step changed.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepEvents {
    /// The CAV merged in this step.
    pub merged: bool,
    /// The CAV left the merging section without merging in this step.
    pub failed_merge: bool,
    /// A collision happened in this step (the first of the episode).
    pub collision: bool,
    /// The merge record settled in this step.
    pub settled: bool,
}

/// One HDV's driver as the step touches it.
#[derive(Clone, Copy, Debug)]
struct HdvDriver {
    /// `DriverParams::constants` of its parameters.
    constants: DriverConstants,
    /// Hidden mode.
    mode: DriverMode,
    /// Steps the mode stays as it is before it switches (drawn at each switch: the per-step
    /// Markov chain of paper eq. (4) with its geometric sojourns drawn whole).
    steps_to_switch: u32,
    /// Position of the next candidate it has not reached (infinite once past them all): one
    /// comparison per step.
    next_crossing: f64,
    /// Last applied acceleration, m/s².
    accel: f64,
}

/// An inflow vehicle that has arrived upstream and waits for its entry gap: drawn from its own
/// stream in the platoon's order (speed, time gap, driver, mode).
#[derive(Clone, Debug)]
struct Entrant {
    rng: EpisodeRng,
    speed: f64,
    gap: f64,
    params: DriverParams,
    mode: DriverMode,
}

impl Entrant {
    /// The `index`-th inflow vehicle of episode `seed`.
    fn draw(cfg: &ScenarioConfig, seed: u64, index: usize) -> Self {
        let mut rng = EpisodeRng::new(seed, ENTRANT_STREAM_BASE + index as u64);
        let speed = rng.range(cfg.hdv_speed_min, cfg.hdv_speed_max);
        let gap = rng.range(cfg.hdv_gap_min, cfg.hdv_gap_max);
        let params = DriverParams::sample(cfg, &mut rng);
        let mode = if rng.bernoulli(cfg.p_start_inattentive) {
            DriverMode::Inattentive
        } else {
            DriverMode::Attentive
        };
        Self {
            rng,
            speed,
            gap,
            params,
            mode,
        }
    }

    /// Front-to-front distance it needs to the vehicle ahead to enter: the initial platoon's
    /// spacing rule.
    fn spacing(&self, cfg: &ScenarioConfig) -> f64 {
        self.speed * self.gap + cfg.vehicle_length + cfg.idm_jam_distance
    }
}

/// The upstream inflow: a Poisson process of arrivals at `inflow_entry`, queued until each has
/// its entry gap.
#[derive(Clone, Debug)]
struct Inflow {
    /// Draws the inter-arrival times ([`INFLOW_STREAM`]).
    rng: EpisodeRng,
    /// Time of the next arrival, s (infinite without inflow).
    next_arrival: f64,
    /// Arrivals that have not entered yet.
    waiting: u32,
    /// The first of them, once drawn.
    head: Option<Entrant>,
}

impl Inflow {
    fn start(cfg: &ScenarioConfig, seed: u64) -> Self {
        let mut rng = EpisodeRng::new(seed, INFLOW_STREAM);
        let next_arrival = Self::interval(cfg, &mut rng);
        Self {
            rng,
            next_arrival,
            waiting: 0,
            head: None,
        }
    }

    /// An exponential inter-arrival time at rate `inflow_rate` (infinite at rate 0).
    fn interval(cfg: &ScenarioConfig, rng: &mut EpisodeRng) -> f64 {
        if cfg.inflow_rate > 0.0 {
            -(1.0 - rng.uniform()).ln() / cfg.inflow_rate
        } else {
            f64::INFINITY
        }
    }
}

/// The simulator state. `Clone` copies everything, random streams included, so a copy rolls
/// forward exactly as the original would (the oracle policy relies on this).
#[derive(Clone, Debug)]
pub struct World {
    cfg: ScenarioConfig,
    /// `1 / dt`, for the per-step speed bounds.
    inv_dt: f64,
    candidates: Vec<f64>,
    step: usize,
    cav: CavState,
    cav_slot: usize,
    /// Index of the first candidate ahead of the CAV (`L` once it has passed them all).
    cav_next_candidate: usize,
    /// The IDM controller the CAV follows its leader with after the merge.
    cav_driver: DriverConstants,
    hdv_p: Vec<f64>,
    hdv_v: Vec<f64>,
    params: Vec<DriverParams>,
    /// What the step changes and reads of each HDV besides position and speed, one record per
    /// HDV (one pointer for the hot loop).
    drivers: Vec<HdvDriver>,
    /// Index of the first candidate each HDV has not reached (`L` once past them all).
    next_candidate: Vec<usize>,
    arrivals: Vec<f64>,
    /// Step at which each HDV entered (see [`Traffic::hdv_entry`]).
    entry_step: Vec<u32>,
    /// Size of the platoon drawn at reset: HDVs `0..initial_hdvs` draw their impulses and mode
    /// switches from the dynamics stream, inflow vehicle `n` from `entrant_rngs[n -
    /// initial_hdvs]`.
    initial_hdvs: usize,
    entrant_rngs: Vec<EpisodeRng>,
    inflow: Inflow,
    rng: EpisodeRng,
    seed: u64,
    merge: Option<MergeRecord>,
    collision: Option<Collision>,
    failed_merge: bool,
}

impl World {
    /// A world for `cfg`, reset with seed 0.
    pub fn new(cfg: ScenarioConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let candidates = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
        let cav_driver = DriverParams {
            desired_speed: cfg.cav_v_max.min(30.0).max(cfg.cav_v_min + 1.0),
            time_headway: 1.2,
            max_accel: cfg.cav_u_max,
            comfort_decel: 2.0_f64.min(-cfg.cav_u_min),
            jam_distance: cfg.idm_jam_distance,
            exponent: 4.0,
            altruism: 0.0,
        }
        .constants();
        let mut world = Self {
            inv_dt: 1.0 / cfg.dt,
            candidates,
            step: 0,
            cav: CavState {
                p: 0.0,
                v: cfg.cav_entry_speed_min,
                u: 0.0,
                lane: CavLane::Ramp,
            },
            cav_slot: 0,
            cav_next_candidate: 0,
            cav_driver,
            hdv_p: Vec::with_capacity(crate::MAX_HDVS),
            hdv_v: Vec::with_capacity(crate::MAX_HDVS),
            params: Vec::with_capacity(crate::MAX_HDVS),
            drivers: Vec::with_capacity(crate::MAX_HDVS),
            next_candidate: Vec::with_capacity(crate::MAX_HDVS),
            arrivals: Vec::with_capacity(crate::MAX_HDVS * cfg.num_candidates),
            entry_step: Vec::with_capacity(crate::MAX_HDVS),
            initial_hdvs: 0,
            entrant_rngs: Vec::with_capacity(crate::MAX_HDVS),
            inflow: Inflow::start(&cfg, 0),
            rng: EpisodeRng::new(0, DYNAMICS_STREAM),
            seed: 0,
            merge: None,
            collision: None,
            failed_merge: false,
            cfg,
        };
        world.reset(0);
        Ok(world)
    }

    /// Starts a new episode drawn from `seed`.
    ///
    /// Starting state: the CAV at `p = 0` on the ramp with an entry speed drawn uniformly; a
    /// platoon of HDVs (size uniform in the configured range) with i.i.d. drivers, initial
    /// speeds and time gaps, placed so that a uniformly chosen point of the platoon reaches the
    /// middle of the merging section within `arrival_jitter` of the CAV's nominal arrival there.
    /// With inflow, more HDVs enter upstream as the episode runs (see
    /// [`ScenarioConfig::inflow_rate`]).
    pub fn reset(&mut self, seed: u64) {
        let cfg = &self.cfg;
        let mut scenario = EpisodeRng::new(seed, SCENARIO_STREAM);
        self.seed = seed;
        self.step = 0;
        self.merge = None;
        self.collision = None;
        self.failed_merge = false;
        self.cav_slot = 0;
        let cav_v0 = scenario.range(cfg.cav_entry_speed_min, cfg.cav_entry_speed_max);
        self.cav = CavState {
            p: 0.0,
            v: cav_v0,
            u: 0.0,
            lane: CavLane::Ramp,
        };
        let n = scenario.int_inclusive(cfg.hdv_count_min, cfg.hdv_count_max);
        self.hdv_p.clear();
        self.hdv_v.clear();
        self.params.clear();
        self.drivers.clear();
        let mut x = 0.0;
        let mut speed_sum = 0.0;
        for i in 0..n {
            let v = scenario.range(cfg.hdv_speed_min, cfg.hdv_speed_max);
            let gap = scenario.range(cfg.hdv_gap_min, cfg.hdv_gap_max);
            if i > 0 {
                x -= v * gap + cfg.vehicle_length + cfg.idm_jam_distance;
            }
            let params = DriverParams::sample(cfg, &mut scenario);
            let mode = if scenario.bernoulli(cfg.p_start_inattentive) {
                DriverMode::Inattentive
            } else {
                DriverMode::Attentive
            };
            self.hdv_p.push(x);
            self.hdv_v.push(v);
            self.params.push(params);
            self.drivers.push(HdvDriver {
                constants: params.constants(),
                mode,
                steps_to_switch: 0,           // drawn from the dynamics stream below
                next_crossing: f64::INFINITY, // set with the candidates below
                accel: 0.0,
            });
            speed_sum += v;
        }
        let mean_speed = speed_sum / n as f64;
        let middle = 0.5 * (cfg.first_candidate + cfg.merge_section_end());
        let cav_arrival = middle / cav_v0 + scenario.range(-cfg.arrival_jitter, cfg.arrival_jitter);
        let anchor = scenario.uniform() * x; // a point between the front (0) and the back (x)
        let offset = middle - mean_speed * cav_arrival - anchor;
        for p in &mut self.hdv_p {
            *p += offset;
        }
        self.reset_candidate_bookkeeping();
        self.initial_hdvs = n;
        self.entry_step.clear();
        self.entry_step.resize(n, 0);
        self.entrant_rngs.clear();
        self.inflow = Inflow::start(&self.cfg, seed);
        self.rng = EpisodeRng::new(seed, DYNAMICS_STREAM);
        self.draw_sojourns();
    }

    /// Draws every driver's steps until its mode switches, for the mode it is in now.
    fn draw_sojourns(&mut self) {
        for d in &mut self.drivers {
            d.steps_to_switch = self.rng.failures_before_success(d.mode.switch_probability(&self.cfg));
        }
    }

    /// Index of the first candidate ahead of position `p`.
    fn first_candidate_after(&self, p: f64) -> usize {
        first_candidate_after(&self.candidates, p)
    }

    /// Next candidates and arrival rows from the current positions: candidates already behind
    /// a vehicle have no observed arrival (`-inf`), those ahead are not reached yet (`NaN`).
    fn reset_candidate_bookkeeping(&mut self) {
        self.cav_next_candidate = self.first_candidate_after(self.cav.p);
        self.next_candidate.clear();
        self.arrivals.clear();
        for i in 0..self.hdv_p.len() {
            let passed = self.first_candidate_after(self.hdv_p[i]);
            self.next_candidate.push(passed);
            self.drivers[i].next_crossing = self.candidates.get(passed).copied().unwrap_or(f64::INFINITY);
            for l in 0..self.candidates.len() {
                self.arrivals
                    .push(if l < passed { f64::NEG_INFINITY } else { f64::NAN });
            }
        }
    }

    /// The scenario the world simulates.
    pub fn config(&self) -> &ScenarioConfig {
        &self.cfg
    }

    /// Seed of the current episode (the last [`Self::reset`]).
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Steps taken since the last reset.
    pub fn step_index(&self) -> usize {
        self.step
    }

    /// Simulated time since the last reset, s: the step index times `dt`.
    pub fn time(&self) -> f64 {
        // Through i64: the signed conversion is one instruction, the unsigned one six; a step
        // count never reaches 2^63.
        self.step as i64 as f64 * self.cfg.dt
    }

    /// The CAV's current state.
    pub fn cav(&self) -> CavState {
        self.cav
    }

    /// Number of HDVs in this episode's platoon.
    pub fn num_hdvs(&self) -> usize {
        self.hdv_p.len()
    }

    /// Candidate positions `p_l`, m, in increasing order.
    pub fn candidates(&self) -> &[f64] {
        &self.candidates
    }

    /// The merge and its safety record; `None` until the CAV merges.
    pub fn merge_record(&self) -> Option<MergeRecord> {
        self.merge
    }

    /// The episode's first collision, if one has happened.
    pub fn collision(&self) -> Option<Collision> {
        self.collision
    }

    /// Whether the CAV has passed the last candidate without merging.
    pub fn failed_merge(&self) -> bool {
        self.failed_merge
    }

    /// Privileged: the hidden parameters of HDV `n` (for recording and the oracle, never for
    /// policies that play by the paper's rules).
    pub fn driver_params(&self, n: usize) -> &DriverParams {
        &self.params[n]
    }

    /// Privileged: the hidden mode of HDV `n`.
    pub fn driver_mode(&self, n: usize) -> DriverMode {
        self.drivers[n].mode
    }

    /// Last applied acceleration of HDV `n`.
    pub fn hdv_accel(&self, n: usize) -> f64 {
        self.drivers[n].accel
    }

    /// The coordinator's view.
    pub fn traffic(&self) -> Traffic<'_> {
        Traffic {
            cfg: &self.cfg,
            time: self.time(),
            step: self.step,
            cav: self.cav,
            cav_slot: self.cav_slot,
            hdv_p: &self.hdv_p,
            hdv_v: &self.hdv_v,
            hdv_arrivals: &self.arrivals,
            hdv_entry: &self.entry_step,
            candidates: &self.candidates,
        }
    }

    /// Whether every HDV in view has passed every candidate (nothing left to observe until
    /// the inflow brings another).
    pub fn all_hdvs_cleared(&self) -> bool {
        self.hdvs_cleared(self.num_hdvs())
    }

    /// Whether HDVs `0..count` have passed every candidate.
    pub fn hdvs_cleared(&self, count: usize) -> bool {
        self.next_candidate[..count].iter().all(|&c| c >= self.candidates.len())
    }

    /// Inflow vehicles that have arrived upstream and wait for their entry gap.
    pub fn inflow_waiting(&self) -> u32 {
        self.inflow.waiting
    }

    /// The acceleration the CAV would really get for command `u_cmd` at speed `v` (see
    /// [`admissible_cav_accel`]).
    #[inline]
    pub fn admissible_cav_accel(&self, v: f64, u_cmd: f64) -> f64 {
        admissible_cav_accel(&self.cfg, self.inv_dt, v, u_cmd)
    }

    /// Advances the world by one step `dt`. `u_cmd` is the CAV's acceleration command (used
    /// while it is on the ramp; after the merge the CAV follows its new leader with an IDM
    /// controller); `merge_request` merges the CAV at the candidate it crosses during this step.
    ///
    /// Allocation-free.
    pub fn step(&mut self, u_cmd: f64, merge_request: bool) -> StepEvents {
        let mut events = StepEvents::default();
        let dt = self.cfg.dt;
        let len = self.cfg.vehicle_length;
        let t0 = self.time();
        let cav_on_ramp = self.cav.lane == CavLane::Ramp;

        // 1. Accelerations from the state at the start of the step (synchronous update), and
        // 2. integration (paper eq. (1) for every vehicle) with the candidate crossings.
        let cav_u = match self.cav.lane {
            CavLane::Ramp => self.admissible_cav_accel(self.cav.v, u_cmd),
            CavLane::Highway => {
                let (gap, dv) = match self.cav_slot {
                    0 => FREE_ROAD,
                    s => (self.hdv_p[s - 1] - self.cav.p - len, self.cav.v - self.hdv_v[s - 1]),
                };
                let a = self.cav_driver.idm_accel(self.cav.v, gap, dv);
                self.admissible_cav_accel(self.cav.v, a)
            }
            CavLane::Exited => 0.0,
        };
        let cav_start = self.cav;
        if self.cav.lane != CavLane::Exited {
            self.cav.p = cav_position_after(self.cav.p, self.cav.v, cav_u, dt);
            self.cav.v += cav_u * dt;
            self.cav.u = cav_u;
        }
        let min_gap = self.step_hdvs(t0, &cav_start);
        let cav_p_old = cav_start.p;
        self.step += 1;
        let t1 = self.time();

        // 3. Lane change and failed merge. The CAV merges at the first candidate it crossed.
        if cav_on_ramp {
            let p_new = self.cav.p;
            let progress = ramp_progress(
                &self.candidates,
                &mut self.cav_next_candidate,
                (t0, dt),
                (cav_p_old, p_new),
                merge_request,
            );
            if let RampProgress::Merged(record) = progress {
                self.cav.lane = CavLane::Highway;
                self.cav_slot = self.hdv_p.iter().filter(|&&p| p > p_new).count();
                self.merge = Some(record);
                events.merged = true;
                // A body overlap at the instant of the lane change is a collision.
                if self.collision.is_none() {
                    if let Some(i) = self.hdv_p.iter().position(|&p| (p - p_new).abs() < len) {
                        self.collision = Some(Collision {
                            time: t1,
                            first: 0,
                            second: i + 1,
                        });
                        events.collision = true;
                    }
                }
            } else if progress == RampProgress::Exited {
                self.cav.lane = CavLane::Exited;
                self.failed_merge = true;
                events.failed_merge = true;
            }
        }

        // 4. Collisions in the highway lane (consecutive bodies in lane order). The HDV loop
        // measured every gap but the one in front of the CAV (or, if it merged in this step,
        // the two around it); only when one of them is short is the overlap looked for.
        let cav_front_gap = match (self.cav.lane, self.cav_slot) {
            (CavLane::Highway, s) if s > 0 => self.hdv_p[s - 1] - self.cav.p,
            _ => f64::INFINITY,
        };
        let possible_overlap = min_gap < len || cav_front_gap < len || events.merged;
        if self.collision.is_none() && possible_overlap {
            if let Some(c) = self.first_highway_overlap(t1) {
                self.collision = Some(c);
                events.collision = true;
            }
        }

        // 5. Settle the merge record once the headways are known.
        if let Some(rec) = self.merge.as_mut() {
            events.settled = rec.try_settle(&self.arrivals, self.candidates.len(), t1, self.cfg.settle_horizon);
        }

        // 6. Upstream inflow.
        if self.inflow.next_arrival <= t1 || self.inflow.waiting > 0 {
            self.admit_inflow(t1);
        }
        events
    }

    /// Counts the arrivals up to `t1` and lets the first waiting vehicle enter if the vehicle
    /// ahead of the entry (the last HDV, or the CAV merged behind them all) leaves it its
    /// spacing; at most one per step. Allocation-free: the buffers hold [`crate::MAX_HDVS`].
    #[cold]
    #[inline(never)]
    fn admit_inflow(&mut self, t1: f64) {
        while self.inflow.next_arrival <= t1 {
            self.inflow.waiting += 1;
            self.inflow.next_arrival += Inflow::interval(&self.cfg, &mut self.inflow.rng);
        }
        let n = self.hdv_p.len();
        if self.inflow.waiting == 0 || n >= crate::MAX_HDVS {
            return;
        }
        let (cfg, seed, initial) = (&self.cfg, self.seed, self.initial_hdvs);
        let head = self
            .inflow
            .head
            .get_or_insert_with(|| Entrant::draw(cfg, seed, n - initial));
        let tail = if self.cav.lane == CavLane::Highway && self.cav_slot == n {
            self.cav.p
        } else {
            self.hdv_p.last().copied().unwrap_or(f64::INFINITY)
        };
        let entry = cfg.inflow_entry;
        if tail - entry < head.spacing(cfg) {
            return;
        }
        let e = self.inflow.head.take().expect("drawn above");
        self.inflow.waiting -= 1;
        self.hdv_p.push(entry);
        self.hdv_v.push(e.speed);
        self.params.push(e.params);
        let mut rng = e.rng;
        self.drivers.push(HdvDriver {
            constants: e.params.constants(),
            mode: e.mode,
            steps_to_switch: rng.failures_before_success(e.mode.switch_probability(&self.cfg)),
            next_crossing: f64::INFINITY,
            accel: 0.0,
        });
        let passed = self.first_candidate_after(entry);
        self.next_candidate.push(passed);
        self.drivers[n].next_crossing = self.candidates.get(passed).copied().unwrap_or(f64::INFINITY);
        for l in 0..self.candidates.len() {
            self.arrivals
                .push(if l < passed { f64::NEG_INFINITY } else { f64::NAN });
        }
        self.entry_step.push(self.step as u32);
        self.entrant_rngs.push(rng);
    }

    /// Moves every HDV one step: acceleration from the state at the start of the step (each
    /// driver sees its leader where the leader was then, carried through the loop in `leader`;
    /// the CAV's is `cav_start`), integration, mode switch and candidate crossings, in one pass
    /// over the platoon. Returns the smallest bumper-to-front distance after the step between
    /// an HDV and the vehicle ahead of it in the highway lane (the CAV, already moved, for the
    /// HDV behind it once merged).
    #[inline]
    fn step_hdvs(&mut self, t0: f64, cav_start: &CavState) -> f64 {
        let cfg = &self.cfg;
        let (dt, len) = (cfg.dt, cfg.vehicle_length);
        let (dt2, inv_dt) = (0.5 * dt * dt, self.inv_dt);
        let cav = *cav_start;
        let cav_new_p = self.cav.p;
        let cav_on_ramp = cav.lane == CavLane::Ramp;
        // The HDV whose leader is the CAV (none before the merge).
        let behind_cav = if cav.lane == CavLane::Highway {
            self.cav_slot
        } else {
            usize::MAX
        };
        let n = self.hdv_p.len();
        let alerting = cfg.alert_switch_probability > 0.0;
        let step = self.step as u64;
        // Local slices of exactly `n` (disjoint fields): no bounds checks, no reloads through `self`.
        let hdv_p = &mut self.hdv_p[..n];
        let hdv_v = &mut self.hdv_v[..n];
        let drivers = &mut self.drivers[..n];
        let rng = &mut self.rng;
        // Inflow vehicles (indices from `initial_hdvs` on) draw from their own streams.
        let initial = self.initial_hdvs;
        let entrant_rngs = &mut self.entrant_rngs[..];
        // The vehicle ahead: (position and speed at the start of the step, position after it);
        // none for the front HDV (see FREE_ROAD).
        let mut ahead = (f64::INFINITY, 0.0, f64::INFINITY);
        let mut min_gap = f64::INFINITY;
        for i in 0..n {
            let (p, v) = (hdv_p[i], hdv_v[i]);
            let (leader_p, leader_v, leader_new_p) = if i == behind_cav {
                (cav.p, cav.v, cav_new_p)
            } else {
                ahead
            };
            // One draw per vehicle and step (and one per mode switch, which does not depend on
            // the traffic): every policy sees the same noise.
            let rng = if i < initial {
                &mut *rng
            } else {
                &mut entrant_rngs[i - initial]
            };
            let z = rng.normal_from_u32();
            let dp = cav_on_ramp.then_some(p - cav.p);
            let d = &mut drivers[i];
            let a = hdv_acceleration(cfg, &d.constants, d.mode, v, leader_p - p - len, v - leader_v, dp, z);
            let floor = -v * inv_dt; // speeds never become negative
            let a = if a < floor { floor } else { a };
            if d.steps_to_switch == 0 {
                if alerting {
                    // With alerts the switch times depend on the traffic: their sojourns come from
                    // counters too, so the stream (impulses) stays the same for every policy.
                    switch_mode_by_counter(cfg, d, (self.seed, i as u64, step));
                } else {
                    switch_mode(cfg, d, rng);
                }
            } else {
                d.steps_to_switch -= 1;
            }
            if alerting && d.mode == DriverMode::Inattentive {
                let close = dp.is_some_and(|dp| dp.abs() < cfg.alert_distance);
                let closing = leader_p.is_finite() && v - leader_v > cfg.alert_closing_speed;
                if close || closing {
                    alert(cfg, d, (self.seed, i as u64, step));
                }
            }
            let p_new = p + v * dt + a * dt2;
            let v_new = v + a * dt;
            hdv_p[i] = p_new;
            hdv_v[i] = if v_new < 0.0 { 0.0 } else { v_new };
            d.accel = a;
            if p_new >= d.next_crossing {
                d.next_crossing = record_crossings(
                    &self.candidates,
                    &mut self.next_candidate[i],
                    &mut self.arrivals[i * self.candidates.len()..],
                    (t0, dt),
                    (p, p_new),
                );
            }
            let gap = leader_new_p - p_new;
            min_gap = if gap < min_gap { gap } else { min_gap };
            ahead = (p, v, p_new);
        }
        min_gap
    }

    fn first_highway_overlap(&self, time: f64) -> Option<Collision> {
        let len = self.cfg.vehicle_length;
        let merged = self.cav.lane == CavLane::Highway;
        for i in 1..self.hdv_p.len() {
            if merged && self.cav_slot == i {
                continue; // the CAV sits between i-1 and i; checked below
            }
            if self.hdv_p[i - 1] - self.hdv_p[i] < len {
                return Some(Collision {
                    time,
                    first: i,
                    second: i + 1,
                });
            }
        }
        if merged {
            let s = self.cav_slot;
            if s > 0 && self.hdv_p[s - 1] - self.cav.p < len {
                return Some(Collision {
                    time,
                    first: s,
                    second: 0,
                });
            }
            if s < self.hdv_p.len() && self.cav.p - self.hdv_p[s] < len {
                return Some(Collision {
                    time,
                    first: 0,
                    second: s + 1,
                });
            }
        }
        None
    }

    /// Test and scenario-construction hook: places the vehicles by hand (front of the platoon
    /// first) keeping the drivers drawn at reset for the first `hdvs.len()` slots.
    pub fn set_state(&mut self, cav: (f64, f64), hdvs: &[(f64, f64)]) {
        assert!(
            hdvs.len() <= self.params.len(),
            "set_state: more HDVs than drawn at reset"
        );
        self.cav.p = cav.0;
        self.cav.v = cav.1;
        self.cav.lane = CavLane::Ramp;
        assert!(
            self.hdv_p.len() == self.initial_hdvs,
            "set_state: call it right after reset, before any inflow vehicle entered"
        );
        self.hdv_p.truncate(hdvs.len());
        self.hdv_v.truncate(hdvs.len());
        self.params.truncate(hdvs.len());
        self.drivers.truncate(hdvs.len());
        self.entry_step.truncate(hdvs.len());
        self.initial_hdvs = hdvs.len();
        for (i, &(p, v)) in hdvs.iter().enumerate() {
            self.hdv_p[i] = p;
            self.hdv_v[i] = v;
        }
        self.reset_candidate_bookkeeping();
    }

    /// Test and scenario-construction hook: overrides the drivers' parameters and modes.
    pub fn set_drivers(&mut self, params: &[DriverParams], mode: DriverMode) {
        assert_eq!(params.len(), self.params.len(), "set_drivers: one driver per HDV");
        self.params.copy_from_slice(params);
        for (d, p) in self.drivers.iter_mut().zip(params) {
            d.constants = p.constants();
            d.mode = mode;
        }
        self.draw_sojourns();
    }
}

/// Index of the first candidate ahead of `p`: those before it are passed (no arrival observed).
pub(crate) fn first_candidate_after(candidates: &[f64], p: f64) -> usize {
    candidates.iter().take_while(|&&c| c <= p).count()
}

/// Records the arrivals of an HDV that moved from `p_old` to `p_new` during the step starting at
/// `t0` at the candidates it crossed (interpolated in the step), and returns the position of the
/// next candidate ahead (infinite once past them all). Candidates are in order, so the crossed
/// ones start at `*next`. Rare (a few times per HDV and episode), so kept out of the hot loop.
#[cold]
#[inline(never)]
pub(crate) fn record_crossings(
    candidates: &[f64],
    next: &mut usize,
    arrival_row: &mut [f64],
    (t0, dt): (f64, f64),
    (p_old, p_new): (f64, f64),
) -> f64 {
    while let Some(&c) = candidates.get(*next) {
        if p_new < c {
            return c;
        }
        arrival_row[*next] = t0 + dt * (c - p_old) / (p_new - p_old);
        *next += 1;
    }
    f64::INFINITY
}

/// An alerted inattentive driver becomes attentive with probability `alert_switch_probability`
/// this step; its next sojourn is drawn then. Both draws are counter-based on
/// `(seed, driver, step)`, so the episode's streams (impulses, other switches) do not depend on
/// whether, or how often, the traffic alerted anybody.
#[cold]
fn alert(cfg: &ScenarioConfig, driver: &mut HdvDriver, (seed, hdv, step): (u64, u64, u64)) {
    if counter_uniform(seed, hdv, step, 0) < cfg.alert_switch_probability {
        driver.mode = DriverMode::Attentive;
        driver.steps_to_switch = geometric_from_uniform(
            DriverMode::Attentive.switch_probability(cfg),
            counter_uniform(seed, hdv, step, 1),
        );
    }
}

/// [`switch_mode`] with the next sojourn drawn from a counter (alerts are on).
#[cold]
#[inline(never)]
fn switch_mode_by_counter(cfg: &ScenarioConfig, driver: &mut HdvDriver, (seed, hdv, step): (u64, u64, u64)) {
    if driver.mode.switch_probability(cfg) > 0.0 {
        driver.mode = driver.mode.other();
    }
    driver.steps_to_switch =
        geometric_from_uniform(driver.mode.switch_probability(cfg), counter_uniform(seed, hdv, step, 2));
}

/// The driver's sojourn in its mode is over: it switches (unless the mode is absorbing, then
/// the sojourn was `u32::MAX` steps and it stays) and draws the length of the next one.
#[cold]
#[inline(never)]
fn switch_mode(cfg: &ScenarioConfig, driver: &mut HdvDriver, rng: &mut EpisodeRng) {
    if driver.mode.switch_probability(cfg) > 0.0 {
        driver.mode = driver.mode.other();
    }
    driver.steps_to_switch = rng.failures_before_success(driver.mode.switch_probability(cfg));
}
