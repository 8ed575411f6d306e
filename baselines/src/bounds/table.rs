//! The calibration set (signed residuals of every calibration trajectory), the score lists
//! per cell `(t, l)` each bound kind is calibrated on, and the bound of every cell.

use std::sync::{Arc, Mutex};

use serde::Serialize;

use confmerge_predict::Dataset;

use super::conformal::ConformalRank;
use super::gaussian::normal_upper_quantile;
use super::{check_eps, BoundError, BoundKind, Margin, UncertaintyBound};

/// What a cell's score measures of a calibration HDV's residual `r = tau - mu` (true minus
/// predicted time to arrival, s).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum Score {
    /// `|r|`: the paper's nonconformity score (symmetric bounds).
    Absolute,
    /// `-r = mu - tau`: how much earlier than predicted the HDV arrived (the lower side).
    Early,
    /// `r = tau - mu`: how much later than predicted it arrived (the upper side).
    Late,
    /// The largest `|r|` over the HDVs of one calibration episode in the cell (its platoon
    /// maximum): one score per episode, so that a bound on it covers every HDV of a new episode
    /// at once.
    Joint,
}

/// The score lists of every cell of one [`Score`] at one pooling threshold.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Cells {
    /// Ascending scores of cell `t * L + l`.
    pub scores: Vec<Vec<f64>>,
    /// First step `t0` of each cell's pool (`t` itself for a cell that is not pooled).
    pub pooled_from: Vec<usize>,
}

impl Cells {
    /// How many scores each cell holds (`K_t^l` of cell `t * L + l`).
    pub fn counts(&self) -> Vec<usize> {
        self.scores.iter().map(Vec::len).collect()
    }
}

/// The calibration set: the signed residual `r = tau - mu` of every calibration trajectory (one
/// HDV per episode, so they are i.i.d.) at every time index and candidate, and per calibration
/// episode the largest `|r|` over all its HDVs. Every bound kind derives its per-cell scores
/// from it ([`CalibrationTable::cells`]).
///
/// Cell `(t, l)` holds the calibration HDVs that are observed at step `t` and have not yet
/// reached candidate `l`: conditioning on that event, which each trajectory's own data decide
/// in the same way for every trajectory, keeps calibration and test HDVs exchangeable among
/// those it selects, so the split-conformal guarantee holds per cell. Late cells hold few such
/// HDVs (`K_t^l` falls as HDVs pass the candidate); pooling ([`CalibrationTable::pool_min`])
/// merges them.
pub struct CalibrationTable {
    /// Time indices `t` covered: the longest calibration trajectory, in steps.
    pub steps: usize,
    /// Number of merge candidates `L` (cells are laid out `t * L + l`).
    pub num_candidates: usize,
    /// Pooling threshold `K_min` of the symmetric bounds (0: no pooling). A late cell with fewer
    /// than `K_min` scores is calibrated on the pool of steps `[t0, t]`, `t0` the last step of
    /// its candidate with at least `K_min` scores: per HDV observed and not yet arrived at `t0`,
    /// the largest score over its steps in the pool. A test HDV's score at `t` is at most its
    /// own largest score over the pool, so the bound covers it whenever the pooled bound covers
    /// that maximum, which the conformal guarantee gives for the HDVs not yet arrived at `t0`.
    pub pool_min: usize,
    /// Residuals `tau - mu` of each trajectory, s, at `t * L + l` (`NaN` where the arrival was
    /// already observed). `f32`, as the predictions and targets are: the scores are exact.
    residuals: Vec<Vec<f32>>,
    /// Per calibration episode, the largest `|r|` over all its HDVs at `t * L + l` (`NaN` where
    /// none is in the cell); empty when the set was made without them (no joint bound).
    platoon_maxima: Vec<Vec<f32>>,
    /// The scenario the calibration trajectories come from (`None`: unknown or real data).
    pub scenario: Option<confmerge_env::ScenarioStamp>,
    /// The checksum of the model whose predictions were scored (`None`: unknown).
    pub model: Option<String>,
    /// Score lists already derived, by score and pooling threshold (bounds are built often).
    derived: Mutex<Vec<DerivedCells>>,
    /// Bound tables already built, by kind and layout (pooling threshold, steps, candidates): a
    /// sweep builds a policy per worker and split, each with its bound, and building them had
    /// been 1-3% of a sweep.
    bounds: Mutex<Vec<BuiltBound>>,
}

/// Cells derived for one (score, pooling threshold).
type DerivedCells = ((Score, usize), Arc<Cells>);

/// A bound table built for one (kind, (pooling threshold, steps, candidates)).
type BuiltBound = ((BoundKind, (usize, usize, usize)), Arc<BoundTable>);

impl Clone for CalibrationTable {
    fn clone(&self) -> Self {
        Self {
            steps: self.steps,
            num_candidates: self.num_candidates,
            pool_min: self.pool_min,
            residuals: self.residuals.clone(),
            platoon_maxima: self.platoon_maxima.clone(),
            scenario: self.scenario.clone(),
            model: self.model.clone(),
            derived: Mutex::new(Vec::new()),
            bounds: Mutex::new(Vec::new()),
        }
    }
}

impl PartialEq for CalibrationTable {
    fn eq(&self, other: &Self) -> bool {
        self.checksum() == other.checksum()
    }
}

impl std::fmt::Debug for CalibrationTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CalibrationTable")
            .field("steps", &self.steps)
            .field("num_candidates", &self.num_candidates)
            .field("trajectories", &self.residuals.len())
            .field("pool_min", &self.pool_min)
            .finish()
    }
}

/// `calibration.bin`'s header: everything but the residuals, and the checksum.
#[derive(Serialize, serde::Deserialize)]
struct CompactHeader {
    num_candidates: usize,
    pool_min: usize,
    /// Per trajectory, then per platoon maximum, and per candidate: how many leading steps have
    /// a value (the arrival is observed after them).
    prefixes: Vec<Vec<u32>>,
    /// Steps of each trajectory, then of each platoon maximum.
    steps: Vec<u32>,
    /// How many of the rows are trajectories (the rest are platoon maxima).
    trajectories: usize,
    scenario: Option<confmerge_env::ScenarioStamp>,
    model: Option<String>,
    checksum: String,
}

/// The first bytes of `calibration.bin` (format 2: signed `f32` residuals per trajectory).
const COMPACT_MAGIC: &[u8; 8] = b"CMCAL\0\0\x02";

impl CalibrationTable {
    /// The calibration set of `residuals` (per trajectory, `steps_i x L` values `tau - mu`,
    /// `NaN` where masked) and `platoon_maxima` (per episode, may be empty); `pool_min` for the
    /// symmetric bounds. Fails when a length is not a multiple of `L`, a value is infinite (or a
    /// platoon maximum negative), or the pool asks for more trajectories than there are.
    pub fn new(
        num_candidates: usize,
        pool_min: usize,
        residuals: Vec<Vec<f32>>,
        platoon_maxima: Vec<Vec<f32>>,
    ) -> Result<Self, BoundError> {
        if num_candidates == 0 {
            return Err(BoundError::Shape("no candidates".into()));
        }
        for (what, rows) in [("trajectory", &residuals), ("platoon maximum", &platoon_maxima)] {
            if let Some(bad) = rows.iter().position(|r| r.len() % num_candidates != 0) {
                return Err(BoundError::Shape(format!(
                    "{what} {bad} has {} values, not a multiple of {num_candidates} candidates",
                    rows[bad].len()
                )));
            }
            if rows.iter().flatten().any(|r| r.is_infinite()) {
                return Err(BoundError::Shape(format!("an infinite value in a {what}")));
            }
        }
        if platoon_maxima.iter().flatten().any(|&r| r < 0.0) {
            return Err(BoundError::Shape("a negative platoon maximum".into()));
        }
        if pool_min > residuals.len() {
            return Err(BoundError::PoolTooLarge {
                pool_min,
                trajectories: residuals.len(),
            });
        }
        let steps = residuals
            .iter()
            .chain(&platoon_maxima)
            .map(|r| r.len() / num_candidates)
            .max()
            .unwrap_or(0);
        Ok(Self {
            steps,
            num_candidates,
            pool_min,
            residuals,
            platoon_maxima,
            scenario: None,
            model: None,
            derived: Mutex::new(Vec::new()),
            bounds: Mutex::new(Vec::new()),
        })
    }

    /// Residuals of `predictions` (time to arrival, `steps x L` per trajectory) against the
    /// data's targets, with each trajectory's episode; masked targets stay `NaN`.
    pub fn from_predictions(data: &Dataset, predictions: &[Vec<f32>]) -> Result<Self, BoundError> {
        Self::from_predictions_pooled(data, predictions, 0)
    }

    /// [`CalibrationTable::from_predictions`] with the symmetric bounds' late cells pooled until
    /// they hold at least `pool_min` scores (0: no pooling).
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
        let mut residuals = Vec::with_capacity(data.len());
        for (traj, pred) in data.trajectories.iter().zip(predictions) {
            if pred.len() != traj.targets.len() {
                return Err(BoundError::Shape(format!(
                    "prediction of {} values for {} targets",
                    pred.len(),
                    traj.targets.len()
                )));
            }
            residuals.push(traj.targets.iter().zip(pred).map(|(&y, &m)| y - m).collect());
        }
        Self::new(data.num_candidates(), pool_min, residuals, Vec::new())
    }

    /// Adds the platoon maxima of [`Score::Joint`] from `platoons` (every HDV of some
    /// calibration episodes, grouped by [`confmerge_predict::Trajectory::source`]; an episode's
    /// HDVs in one call) and their `predictions`.
    pub fn add_platoons(&mut self, platoons: &Dataset, predictions: &[Vec<f32>]) -> Result<(), BoundError> {
        if predictions.len() != platoons.len() || platoons.num_candidates() != self.num_candidates {
            return Err(BoundError::Shape(format!(
                "{} predictions for {} platoon trajectories of {} candidates",
                predictions.len(),
                platoons.len(),
                platoons.num_candidates()
            )));
        }
        let mut order: Vec<u64> = Vec::new();
        let mut maxima: Vec<Vec<f32>> = Vec::new();
        for (traj, pred) in platoons.trajectories.iter().zip(predictions) {
            if pred.len() != traj.targets.len() {
                return Err(BoundError::Shape("a platoon prediction of the wrong length".into()));
            }
            let i = order.iter().rposition(|&e| e == traj.source).unwrap_or_else(|| {
                order.push(traj.source);
                maxima.push(Vec::new());
                order.len() - 1
            });
            let m = &mut maxima[i];
            if m.len() < pred.len() {
                m.resize(pred.len(), f32::NAN);
            }
            for ((m, &y), &p) in m.iter_mut().zip(&traj.targets).zip(pred) {
                // NaN (masked) never wins: `f32::max` returns the other operand.
                *m = m.max((y - p).abs());
            }
        }
        if maxima.iter().flatten().any(|r| r.is_infinite()) {
            return Err(BoundError::Shape("an infinite platoon residual".into()));
        }
        self.steps = maxima
            .iter()
            .map(|r| r.len() / self.num_candidates)
            .fold(self.steps, usize::max);
        self.platoon_maxima.extend(maxima);
        self.derived.lock().unwrap_or_else(|e| e.into_inner()).clear();
        self.bounds.lock().unwrap_or_else(|e| e.into_inner()).clear();
        Ok(())
    }

    /// Calibration trajectories.
    pub fn trajectories(&self) -> usize {
        self.residuals.len()
    }

    /// Calibration episodes with platoon maxima (the sample size of [`Score::Joint`]; 0 when
    /// the set has none).
    pub fn episodes(&self) -> usize {
        self.platoon_maxima.len()
    }

    /// The ascending score lists of every cell for `score`, late cells pooled at `pool_min`
    /// (0: none; at most the number of samples). Derived once per (score, pool) and shared.
    pub fn cells(&self, score: Score, pool_min: usize) -> Arc<Cells> {
        let key = (score, pool_min);
        let mut derived = self.derived.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, c)) = derived.iter().find(|(k, _)| *k == key) {
            return c.clone();
        }
        let per_sample = self.samples(score);
        let views: Vec<&[f64]> = per_sample.iter().map(Vec::as_slice).collect();
        let (mut scores, pooled_from) = cell_scores(&views, self.steps, self.num_candidates, pool_min);
        // Unstable is enough: scores equal under `total_cmp` are the same bits, so any order of
        // them is the same list (and the stable sort was 3% of a short sweep's instructions, callgrind).
        for s in &mut scores {
            s.sort_unstable_by(f64::total_cmp);
        }
        let cells = Arc::new(Cells { scores, pooled_from });
        derived.push((key, cells.clone()));
        cells
    }

    /// The bound of `kind` on this table at its pooling ([`BoundTable::new`]), built once and
    /// shared by every policy that asks for it (built again if a public field it reads changes).
    pub fn bound(&self, kind: BoundKind) -> Result<Arc<BoundTable>, BoundError> {
        let key = (kind, (self.pool_min, self.steps, self.num_candidates));
        let lock = || self.bounds.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, b)) = lock().iter().find(|(k, _)| *k == key) {
            return Ok(b.clone());
        }
        // Built outside the lock (it derives cells under a lock of its own); two threads that
        // build the same bound at once build the same table, and the first one kept serves.
        let built = Arc::new(BoundTable::new(kind, self)?);
        let mut bounds = lock();
        if let Some((_, b)) = bounds.iter().find(|(k, _)| *k == key) {
            return Ok(b.clone());
        }
        bounds.push((key, built.clone()));
        Ok(built)
    }

    /// The cells of the paper's symmetric score `|r|` at the table's own pooling.
    pub fn absolute(&self) -> Arc<Cells> {
        self.cells(Score::Absolute, self.pool_min)
    }

    /// One score vector per calibration sample (`NaN` where masked): per trajectory for the
    /// per-HDV scores, per episode (its platoon maximum) for [`Score::Joint`].
    fn samples(&self, score: Score) -> Vec<Vec<f64>> {
        let per_trajectory = |f: fn(f32) -> f64| -> Vec<Vec<f64>> {
            self.residuals
                .iter()
                .map(|r| r.iter().map(|&x| f(x)).collect())
                .collect()
        };
        match score {
            Score::Absolute => per_trajectory(|r| r.abs() as f64),
            Score::Early => per_trajectory(|r| -r as f64),
            Score::Late => per_trajectory(|r| r as f64),
            Score::Joint => self
                .platoon_maxima
                .iter()
                .map(|r| r.iter().map(|&x| x as f64).collect())
                .collect(),
        }
    }

    /// The checksum of the set's content: FNV-1a of its layout, pooling, every residual's and
    /// platoon maximum's bits (one NaN pattern for every masked value), the scenario and the
    /// model.
    pub fn checksum(&self) -> String {
        let sizes = [self.num_candidates, self.pool_min, self.residuals.len()]
            .into_iter()
            .chain(self.residuals.iter().chain(&self.platoon_maxima).map(Vec::len))
            .flat_map(|n| (n as u64).to_le_bytes());
        let values = self
            .residuals
            .iter()
            .chain(&self.platoon_maxima)
            .flatten()
            .flat_map(|r| if r.is_nan() { f32::NAN } else { *r }.to_le_bytes());
        let stamps = format!(
            "{}|{}",
            self.scenario
                .as_ref()
                .map_or(String::new(), |s| format!("{}:{}", s.name, s.fingerprint)),
            self.model.as_deref().unwrap_or("")
        );
        confmerge_env::fnv1a_hex(sizes.chain(values).chain(stamps.into_bytes()))
    }

    /// The set as `calibration.bin`: 8 magic bytes, the length of a JSON header (u64 LE), the
    /// header (layout, per row and candidate the number of leading steps with a value, the
    /// stamps and the checksum), then those values as `f32` LE: the residuals trajectory by
    /// trajectory, then the platoon maxima, each candidate by candidate. Lossless; masked values
    /// after a row's last value are not stored.
    pub fn to_compact(&self) -> Vec<u8> {
        let l_count = self.num_candidates;
        let rows = || self.residuals.iter().chain(&self.platoon_maxima);
        let prefix = |r: &[f32], l: usize| -> u32 {
            let steps = r.len() / l_count;
            (0..steps)
                .rev()
                .find(|&t| !r[t * l_count + l].is_nan())
                .map_or(0, |t| t as u32 + 1)
        };
        let prefixes: Vec<Vec<u32>> = rows().map(|r| (0..l_count).map(|l| prefix(r, l)).collect()).collect();
        let header = serde_json::to_vec(&CompactHeader {
            num_candidates: l_count,
            pool_min: self.pool_min,
            prefixes: prefixes.clone(),
            steps: rows().map(|r| (r.len() / l_count) as u32).collect(),
            trajectories: self.residuals.len(),
            scenario: self.scenario.clone(),
            model: self.model.clone(),
            checksum: self.checksum(),
        })
        .expect("a header serialises");
        let stored: usize = prefixes.iter().flatten().map(|&n| n as usize).sum();
        let mut out = Vec::with_capacity(16 + header.len() + 4 * stored);
        out.extend_from_slice(COMPACT_MAGIC);
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        for (r, p) in rows().zip(&prefixes) {
            for (l, &n) in p.iter().enumerate() {
                for t in 0..n as usize {
                    let x = r[t * l_count + l];
                    out.extend_from_slice(&if x.is_nan() { f32::NAN } else { x }.to_le_bytes());
                }
            }
        }
        out
    }

    /// Reads [`CalibrationTable::to_compact`]'s bytes; a truncated, padded or changed file (its
    /// checksum) is an error saying which.
    pub fn from_compact(bytes: &[u8]) -> Result<Self, String> {
        let rest = bytes.strip_prefix(COMPACT_MAGIC.as_slice()).ok_or(
            "not a calibration file of this version (magic bytes); `confmerge reproduce --out DIR` writes one",
        )?;
        let (len, rest) = rest.split_first_chunk::<8>().ok_or("truncated header length")?;
        let len = usize::try_from(u64::from_le_bytes(*len)).map_err(|_| "header length out of range")?;
        if len > rest.len() {
            return Err("truncated header".into());
        }
        let (header, body) = rest.split_at(len);
        let h: CompactHeader = serde_json::from_slice(header).map_err(|e| format!("header: {e}"))?;
        let l_count = h.num_candidates;
        if l_count == 0 || h.prefixes.len() != h.steps.len() || h.trajectories > h.steps.len() {
            return Err("header sizes do not match".into());
        }
        if h.steps.iter().any(|&s| s as usize > confmerge_env::MAX_STEPS) {
            return Err(format!("a row longer than {} steps", confmerge_env::MAX_STEPS));
        }
        let mut total = 0usize;
        for (p, &steps) in h.prefixes.iter().zip(&h.steps) {
            if p.len() != l_count || p.iter().any(|&n| n > steps) {
                return Err("a value count exceeds its row".into());
            }
            total += p.iter().map(|&n| n as usize).sum::<usize>();
        }
        if total.checked_mul(4) != Some(body.len()) {
            return Err(format!("{} bytes of values, the header says {}", body.len(), 4 * total));
        }
        let mut values = body
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")));
        let mut rows = Vec::with_capacity(h.steps.len());
        for (p, &steps) in h.prefixes.iter().zip(&h.steps) {
            let mut r = vec![f32::NAN; steps as usize * l_count];
            for (l, &n) in p.iter().enumerate() {
                for t in 0..n as usize {
                    r[t * l_count + l] = values.next().expect("counted");
                }
            }
            rows.push(r);
        }
        let maxima = rows.split_off(h.trajectories);
        let mut table = Self::new(l_count, h.pool_min, rows, maxima).map_err(|e| e.to_string())?;
        table.scenario = h.scenario;
        table.model = h.model;
        if table.checksum() != h.checksum {
            return Err("checksum mismatch: the calibration file is corrupted".into());
        }
        Ok(table)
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

/// Pooling threshold of [`BoundKind::Monotone`] when the table pools less: enough scores for
/// a finite bound at `eps >= 0.01` (`q = ceil(101 * 0.99) = 100`), so that the running maximum
/// from the last step is finite.
pub const MONOTONE_POOL_MIN: usize = 100;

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
    /// Margin below the prediction of cell `t * L + l` (`tau >= mu - early`), s.
    pub early: Vec<f64>,
    /// Margin above it (`tau <= mu + late`), s; equal to `early` for a symmetric bound.
    pub late: Vec<f64>,
}

/// The conformal bound of every cell: its `q`-th smallest score, `+inf` when `q > K`.
fn conformal_values(cells: &Cells, eps: f64) -> Result<Vec<f64>, BoundError> {
    let rank = ConformalRank::new(eps)?;
    Ok(cells
        .scores
        .iter()
        .map(|s| rank.of(s.len()).map_or(f64::INFINITY, |q| s[q - 1]))
        .collect())
}

impl BoundTable {
    /// Evaluates bound `kind` on every cell of `table`; fails only when `eps` is invalid.
    pub fn new(kind: BoundKind, table: &CalibrationTable) -> Result<Self, BoundError> {
        if let Some(eps) = kind.eps() {
            check_eps(eps)?;
        }
        let (l_count, steps) = (table.num_candidates, table.steps);
        let symmetric = |values: Vec<f64>| (values.clone(), values);
        let (early, late) = match kind {
            BoundKind::Conformal { eps } => symmetric(conformal_values(&table.absolute(), eps)?),
            BoundKind::Gaussian { eps } => {
                let z = normal_upper_quantile(eps / 2.0);
                symmetric(
                    table
                        .absolute()
                        .scores
                        .iter()
                        .map(|s| {
                            if s.len() < 2 {
                                f64::INFINITY
                            } else {
                                z * (s.iter().map(|r| r * r).sum::<f64>() / s.len() as f64).sqrt()
                            }
                        })
                        .collect(),
                )
            }
            BoundKind::None => symmetric(vec![0.0; steps * l_count]),
            BoundKind::OneSided { eps } => {
                // Each side at eps / 2; a negative quantile (the HDV is on that side of its
                // prediction with probability > 1 - eps / 2) is raised to 0, which covers more.
                let side = |score| -> Result<Vec<f64>, BoundError> {
                    Ok(conformal_values(&table.cells(score, table.pool_min), eps / 2.0)?
                        .into_iter()
                        .map(|c| c.max(0.0))
                        .collect())
                };
                (side(Score::Early)?, side(Score::Late)?)
            }
            BoundKind::Joint { eps } => {
                if table.episodes() == 0 {
                    return Err(BoundError::NoPlatoons);
                }
                let pool = table.pool_min.min(table.episodes());
                symmetric(conformal_values(&table.cells(Score::Joint, pool), eps)?)
            }
            BoundKind::Monotone { eps } => {
                let pool = table.pool_min.max(MONOTONE_POOL_MIN.min(table.trajectories()));
                let mut values = conformal_values(&table.cells(Score::Absolute, pool), eps)?;
                for l in 0..l_count {
                    for t in (0..steps.saturating_sub(1)).rev() {
                        let later = values[(t + 1) * l_count + l];
                        let here = &mut values[t * l_count + l];
                        *here = here.max(later);
                    }
                }
                symmetric(values)
            }
        };
        Ok(Self {
            kind,
            steps,
            num_candidates: l_count,
            early,
            late,
        })
    }
}

impl UncertaintyBound for BoundTable {
    #[inline]
    fn window(&self, t: usize, l: usize) -> Margin {
        if matches!(self.kind, BoundKind::None) {
            Margin::symmetric(0.0)
        } else if t < self.steps {
            let cell = t * self.num_candidates + l;
            Margin {
                early: self.early[cell],
                late: self.late[cell],
            }
        } else {
            Margin::symmetric(f64::INFINITY)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_compact_file_round_trips_and_refuses_damage() {
        let nan = f32::NAN;
        let mut table = CalibrationTable::new(
            2,
            1,
            vec![vec![0.5, -1.25, 7.0, nan, nan, nan], vec![0.1, nan, nan, 3.0]],
            vec![vec![0.5, 1.25, 7.0, 3.0]],
        )
        .unwrap();
        table.model = Some("abc".into());
        let bytes = table.to_compact();
        let back = CalibrationTable::from_compact(&bytes).unwrap();
        assert_eq!(back, table);
        assert_eq!(back.to_compact(), bytes);
        assert_eq!(back.absolute(), table.absolute());
        assert_eq!(back.cells(Score::Joint, 0), table.cells(Score::Joint, 0));
        // Masked values after a row's last value are not stored: 4 + 2 + 4 values.
        let header = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
        assert_eq!(bytes.len(), 16 + header + 4 * 10);
        assert!(CalibrationTable::from_compact(&bytes[..bytes.len() - 1])
            .unwrap_err()
            .contains("bytes of values"));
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
        let mut old = bytes.clone();
        old[7] = 1;
        assert!(CalibrationTable::from_compact(&old).unwrap_err().contains("reproduce"));
        assert!(CalibrationTable::from_compact(&bytes[..12])
            .unwrap_err()
            .contains("truncated"));
    }

    #[test]
    fn the_scores_of_each_kind_come_from_the_signed_residuals() {
        let nan = f32::NAN;
        let table = CalibrationTable::new(
            1,
            0,
            vec![vec![1.0, -2.0], vec![-3.0, nan], vec![0.5, 4.0]],
            vec![vec![3.0, 4.0], vec![1.0, nan]],
        )
        .unwrap();
        assert_eq!(
            table.cells(Score::Absolute, 0).scores,
            vec![vec![0.5, 1.0, 3.0], vec![2.0, 4.0]]
        );
        assert_eq!(
            table.cells(Score::Late, 0).scores,
            vec![vec![-3.0, 0.5, 1.0], vec![-2.0, 4.0]]
        );
        assert_eq!(
            table.cells(Score::Early, 0).scores,
            vec![vec![-1.0, -0.5, 3.0], vec![-4.0, 2.0]]
        );
        assert_eq!(table.cells(Score::Joint, 0).scores, vec![vec![1.0, 3.0], vec![4.0]]);
        assert_eq!((table.trajectories(), table.episodes(), table.steps), (3, 2, 2));
        assert_eq!(table.absolute().counts(), vec![3, 2]);
        assert!(
            CalibrationTable::new(2, 0, vec![vec![1.0]], vec![]).is_err(),
            "not a multiple of L"
        );
        assert!(CalibrationTable::new(1, 0, vec![vec![f32::INFINITY]], vec![]).is_err());
        assert!(
            CalibrationTable::new(1, 0, vec![], vec![vec![-1.0]]).is_err(),
            "negative maximum"
        );
    }

    #[test]
    fn platoon_maxima_are_the_largest_error_of_each_episode() {
        let traj = |source: u64, targets: Vec<f32>| confmerge_predict::Trajectory {
            obs: vec![[0.0; 8]; targets.len()],
            targets,
            source,
            vehicle: 0,
        };
        let nan = f32::NAN;
        let platoons = Dataset {
            candidates: vec![100.0],
            dt: 0.1,
            trajectories: vec![
                traj(7, vec![5.0, 4.0, 3.0]),
                traj(7, vec![6.0, nan]),
                traj(9, vec![2.0]),
            ],
        };
        // Predictions 1 s early for the first, 3 s late for the second HDV of episode 7.
        let predictions = vec![vec![4.0f32, 3.0, 2.0], vec![9.0, 9.0], vec![2.5]];
        let mut table = CalibrationTable::new(1, 0, vec![vec![0.0]], vec![]).unwrap();
        table.add_platoons(&platoons, &predictions).unwrap();
        assert_eq!(table.episodes(), 2);
        assert_eq!(table.steps, 3);
        assert_eq!(
            table.cells(Score::Joint, 0).scores,
            vec![vec![0.5, 3.0], vec![1.0], vec![1.0]]
        );
        assert!(table.add_platoons(&platoons, &predictions[..2]).is_err());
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
    /// the policies make: cell `(t, l)` holds the scores `1, 2, ..., K` (signs alternating), so its bound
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
        // Cell (t, l) holds the scores 1..=t: trajectory i (of max_k) has residual (-1)^i i from
        // step i on (NaN before), at every candidate.
        let residuals: Vec<Vec<f32>> = (1..=max_k)
            .map(|i| {
                (0..=max_k)
                    .flat_map(|t| {
                        let r = if t >= i {
                            if i % 2 == 0 {
                                i as f32
                            } else {
                                -(i as f32)
                            }
                        } else {
                            f32::NAN
                        };
                        std::iter::repeat_n(r, l_count)
                    })
                    .collect()
            })
            .collect();
        let table = CalibrationTable::new(l_count, 0, residuals, Vec::new()).unwrap();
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

    /// `q = ceil((K + 1)(1 - eps))` for eps = num / den, exactly; `None` when `q > K`.
    fn exact_rank(k: usize, num: u64, den: u64) -> Option<usize> {
        let q = ((k as u64 + 1) * (den - num)).div_ceil(den) as usize;
        (q <= k).then_some(q)
    }

    /// One-sided: cell `t` holds residuals `+1..+t` and `-1..-t` (`2t` HDVs), so the late
    /// scores sorted are `-t..-1, 1..t` and the early ones the same. Each side's bound must be
    /// the rank at `eps / 2` of those `2t` scores, raised to 0 when negative; a rank off by one
    /// (or the side's eps not halved) changes it.
    #[test]
    fn each_side_holds_exactly_the_conformal_rank_at_half_eps() {
        let max_t = 150usize;
        let mut residuals = Vec::new();
        for sign in [1.0f32, -1.0] {
            for i in 1..=max_t {
                residuals.push(
                    (0..=max_t)
                        .map(|t| if t >= i { sign * i as f32 } else { f32::NAN })
                        .collect(),
                );
            }
        }
        let table = CalibrationTable::new(1, 0, residuals, Vec::new()).unwrap();
        for (num, den) in [(1u64, 10u64), (1, 20), (1, 100), (3, 10)] {
            let eps: f64 = format!("{}", num as f64 / den as f64).parse().unwrap();
            let bound = BoundTable::new(BoundKind::OneSided { eps }, &table).unwrap();
            for t in 0..=max_t {
                let k = 2 * t;
                let want = match exact_rank(k, num, 2 * den) {
                    None => f64::INFINITY,
                    // Sorted: rank q <= t is -(t - q + 1) (raised to 0), rank q > t is q - t.
                    Some(q) if q <= t => 0.0,
                    Some(q) => (q - t) as f64,
                };
                let m = bound.window(t, 0);
                assert_eq!((m.early, m.late), (want, want), "t {t} eps {num}/{den}");
            }
        }
    }

    /// Joint: episode `i` of cell `t` (`i <= t`) has two HDVs with errors `i` and `i / 2`, so the
    /// cell holds the platoon maxima `1..=t`: `t` episodes, not `2t` HDVs. The bound is the
    /// rank over episodes.
    #[test]
    fn the_joint_bound_ranks_episodes_exactly() {
        let max_t = 150usize;
        let maxima: Vec<Vec<f32>> = (1..=max_t)
            .map(|i| (0..=max_t).map(|t| if t >= i { i as f32 } else { f32::NAN }).collect())
            .collect();
        let mut table = CalibrationTable::new(1, 0, vec![vec![0.0; max_t + 1]], Vec::new()).unwrap();
        assert_eq!(
            BoundTable::new(BoundKind::Joint { eps: 0.1 }, &table).unwrap_err(),
            BoundError::NoPlatoons
        );
        // The same maxima through `add_platoons`: per episode two trajectories.
        let traj = |source: u64, err: f32, i: usize| confmerge_predict::Trajectory {
            obs: vec![[0.0; 8]; max_t + 1],
            targets: (0..=max_t)
                .map(|t| if t >= i { 10.0 + err } else { f32::NAN })
                .collect(),
            source,
            vehicle: 0,
        };
        let platoons = Dataset {
            candidates: vec![100.0],
            dt: 0.1,
            trajectories: (1..=max_t)
                .flat_map(|i| [traj(i as u64, i as f32, i), traj(i as u64, -(i as f32) / 2.0, i)])
                .collect(),
        };
        let predictions = vec![vec![10.0f32; max_t + 1]; platoons.len()];
        table.add_platoons(&platoons, &predictions).unwrap();
        assert_eq!(
            table.cells(Score::Joint, 0).scores,
            CalibrationTable::new(1, 0, vec![], maxima)
                .unwrap()
                .cells(Score::Joint, 0)
                .scores
        );
        for (num, den) in [(1u64, 10u64), (1, 20), (1, 100)] {
            let eps: f64 = format!("{}", num as f64 / den as f64).parse().unwrap();
            let bound = BoundTable::new(BoundKind::Joint { eps }, &table).unwrap();
            for t in 0..=max_t {
                let want = exact_rank(t, num, den).map_or(f64::INFINITY, |q| q as f64);
                assert_eq!(bound.margin(t, 0), want, "t {t} eps {num}/{den}");
            }
        }
    }

    /// Monotone: the running maximum from the last step of the conformal bound at the pooling
    /// [`MONOTONE_POOL_MIN`]: never below it, non-increasing, and equal to it where that is
    /// already non-increasing; `+inf` beyond the table.
    #[test]
    fn the_monotone_bound_is_the_running_maximum_of_the_pooled_bound() {
        let mut rng = confmerge_env::EpisodeRng::new(5, 0);
        let (steps, l_count, n) = (60usize, 2usize, 400usize);
        // Errors that grow then shrink with t (not monotone), HDVs leaving at random steps.
        let residuals: Vec<Vec<f32>> = (0..n)
            .map(|_| {
                let leave = 20 + (rng.uniform() * 40.0) as usize;
                (0..steps)
                    .flat_map(|t| {
                        let scale = 1.0 + (t as f64 / 10.0).sin().abs();
                        let r = (rng.uniform() - 0.5) * scale;
                        [if t < leave { r as f32 } else { f32::NAN }; 2]
                    })
                    .collect()
            })
            .collect();
        let table = CalibrationTable::new(l_count, 0, residuals, Vec::new()).unwrap();
        for eps in [0.1, 0.05, 0.01] {
            let mono = BoundTable::new(BoundKind::Monotone { eps }, &table).unwrap();
            let pooled = conformal_values(&table.cells(Score::Absolute, MONOTONE_POOL_MIN), eps).unwrap();
            for l in 0..l_count {
                let mut running = f64::NEG_INFINITY;
                for t in (0..steps).rev() {
                    running = running.max(pooled[t * l_count + l]);
                    assert_eq!(mono.margin(t, l), running, "eps {eps} t {t} l {l}");
                    assert!(running.is_finite(), "pooling keeps every cell finite");
                    if t + 1 < steps {
                        assert!(mono.margin(t, l) >= mono.margin(t + 1, l));
                    }
                }
                assert_eq!(mono.margin(steps, l), f64::INFINITY);
            }
        }
    }

    #[test]
    fn all_masked_cells_give_infinite_bounds() {
        let nan = f32::NAN;
        let table =
            CalibrationTable::new(2, 0, vec![vec![nan, 1.0], vec![nan, -2.0], vec![nan, 3.0]], Vec::new()).unwrap();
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

    /// The shared bound is the one `BoundTable::new` builds, built once per kind and pooling.
    #[test]
    fn a_shared_bound_is_built_once_per_kind_and_pooling() {
        let rows: Vec<Vec<f32>> = (0..40)
            .map(|i| vec![i as f32 * 0.1 - 2.0, 1.5 - i as f32 * 0.07])
            .collect();
        let mut table = CalibrationTable::new(1, 0, rows, Vec::new()).unwrap();
        for kind in [
            BoundKind::Conformal { eps: 0.1 },
            BoundKind::Gaussian { eps: 0.1 },
            BoundKind::OneSided { eps: 0.05 },
            BoundKind::Monotone { eps: 0.2 },
            BoundKind::None,
        ] {
            let shared = table.bound(kind).unwrap();
            assert_eq!(*shared, BoundTable::new(kind, &table).unwrap(), "{kind:?}");
            assert!(
                Arc::ptr_eq(&shared, &table.bound(kind).unwrap()),
                "{kind:?} built twice"
            );
        }
        let conformal = BoundKind::Conformal { eps: 0.1 };
        let unpooled = table.bound(conformal).unwrap();
        table.pool_min = 30;
        let pooled = table.bound(conformal).unwrap();
        assert!(!Arc::ptr_eq(&unpooled, &pooled));
        assert_eq!(*pooled, BoundTable::new(conformal, &table).unwrap());
        assert!(table.bound(BoundKind::Conformal { eps: 1.5 }).is_err());
    }
}
