//! A loader for exiD-format (levelX) recordings, for users who hold that data (it cannot be
//! redistributed; the tests use small files in the same format that they write themselves).
//!
//! Files of one recording `XX`: `XX_recordingMeta.csv` (its `frameRate` gives the sampling
//! time), `XX_tracksMeta.csv` (`trackId`, `class`) and `XX_tracks.csv`, all read by column
//! name. In `XX_tracks.csv`, list-valued columns (`laneletId`, ...) hold `;`-separated values
//! and absent neighbour ids are `-1`.
//!
//! The vehicles kept are those driving on the lane next to the merging lane, given as its
//! lanelet ids ([`ExidOptions::lanelets`]); each contributes the longest run of consecutive
//! frames it spends there. The longitudinal coordinate is the projection of
//! `(xCenter, yCenter)` on the road direction ([`ExidOptions::heading_deg`], by default the
//! circular mean of the kept rows' `heading`), shifted so that the smallest kept position is 0;
//! speeds are `lonVelocity`. Leader and follower are `leadId` and `rearId` (their positions and
//! speeds at the same frame); there is no CAV, so it and absent neighbours use the simulator's
//! missing-neighbour convention. Targets: time to arrival at [`ExidOptions::points`].

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use confmerge_env::MISSING_NEIGHBOUR_GAP;

use crate::dataset::{first_crossing, trajectory_from_arrivals, whole_number, Dataset, MAX_WHOLE};
use crate::error::PredictError;

/// What to extract from a recording.
#[derive(Clone, Debug, PartialEq)]
pub struct ExidOptions {
    /// Lanelet ids of the lane next to the merging lane.
    pub lanelets: Vec<i64>,
    /// Road direction in degrees (exiD's heading convention); `None` estimates it.
    pub heading_deg: Option<f64>,
    /// Arrival points along the projected coordinate, m.
    pub points: Vec<f64>,
}

struct Table {
    path: String,
    headers: Vec<String>,
    rows: Vec<(u64, csv::StringRecord)>,
}

impl Table {
    fn read(path: &Path) -> Result<Self, PredictError> {
        let shown = path.display().to_string();
        let err = |line, reason: String| PredictError::DataFormat {
            path: shown.clone(),
            line,
            reason,
        };
        let file = confmerge_env::open_lines(path).map_err(|e| err(0, e.to_string()))?;
        let mut r = csv::ReaderBuilder::new().from_reader(file);
        let headers: Vec<String> = r
            .headers()
            .map_err(|e| err(1, e.to_string()))?
            .iter()
            .map(|h| h.trim().to_string())
            .collect();
        crate::dataset::unique_columns(headers.iter().map(String::as_str), &shown)?;
        let mut rows = Vec::new();
        for (i, rec) in r.records().enumerate() {
            let line = i as u64 + 2;
            rows.push((line, rec.map_err(|e| err(line, e.to_string()))?));
        }
        Ok(Self {
            path: shown,
            headers,
            rows,
        })
    }

    fn col(&self, name: &str) -> Result<usize, PredictError> {
        self.headers
            .iter()
            .position(|h| h == name)
            .ok_or_else(|| PredictError::DataFormat {
                path: self.path.clone(),
                line: 1,
                reason: format!("missing column `{name}`"),
            })
    }

    fn num(&self, row: &(u64, csv::StringRecord), c: usize) -> Result<f64, PredictError> {
        let text = row.1.get(c).unwrap_or("").trim();
        text.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| PredictError::DataFormat {
                path: self.path.clone(),
                line: row.0,
                reason: format!("`{}` is not a finite number: {text:?}", self.headers[c]),
            })
    }

    /// An id or a frame: a whole number from `min` (-1 where exiD writes "none") up to
    /// [`MAX_WHOLE`].
    fn whole(&self, row: &(u64, csv::StringRecord), c: usize, min: f64) -> Result<i64, PredictError> {
        let v = self.num(row, c)?;
        whole_number(v, min).ok_or_else(|| PredictError::DataFormat {
            path: self.path.clone(),
            line: row.0,
            reason: format!(
                "`{}` must be a whole number in {min}..={MAX_WHOLE}, got {v}",
                self.headers[c]
            ),
        })
    }

    fn list(&self, row: &(u64, csv::StringRecord), c: usize) -> Result<Vec<i64>, PredictError> {
        let text = row.1.get(c).unwrap_or("").trim();
        text.split(';')
            .map(|v| v.trim().parse::<f64>().ok().and_then(|x| whole_number(x, -1.0)))
            .collect::<Option<Vec<i64>>>()
            .ok_or_else(|| PredictError::DataFormat {
                path: self.path.clone(),
                line: row.0,
                reason: format!("`{}` is not a `;`-separated list of ids: {text:?}", self.headers[c]),
            })
    }
}

/// The three files of recording `prefix` (for example `data/00` for `data/00_tracks.csv`).
pub fn recording_files(prefix: &Path) -> [PathBuf; 3] {
    let p = prefix.display().to_string();
    [
        format!("{p}_recordingMeta.csv"),
        format!("{p}_tracksMeta.csv"),
        format!("{p}_tracks.csv"),
    ]
    .map(PathBuf::from)
}

struct Row {
    frame: i64,
    x: f64,
    y: f64,
    heading: f64,
    v: f64,
    lead: i64,
    rear: i64,
    on_lane: bool,
}

/// Loads one exiD recording as an arrival-time data set.
pub fn load_exid(prefix: &Path, opts: &ExidOptions) -> Result<Dataset, PredictError> {
    let [rec_path, meta_path, tracks_path] = recording_files(prefix);
    let rec = Table::read(&rec_path)?;
    let c_rate = rec.col("frameRate")?;
    let first = rec
        .rows
        .first()
        .ok_or_else(|| PredictError::EmptyDataset(format!("{}: no rows", rec.path)))?;
    let rate = rec.num(first, c_rate)?;
    if rate <= 0.0 {
        return Err(PredictError::DataFormat {
            path: rec.path.clone(),
            line: first.0,
            reason: format!("frameRate must be > 0, got {rate}"),
        });
    }
    let dt = 1.0 / rate;
    let meta = Table::read(&meta_path)?;
    let (c_mid, c_class) = (meta.col("trackId")?, meta.col("class")?);
    let mut class: HashMap<i64, String> = HashMap::new();
    for row in &meta.rows {
        class.insert(
            meta.whole(row, c_mid, 0.0)?,
            row.1.get(c_class).unwrap_or("").trim().to_lowercase(),
        );
    }
    let t = Table::read(&tracks_path)?;
    let cols = [
        "trackId",
        "frame",
        "xCenter",
        "yCenter",
        "heading",
        "lonVelocity",
        "laneletId",
        "leadId",
        "rearId",
    ]
    .map(|n| t.col(n));
    let [c_id, c_frame, c_x, c_y, c_head, c_v, c_lane, c_lead, c_rear] = cols;
    let (c_id, c_frame, c_x, c_y, c_head, c_v, c_lane, c_lead, c_rear) =
        (c_id?, c_frame?, c_x?, c_y?, c_head?, c_v?, c_lane?, c_lead?, c_rear?);
    let mut tracks: HashMap<i64, Vec<Row>> = HashMap::new();
    let mut order: Vec<i64> = Vec::new();
    for row in &t.rows {
        let id = t.whole(row, c_id, 0.0)?;
        if !class.contains_key(&id) {
            return Err(PredictError::DataFormat {
                path: t.path.clone(),
                line: row.0,
                reason: format!("track {id} is not in {}", meta.path),
            });
        }
        let lanes = t.list(row, c_lane)?;
        let r = Row {
            frame: t.whole(row, c_frame, 0.0)?,
            x: t.num(row, c_x)?,
            y: t.num(row, c_y)?,
            heading: t.num(row, c_head)?,
            v: t.num(row, c_v)?,
            lead: t.whole(row, c_lead, -1.0)?,
            rear: t.whole(row, c_rear, -1.0)?,
            on_lane: lanes.iter().any(|l| opts.lanelets.contains(l)),
        };
        let entry = tracks.entry(id).or_insert_with(|| {
            order.push(id);
            Vec::new()
        });
        if entry.last().is_some_and(|last: &Row| r.frame <= last.frame) {
            return Err(PredictError::DataFormat {
                path: t.path.clone(),
                line: row.0,
                reason: format!("frame {} does not increase for track {id}", r.frame),
            });
        }
        entry.push(r);
    }
    // Road direction and origin from the kept rows.
    let kept = || tracks.values().flatten().filter(|r| r.on_lane);
    let heading = match opts.heading_deg {
        Some(h) => h.to_radians(),
        None => {
            let (s, c) = kept().fold((0.0, 0.0), |(s, c), r| {
                (s + r.heading.to_radians().sin(), c + r.heading.to_radians().cos())
            });
            s.atan2(c)
        }
    };
    let (dir_x, dir_y) = (heading.cos(), heading.sin());
    let project = |r: &Row| r.x * dir_x + r.y * dir_y;
    let origin = kept().map(project).fold(f64::INFINITY, f64::min);
    if !origin.is_finite() {
        return Err(PredictError::EmptyDataset(format!(
            "{}: no vehicle on lanelets {:?}",
            t.path, opts.lanelets
        )));
    }
    let at = |id: i64, frame: i64| -> Option<(f64, f64)> {
        let rows = tracks.get(&id)?;
        let first = rows.first()?.frame;
        let r = rows
            .get(usize::try_from(frame - first).ok()?)
            .filter(|r| r.frame == frame)?;
        Some((project(r) - origin, r.v))
    };
    let mut trajectories = Vec::new();
    for id in order {
        let rows = &tracks[&id];
        // The longest run of consecutive frames on the lane.
        let (mut best, mut start) = ((0, 0), None);
        for (k, r) in rows.iter().enumerate() {
            let continues = r.on_lane && k > 0 && rows[k - 1].on_lane && rows[k - 1].frame + 1 == r.frame;
            match (r.on_lane, continues) {
                (true, true) => {}
                (true, false) => start = Some(k),
                (false, _) => start = None,
            }
            if let Some(s) = start {
                if k + 1 - s > best.1 - best.0 {
                    best = (s, k + 1);
                }
            }
        }
        let run = &rows[best.0..best.1];
        if run.len() < 2 {
            continue;
        }
        let pos: Vec<f64> = run.iter().map(|r| project(r) - origin).collect();
        let arrival: Vec<f64> = opts
            .points
            .iter()
            .map(|&c| first_crossing(&pos, c).map_or(f64::NAN, |(k, frac)| ((k - 1) as f64 + frac) * dt))
            .collect();
        let obs = run
            .iter()
            .zip(&pos)
            .map(|(r, &p)| {
                let v = r.v;
                let neighbour = |nid: i64, ahead: bool| {
                    (nid >= 0).then(|| at(nid, r.frame)).flatten().unwrap_or((
                        if ahead {
                            p + MISSING_NEIGHBOUR_GAP
                        } else {
                            p - MISSING_NEIGHBOUR_GAP
                        },
                        v,
                    ))
                };
                let (lead, rear) = (neighbour(r.lead, true), neighbour(r.rear, false));
                [lead.0, lead.1, p, v, rear.0, rear.1, p + MISSING_NEIGHBOUR_GAP, v].map(|x| x as f32)
            })
            .collect();
        trajectories.extend(trajectory_from_arrivals(obs, |k| k as f64 * dt, &arrival, 0, id as u64));
    }
    if trajectories.is_empty() {
        return Err(PredictError::EmptyDataset(format!(
            "{}: no vehicle reaches an arrival point on lanelets {:?}",
            t.path, opts.lanelets
        )));
    }
    Ok(Dataset {
        candidates: opts.points.clone(),
        dt,
        trajectories,
    })
}
