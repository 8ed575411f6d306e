//! Calibration scores per cell `(t, l)` and the bound of every cell evaluated from them.

use serde::Serialize;

use confmerge_predict::Dataset;

use super::conformal::conformal_rank;
use super::gaussian::normal_upper_quantile;
use super::{check_eps, BoundError, BoundKind, UncertaintyBound};
use crate::evaluation::nonconformity_scores;

/// Sorted nonconformity scores `|tau - mu|` per cell `(t, l)` of the calibration data.
///
/// Cell `(t, l)` holds the calibration HDVs that are observed at step `t` and have not yet
/// reached candidate `l`: conditioning on that event, which each trajectory's own data decide
/// in the same way for every trajectory, keeps calibration and test HDVs exchangeable among
/// those it selects, so the split-conformal guarantee holds per cell. Late cells hold few such
/// HDVs (`K_t^l` falls as HDVs pass the candidate); [`CalibrationTable::pool_min`] pools them.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct CalibrationTable {
    /// Time indices `t` covered: the longest calibration trajectory, in steps.
    pub steps: usize,
    /// Number of merge candidates `L` (cells are laid out `t * L + l`).
    pub num_candidates: usize,
    /// `K_t^l` of cell `t * L + l`: how many scores it holds (written out for readers; equal
    /// to the length of its score list).
    pub counts: Vec<usize>,
    /// Pooling threshold `K_min` (0: no pooling). A late cell with fewer than `K_min` scores
    /// is calibrated on the pool of steps `[t0, t]`, `t0` the last step of its candidate with
    /// at least `K_min` scores: per HDV observed and not yet arrived at `t0`, the largest score
    /// over its steps in the pool. A test HDV's score at `t` is at most its own largest score
    /// over the pool, so the bound covers it whenever the pooled bound covers that maximum,
    /// which the conformal guarantee gives for the HDVs not yet arrived at `t0`.
    pub pool_min: usize,
    /// First step `t0` of each cell's pool (`t` itself for a cell that is not pooled).
    pub pooled_from: Vec<usize>,
    /// Ascending scores of cell `t * L + l`.
    pub scores: Vec<Vec<f64>>,
    /// The scenario the calibration trajectories come from (`None`: unknown or real data).
    #[serde(default)]
    pub scenario: Option<confmerge_env::ScenarioStamp>,
    /// The checksum of the model whose predictions were scored (`None`: unknown).
    #[serde(default)]
    pub model: Option<String>,
}

/// `calibration.json`: the table and a checksum over all of it (FNV-1a of its layout, counts,
/// pools, every score's bytes, the scenario and the model), so that a changed digit is caught
/// even where the JSON still parses and the table stays consistent.
#[derive(Serialize, serde::Deserialize)]
struct CompactHeader {
    steps: usize,
    num_candidates: usize,
    counts: Vec<usize>,
    pool_min: usize,
    pooled_from: Vec<usize>,
    scenario: Option<confmerge_env::ScenarioStamp>,
    model: Option<String>,
    checksum: String,
}

/// The first bytes of `calibration.bin` (format 1).
const COMPACT_MAGIC: &[u8; 8] = b"CMCAL\0\0\x01";

#[derive(Serialize, serde::Deserialize)]
struct CalibrationFile {
    #[serde(flatten)]
    table: CalibrationTable,
    checksum: String,
}

impl CalibrationTable {
    /// The checksum of the table's content.
    pub fn checksum(&self) -> String {
        let sizes = [self.steps, self.num_candidates, self.pool_min]
            .into_iter()
            .chain(self.counts.iter().copied())
            .chain(self.pooled_from.iter().copied())
            .flat_map(|n| (n as u64).to_le_bytes());
        let scores = self.scores.iter().flatten().flat_map(|s| s.to_le_bytes());
        let stamps = format!(
            "{}|{}",
            self.scenario
                .as_ref()
                .map_or(String::new(), |s| format!("{}:{}", s.name, s.fingerprint)),
            self.model.as_deref().unwrap_or("")
        );
        confmerge_env::fnv1a_hex(sizes.chain(scores).chain(stamps.into_bytes()))
    }

    /// The table as the text of `calibration.json`, with its checksum.
    pub fn to_json(&self) -> String {
        serde_json::to_string(&CalibrationFile {
            table: self.clone(),
            checksum: self.checksum(),
        })
        .expect("a calibration table serialises")
    }

    /// The table as `calibration.bin`: 8 magic bytes, the length of a JSON header (u64 LE), the
    /// header (everything but the scores, with the checksum), then every score as an `f64` LE in
    /// cell order. Lossless and 2.4x smaller than the JSON (0.4x once zipped, as in a wheel).
    pub fn to_compact(&self) -> Vec<u8> {
        let header = serde_json::to_vec(&CompactHeader {
            steps: self.steps,
            num_candidates: self.num_candidates,
            counts: self.counts.clone(),
            pool_min: self.pool_min,
            pooled_from: self.pooled_from.clone(),
            scenario: self.scenario.clone(),
            model: self.model.clone(),
            checksum: self.checksum(),
        })
        .expect("a header serialises");
        let mut out = Vec::with_capacity(16 + header.len() + 8 * self.counts.iter().sum::<usize>());
        out.extend_from_slice(COMPACT_MAGIC);
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        for s in self.scores.iter().flatten() {
            out.extend_from_slice(&s.to_le_bytes());
        }
        out
    }

    /// Reads [`CalibrationTable::to_compact`]'s bytes; a truncated, padded or changed file (its
    /// checksum) is an error saying which.
    pub fn from_compact(bytes: &[u8]) -> Result<Self, String> {
        let rest = bytes
            .strip_prefix(COMPACT_MAGIC.as_slice())
            .ok_or("not a compact calibration (magic bytes)")?;
        let (len, rest) = rest.split_first_chunk::<8>().ok_or("truncated header length")?;
        let len = usize::try_from(u64::from_le_bytes(*len)).map_err(|_| "header length out of range")?;
        if len > rest.len() {
            return Err("truncated header".into());
        }
        let (header, body) = rest.split_at(len);
        let h: CompactHeader = serde_json::from_slice(header).map_err(|e| format!("header: {e}"))?;
        let total = h
            .counts
            .iter()
            .try_fold(0usize, |a, &k| a.checked_add(k))
            .and_then(|n| n.checked_mul(8))
            .ok_or("score counts overflow")?;
        if total != body.len() {
            return Err(format!("{} bytes of scores, the counts say {total}", body.len()));
        }
        let mut values = body
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")));
        let scores = h.counts.iter().map(|&k| values.by_ref().take(k).collect()).collect();
        let table = Self {
            steps: h.steps,
            num_candidates: h.num_candidates,
            counts: h.counts,
            pool_min: h.pool_min,
            pooled_from: h.pooled_from,
            scores,
            scenario: h.scenario,
            model: h.model,
        };
        if table.checksum() != h.checksum {
            return Err("checksum mismatch: the calibration file is corrupted".into());
        }
        Ok(table)
    }

    /// Parses `calibration.json`: a JSON error, or `Ok(Err(reason))` when it parses but its
    /// checksum does not match (the file is corrupted).
    pub fn from_json(text: &str) -> Result<Result<Self, String>, serde_json::Error> {
        let file: CalibrationFile = serde_json::from_str(text)?;
        Ok(if file.table.checksum() == file.checksum {
            Ok(file.table)
        } else {
            Err("checksum mismatch: the calibration file is corrupted".to_string())
        })
    }
}

/// The score lists of every cell `t * L + l` from per-trajectory scores (`NaN` where masked),
/// late cells pooled as [`CalibrationTable::pool_min`] describes (`pool_min = 0`: none).
/// Returns the (unsorted) lists and each cell's first pooled step.
pub fn cell_scores(
    trajectories: &[&[f64]],
    steps: usize,
    l_count: usize,
    pool_min: usize,
) -> (Vec<Vec<f64>>, Vec<usize>) {
    let mut cells = vec![Vec::new(); steps * l_count];
    for traj in trajectories {
        for (cell, &r) in traj.iter().enumerate() {
            if !r.is_nan() {
                cells[cell].push(r);
            }
        }
    }
    let mut pooled_from: Vec<usize> = (0..steps * l_count).map(|cell| cell / l_count.max(1)).collect();
    if pool_min == 0 {
        return (cells, pooled_from);
    }
    for l in 0..l_count {
        // K_t^l never grows with t (an arrival stays masked), so the pooled cells are a tail.
        let Some(t0) = (0..steps).rev().find(|&t| cells[t * l_count + l].len() >= pool_min) else {
            continue;
        };
        for t in t0 + 1..steps {
            cells[t * l_count + l].clear();
            pooled_from[t * l_count + l] = t0;
        }
        for traj in trajectories {
            let score = |t: usize| traj.get(t * l_count + l).copied().filter(|r| !r.is_nan());
            let Some(mut running) = score(t0) else {
                continue;
            };
            for t in t0 + 1..steps {
                if let Some(r) = score(t) {
                    running = running.max(r);
                }
                cells[t * l_count + l].push(running);
            }
        }
    }
    (cells, pooled_from)
}

impl CalibrationTable {
    /// Scores of `predictions` (time to arrival, `steps x L` per trajectory) against the data's
    /// targets; masked targets are left out, so cell `(t, l)` holds `K_t^l` scores.
    pub fn from_predictions(data: &Dataset, predictions: &[Vec<f32>]) -> Result<Self, BoundError> {
        Self::from_predictions_pooled(data, predictions, 0)
    }

    /// [`CalibrationTable::from_predictions`] with late cells pooled until they hold at least
    /// `pool_min` scores (0: no pooling).
    pub fn from_predictions_pooled(
        data: &Dataset,
        predictions: &[Vec<f32>],
        pool_min: usize,
    ) -> Result<Self, BoundError> {
        if predictions.len() != data.len() {
            return Err(BoundError::Shape(format!(
                "{} predictions for {} trajectories",
                predictions.len(),
                data.len()
            )));
        }
        for (traj, pred) in data.trajectories.iter().zip(predictions) {
            if pred.len() != traj.targets.len() {
                return Err(BoundError::Shape(format!(
                    "prediction of {} values for {} targets",
                    pred.len(),
                    traj.targets.len()
                )));
            }
        }
        if pool_min > data.len() {
            return Err(BoundError::PoolTooLarge {
                pool_min,
                trajectories: data.len(),
            });
        }
        let l_count = data.num_candidates();
        let steps = data.max_steps();
        let per_trajectory = nonconformity_scores(data, predictions);
        let views: Vec<&[f64]> = per_trajectory.iter().map(|v| v.as_slice()).collect();
        let (mut scores, pooled_from) = cell_scores(&views, steps, l_count, pool_min);
        for s in &mut scores {
            s.sort_by(f64::total_cmp);
        }
        Ok(Self {
            steps,
            num_candidates: l_count,
            counts: scores.iter().map(Vec::len).collect(),
            pool_min,
            pooled_from,
            scores,
            scenario: None,
            model: None,
        })
    }

    /// `K_t^l`; 0 beyond the table.
    pub fn count(&self, t: usize, l: usize) -> usize {
        if t < self.steps {
            self.scores[t * self.num_candidates + l].len()
        } else {
            0
        }
    }
}

/// A bound evaluated for every cell of a calibration table: a lookup at run time.
///
/// Conservative edges: a time index beyond the table, or a cell with fewer scores than the
/// bound needs (`q > K` for conformal, `K < 2` for Gaussian), gives `+inf`: the planner then
/// keeps clear of the HDV altogether. `None` is 0 everywhere.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BoundTable {
    /// Which bound the values hold ([`BoundKind::None`] gives 0 everywhere, even beyond the table).
    pub kind: BoundKind,
    /// Time indices covered, as in the calibration table; later ones give `+inf`.
    pub steps: usize,
    /// Number of merge candidates `L` (cells are laid out `t * L + l`).
    pub num_candidates: usize,
    /// Margin `C^l(t)` of cell `t * L + l`, s (`+inf` where the cell has too few scores).
    pub values: Vec<f64>,
}

impl BoundTable {
    /// Evaluates bound `kind` on every cell of `table`; fails only when `eps` is invalid.
    pub fn new(kind: BoundKind, table: &CalibrationTable) -> Result<Self, BoundError> {
        let values = match kind {
            BoundKind::Conformal { eps } => {
                check_eps(eps)?;
                table
                    .scores
                    .iter()
                    .map(|s| conformal_rank(s.len(), eps).map(|q| q.map_or(f64::INFINITY, |q| s[q - 1])))
                    .collect::<Result<Vec<_>, _>>()?
            }
            BoundKind::Gaussian { eps } => {
                check_eps(eps)?;
                let z = normal_upper_quantile(eps / 2.0);
                table
                    .scores
                    .iter()
                    .map(|s| {
                        if s.len() < 2 {
                            f64::INFINITY
                        } else {
                            z * (s.iter().map(|r| r * r).sum::<f64>() / s.len() as f64).sqrt()
                        }
                    })
                    .collect()
            }
            BoundKind::None => vec![0.0; table.scores.len()],
        };
        Ok(Self {
            kind,
            steps: table.steps,
            num_candidates: table.num_candidates,
            values,
        })
    }
}

impl UncertaintyBound for BoundTable {
    #[inline]
    fn margin(&self, t: usize, l: usize) -> f64 {
        if matches!(self.kind, BoundKind::None) {
            0.0
        } else if t < self.steps {
            self.values[t * self.num_candidates + l]
        } else {
            f64::INFINITY
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_compact_file_round_trips_and_refuses_damage() {
        let table = CalibrationTable {
            steps: 2,
            num_candidates: 2,
            counts: vec![3, 0, 2, 1],
            pool_min: 0,
            pooled_from: vec![0, 0, 1, 1],
            scores: vec![vec![0.5, 1.25, 7.0], vec![], vec![0.1, 0.2], vec![3.0]],
            scenario: None,
            model: Some("abc".into()),
        };
        let bytes = table.to_compact();
        assert_eq!(CalibrationTable::from_compact(&bytes).unwrap(), table);
        assert!(CalibrationTable::from_compact(&bytes[..bytes.len() - 1])
            .unwrap_err()
            .contains("bytes of scores"));
        let mut padded = bytes.clone();
        padded.push(0);
        assert!(CalibrationTable::from_compact(&padded).is_err());
        let mut flipped = bytes.clone();
        let last = flipped.len() - 3;
        flipped[last] ^= 1;
        assert!(CalibrationTable::from_compact(&flipped)
            .unwrap_err()
            .contains("checksum"));
        assert!(CalibrationTable::from_compact(b"CMCAL").unwrap_err().contains("magic"));
        assert!(CalibrationTable::from_compact(&bytes[..12])
            .unwrap_err()
            .contains("truncated"));
    }

    #[test]
    fn a_pool_larger_than_the_calibration_set_is_an_error() {
        let data = Dataset {
            candidates: vec![100.0],
            dt: 0.1,
            trajectories: vec![confmerge_predict::Trajectory {
                obs: vec![[0.0; 8]; 2],
                targets: vec![1.0, 0.9],
                source: 0,
                vehicle: 0,
            }],
        };
        let predictions = vec![vec![1.0f32, 1.0]];
        assert!(CalibrationTable::from_predictions_pooled(&data, &predictions, 1).is_ok());
        let err = CalibrationTable::from_predictions_pooled(&data, &predictions, 2).unwrap_err();
        assert!(
            matches!(
                err,
                BoundError::PoolTooLarge {
                    pool_min: 2,
                    trajectories: 1
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn late_cells_pool_the_largest_score_since_the_last_full_step() {
        let nan = f64::NAN;
        let a = [1.0, 2.0, nan, nan];
        let b = [3.0, 1.0, 5.0, nan];
        let c = [2.0, 4.0, 0.5, 6.0];
        let trajectories: Vec<&[f64]> = vec![&a, &b, &c];
        // K_t = 3, 3, 2, 1. With K_min = 3 the cells after step 1 pool steps [1, t] over the
        // HDVs observed at step 1 (all three), each contributing its largest score there.
        let (cells, from) = cell_scores(&trajectories, 4, 1, 3);
        let sorted = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v
        };
        assert_eq!(sorted(cells[0].clone()), vec![1.0, 2.0, 3.0]);
        assert_eq!(sorted(cells[1].clone()), vec![1.0, 2.0, 4.0]);
        assert_eq!(sorted(cells[2].clone()), vec![2.0, 4.0, 5.0]);
        assert_eq!(sorted(cells[3].clone()), vec![2.0, 5.0, 6.0]);
        assert_eq!(from, vec![0, 1, 1, 1]);
        // Without pooling each cell keeps its own scores.
        let (cells, from) = cell_scores(&trajectories, 4, 1, 0);
        assert_eq!(sorted(cells[2].clone()), vec![0.5, 5.0]);
        assert_eq!(cells[3], vec![6.0]);
        assert_eq!(from, vec![0, 1, 2, 3]);
        // Two candidates interleaved: candidate 1 needs no pooling at K_min = 2.
        let a2 = [1.0, 7.0, 2.0, 7.0, nan, 7.0];
        let b2 = [3.0, 8.0, 1.0, 8.0, nan, 8.0];
        let (cells, from) = cell_scores(&[&a2[..], &b2[..]], 3, 2, 2);
        assert_eq!(
            sorted(cells[4].clone()),
            vec![1.0, 2.0],
            "candidate 0 at step 2: step 1 scores"
        );
        assert_eq!(sorted(cells[5].clone()), vec![7.0, 8.0]);
        assert_eq!(from, vec![0, 0, 1, 1, 1, 2]);
    }

    /// The rank of every cell, checked exactly on constructed data through `margin`, the lookup
    /// the policies make: cell `(t, l)` holds the scores `1, 2, ..., K` (shuffled), so its bound
    /// is the rank `q` itself, which must equal `ceil((K + 1)(1 - eps))` computed here in
    /// rational arithmetic from eps = num / den (`+inf` when `q > K`). A rank off by one in either
    /// direction fails for every K here; the statistical test's per-cell windows could not see
    /// it at K = 500 (it moves coverage by 1 / (K + 1)).
    #[test]
    fn every_cell_holds_exactly_the_conformal_rank() {
        let eps_fractions = [
            (1u64, 10u64),
            (1, 20),
            (1, 100),
            (3, 10),
            (1, 2),
            (7, 1000),
            (999, 1000),
        ];
        let max_k = 120usize;
        let l_count = eps_fractions.len();
        let mut scores = Vec::new();
        for k in 0..=max_k {
            for _ in 0..l_count {
                // 1..=K in an order of their own (the table sorts them).
                let mut v: Vec<f64> = (1..=k).map(|i| i as f64).collect();
                v.reverse();
                v.rotate_left(k / 3);
                v.sort_by(f64::total_cmp);
                scores.push(v);
            }
        }
        let table = CalibrationTable {
            steps: max_k + 1,
            num_candidates: l_count,
            counts: scores.iter().map(Vec::len).collect(),
            pool_min: 0,
            pooled_from: (0..scores.len()).map(|c| c / l_count).collect(),
            scores,
            scenario: None,
            model: None,
        };
        for (l, &(num, den)) in eps_fractions.iter().enumerate() {
            let eps: f64 = format!("{}", num as f64 / den as f64).parse().unwrap();
            let bound = BoundTable::new(BoundKind::Conformal { eps }, &table).unwrap();
            for k in 0..=max_k {
                // q = ceil((K + 1)(den - num) / den), in integers.
                let n = (k as u64 + 1) * (den - num);
                let q = n.div_ceil(den) as usize;
                let want = if q > k { f64::INFINITY } else { q as f64 };
                assert_eq!(bound.margin(k, l), want, "K {k} eps {num}/{den}");
            }
        }
    }

    #[test]
    fn all_masked_cells_give_infinite_bounds() {
        let table = CalibrationTable {
            steps: 1,
            num_candidates: 2,
            counts: vec![0, 3],
            pool_min: 0,
            pooled_from: vec![0, 0],
            scores: vec![vec![], vec![1.0, 2.0, 3.0]],
            scenario: None,
            model: None,
        };
        let c = BoundTable::new(BoundKind::Conformal { eps: 0.5 }, &table).unwrap();
        assert_eq!(c.margin(0, 0), f64::INFINITY);
        assert_eq!(c.margin(0, 1), 2.0);
        assert_eq!(c.margin(5, 1), f64::INFINITY, "beyond the table is conservative");
        let g = BoundTable::new(BoundKind::Gaussian { eps: 0.1 }, &table).unwrap();
        assert_eq!(g.margin(0, 0), f64::INFINITY);
        assert!((g.margin(0, 1) - 1.6448536269514722 * (14.0f64 / 3.0).sqrt()).abs() < 1e-7);
        let n = BoundTable::new(BoundKind::None, &table).unwrap();
        assert_eq!(n.margin(9, 0), 0.0);
    }
}
