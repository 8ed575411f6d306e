//! The coordinator's view of a world this crate does not simulate (highway-env, say): the
//! other simulator moves the human drivers, this type keeps what the paper's CAV may observe
//! ([`Traffic`]) and the merge's safety record by the same rules as [`crate::World`].
//!
//! The CAV is ours in either world: on the ramp it is the paper's double integrator (eq. (1)
//! under eqs. (2)-(3)), integrated here with the world's own arithmetic, so that a policy's
//! merge request lands on the candidate it aimed at; the other simulator places its ego where
//! [`ObservedTraffic::cav`] says. From the merge on, the other simulator drives it (its lane
//! change and car following) and reports its position and speed.

use crate::world::{first_candidate_after, ramp_progress, record_crossings, RampProgress};
use crate::{
    admissible_cav_accel, cav_position_after, CavLane, CavState, EnvError, MergeRecord, ScenarioConfig, StepEvents,
    Traffic, MAX_HDVS,
};

/// The coordinator's view of another simulator's traffic, advanced one step `dt` at a time.
///
/// HDV `n` is the `n`-th vehicle the caller has ever reported: vehicles keep their index for
/// the whole episode and new ones are appended (as the world's inflow is), so positions are
/// passed in the same order every step. Arrival times `tau_n^l` are interpolated within the
/// step in which an HDV passes candidate `l`, exactly as the world records them.
#[derive(Clone, Debug)]
pub struct ObservedTraffic {
    cfg: ScenarioConfig,
    candidates: Vec<f64>,
    step: usize,
    cav: CavState,
    cav_slot: usize,
    cav_next_candidate: usize,
    hdv_p: Vec<f64>,
    hdv_v: Vec<f64>,
    next_candidate: Vec<usize>,
    arrivals: Vec<f64>,
    entry_step: Vec<u32>,
    merge: Option<MergeRecord>,
    failed_merge: bool,
    collision: bool,
}

impl ObservedTraffic {
    /// The view for scenario `cfg` (its candidates, limits, `dt`, `delta` and settle horizon);
    /// call [`ObservedTraffic::start`] before the first step.
    pub fn new(cfg: ScenarioConfig) -> Result<Self, EnvError> {
        cfg.validate()?;
        let candidates = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
        Ok(Self {
            cfg,
            candidates,
            step: 0,
            cav: CavState {
                p: 0.0,
                v: 0.0,
                u: 0.0,
                lane: CavLane::Ramp,
            },
            cav_slot: 0,
            cav_next_candidate: 0,
            hdv_p: Vec::new(),
            hdv_v: Vec::new(),
            next_candidate: Vec::new(),
            arrivals: Vec::new(),
            entry_step: Vec::new(),
            merge: None,
            failed_merge: false,
            collision: false,
        })
    }

    /// Starts an episode: the CAV on the ramp at position `cav_p` with speed `cav_v`, and the
    /// HDVs in view (front of the platoon first). Candidates behind a vehicle have no observed
    /// arrival. A rejected state leaves the view as it was.
    pub fn start(&mut self, (cav_p, cav_v): (f64, f64), hdv_p: &[f64], hdv_v: &[f64]) -> Result<(), EnvError> {
        check_finite("CAV state", &[cav_p, cav_v])?;
        check_hdvs(hdv_p, hdv_v)?;
        if hdv_p.windows(2).any(|w| w[0] < w[1]) {
            return Err(EnvError::Observation(
                "HDV positions must start front of the platoon first (non-increasing)".into(),
            ));
        }
        if first_candidate_after(&self.candidates, cav_p) >= self.candidates.len() {
            return Err(EnvError::Observation(format!(
                "the CAV starts at {cav_p} m, past the last candidate"
            )));
        }
        if !(cav_v >= self.cfg.cav_v_min && cav_v <= self.cfg.cav_v_max) {
            return Err(EnvError::Observation(format!(
                "CAV speed {cav_v} m/s lies outside the scenario's [{}, {}]",
                self.cfg.cav_v_min, self.cfg.cav_v_max
            )));
        }
        self.step = 0;
        self.cav = CavState {
            p: cav_p,
            v: cav_v,
            u: 0.0,
            lane: CavLane::Ramp,
        };
        self.cav_slot = 0;
        self.cav_next_candidate = first_candidate_after(&self.candidates, cav_p);
        self.hdv_p.clear();
        self.hdv_v.clear();
        self.next_candidate.clear();
        self.arrivals.clear();
        self.entry_step.clear();
        self.merge = None;
        self.failed_merge = false;
        self.collision = false;
        self.take_hdvs(hdv_p, hdv_v);
        Ok(())
    }

    /// The acceleration the CAV gets on the ramp for command `u_cmd` ([`admissible_cav_accel`]).
    pub fn cav_accel_for(&self, u_cmd: f64) -> f64 {
        admissible_cav_accel(&self.cfg, 1.0 / self.cfg.dt, self.cav.v, u_cmd)
    }

    /// Where the CAV on the ramp will be after one step under command `u_cmd`: (position,
    /// speed), the bits [`ObservedTraffic::advance`] computes, for the other simulator to place
    /// its ego during the step. `None` once it has left the ramp.
    pub fn cav_after(&self, u_cmd: f64) -> Option<(f64, f64)> {
        (self.cav.lane == CavLane::Ramp).then(|| {
            let u = self.cav_accel_for(u_cmd);
            (
                cav_position_after(self.cav.p, self.cav.v, u, self.cfg.dt),
                self.cav.v + u * self.cfg.dt,
            )
        })
    }

    /// Advances the view by one step `dt`.
    ///
    /// - `u_cmd`, `merge_request`: the policy's command for the step. While the CAV is on the
    ///   ramp it moves by eq. (1) under its admissible acceleration and merges at the first
    ///   candidate it crosses if `merge_request` (the world's rule); it has failed to merge
    ///   once past the last candidate.
    /// - `merged_cav`: position and speed of the CAV after the step as the other simulator
    ///   reports them, used once it has merged (ignored on the ramp).
    /// - `hdv_p`, `hdv_v`: every HDV after the step, in the order they were first reported,
    ///   new ones appended.
    /// - `collision`: the other simulator found a collision in this step (its own test).
    pub fn advance(
        &mut self,
        (u_cmd, merge_request): (f64, bool),
        merged_cav: (f64, f64),
        hdv_p: &[f64],
        hdv_v: &[f64],
        collision: bool,
    ) -> Result<StepEvents, EnvError> {
        if hdv_p.len() < self.hdv_p.len() {
            return Err(EnvError::Observation(format!(
                "{} HDVs reported after {} were in view: vehicles keep their index and are never removed",
                hdv_p.len(),
                self.hdv_p.len()
            )));
        }
        check_finite("merged CAV state", &[merged_cav.0, merged_cav.1])?;
        check_finite("command", &[u_cmd])?;
        check_hdvs(hdv_p, hdv_v)?;
        // Every check before anything changes: a rejected report leaves the view as it was.
        let mut events = StepEvents::default();
        let dt = self.cfg.dt;
        let t0 = self.time();
        let t1 = (self.step + 1) as f64 * dt;
        let stride = self.candidates.len();
        let old_count = self.hdv_p.len();
        // HDVs in view before the step: crossings between their old and new positions.
        for i in 0..old_count {
            let p_old = self.hdv_p[i];
            record_crossings(
                &self.candidates,
                &mut self.next_candidate[i],
                &mut self.arrivals[i * stride..(i + 1) * stride],
                (t0, dt),
                (p_old, hdv_p[i]),
            );
            self.hdv_p[i] = hdv_p[i];
            self.hdv_v[i] = hdv_v[i];
        }
        self.step += 1;
        self.take_hdvs(&hdv_p[old_count..], &hdv_v[old_count..]);
        match self.cav.lane {
            CavLane::Ramp => {
                let p_old = self.cav.p;
                let u = self.cav_accel_for(u_cmd);
                let (p_new, v_new) = self.cav_after(u_cmd).expect("on the ramp");
                self.cav.p = p_new;
                self.cav.v = v_new;
                self.cav.u = u;
                match ramp_progress(
                    &self.candidates,
                    &mut self.cav_next_candidate,
                    (t0, dt),
                    (p_old, p_new),
                    merge_request,
                ) {
                    RampProgress::Merged(record) => {
                        self.cav.lane = CavLane::Highway;
                        self.cav_slot = self.hdv_p.iter().filter(|&&p| p > p_new).count();
                        self.merge = Some(record);
                        events.merged = true;
                    }
                    RampProgress::Exited => {
                        self.cav.lane = CavLane::Exited;
                        self.failed_merge = true;
                        events.failed_merge = true;
                    }
                    RampProgress::OnRamp => {}
                }
            }
            CavLane::Highway => {
                self.cav.u = (merged_cav.1 - self.cav.v) / dt;
                self.cav.p = merged_cav.0;
                self.cav.v = merged_cav.1;
            }
            CavLane::Exited => {}
        }
        if collision && !self.collision {
            self.collision = true;
            events.collision = true;
        }
        if let Some(rec) = self.merge.as_mut() {
            events.settled = rec.try_settle(&self.arrivals, stride, t1, self.cfg.settle_horizon);
        }
        Ok(events)
    }

    /// Appends HDVs coming into view at the current step (checked by [`check_hdvs`]).
    fn take_hdvs(&mut self, hdv_p: &[f64], hdv_v: &[f64]) {
        for (&p, &v) in hdv_p.iter().zip(hdv_v) {
            let passed = first_candidate_after(&self.candidates, p);
            self.hdv_p.push(p);
            self.hdv_v.push(v);
            self.next_candidate.push(passed);
            self.arrivals
                .extend((0..self.candidates.len()).map(|l| if l < passed { f64::NEG_INFINITY } else { f64::NAN }));
            self.entry_step.push(self.step as u32);
        }
    }

    /// The coordinator's view, as policies take it.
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

    /// The scenario of the view.
    pub fn config(&self) -> &ScenarioConfig {
        &self.cfg
    }

    /// Time since the start, s (`step * dt`, as the world's).
    pub fn time(&self) -> f64 {
        self.step as f64 * self.cfg.dt
    }

    /// Steps since the start.
    pub fn step_index(&self) -> usize {
        self.step
    }

    /// The CAV's state: where the other simulator places its ego while on the ramp.
    pub fn cav(&self) -> CavState {
        self.cav
    }

    /// The merge and its safety record (eq. (5)); `None` until the CAV merges.
    pub fn merge_record(&self) -> Option<MergeRecord> {
        self.merge
    }

    /// Whether the CAV passed the last candidate without merging.
    pub fn failed_merge(&self) -> bool {
        self.failed_merge
    }

    /// Whether the other simulator reported a collision.
    pub fn collision(&self) -> bool {
        self.collision
    }

    /// Whether every HDV in view has passed every candidate.
    pub fn all_hdvs_cleared(&self) -> bool {
        self.next_candidate.iter().all(|&c| c >= self.candidates.len())
    }

    /// Whether the episode is over as the world's would be: a collision, a failed merge or a
    /// settled merge record.
    pub fn terminated(&self) -> bool {
        self.collision || self.failed_merge || self.merge.is_some_and(|m| m.settled)
    }

    /// Whether the time limit is reached.
    pub fn truncated(&self) -> bool {
        !self.terminated() && self.step >= self.cfg.max_steps()
    }
}

/// The checks of an HDV report: as many speeds as positions, finite values, at most
/// [`MAX_HDVS`] vehicles (the world's buffers; a view holds every vehicle ever reported).
fn check_hdvs(hdv_p: &[f64], hdv_v: &[f64]) -> Result<(), EnvError> {
    if hdv_p.len() > MAX_HDVS {
        return Err(EnvError::Observation(format!("more than {MAX_HDVS} HDVs in view")));
    }
    if hdv_p.len() != hdv_v.len() {
        return Err(EnvError::Observation(format!(
            "{} HDV positions but {} speeds",
            hdv_p.len(),
            hdv_v.len()
        )));
    }
    check_finite("HDV positions", hdv_p)?;
    check_finite("HDV speeds", hdv_v)
}

fn check_finite(what: &str, values: &[f64]) -> Result<(), EnvError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(EnvError::Observation(format!("{what}: value {i} is {}", values[i]))),
        None => Ok(()),
    }
}
