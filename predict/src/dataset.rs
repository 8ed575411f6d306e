//! Arrival-time data sets: per HDV, the history of `o_n(t)` and the targets `tau_n^l - t`.
//!
//! The time index `t` of a trajectory counts steps since the HDV was first observed (the
//! start of the episode in the simulator, the first frame in real data); the conformal table
//! is indexed by it. A target is masked (`NaN`) where the HDV has already reached the
//! candidate, or never reached it while observed.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use confmerge_env::{CavLane, EpisodeRng, ScenarioConfig, Traffic, World, HDV_OBS_DIM};

use crate::error::PredictError;

/// Largest magnitude of an observation entry (positions in m, speeds in m/s): a road of a
/// thousand kilometres. Beyond it a value is a unit or parsing mistake, which would otherwise
/// dominate the normalisation and train a useless model without a word.
pub const MAX_OBSERVATION: f32 = 1e6;

/// Largest time to arrival a target may hold, s (a day). A target is never negative: it is
/// masked (`NaN`, `null`) once the candidate is reached.
pub const MAX_TARGET: f32 = 86_400.0;

/// One HDV's recorded trajectory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// `o_n(t)` for every step.
    pub obs: Vec<[f32; HDV_OBS_DIM]>,
    /// Time to arrival at each candidate, s, `steps x L` row-major; `NaN` where masked (`null`
    /// in a data set file).
    #[serde(with = "nan_as_null")]
    pub targets: Vec<f32>,
    /// Where it came from: the episode seed (0 in real recordings and from
    /// [`Trajectory::from_flat`]).
    pub source: u64,
    /// Index of the HDV in its episode, or the track id in a real recording (0 from
    /// [`Trajectory::from_flat`]).
    pub vehicle: u64,
}

impl Trajectory {
    /// Number of observed steps, the length of `obs`.
    pub fn steps(&self) -> usize {
        self.obs.len()
    }

    /// Checks shapes and finiteness; `index` names the trajectory in the error.
    pub fn validate(&self, index: usize, num_candidates: usize) -> Result<(), PredictError> {
        let expected = self.obs.len() * num_candidates;
        if self.targets.len() != expected {
            return Err(PredictError::WrongTargetShape {
                expected,
                steps: self.obs.len(),
                candidates: num_candidates,
                got: self.targets.len(),
            });
        }
        for (step, o) in self.obs.iter().enumerate() {
            if let Some(feature) = o.iter().position(|v| !v.is_finite()) {
                return Err(PredictError::NonFiniteObservation {
                    trajectory: index,
                    step,
                    feature,
                    value: o[feature] as f64,
                });
            }
            if let Some(feature) = o.iter().position(|v| v.abs() > MAX_OBSERVATION) {
                return Err(PredictError::ObservationOutOfRange {
                    trajectory: index,
                    step,
                    feature,
                    value: o[feature] as f64,
                });
            }
        }
        let out_of_range = |t: &f32| !t.is_nan() && !(0.0..=MAX_TARGET).contains(t);
        if let Some(at) = self.targets.iter().position(out_of_range) {
            return Err(PredictError::TargetOutOfRange {
                trajectory: index,
                step: at / num_candidates.max(1),
                candidate: at % num_candidates.max(1),
                value: self.targets[at] as f64,
            });
        }
        Ok(())
    }

    /// Builds a trajectory from a flat `steps x width` observation array (the batch API's
    /// input), checking the width.
    pub fn from_flat(obs: &[f32], width: usize, targets: Vec<f32>) -> Result<Self, PredictError> {
        if width != HDV_OBS_DIM || obs.len() % HDV_OBS_DIM != 0 {
            return Err(PredictError::WrongInputWidth {
                expected: HDV_OBS_DIM,
                got: width,
            });
        }
        let obs = obs
            .chunks_exact(HDV_OBS_DIM)
            .map(|c| c.try_into().expect("chunk of 8"))
            .collect();
        Ok(Self {
            obs,
            targets,
            source: 0,
            vehicle: 0,
        })
    }
}

/// Masked targets as JSON `null` (JSON has no NaN).
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(values: &[f32], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(values.iter().map(|v| (!v.is_nan()).then_some(*v)))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        let values: Vec<Option<f32>> = Vec::deserialize(d)?;
        Ok(values.into_iter().map(|v| v.unwrap_or(f32::NAN)).collect())
    }
}

/// A set of trajectories over the same candidates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    /// Positions of the candidate merge points (the arrival points in real data), m along the
    /// road; `L` is their number.
    pub candidates: Vec<f64>,
    /// Time between two steps of a trajectory, s.
    pub dt: f64,
    /// The trajectories, each with `L` targets per step.
    pub trajectories: Vec<Trajectory>,
}

impl Dataset {
    /// Number of candidates `L`.
    pub fn num_candidates(&self) -> usize {
        self.candidates.len()
    }

    /// Number of trajectories.
    pub fn len(&self) -> usize {
        self.trajectories.len()
    }

    /// Whether there are no trajectories.
    pub fn is_empty(&self) -> bool {
        self.trajectories.is_empty()
    }

    /// Writes the data set as JSON, atomically (temporary file, then rename): the file
    /// [`Dataset::load`] reads, how recordings of another simulator reach the trainer.
    pub fn save(&self, path: &std::path::Path) -> Result<(), PredictError> {
        let text = serde_json::to_string(self).expect("a data set serialises");
        confmerge_env::write_atomic(path, text.as_bytes()).map_err(|source| PredictError::Io {
            path: path.display().to_string(),
            source,
        })
    }

    /// Reads a data set written by [`Dataset::save`] and checks it ([`Dataset::validate`],
    /// candidates increasing, `dt` positive).
    pub fn load(path: &std::path::Path) -> Result<Self, PredictError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| PredictError::Io {
            path: origin.clone(),
            source,
        })?;
        let bad = |reason: String| PredictError::DataFormat {
            path: origin.clone(),
            line: 0,
            reason,
        };
        let data: Dataset = serde_json::from_str(&text).map_err(|e| bad(format!("not a data set file: {e}")))?;
        let c = &data.candidates;
        if c.is_empty() || c.iter().any(|x| !x.is_finite()) || c.windows(2).any(|w| w[0] >= w[1]) {
            return Err(bad("candidates must be at least one, finite and increasing".into()));
        }
        if !(data.dt > 0.0 && data.dt.is_finite()) {
            return Err(bad(format!("dt must be a positive number, got {}", data.dt)));
        }
        data.validate().map_err(|e| bad(e.to_string()))?;
        Ok(data)
    }

    /// Checks that the data set was recorded on `cfg`'s candidates and time step: a model
    /// trained on it predicts arrival times at these points, step by step, and is deployed
    /// in the scenario (`--toolbox`, `--deploy`), so another `dt` or other points would give a
    /// model that is silently wrong there. `origin` names the file in the error.
    pub fn check_scenario(&self, cfg: &ScenarioConfig, origin: &str) -> Result<(), PredictError> {
        let scenario: Vec<f64> = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0);
        let reason = if !close(self.dt, cfg.dt) {
            Some(format!("dt is {:?} s but the scenario's is {:?} s", self.dt, cfg.dt))
        } else if self.candidates.len() != scenario.len()
            || !self.candidates.iter().zip(&scenario).all(|(a, b)| close(*a, *b))
        {
            Some(format!(
                "candidates are {:?} m but the scenario's are {:?} m",
                self.candidates, scenario
            ))
        } else {
            None
        };
        match reason {
            Some(reason) => Err(PredictError::DataFormat {
                path: origin.to_string(),
                line: 0,
                reason: format!(
                    "{reason} (record it on the scenario's, or give the scenario with --config / --scenario)"
                ),
            }),
            None => Ok(()),
        }
    }

    /// Checks that there is at least one trajectory and that every one passes
    /// [`Trajectory::validate`].
    pub fn validate(&self) -> Result<(), PredictError> {
        if self.trajectories.is_empty() {
            return Err(PredictError::EmptyDataset("no trajectories".into()));
        }
        for (i, t) in self.trajectories.iter().enumerate() {
            t.validate(i, self.num_candidates())?;
        }
        Ok(())
    }

    /// Number of unmasked targets.
    pub fn num_targets(&self) -> usize {
        self.trajectories
            .iter()
            .map(|t| t.targets.iter().filter(|v| !v.is_nan()).count())
            .sum()
    }

    /// The longest trajectory, in steps.
    pub fn max_steps(&self) -> usize {
        self.trajectories.iter().map(|t| t.steps()).max().unwrap_or(0)
    }

    /// A data set with the trajectories at `indices`.
    pub fn subset(&self, indices: &[usize]) -> Dataset {
        Dataset {
            candidates: self.candidates.clone(),
            dt: self.dt,
            trajectories: indices.iter().map(|&i| self.trajectories[i].clone()).collect(),
        }
    }
}

/// Checks that no column name (trimmed) appears twice in a CSV header: a repeated column
/// would be read from its first copy and the second ignored without a word.
pub fn unique_columns<'a>(headers: impl IntoIterator<Item = &'a str>, path: &str) -> Result<(), PredictError> {
    let mut seen = std::collections::HashSet::new();
    for h in headers {
        if !seen.insert(h.trim()) {
            return Err(PredictError::DataFormat {
                path: path.to_string(),
                line: 1,
                reason: format!("column `{}` appears twice", h.trim()),
            });
        }
    }
    Ok(())
}

/// 2^53: above it not every integer is an `f64`, so ids and frames could not be told apart.
pub const MAX_WHOLE: f64 = 9_007_199_254_740_992.0;

/// `v` as an integer if it is a whole number in `min..=MAX_WHOLE`. Ids and frames of real
/// recordings are read as numbers and never cast blindly: ids -1 and -2 used to merge into one
/// track, and a frame of -1e19 wrapped.
pub fn whole_number(v: f64, min: f64) -> Option<i64> {
    (v.fract() == 0.0 && v >= min && v <= MAX_WHOLE).then_some(v as i64)
}

/// Where the sampled path `pos` first reaches `c`: `(k, frac)` with the crossing between samples
/// `k - 1` and `k` at fraction `frac`; `None` if it never does (or starts beyond it).
pub fn first_crossing(pos: &[f64], c: f64) -> Option<(usize, f64)> {
    (1..pos.len())
        .find(|&k| pos[k - 1] < c && pos[k] >= c)
        .map(|k| (k, (c - pos[k - 1]) / (pos[k] - pos[k - 1])))
}

/// A trajectory from per-step observations, the time of each step (`time(k)`, s since the
/// first) and the arrival time at each candidate (same clock; `NaN` when never reached):
/// targets `tau - time(k)`, masked once reached; trailing steps with nothing left to predict are
/// dropped. `None` when nothing is left to learn at all.
pub fn trajectory_from_arrivals(
    mut obs: Vec<[f32; HDV_OBS_DIM]>,
    time: impl Fn(usize) -> f64,
    arrivals: &[f64],
    source: u64,
    vehicle: u64,
) -> Option<Trajectory> {
    let l_count = arrivals.len();
    let mut targets = Vec::with_capacity(obs.len() * l_count);
    let mut last_useful = 0;
    for k in 0..obs.len() {
        let now = time(k);
        for &tau in arrivals {
            if tau.is_finite() && tau > now {
                targets.push((tau - now) as f32);
                last_useful = k + 1;
            } else {
                targets.push(f32::NAN);
            }
        }
    }
    if last_useful == 0 {
        return None;
    }
    obs.truncate(last_useful);
    targets.truncate(last_useful * l_count);
    Some(Trajectory {
        obs,
        targets,
        source,
        vehicle,
    })
}

/// Stream of the behaviour policy's draws (streams 0 and 1 belong to the world).
pub const BEHAVIOUR_STREAM: u64 = 2;

/// The randomised CAV behaviour policy used to collect data: a per-episode mean acceleration
/// drawn in `[-1.5, 1.0]` m/s² plus an Ornstein–Uhlenbeck perturbation (correlation 0.95 per
/// step, innovation 0.3 m/s²), and a target candidate drawn uniformly; from the target on, it
/// merges at the first candidate where no HDV body is within 2 m of its own, and otherwise leaves
/// the ramp (failed merge). The plans it visits range from early to late merges, so yielding
/// and non-yielding reactions both appear in the data.
#[derive(Clone, Debug)]
pub struct BehaviourPolicy {
    rng: EpisodeRng,
    mean_accel: f64,
    perturbation: f64,
    target_candidate: usize,
}

impl BehaviourPolicy {
    /// The policy of the episode with `seed`: mean acceleration and target candidate are drawn
    /// from its own stream [`BEHAVIOUR_STREAM`], so the world's draws are unaffected.
    pub fn new(seed: u64, num_candidates: usize) -> Self {
        let mut rng = EpisodeRng::new(seed, BEHAVIOUR_STREAM);
        let mean_accel = rng.range(-1.5, 1.0);
        let target_candidate = rng.int_inclusive(0, num_candidates - 1);
        Self {
            rng,
            mean_accel,
            perturbation: 0.0,
            target_candidate,
        }
    }

    /// Acceleration command and merge request for the current state (the world's, or another
    /// simulator's through [`confmerge_env::ObservedTraffic`]).
    pub fn act(&mut self, traffic: &Traffic<'_>) -> (f64, bool) {
        self.perturbation = 0.95 * self.perturbation + 0.3 * self.rng.normal();
        let u = self.mean_accel + self.perturbation;
        let cav = traffic.cav;
        if cav.lane != CavLane::Ramp {
            return (u, false);
        }
        let cfg = traffic.cfg;
        let next = traffic.candidates.iter().position(|&c| c > cav.p);
        let merge = match next {
            Some(l) if l >= self.target_candidate => {
                let clear = cfg.vehicle_length + 2.0;
                traffic.hdv_p.iter().all(|&p| (p - traffic.candidates[l]).abs() > clear)
            }
            _ => false,
        };
        (u, merge)
    }
}

/// The HDV trajectories of one data-collection episode, recorded step by step: `o_n(t)` of
/// every HDV in view from the step it came into view until it has passed the last candidate,
/// turned into targets by [`TrajectoryRecorder::finish`]. The simulator's episodes and those
/// recorded in another simulator ([`confmerge_env::ObservedTraffic`]) go through it alike.
#[derive(Clone, Debug, Default)]
pub struct TrajectoryRecorder {
    obs: Vec<Vec<[f32; HDV_OBS_DIM]>>,
}

impl TrajectoryRecorder {
    /// Records the observations of the current step.
    pub fn record(&mut self, traffic: &Traffic<'_>) {
        let last = traffic.candidates.len() - 1;
        self.obs.resize(traffic.num_hdvs(), Vec::new());
        for (i, o) in self.obs.iter_mut().enumerate() {
            // Past every candidate nothing is left to predict (the steps would be cut below):
            // not recording them keeps a long episode's memory to what is learnt from it.
            if traffic.arrival(i, last).is_none() {
                o.push(traffic.hdv_observation(i).map(|x| x as f32));
            }
        }
    }

    /// One trajectory per HDV with something to learn, from the arrivals in `traffic` (the
    /// episode's last state); `source` names the episode.
    pub fn finish(self, traffic: &Traffic<'_>, source: u64) -> Vec<Trajectory> {
        let (dt, l_count) = (traffic.cfg.dt, traffic.candidates.len());
        self.obs
            .into_iter()
            .enumerate()
            .filter_map(|(i, o)| {
                // Candidates passed before the start (-inf) have no observed arrival.
                let arrivals: Vec<f64> = (0..l_count)
                    .map(|l| traffic.arrival(i, l).filter(|t| t.is_finite()).unwrap_or(f64::NAN))
                    .collect();
                let entry = traffic.hdv_entry[i] as f64;
                trajectory_from_arrivals(o, |k| (entry + k as f64) * dt, &arrivals, source, i as u64)
            })
            .collect()
    }
}

/// Runs one data-collection episode under the behaviour policy until every HDV in view has
/// passed the last candidate (or the time limit) and returns one trajectory per HDV, each from
/// the step it came into view (inflow vehicles later than the platoon).
pub fn collect_episode(cfg: &ScenarioConfig, seed: u64) -> Result<Vec<Trajectory>, PredictError> {
    let mut world = World::new(cfg.clone()).map_err(confmerge_env::EnvError::from)?;
    world.reset(seed);
    let mut policy = BehaviourPolicy::new(seed, cfg.num_candidates);
    let mut recorder = TrajectoryRecorder::default();
    let max_steps = cfg.max_steps();
    while world.step_index() < max_steps && !world.all_hdvs_cleared() {
        let traffic = world.traffic();
        recorder.record(&traffic);
        let (u, merge) = policy.act(&traffic);
        world.step(u, merge);
    }
    Ok(recorder.finish(&world.traffic(), seed))
}

/// Every HDV trajectory of the data-collection episodes `seeds` (in parallel, in seed order):
/// the data set `confmerge collect` writes.
pub fn collect_dataset(cfg: &ScenarioConfig, seeds: std::ops::Range<u64>) -> Result<Dataset, PredictError> {
    cfg.validate().map_err(confmerge_env::EnvError::from)?;
    let seeds: Vec<u64> = seeds.collect();
    let episodes: Result<Vec<_>, _> = seeds.par_iter().map(|&s| collect_episode(cfg, s)).collect();
    Ok(Dataset {
        candidates: (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect(),
        dt: cfg.dt,
        trajectories: episodes?.into_iter().flatten().collect(),
    })
}

/// Sizes of the three splits (in HDV trajectories) and the seed of the split.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitSizes {
    /// Training trajectories: every HDV of as many episodes as it takes.
    pub train: usize,
    /// Calibration episodes, one HDV each (an episode without a usable HDV gives none).
    pub calibration: usize,
    /// Test episodes, one HDV each, as for calibration.
    pub test: usize,
    /// Base episode seed: split episodes are seeded `seed + offset + e`, with a distinct offset
    /// per split.
    pub seed: u64,
}

impl Default for SplitSizes {
    fn default() -> Self {
        Self {
            train: 3000,
            calibration: 500,
            test: 100,
            seed: 0,
        }
    }
}

/// Train, calibration and test data from disjoint episodes.
#[derive(Clone, Debug)]
pub struct SimulatedSplits {
    /// Trajectories to fit the predictor on.
    pub train: Dataset,
    /// Held-out trajectories for the conformal scores.
    pub calibration: Dataset,
    /// Held-out trajectories to measure coverage and error on.
    pub test: Dataset,
}

/// Episode-seed offsets of the three splits, far apart so that they never share an episode.
const CALIBRATION_SEED_OFFSET: u64 = 1 << 40;
const TEST_SEED_OFFSET: u64 = 2 << 40;

/// Collects the three splits in parallel (one seed per episode).
///
/// Train takes every HDV of its episodes. Calibration and test take **one HDV per episode**,
/// chosen uniformly by the episode's seed: episodes are i.i.d., so these trajectories are
/// i.i.d. too and the split-conformal guarantee holds exactly (HDVs of one platoon are not
/// independent of each other).
pub fn collect_splits(cfg: &ScenarioConfig, sizes: &SplitSizes) -> Result<SimulatedSplits, PredictError> {
    cfg.validate().map_err(confmerge_env::EnvError::from)?;
    let dataset = |trajectories| Dataset {
        candidates: (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect(),
        dt: cfg.dt,
        trajectories,
    };
    // Train: episodes in parallel batches until enough trajectories.
    let mut train = Vec::with_capacity(sizes.train);
    let mut next_episode = 0u64;
    while train.len() < sizes.train {
        let need = sizes.train - train.len();
        // A first batch of 16 episodes, then enough for what is missing at the rate seen so
        // far, not many more: a batch's trajectories are held at once (inflow episodes hold
        // dozens each). Which trajectories are kept does not depend on the batches.
        let batch = if next_episode == 0 {
            16
        } else {
            let per_episode = (train.len() as f64 / next_episode as f64).max(0.5);
            ((need as f64 / per_episode).ceil() as u64).max(16)
        };
        let seeds: Vec<u64> = (next_episode..next_episode + batch)
            .map(|e| sizes.seed.wrapping_add(e))
            .collect();
        next_episode += batch;
        let episodes: Result<Vec<_>, _> = seeds.par_iter().map(|&s| collect_episode(cfg, s)).collect();
        for ep in episodes? {
            for t in ep {
                if train.len() < sizes.train {
                    train.push(t);
                }
            }
        }
    }
    let one_per_episode = |offset: u64, count: usize| -> Result<Vec<Trajectory>, PredictError> {
        let picks: Result<Vec<Option<Trajectory>>, PredictError> = (0..count as u64)
            .into_par_iter()
            .map(|e| {
                let seed = sizes.seed.wrapping_add(offset).wrapping_add(e);
                let mut ep = collect_episode(cfg, seed)?;
                let mut rng = EpisodeRng::new(seed, BEHAVIOUR_STREAM + 1);
                let k = rng.int_inclusive(0, ep.len().saturating_sub(1));
                Ok::<_, PredictError>(if ep.is_empty() { None } else { Some(ep.swap_remove(k)) })
            })
            .collect();
        Ok(picks?.into_iter().flatten().collect())
    };
    Ok(SimulatedSplits {
        train: dataset(train),
        calibration: dataset(one_per_episode(CALIBRATION_SEED_OFFSET, sizes.calibration)?),
        test: dataset(one_per_episode(TEST_SEED_OFFSET, sizes.test)?),
    })
}

/// Which split's episodes [`collect_platoons`] replays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlatoonSplit {
    /// The calibration episodes (`0..sizes.calibration`).
    Calibration,
    /// The test episodes (`0..sizes.test`).
    Test,
}

/// Every HDV of the calibration or test episodes `episodes` of [`collect_splits`] with
/// `sizes`: the platoons the chosen HDV of each episode comes from (the same seeds, so the same
/// episodes), in episode order and front to back within one, for the bound that is joint over
/// an episode's drivers and for studies that need a whole platoon. Collected by range, so that
/// a caller can hold a few at a time.
pub fn collect_platoons(
    cfg: &ScenarioConfig,
    sizes: &SplitSizes,
    split: PlatoonSplit,
    episodes: std::ops::Range<usize>,
) -> Result<Dataset, PredictError> {
    cfg.validate().map_err(confmerge_env::EnvError::from)?;
    let offset = match split {
        PlatoonSplit::Calibration => CALIBRATION_SEED_OFFSET,
        PlatoonSplit::Test => TEST_SEED_OFFSET,
    };
    let per_episode: Result<Vec<Vec<Trajectory>>, PredictError> = (episodes.start as u64..episodes.end as u64)
        .into_par_iter()
        .map(|e| collect_episode(cfg, sizes.seed.wrapping_add(offset).wrapping_add(e)))
        .collect();
    Ok(Dataset {
        candidates: (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect(),
        dt: cfg.dt,
        trajectories: per_episode?.into_iter().flatten().collect(),
    })
}

/// The network's input encoding of `o_n(t)`: the neighbours' positions relative to the HDV's
/// own (leader gap, follower gap, CAV offset), own position and all speeds as they are; then
/// each feature standardised with the mean and standard deviation fitted on training data.
#[inline]
pub fn relative_features(o: &[f32; HDV_OBS_DIM]) -> [f32; HDV_OBS_DIM] {
    let p = o[2];
    [o[0] - p, o[1], p, o[3], p - o[4], o[5], o[6] - p, o[7]]
}

/// Per-feature mean and standard deviation of the encoded observations
/// ([`relative_features`]), fitted on training data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// Mean of each encoded feature: m for positions and gaps, m/s for speeds.
    pub input_mean: [f32; HDV_OBS_DIM],
    /// Standard deviation of each encoded feature, same units; 1 for a constant feature.
    pub input_std: [f32; HDV_OBS_DIM],
    /// Targets are divided by this (s) for training; the root mean square of the targets.
    pub target_scale: f32,
}

impl Normalisation {
    /// Fits on every observation and unmasked target of `data`; an error if it has none.
    pub fn fit(data: &Dataset) -> Result<Self, PredictError> {
        Self::fit_on(data.trajectories.iter())
    }

    /// Fits on the observations and unmasked targets of `trajectories` (a subset of a data set
    /// without copying it).
    pub fn fit_on<'a>(trajectories: impl Iterator<Item = &'a Trajectory>) -> Result<Self, PredictError> {
        let mut sum = [0.0f64; HDV_OBS_DIM];
        let mut sq = [0.0f64; HDV_OBS_DIM];
        let mut count = 0usize;
        let (mut tsq, mut tcount) = (0.0f64, 0usize);
        for t in trajectories {
            for o in &t.obs {
                let o = relative_features(o);
                for k in 0..HDV_OBS_DIM {
                    sum[k] += o[k] as f64;
                    sq[k] += (o[k] as f64).powi(2);
                }
                count += 1;
            }
            for &y in t.targets.iter().filter(|y| !y.is_nan()) {
                tsq += (y as f64).powi(2);
                tcount += 1;
            }
        }
        if count == 0 || tcount == 0 {
            return Err(PredictError::EmptyDataset(
                "no observations or no targets to fit on".into(),
            ));
        }
        let mut input_mean = [0.0f32; HDV_OBS_DIM];
        let mut input_std = [1.0f32; HDV_OBS_DIM];
        for k in 0..HDV_OBS_DIM {
            let m = sum[k] / count as f64;
            let var = (sq[k] / count as f64 - m * m).max(0.0);
            input_mean[k] = m as f32;
            input_std[k] = if var > 1e-12 { var.sqrt() as f32 } else { 1.0 };
        }
        Ok(Self {
            input_mean,
            input_std,
            target_scale: ((tsq / tcount as f64).sqrt() as f32).max(1e-3),
        })
    }

    /// The standardised network input for observation `o`.
    #[inline]
    pub fn encode(&self, o: &[f32; HDV_OBS_DIM]) -> [f32; HDV_OBS_DIM] {
        let mut x = relative_features(o);
        for k in 0..HDV_OBS_DIM {
            x[k] = (x[k] - self.input_mean[k]) / self.input_std[k];
        }
        x
    }
}
