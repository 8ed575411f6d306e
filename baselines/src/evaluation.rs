//! Open-loop evaluation of a bound: coverage on test trajectories, nonconformity scores, and
//! the split study (coverage over random calibration/test re-splits).

use serde::Serialize;

use confmerge_predict::Dataset;

use crate::bounds::table::cell_scores;
use crate::bounds::{check_eps, conformal_rank, BoundError, UncertaintyBound};

/// Open-loop coverage of a bound on test trajectories.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Coverage {
    /// Covered `(trajectory, t, l)` cells: true time to arrival inside the bound's window.
    pub covered: usize,
    /// Evaluated `(trajectory, t, l)` cells (masked targets, already arrived, are left out).
    pub total: usize,
    /// Per time index: (covered, total).
    pub per_step: Vec<(usize, usize)>,
    /// Per candidate: (covered, total).
    pub per_candidate: Vec<(usize, usize)>,
    /// Mean width `C- + C+` (`2C` for a symmetric bound) over the finite cells, s (`+inf` when
    /// no cell is finite).
    pub mean_width: f64,
    /// Cells whose margin is `+inf` (always covered; left out of `mean_width`).
    pub infinite_cells: usize,
}

impl Coverage {
    /// Fraction of evaluated cells covered (0 when there are none).
    pub fn rate(&self) -> f64 {
        self.covered as f64 / self.total.max(1) as f64
    }
}

/// Fraction of test cells whose true time to arrival lies in `[mu - C-, mu + C+]`.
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
                let c = bound.window(t, l);
                let inside = c.covers(pred[t * l_count + l] as f64, y as f64);
                total += 1;
                covered += inside as usize;
                per_step[t].1 += 1;
                per_step[t].0 += inside as usize;
                per_candidate[l].1 += 1;
                per_candidate[l].0 += inside as usize;
                if c.early.is_finite() && c.late.is_finite() {
                    width_sum += c.early + c.late;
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
    /// Test scores of the cell covered by its calibrated bound, summed over the splits.
    pub covered: f64,
    /// Unmasked test scores of the cell, summed over the splits.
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
    /// Mean test coverage over the splits (0 without splits).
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
