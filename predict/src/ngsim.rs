//! Real human driving: the NGSIM US-101 sample (`../shared/data/ngsim-us101/`) as an
//! arrival-time data set.
//!
//! - **Columns** are found by name: `Vehicle_ID`, `Frame_ID`, `local_y(m)` (longitudinal
//!   position, m), `v_Vel(m)` (speed, m/s), `Space_Headway(m)` (front-to-front distance to the
//!   leader, m; 0 when there is none), `Global_Time` (ms, must advance 100 ms a frame). Rows must be grouped by vehicle with strictly increasing
//!   frames; a malformed row, a missing or repeated column, a line over
//!   [`confmerge_env::MAX_LINE_BYTES`] or a non-increasing frame is an error naming the file and line.
//! - **Arrival points**: [`NGSIM_POINTS`] = 10 points 50 m apart from 100 m to 550 m along the
//!   640 m section; arrival times are interpolated within the 0.1 s frame.
//! - **Observation** `o_n(t)` as in the simulator: the leader's position is
//!   `local_y + Space_Headway`; its speed is the central difference of that position over the
//!   frames where the same leader is seen (a jump of more than [`LEADER_JUMP`] m between frames
//!   means a new leader), smoothed by a centred moving average over 5 frames (0.5 s). The data
//!   have no follower and no CAV, so those entries (and a missing leader) use the simulator's
//!   missing-neighbour convention ([`MISSING_NEIGHBOUR_GAP`] away at the vehicle's own speed).
//! - **Targets**: time to arrival at each point, masked once passed.

use std::collections::HashMap;
use std::path::Path;

use confmerge_env::MISSING_NEIGHBOUR_GAP;

use crate::dataset::{first_crossing, trajectory_from_arrivals, whole_number, Dataset, Trajectory, MAX_WHOLE};
use crate::error::PredictError;

/// Sampling time of NGSIM, s.
pub const NGSIM_DT: f64 = 0.1;
/// The 10 arrival points, m along the section.
pub const NGSIM_POINTS: [f64; 10] = [100.0, 150.0, 200.0, 250.0, 300.0, 350.0, 400.0, 450.0, 500.0, 550.0];
/// A leader position that jumps by more than this between frames is a different leader, m.
pub const LEADER_JUMP: f64 = 3.0;

/// One vehicle's raw track.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Track {
    /// The vehicle's `Vehicle_ID`.
    pub id: u64,
    /// `Frame_ID` of each sample, strictly increasing (one frame is [`NGSIM_DT`]).
    pub frames: Vec<i64>,
    /// Longitudinal position `local_y(m)` of each sample, m.
    pub position: Vec<f64>,
    /// Speed `v_Vel(m)` of each sample, m/s.
    pub speed: Vec<f64>,
    /// Leader position, `NaN` when there is no leader.
    pub leader: Vec<f64>,
}

fn column(headers: &csv::StringRecord, name: &str, path: &str) -> Result<usize, PredictError> {
    headers
        .iter()
        .position(|h| h.trim() == name)
        .ok_or_else(|| PredictError::DataFormat {
            path: path.to_string(),
            line: 1,
            reason: format!("missing column `{name}`"),
        })
}

/// Reads the NGSIM CSV into one track per vehicle, in file order.
pub fn read_ngsim(path: &Path) -> Result<Vec<Track>, PredictError> {
    let shown = path.display().to_string();
    let file = confmerge_env::open_lines(path).map_err(|e| PredictError::DataFormat {
        path: shown.clone(),
        line: 0,
        reason: e.to_string(),
    })?;
    let mut reader = csv::ReaderBuilder::new().flexible(false).from_reader(file);
    let headers = reader.headers().map_err(|e| PredictError::DataFormat {
        path: shown.clone(),
        line: 1,
        reason: e.to_string(),
    })?;
    let headers = headers.clone();
    crate::dataset::unique_columns(headers.iter(), &shown)?;
    let c_id = column(&headers, "Vehicle_ID", &shown)?;
    let c_frame = column(&headers, "Frame_ID", &shown)?;
    let c_y = column(&headers, "local_y(m)", &shown)?;
    let c_v = column(&headers, "v_Vel(m)", &shown)?;
    let c_gap = column(&headers, "Space_Headway(m)", &shown)?;
    // It must advance NGSIM_DT per frame: the loader's time base.
    let c_time = column(&headers, "Global_Time", &shown)?;
    let mut last_time: Option<(u64, i64, f64)> = None;
    let mut tracks: Vec<Track> = Vec::new();
    let mut seen: HashMap<u64, ()> = HashMap::new();
    for (i, record) in reader.records().enumerate() {
        let line = i as u64 + 2;
        let bad = |reason: String| PredictError::DataFormat {
            path: shown.clone(),
            line,
            reason,
        };
        let record = record.map_err(|e| bad(e.to_string()))?;
        let field = |c: usize, name: &str| -> Result<f64, PredictError> {
            let text = record.get(c).unwrap_or("").trim();
            let v: f64 = text
                .parse()
                .map_err(|_| bad(format!("`{name}` is not a number: {text:?}")))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(bad(format!("`{name}` is not finite")))
            }
        };
        let whole = |c: usize, name: &str| -> Result<i64, PredictError> {
            let v = field(c, name)?;
            whole_number(v, 0.0)
                .ok_or_else(|| bad(format!("`{name}` must be a whole number in 0..={MAX_WHOLE}, got {v}")))
        };
        let id = whole(c_id, "Vehicle_ID")? as u64;
        let frame = whole(c_frame, "Frame_ID")?;
        let (y, v, gap) = (
            field(c_y, "local_y(m)")?,
            field(c_v, "v_Vel(m)")?,
            field(c_gap, "Space_Headway(m)")?,
        );
        for (value, name) in [(v, "v_Vel(m)"), (gap, "Space_Headway(m)")] {
            if value < 0.0 {
                return Err(bad(format!("`{name}` is negative: {value}")));
            }
        }
        let new_vehicle = tracks.last().is_none_or(|t| t.id != id);
        if new_vehicle {
            if seen.insert(id, ()).is_some() {
                return Err(bad(format!(
                    "vehicle {id} appears again after other vehicles (rows must be grouped by vehicle)"
                )));
            }
            tracks.push(Track { id, ..Track::default() });
        }
        let t = tracks.last_mut().expect("pushed");
        if let Some(&last) = t.frames.last() {
            if frame <= last {
                return Err(bad(format!(
                    "Frame_ID {frame} does not increase (previous {last}) for vehicle {id}"
                )));
            }
        }
        let time_ms = field(c_time, "Global_Time")?;
        if let Some((last_id, last_frame, last_ms)) = last_time.filter(|(i, _, _)| *i == id) {
            let expected = (frame - last_frame) as f64 * NGSIM_DT * 1000.0;
            if ((time_ms - last_ms) - expected).abs() > 1.0 {
                return Err(bad(format!(
                    "Global_Time advances {} ms over {} frames of vehicle {last_id}; the loader assumes {} s per frame",
                    time_ms - last_ms,
                    frame - last_frame,
                    NGSIM_DT
                )));
            }
        }
        last_time = Some((id, frame, time_ms));
        t.frames.push(frame);
        t.position.push(y);
        t.speed.push(v);
        t.leader.push(if gap > 0.0 { y + gap } else { f64::NAN });
    }
    if tracks.is_empty() {
        return Err(PredictError::EmptyDataset(format!("{shown}: no rows")));
    }
    Ok(tracks)
}

/// Leader speed from its positions: central differences within runs of the same leader, then a
/// centred 5-frame moving average; `NaN` where there is no leader.
pub fn leader_speed(track: &Track, dt: f64) -> Vec<f64> {
    let n = track.leader.len();
    let same = |a: usize, b: usize| {
        let (x, y) = (track.leader[a], track.leader[b]);
        x.is_finite()
            && y.is_finite()
            && (y - x).abs() <= LEADER_JUMP + 40.0 * dt
            && (track.frames[b] - track.frames[a]) == (b - a) as i64
    };
    let mut raw = vec![f64::NAN; n];
    for i in 0..n {
        if !track.leader[i].is_finite() {
            continue;
        }
        let prev = (i > 0 && same(i - 1, i)).then(|| i - 1);
        let next = (i + 1 < n && same(i, i + 1)).then_some(i + 1);
        raw[i] = match (prev, next) {
            (Some(a), Some(b)) => (track.leader[b] - track.leader[a]) / (2.0 * dt),
            (Some(a), None) => (track.leader[i] - track.leader[a]) / dt,
            (None, Some(b)) => (track.leader[b] - track.leader[i]) / dt,
            (None, None) => track.speed[i], // a single frame: assume the follower's speed
        };
    }
    (0..n)
        .map(|i| {
            if raw[i].is_nan() {
                return f64::NAN;
            }
            let (lo, hi) = (i.saturating_sub(2), (i + 2).min(n - 1));
            let vals: Vec<f64> = (lo..=hi)
                .filter(|&j| raw[j].is_finite() && (j == i || same(j.min(i), j.max(i))))
                .map(|j| raw[j])
                .collect();
            (vals.iter().sum::<f64>() / vals.len() as f64).max(0.0)
        })
        .collect()
}

/// Turns a track into a trajectory over `points` (observation convention of the simulator).
pub fn track_to_trajectory(track: &Track, points: &[f64], dt: f64) -> Option<Trajectory> {
    // Arrival times by linear interpolation between frames (time from the first frame).
    let elapsed = |k: usize| (track.frames[k] - track.frames[0]) as f64 * dt;
    let arrival: Vec<f64> = points
        .iter()
        .map(|&c| {
            first_crossing(&track.position, c).map_or(f64::NAN, |(k, frac)| {
                elapsed(k - 1) + frac * (elapsed(k) - elapsed(k - 1))
            })
        })
        .collect();
    let lead_v = leader_speed(track, dt);
    let obs = (0..track.position.len())
        .map(|k| {
            let (p, v) = (track.position[k], track.speed[k]);
            let (lp, lv) = if track.leader[k].is_finite() && lead_v[k].is_finite() {
                (track.leader[k], lead_v[k])
            } else {
                (p + MISSING_NEIGHBOUR_GAP, v)
            };
            [lp, lv, p, v, p - MISSING_NEIGHBOUR_GAP, v, p + MISSING_NEIGHBOUR_GAP, v].map(|x| x as f32)
        })
        .collect();
    trajectory_from_arrivals(obs, elapsed, &arrival, 0, track.id)
}

/// The NGSIM file as a data set over [`NGSIM_POINTS`].
pub fn load_ngsim(path: &Path) -> Result<Dataset, PredictError> {
    let tracks = read_ngsim(path)?;
    let trajectories: Vec<Trajectory> = tracks
        .iter()
        .filter_map(|t| track_to_trajectory(t, &NGSIM_POINTS, NGSIM_DT))
        .collect();
    if trajectories.is_empty() {
        return Err(PredictError::EmptyDataset(format!(
            "{}: no vehicle reaches an arrival point",
            path.display()
        )));
    }
    Ok(Dataset {
        candidates: NGSIM_POINTS.to_vec(),
        dt: NGSIM_DT,
        trajectories,
    })
}
