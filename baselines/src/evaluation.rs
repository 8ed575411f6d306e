//! Open-loop evaluation of a bound: coverage on test trajectories, nonconformity scores, and
//! the split study (coverage over random calibration/test re-splits).

use rayon::prelude::*;
use serde::Serialize;

use confmerge_predict::Dataset;

use crate::bounds::table::cell_scores;
use crate::bounds::{check_eps, BoundError, ConformalRank, Label, UncertaintyBound};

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

/// Open-loop coverage of a whole platoon at once: of the `(episode, t, l)` cells that at least
/// one HDV of the episode is in (time index `t` counted per HDV, as the calibration's platoon
/// maxima count it), those in which *every* such HDV's truth lies in its window.
/// Trajectories of one episode (one [`confmerge_predict::Trajectory::source`]) must be
/// consecutive, as [`confmerge_predict::collect_platoons`] gives them. Returns
/// `(covered cells, cells)`.
pub fn joint_coverage(data: &Dataset, predictions: &[Vec<f32>], bound: &dyn UncertaintyBound) -> (usize, usize) {
    let l_count = data.num_candidates();
    let (mut covered, mut cells) = (0, 0);
    // Per cell of the current episode: None (no HDV in it) or whether all were covered so far.
    let mut episode: Vec<Option<bool>> = Vec::new();
    let mut flush = |episode: &mut Vec<Option<bool>>| {
        for c in episode.drain(..).flatten() {
            cells += 1;
            covered += c as usize;
        }
    };
    let mut source = None;
    for (traj, pred) in data.trajectories.iter().zip(predictions) {
        if source != Some(traj.source) {
            flush(&mut episode);
            source = Some(traj.source);
        }
        if episode.len() < traj.targets.len() {
            episode.resize(traj.targets.len(), None);
        }
        for (cell, &y) in traj.targets.iter().enumerate() {
            if y.is_nan() {
                continue;
            }
            let inside = bound
                .window(cell / l_count, cell % l_count)
                .covers(pred[cell] as f64, y as f64);
            episode[cell] = Some(episode[cell].unwrap_or(true) && inside);
        }
    }
    flush(&mut episode);
    (covered, cells)
}

/// Runs a bound over test trajectories as a stream, labels delayed as they would be on the
/// road, and returns whether each labelled prediction was covered, in the order the bound
/// learnt them.
///
/// Trajectories are taken one after another in the order given (for a recording sorted by
/// time, earlier vehicles first; for simulated platoons, episode by episode); a new episode
/// (another [`confmerge_predict::Trajectory::source`]) is announced with
/// [`UncertaintyBound::start_episode`]. At step `t` every candidate `l` not yet reached is
/// predicted with the window the bound gives now; the predictions of candidate `l` are
/// labelled, all at once, at the first step the HDV is past it (its target masked), or at the
/// end of the trajectory. The coverage of a bound that learns nothing is the same as
/// [`coverage`]'s, counted in another order. Called again with the same bound, the stream goes
/// on (`out` keeps growing).
pub fn stream_coverage(data: &Dataset, predictions: &[Vec<f32>], bound: &mut dyn UncertaintyBound, out: &mut Stream) {
    let l_count = data.num_candidates();
    let mut pending: Vec<Vec<Label>> = vec![Vec::new(); l_count];
    fn release(pending: &mut Vec<Label>, bound: &mut dyn UncertaintyBound, out: &mut Stream) {
        for label in pending.drain(..) {
            out.push(label.covered());
            let m = label.margin;
            if m.early.is_finite() && m.late.is_finite() {
                out.finite += 1;
                out.width_sum += m.early + m.late;
            }
            bound.observe(&label);
        }
    }
    let mut episode = None;
    for (traj, pred) in data.trajectories.iter().zip(predictions) {
        if episode != Some(traj.source) {
            bound.start_episode();
            episode = Some(traj.source);
        }
        for t in 0..traj.steps() {
            for (l, waiting) in pending.iter_mut().enumerate() {
                let y = traj.targets[t * l_count + l];
                if y.is_nan() {
                    release(waiting, bound, out);
                    continue;
                }
                let now = t as f64 * data.dt;
                waiting.push(Label {
                    t,
                    candidate: l,
                    hdv: traj.vehicle as usize,
                    predicted: now + pred[t * l_count + l] as f64,
                    truth: now + y as f64,
                    margin: bound.window(t, l),
                });
            }
        }
        for waiting in &mut pending {
            release(waiting, bound, out);
        }
    }
}

/// What [`stream_coverage`] saw: how many labelled predictions and how many of them covered,
/// the running count of covered ones every [`STREAM_BLOCK`] labels (for coverage curves, without
/// holding millions of flags), and the widths of the finite windows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stream {
    /// Labelled predictions.
    pub labels: usize,
    /// Of them, those whose window (as made) held the truth.
    pub hits: usize,
    /// `hits` after each multiple of [`STREAM_BLOCK`] labels.
    pub checkpoints: Vec<usize>,
    /// Labelled predictions whose window was finite.
    pub finite: usize,
    /// Sum of the finite windows' widths `C- + C+`, s.
    pub width_sum: f64,
}

/// Labels between two of [`Stream::checkpoints`].
pub const STREAM_BLOCK: usize = 64;

impl Stream {
    fn push(&mut self, covered: bool) {
        self.labels += 1;
        self.hits += covered as usize;
        if self.labels % STREAM_BLOCK == 0 {
            self.checkpoints.push(self.hits);
        }
    }

    /// Fraction of the labelled predictions covered (0 for none).
    pub fn rate(&self) -> f64 {
        self.hits as f64 / self.labels.max(1) as f64
    }

    /// Mean width of the finite windows, s (`+inf` when none is finite).
    pub fn mean_width(&self) -> f64 {
        if self.finite == 0 {
            f64::INFINITY
        } else {
            self.width_sum / self.finite as f64
        }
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
    let mut studies = split_studies(scores, calibration, test, splits, &[eps], seed)?;
    Ok(studies.pop().expect("one study per eps"))
}

/// The number of cells of a split study's `scores` (the longest trajectory's), after checking
/// that the pool holds `calibration + test` trajectories.
fn split_cells(scores: &[Vec<f64>], calibration: usize, test: usize) -> Result<usize, BoundError> {
    if calibration + test > scores.len() {
        return Err(BoundError::Shape(format!(
            "{calibration} + {test} trajectories asked of a pool of {}",
            scores.len()
        )));
    }
    Ok(scores.iter().map(|s| s.len()).max().unwrap_or(0))
}

/// A trajectory's role in one split of [`split_studies`].
const NEITHER: u8 = 0;
const CALIBRATION: u8 = 1;
const TEST: u8 = 2;

/// [`split_study`] at every eps of `eps_list` in one pass: the splits depend only on `seed`, so
/// each study is the one [`split_study`] returns at its eps (tested against
/// [`split_study_pooled`], which builds each split's cells as the calibration table does).
///
/// Without pooling the cells are independent, so each is taken alone, on the threads of the
/// rayon pool: its unmasked scores are gathered once, by trajectory, and each split reads them
/// with the trajectory's role in the split (calibration, test or neither, drawn for every split
/// first) into a buffer its thread reuses. Nothing is allocated per split or per cell, and a
/// cell's scores lie together in memory (the per-split tables of [`split_study_pooled`] spent
/// most of the re-split study's time in the allocator).
pub fn split_studies(
    scores: &[Vec<f64>],
    calibration: usize,
    test: usize,
    splits: usize,
    eps_list: &[f64],
    seed: u64,
) -> Result<Vec<SplitStudy>, BoundError> {
    for &eps in eps_list {
        check_eps(eps)?;
    }
    let cells = split_cells(scores, calibration, test)?;
    // The unmasked scores of each cell with their trajectory, cell by cell (`start[c]..start[c + 1]`).
    let mut start = vec![0usize; cells + 1];
    for s in scores {
        for (cell, r) in s.iter().enumerate() {
            start[cell + 1] += !r.is_nan() as usize;
        }
    }
    for c in 0..cells {
        start[c + 1] += start[c];
    }
    let mut entries = vec![(0usize, 0.0f64); start[cells]];
    let mut fill = start.clone();
    for (i, s) in scores.iter().enumerate() {
        for (cell, &r) in s.iter().enumerate().filter(|(_, r)| !r.is_nan()) {
            entries[fill[cell]] = (i, r);
            fill[cell] += 1;
        }
    }
    let ranks: Vec<Vec<Option<usize>>> = eps_list
        .iter()
        .map(|&eps| ConformalRank::new(eps).map(|rank| (0..=scores.len()).map(|k| rank.of(k)).collect()))
        .collect::<Result<_, _>>()?;
    let e_count = eps_list.len();
    // Every split's roles first, in split order (one random stream), then the cells side by
    // side: a cell's totals and each split's counts are sums of whole numbers, the same in any
    // order, so the study is the one a split-by-split pass gives, bit for bit.
    let n = scores.len();
    let mut rng = confmerge_env::EpisodeRng::new(seed, 3);
    let mut order: Vec<usize> = (0..n).collect();
    let mut roles = vec![NEITHER; splits * n];
    for role in roles.chunks_mut(n.max(1)).take(splits) {
        confmerge_predict::train::shuffle(&mut order, &mut rng);
        for (k, &i) in order[..calibration + test].iter().enumerate() {
            role[i] = if k < calibration { CALIBRATION } else { TEST };
        }
    }
    let mut cell_totals = vec![
        CellTotals {
            min_k: usize::MAX,
            ..CellTotals::default()
        };
        cells * e_count
    ];
    let counts = cell_totals
        .par_chunks_mut(e_count.max(1))
        .enumerate()
        .fold(
            || SplitCounts::new(splits, e_count),
            |mut counts, (cell, totals)| {
                let cell_entries = &entries[start[cell]..start[cell + 1]];
                counts.add_cell(cell_entries, &roles, n, &ranks, totals);
                counts
            },
        )
        .reduce(|| SplitCounts::new(splits, e_count), SplitCounts::merged);
    let (covered, total) = (&counts.covered, &counts.total);
    Ok((0..e_count)
        .map(|e| SplitStudy {
            per_split: (0..splits)
                .map(|split| covered[split * e_count + e] as f64 / total[split].max(1) as f64)
                .collect(),
            cells: cell_totals.iter().skip(e).step_by(e_count).copied().collect(),
        })
        .collect())
}

/// What [`split_studies`] counts per split, summed over the cells one thread took: the test
/// scores covered per (split, eps) and the test scores per split (whole numbers, so the sums do
/// not depend on how the cells were shared out), with the thread's buffers.
struct SplitCounts {
    covered: Vec<usize>,
    total: Vec<usize>,
    calib: Vec<f64>,
    tested: Vec<f64>,
}

impl SplitCounts {
    fn new(splits: usize, e_count: usize) -> Self {
        Self {
            covered: vec![0; splits * e_count],
            total: vec![0; splits],
            calib: Vec::new(),
            tested: Vec::new(),
        }
    }

    /// Adds one cell, its unmasked scores `entries` (by trajectory), over every split (`roles`:
    /// `n` per split), to the counts and to the cell's totals (one per eps).
    fn add_cell(
        &mut self,
        entries: &[(usize, f64)],
        roles: &[u8],
        n: usize,
        ranks: &[Vec<Option<usize>>],
        totals: &mut [CellTotals],
    ) {
        let e_count = totals.len();
        for (split, role) in roles.chunks(n.max(1)).enumerate().take(self.total.len()) {
            let (calib, tested) = (&mut self.calib, &mut self.tested);
            calib.clear();
            tested.clear();
            for &(i, r) in entries {
                match role[i] {
                    CALIBRATION => calib.push(r),
                    TEST => tested.push(r),
                    _ => {}
                }
            }
            if tested.is_empty() {
                continue;
            }
            let k = calib.len();
            self.total[split] += tested.len();
            // Every rank asked for lies in the tail from the lowest of them: one selection puts
            // that tail at the end, and sorted it holds each eps's bound at its rank.
            if let Some(q_low) = ranks.iter().filter_map(|r| r[k]).min() {
                calib.select_nth_unstable_by(q_low - 1, f64::total_cmp);
                calib[q_low - 1..].sort_unstable_by(f64::total_cmp);
            }
            for (e, st) in totals.iter_mut().enumerate() {
                let bound = ranks[e][k].map_or(f64::INFINITY, |q| calib[q - 1]);
                let inside = tested.iter().filter(|&&s| s <= bound).count();
                st.total += tested.len() as f64;
                st.covered += inside as f64;
                st.min_k = st.min_k.min(k);
                self.covered[split * e_count + e] += inside;
            }
        }
    }

    fn merged(mut self, other: Self) -> Self {
        self.covered.iter_mut().zip(&other.covered).for_each(|(a, b)| *a += b);
        self.total.iter_mut().zip(&other.total).for_each(|(a, b)| *a += b);
        self
    }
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
    let rank = ConformalRank::new(eps)?;
    let cells = split_cells(scores, calibration, test)?;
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
            let bound = match rank.of(k) {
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
    use crate::bounds::{AdaptiveConformal, BoundKind, BoundTable, CalibrationTable, Margin};
    use confmerge_predict::Trajectory;

    /// Two HDVs of one episode and one of another, two candidates, three steps; targets in
    /// seconds to arrival, NaN once past.
    fn data() -> (Dataset, Vec<Vec<f32>>) {
        let nan = f32::NAN;
        let traj = |source: u64, vehicle: u64, targets: Vec<f32>| Trajectory {
            obs: vec![[0.0; confmerge_env::HDV_OBS_DIM]; targets.len() / 2],
            targets,
            source,
            vehicle,
        };
        let data = Dataset {
            candidates: vec![0.0, 1.0],
            dt: 1.0,
            trajectories: vec![
                traj(1, 0, vec![2.0, 4.0, 1.0, 3.0, nan, 2.0]),
                traj(1, 1, vec![3.0, 5.0, 2.0, 4.0, 1.0, 3.0]),
                traj(2, 0, vec![1.0, 2.0, nan, 1.0, nan, nan]),
            ],
        };
        // Errors (truth - predicted): HDV 0 off by 0.5 everywhere, HDV 1 by 2 at candidate 1,
        // the other episode's HDV exact.
        let predictions = vec![
            vec![1.5, 3.5, 0.5, 2.5, 0.0, 1.5],
            vec![3.0, 3.0, 2.0, 2.0, 1.0, 1.0],
            vec![1.0, 2.0, 0.0, 1.0, 0.0, 0.0],
        ];
        (data, predictions)
    }

    struct Fixed(f64);
    impl UncertaintyBound for Fixed {
        fn window(&self, _t: usize, _l: usize) -> Margin {
            Margin::symmetric(self.0)
        }
    }

    #[test]
    fn joint_coverage_needs_every_hdv_of_the_episode_in_the_cell() {
        let (data, pred) = data();
        // Margin 1: HDV 1 misses at candidate 1 in its three steps, so episode 1's cells at
        // candidate 1 fail (3 of them) and those at candidate 0 hold (3: t = 0, 1 by both, t = 2
        // by HDV 1 alone); episode 2 holds its three cells.
        assert_eq!(joint_coverage(&data, &pred, &Fixed(1.0)), (6, 9));
        assert_eq!(joint_coverage(&data, &pred, &Fixed(2.0)), (9, 9));
        // Margin 0.2: HDV 0's 0.5 misses too; only HDV 1's lone cell at (2, 0) and episode 2's.
        assert_eq!(joint_coverage(&data, &pred, &Fixed(0.2)), (4, 9));
    }

    /// A fixed margin that records each label it is told.
    struct Recording(f64, Vec<Label>);
    impl UncertaintyBound for Recording {
        fn window(&self, _t: usize, _l: usize) -> Margin {
            Margin::symmetric(self.0)
        }
        fn learns(&self) -> bool {
            true
        }
        fn observe(&mut self, label: &Label) {
            self.1.push(*label);
        }
    }

    #[test]
    fn a_stream_labels_each_prediction_once_when_its_arrival_is_known() {
        let (data, pred) = data();
        let mut bound = Recording(1.0, Vec::new());
        let mut stream = Stream::default();
        stream_coverage(&data, &pred, &mut bound, &mut stream);
        let cov = coverage(&data, &pred, &Fixed(1.0));
        assert_eq!((stream.labels, stream.hits), (cov.total, cov.covered));
        // HDV 0's candidate 0 is labelled at step 2 (two predictions), before its candidate 1
        // at the end (three): all covered; then HDV 1's candidate 0, then candidate 1 (missed).
        let order: Vec<(u64, usize, usize, bool)> = bound
            .1
            .iter()
            .map(|l| (l.hdv as u64, l.candidate, l.t, l.covered()))
            .collect();
        let mut expected = vec![(0, 0, 0, true), (0, 0, 1, true)];
        expected.extend((0..3).map(|t| (0, 1, t, true)));
        expected.extend((0..3).map(|t| (1, 0, t, true)));
        expected.extend((0..3).map(|t| (1, 1, t, false)));
        expected.extend([(0, 0, 0, true), (0, 1, 0, true), (0, 1, 1, true)]);
        assert_eq!(order, expected);
        // Labels carry the truth and prediction in absolute time.
        let first = bound.1[0];
        assert_eq!((first.predicted, first.truth), (1.5, 2.0));
        assert_eq!((stream.finite, stream.width_sum), (14, 28.0));
    }

    #[test]
    fn an_online_bound_moves_only_as_its_labels_arrive() {
        let (data, pred) = data();
        let residuals = vec![vec![0.5f32; 6]; 9];
        let table = CalibrationTable::new(2, 0, residuals, Vec::new()).unwrap();
        let fixed = BoundTable::new(BoundKind::Conformal { eps: 0.1 }, &table).unwrap();
        let mut adaptive = AdaptiveConformal::new(0.1, 0.01, &table).unwrap();
        let mut stream = Stream::default();
        stream_coverage(&data, &pred, &mut adaptive, &mut stream);
        // K = 9 at eps 0.1: q = 9, the margin 0.5 at the start, as the fixed bound's; HDV 1's
        // three predictions of candidate 1 miss by 2 s.
        assert_eq!(fixed.window(0, 0), Margin::symmetric(0.5));
        assert_eq!(stream.labels - stream.hits, 3);
        let misses = (stream.labels - stream.hits) as f64;
        assert_eq!(adaptive.labels(), 14);
        assert!((adaptive.level() - (0.1 + 0.01 * (14.0 * 0.1 - misses))).abs() < 1e-12);
    }

    /// The one-pass study gives, at each eps, exactly what the per-split tables give: the same
    /// splits, bounds and counts (ragged trajectories, masked cells, ties and cells with too few
    /// calibration scores for a finite bound included).
    #[test]
    fn the_one_pass_study_is_the_per_split_tables_study_at_every_eps() {
        let mut rng = confmerge_env::EpisodeRng::new(5, 0);
        let scores: Vec<Vec<f64>> = (0..60)
            .map(|i| {
                (0..(20 + i % 7))
                    .map(|cell| {
                        let u = rng.uniform();
                        // Masked late, sometimes early; values on a coarse grid, so ties occur.
                        if cell > 16 + i % 5 || u < 0.1 {
                            f64::NAN
                        } else {
                            (u * 8.0).floor() / 4.0
                        }
                    })
                    .collect()
            })
            .collect();
        let eps_list = [0.3, 0.1, 0.05, 0.01];
        let studies = split_studies(&scores, 30, 25, 40, &eps_list, 9).unwrap();
        for (study, &eps) in studies.iter().zip(&eps_list) {
            let tables = split_study_pooled(&scores, 1, 30, 25, 40, eps, 9, 0).unwrap();
            assert_eq!(study, &tables, "eps {eps}");
            assert_eq!(study, &split_study(&scores, 30, 25, 40, eps, 9).unwrap());
        }
        // At eps 0.01 no cell has enough calibration scores for a finite bound (q = 31 > K = 30):
        // every test score is covered.
        assert!(studies[3].per_split.iter().all(|&c| c == 1.0));
        assert!(studies[1].per_split.iter().all(|&c| c < 1.0));
        assert!(split_studies(&scores, 50, 11, 1, &[0.1], 9).is_err());
        assert!(split_studies(&scores, 30, 25, 1, &[0.1, 1.5], 9).is_err());
    }
}
