//! Episode recording: every vehicle's state every step, plan events and the merge record,
//! exportable as CSV.

use serde::Serialize;

use crate::world::{MergeRecord, World};

/// One vehicle at one step.
///
/// CSV columns: `step, time` (s), `vehicle` (0 = CAV, `1 + n` = HDV `n`, front first), `kind`
/// (`cav`/`hdv`), `lane` (`ramp`/`highway`/`exited`), `position` (m), `speed` (m/s), `accel`
/// (m/s², the acceleration applied in the step that led here), `mode` (HDV hidden mode,
/// `attentive`/`inattentive`; empty for the CAV), `altruism` (HDV `rho`, m/s²; empty for the CAV).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RecordRow {
    /// Step index since reset.
    pub step: usize,
    /// Simulated time, s.
    pub time: f64,
    /// Vehicle id: 0 is the CAV, `1 + n` is HDV `n` (front of the platoon first).
    pub vehicle: usize,
    /// `cav` or `hdv`.
    pub kind: &'static str,
    /// `ramp`, `highway` or `exited` (always `highway` for an HDV).
    pub lane: &'static str,
    /// Position along the road, m (0 at the CAV's ramp entry).
    pub position: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// Acceleration applied in the step that led here, m/s² (0 at reset).
    pub accel: f64,
    /// HDV hidden mode, `attentive`/`inattentive`; empty for the CAV.
    pub mode: &'static str,
    /// HDV altruism level `rho`, m/s²; empty for the CAV.
    pub altruism: Option<f64>,
}

/// A plan the CAV's policy made at one step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PlanEvent {
    /// Step index at which the plan was made.
    pub step: usize,
    /// Simulated time of the plan, s.
    pub time: f64,
    /// Whether the policy found a feasible merge plan.
    pub feasible: bool,
    /// Planned candidate, -1 when infeasible.
    pub candidate: i64,
    /// Planned merge time (absolute), s, `NaN` when infeasible.
    pub merge_time: f64,
    /// Planned merge speed, m/s, `NaN` when infeasible.
    pub merge_speed: f64,
}

/// A whole episode.
#[derive(Clone, Debug, Default)]
pub struct Recording {
    /// Seed the episode was reset with.
    pub seed: u64,
    /// Every vehicle at every captured step, in capture order (the CAV first at each step).
    pub rows: Vec<RecordRow>,
    /// The policy's plans, appended by the caller, one per planning step.
    pub plans: Vec<PlanEvent>,
    /// The merge record as of the last capture; `None` while the CAV has not merged.
    pub merge: Option<MergeRecord>,
}

impl Recording {
    /// An empty recording of the episode with seed `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            ..Self::default()
        }
    }

    /// Appends the state of every vehicle.
    pub fn capture(&mut self, world: &World) {
        let traffic = world.traffic();
        let cav = traffic.cav;
        self.rows.push(RecordRow {
            step: traffic.step,
            time: traffic.time,
            vehicle: 0,
            kind: "cav",
            lane: cav.lane.as_str(),
            position: cav.p,
            speed: cav.v,
            accel: cav.u,
            mode: "",
            altruism: None,
        });
        for n in 0..traffic.num_hdvs() {
            self.rows.push(RecordRow {
                step: traffic.step,
                time: traffic.time,
                vehicle: n + 1,
                kind: "hdv",
                lane: "highway",
                position: traffic.hdv_p[n],
                speed: traffic.hdv_v[n],
                accel: world.hdv_accel(n),
                mode: world.driver_mode(n).as_str(),
                altruism: Some(world.driver_params(n).altruism),
            });
        }
        self.merge = world.merge_record();
    }

    /// The vehicle rows as CSV with a header row.
    pub fn to_csv(&self) -> Result<Vec<u8>, csv::Error> {
        let mut w = csv::Writer::from_writer(Vec::new());
        for row in &self.rows {
            w.serialize(row)?;
        }
        w.into_inner().map_err(|e| e.into_error().into())
    }

    /// The plan events as CSV with a header row.
    pub fn plans_to_csv(&self) -> Result<Vec<u8>, csv::Error> {
        let mut w = csv::Writer::from_writer(Vec::new());
        for p in &self.plans {
            w.serialize(p)?;
        }
        if self.plans.is_empty() {
            w.write_record(["step", "time", "feasible", "candidate", "merge_time", "merge_speed"])?;
        }
        w.into_inner().map_err(|e| e.into_error().into())
    }
}
