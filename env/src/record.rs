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
    pub step: usize,
    pub time: f64,
    pub vehicle: usize,
    pub kind: &'static str,
    pub lane: &'static str,
    pub position: f64,
    pub speed: f64,
    pub accel: f64,
    pub mode: &'static str,
    pub altruism: Option<f64>,
}

/// A plan the CAV's policy made at one step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PlanEvent {
    pub step: usize,
    pub time: f64,
    pub feasible: bool,
    /// Planned candidate, -1 when infeasible.
    pub candidate: i64,
    /// Planned merge time (absolute), `NaN` when infeasible.
    pub merge_time: f64,
    /// Planned merge speed, `NaN` when infeasible.
    pub merge_speed: f64,
}

/// A whole episode.
#[derive(Clone, Debug, Default)]
pub struct Recording {
    pub seed: u64,
    pub rows: Vec<RecordRow>,
    pub plans: Vec<PlanEvent>,
    pub merge: Option<MergeRecord>,
}

impl Recording {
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
