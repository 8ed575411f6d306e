//! Uncertainty bounds `C^l(t)` per time index and candidate (paper §IV): split conformal,
//! Gaussian and none, all from the same calibration scores.

use serde::Serialize;
use thiserror::Error;

use confmerge_predict::Dataset;

#[derive(Clone, Debug, Error, PartialEq)]
pub enum BoundError {
    #[error("eps must lie in (0, 1), got {0}")]
    InvalidEps(f64),
    #[error("calibration predictions do not match the data set: {0}")]
    Shape(String),
}

/// Checks `eps` and returns it.
pub fn check_eps(eps: f64) -> Result<f64, BoundError> {
    if eps.is_finite() && eps > 0.0 && eps < 1.0 {
        Ok(eps)
    } else {
        Err(BoundError::InvalidEps(eps))
    }
}

/// `eps` as the exact decimal fraction `num / 10^digits` a user wrote (the shortest decimal that
/// round-trips to the same `f64`), so that `0.1` means one tenth, not `0.1000000000000000055…`.
fn decimal_fraction(eps: f64) -> (u128, u128) {
    let text = format!("{eps}");
    let (int_part, frac_part) = text.split_once('.').unwrap_or((&text, ""));
    debug_assert_eq!(int_part, "0");
    let digits = frac_part.len() as u32;
    let num: u128 = if frac_part.is_empty() {
        0
    } else {
        frac_part.parse().expect("digits")
    };
    (num, 10u128.pow(digits))
}

/// The conformal rank `q = ceil((K + 1)(1 - eps))`, computed in exact integer arithmetic.
/// `None` when `q > K` (the bound is `+inf`; it is never clamped to the largest score).
pub fn conformal_rank(k: usize, eps: f64) -> Result<Option<usize>, BoundError> {
    let eps = check_eps(eps)?;
    let (num, den) = decimal_fraction(eps);
    let total = (k as u128 + 1) * (den - num);
    let q = total.div_ceil(den) as usize;
    Ok((q <= k).then_some(q))
}

/// The split-conformal bound from nonconformity scores: the `q`-th smallest, or `+inf`.
pub fn conformal_bound(scores: &[f64], eps: f64) -> Result<f64, BoundError> {
    match conformal_rank(scores.len(), eps)? {
        None => Ok(f64::INFINITY),
        Some(q) => {
            let mut s: Vec<f64> = scores.to_vec();
            let (_, kth, _) = s.select_nth_unstable_by(q - 1, f64::total_cmp);
            Ok(*kth)
        }
    }
}

/// Standard normal quantile (Acklam's rational approximation; relative error below 1.2e-9).
pub fn normal_quantile(p: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0, "normal_quantile needs p in (0, 1)");
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.38357751867269e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    if p < 0.02425 {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p > 1.0 - 0.02425 {
        let q = (-2.0 * (1.0 - p).ln()).sqrt();
        -(((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// Sorted nonconformity scores `|tau - mu|` per cell `(t, l)` of the calibration data.
///
/// Cell `(t, l)` holds the calibration HDVs that are observed at step `t` and have not yet
/// reached candidate `l`: conditioning on that event, which each trajectory's own data decide
/// in the same way for every trajectory, keeps calibration and test HDVs exchangeable among
/// those it selects, so the split-conformal guarantee holds per cell. Late cells hold few such
/// HDVs (`K_t^l` falls as HDVs pass the candidate); [`CalibrationTable::pool_min`] pools them.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct CalibrationTable {
    pub steps: usize,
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

/// Which bound.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum BoundKind {
    /// Split conformal at miscoverage `eps`.
    Conformal { eps: f64 },
    /// `z_{1-eps/2}` times the root-mean-square residual of the cell.
    Gaussian { eps: f64 },
    /// `C = 0`.
    None,
}

impl BoundKind {
    pub fn label(&self) -> String {
        match self {
            BoundKind::Conformal { .. } => "conformal".into(),
            BoundKind::Gaussian { .. } => "gaussian".into(),
            BoundKind::None => "none".into(),
        }
    }

    pub fn eps(&self) -> Option<f64> {
        match self {
            BoundKind::Conformal { eps } | BoundKind::Gaussian { eps } => Some(*eps),
            BoundKind::None => None,
        }
    }
}

/// Uncertainty margin `C^l(t)` for time index `t` and candidate `l`.
pub trait UncertaintyBound: Send + Sync {
    fn margin(&self, t: usize, l: usize) -> f64;
}

/// A bound evaluated for every cell of a calibration table: a lookup at run time.
///
/// Conservative edges: a time index beyond the table, or a cell with fewer scores than the
/// bound needs (`q > K` for conformal, `K < 2` for Gaussian), gives `+inf`: the planner then
/// keeps clear of the HDV altogether. `None` is 0 everywhere.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BoundTable {
    pub kind: BoundKind,
    pub steps: usize,
    pub num_candidates: usize,
    pub values: Vec<f64>,
}

impl BoundTable {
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
                let z = normal_quantile(1.0 - eps / 2.0);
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

/// Open-loop coverage of a bound on test trajectories.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Coverage {
    /// Covered and total `(trajectory, t, l)` cells.
    pub covered: usize,
    pub total: usize,
    /// Per time index: (covered, total).
    pub per_step: Vec<(usize, usize)>,
    /// Per candidate: (covered, total).
    pub per_candidate: Vec<(usize, usize)>,
    /// Mean width `2C` over the finite cells, s, and the number of infinite ones.
    pub mean_width: f64,
    pub infinite_cells: usize,
}

impl Coverage {
    pub fn rate(&self) -> f64 {
        self.covered as f64 / self.total.max(1) as f64
    }
}

/// Fraction of test cells whose true time to arrival lies in `[mu - C, mu + C]`.
pub fn coverage(data: &Dataset, predictions: &[Vec<f32>], bound: &dyn UncertaintyBound) -> Coverage {
    let l_count = data.num_candidates();
    let steps = data.max_steps();
    let mut per_step = vec![(0, 0); steps];
    let mut per_candidate = vec![(0, 0); l_count];
    let (mut covered, mut total, mut width_sum, mut finite, mut infinite) = (0, 0, 0.0, 0usize, 0);
    for (traj, pred) in data.trajectories.iter().zip(predictions) {
        for t in 0..traj.steps() {
            for l in 0..l_count {
                let y = traj.targets[t * l_count + l];
                if y.is_nan() {
                    continue;
                }
                let c = bound.margin(t, l);
                let inside = ((y - pred[t * l_count + l]) as f64).abs() <= c;
                total += 1;
                covered += inside as usize;
                per_step[t].1 += 1;
                per_step[t].0 += inside as usize;
                per_candidate[l].1 += 1;
                per_candidate[l].0 += inside as usize;
                if c.is_finite() {
                    width_sum += 2.0 * c;
                    finite += 1;
                } else {
                    infinite += 1;
                }
            }
        }
    }
    Coverage {
        covered,
        total,
        per_step,
        per_candidate,
        mean_width: if finite > 0 {
            width_sum / finite as f64
        } else {
            f64::INFINITY
        },
        infinite_cells: infinite,
    }
}

/// Nonconformity scores `|tau - mu|` of every cell of every trajectory (`NaN` where masked).
pub fn nonconformity_scores(data: &Dataset, predictions: &[Vec<f32>]) -> Vec<Vec<f64>> {
    data.trajectories
        .iter()
        .zip(predictions)
        .map(|(t, p)| {
            t.targets
                .iter()
                .zip(p)
                .map(|(&y, &m)| if y.is_nan() { f64::NAN } else { (y - m).abs() as f64 })
                .collect()
        })
        .collect()
}

/// Per-cell totals of a split study.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct CellTotals {
    pub covered: f64,
    pub total: f64,
    /// Smallest calibration count `K` the cell had over the splits.
    pub min_k: usize,
}

/// Conformal coverage over random calibration/test re-splits of one pool of i.i.d. trajectories.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SplitStudy {
    /// Overall test coverage of each split.
    pub per_split: Vec<f64>,
    /// Per cell `(t, l)`, summed over the splits.
    pub cells: Vec<CellTotals>,
}

impl SplitStudy {
    pub fn mean(&self) -> f64 {
        self.per_split.iter().sum::<f64>() / self.per_split.len().max(1) as f64
    }

    /// The `q`-quantile of the per-split coverage.
    pub fn quantile(&self, q: f64) -> f64 {
        let mut v = self.per_split.clone();
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * q).round() as usize]
    }
}

/// Draws `splits` random partitions of the pool into `calibration` and `test` trajectories,
/// calibrates the conformal bound of every cell on the first part and measures coverage on the
/// second: the distribution the paper's single number (91.28%) is one draw of.
pub fn split_study(
    scores: &[Vec<f64>],
    calibration: usize,
    test: usize,
    splits: usize,
    eps: f64,
    seed: u64,
) -> Result<SplitStudy, BoundError> {
    // Without pooling the cells are independent, so their layout does not matter.
    split_study_pooled(scores, 1, calibration, test, splits, eps, seed, 0)
}

/// [`split_study`] with each split's calibration cells pooled as [`cell_scores`] does
/// (`pool_min = 0`: none); `l_count` candidates per step. Test scores stay per step: what is
/// checked is the coverage of the score at `t` by the pooled bound.
#[allow(clippy::too_many_arguments)]
pub fn split_study_pooled(
    scores: &[Vec<f64>],
    l_count: usize,
    calibration: usize,
    test: usize,
    splits: usize,
    eps: f64,
    seed: u64,
    pool_min: usize,
) -> Result<SplitStudy, BoundError> {
    check_eps(eps)?;
    if calibration + test > scores.len() {
        return Err(BoundError::Shape(format!(
            "{calibration} + {test} trajectories asked of a pool of {}",
            scores.len()
        )));
    }
    let cells = scores.iter().map(|s| s.len()).max().unwrap_or(0);
    let steps = cells / l_count.max(1);
    let mut totals = vec![
        CellTotals {
            min_k: usize::MAX,
            ..CellTotals::default()
        };
        cells
    ];
    let mut rng = confmerge_env::EpisodeRng::new(seed, 3);
    let mut order: Vec<usize> = (0..scores.len()).collect();
    let mut per_split = Vec::with_capacity(splits);
    let mut views: Vec<&[f64]> = Vec::with_capacity(calibration);
    for _ in 0..splits {
        confmerge_predict::train::shuffle(&mut order, &mut rng);
        let (cal_idx, rest) = order.split_at(calibration);
        views.clear();
        views.extend(cal_idx.iter().map(|&i| scores[i].as_slice()));
        let (mut calib_cells, _) = cell_scores(&views, steps, l_count, pool_min);
        let (mut covered, mut total) = (0.0f64, 0.0f64);
        for (cell, st) in totals.iter_mut().enumerate() {
            let calib = &mut calib_cells[cell];
            let k = calib.len();
            let bound = match conformal_rank(k, eps)? {
                None => f64::INFINITY,
                Some(q) => *calib.select_nth_unstable_by(q - 1, f64::total_cmp).1,
            };
            for &i in &rest[..test] {
                if let Some(&s) = scores[i].get(cell).filter(|s| !s.is_nan()) {
                    let inside = (s <= bound) as u8 as f64;
                    st.total += 1.0;
                    st.covered += inside;
                    st.min_k = st.min_k.min(k);
                    covered += inside;
                    total += 1.0;
                }
            }
        }
        per_split.push(covered / total.max(1.0));
    }
    Ok(SplitStudy {
        per_split,
        cells: totals,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rank_edge_cases_of_the_issue() {
        // K = 9, eps = 0.1: q = ceil(10 * 0.9) = 9 = K, the largest score.
        assert_eq!(conformal_rank(9, 0.1).unwrap(), Some(9));
        // K = 8: q = ceil(9 * 0.9) = ceil(8.1) = 9 > 8: +inf.
        assert_eq!(conformal_rank(8, 0.1).unwrap(), None);
        let scores: Vec<f64> = (1..=9).map(|i| i as f64).collect();
        assert_eq!(conformal_bound(&scores, 0.1).unwrap(), 9.0);
        assert_eq!(conformal_bound(&scores[..8], 0.1).unwrap(), f64::INFINITY);
        assert_eq!(conformal_bound(&[], 0.1).unwrap(), f64::INFINITY);
    }

    #[test]
    fn exact_rank_where_floating_point_fails() {
        // (K+1)(1-eps) is an integer in exact arithmetic; floating point rounds it up.
        for (k, eps, q) in [
            (9usize, 0.1, 9usize),
            (19, 0.05, 19),
            (99, 0.01, 99),
            (499, 0.1, 450),
            (999, 0.3, 700),
        ] {
            assert_eq!(conformal_rank(k, eps).unwrap(), Some(q), "K {k} eps {eps}");
        }
        assert_eq!(conformal_rank(500, 0.1).unwrap(), Some(451));
    }

    #[test]
    fn ties_and_order() {
        assert_eq!(
            conformal_bound(&[3.0, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 5.0], 0.5).unwrap(),
            2.0
        );
        assert_eq!(conformal_bound(&[2.0; 19], 0.05).unwrap(), 2.0);
    }

    #[test]
    fn eps_outside_unit_interval_is_a_typed_error() {
        for eps in [0.0, 1.0, -0.1, 1.5, f64::NAN] {
            assert!(matches!(conformal_rank(10, eps), Err(BoundError::InvalidEps(_))));
        }
    }

    #[test]
    fn normal_quantile_known_values() {
        assert!((normal_quantile(0.975) - 1.959963984540054).abs() < 1e-8);
        assert!((normal_quantile(0.95) - 1.6448536269514722).abs() < 1e-8);
        assert!((normal_quantile(0.995) - 2.5758293035489).abs() < 1e-8);
        assert!((normal_quantile(0.5)).abs() < 1e-12);
        assert!((normal_quantile(0.001) + 3.090232306167813).abs() < 1e-8);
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

    #[test]
    fn all_masked_cells_give_infinite_bounds() {
        let table = CalibrationTable {
            steps: 1,
            num_candidates: 2,
            counts: vec![0, 3],
            pool_min: 0,
            pooled_from: vec![0, 0],
            scores: vec![vec![], vec![1.0, 2.0, 3.0]],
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
