//! The predictor interface, the LSTM predictor and the constant-velocity baseline.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

use confmerge_env::{HDV_OBS_DIM, MAX_CANDIDATES, MAX_HDVS};

use crate::dataset::{Dataset, Normalisation, Trajectory};
use crate::error::PredictError;
use crate::network::{forward_chunk, BlockStream, Chunk, Layout, Workspace, INPUT};

/// Predicts, for every HDV and candidate, the time until the HDV reaches the candidate (s).
pub trait Predictor: Send + Sync {
    /// Short identifier in reports and result tables, e.g. `lstm`.
    fn name(&self) -> &str;
    /// Number of candidates `L` it predicts for, per HDV and step.
    fn num_candidates(&self) -> usize;
    /// Time-to-arrival predictions for every step of a recorded trajectory, `steps x L`.
    fn predict(&self, trajectory: &Trajectory) -> Vec<f32>;
    /// A fresh streaming state for one episode (owns what it needs, so a policy can keep it).
    fn stream(&self) -> Box<dyn PredictorStream>;

    /// Predictions for many trajectories, in parallel (a batched model overrides this).
    fn predict_many(&self, items: &[&Trajectory]) -> Vec<Vec<f32>> {
        items.par_iter().map(|t| self.predict(t)).collect()
    }

    /// Batch API: predictions for every trajectory of a data set, checked against it.
    fn predict_dataset(&self, data: &Dataset) -> Result<Vec<Vec<f32>>, PredictError> {
        if data.num_candidates() != self.num_candidates() {
            return Err(PredictError::CandidateMismatch {
                model: self.num_candidates(),
                data: data.num_candidates(),
            });
        }
        data.validate()?;
        let items: Vec<&Trajectory> = data.trajectories.iter().collect();
        Ok(self.predict_many(&items))
    }
}

/// Closed-loop inference: one hidden state per HDV, advanced one step at a time.
pub trait PredictorStream: Send {
    /// Starts an episode with `num_hdvs` HDVs (at most [`MAX_HDVS`]).
    fn reset(&mut self, num_hdvs: usize);
    /// Advances every HDV by one observation (`obs[n] = o_n(t)`) and writes the predicted time
    /// to arrival of HDV `n` at candidate `l` into `out[n * L + l]`. `obs` may hold more HDVs
    /// than the last step (inflow vehicles that have just come into view, appended at the
    /// end): they start from the state of a fresh trajectory. Allocation-free.
    fn step(&mut self, obs: &[[f64; HDV_OBS_DIM]], out: &mut [f64]);
    /// HDVs `0..count` have passed every candidate: their predictions are not needed any more,
    /// and a stream may stop advancing them (their outputs are then stale).
    fn retire(&mut self, _count: usize) {}
}

/// The paper's LSTM encoder–decoder with its input normalisation.
#[derive(Clone, Debug, PartialEq)]
pub struct LstmPredictor {
    /// Where each tensor sits in `params`; fixes `L`.
    pub layout: Layout,
    /// Flat parameter vector, [`Layout::total`] values in PyTorch order.
    pub params: Vec<f32>,
    /// Input standardisation and target scale, fitted on the training data.
    pub norm: Normalisation,
    /// The simulated scenario it was trained on (`None` for real data or unknown).
    pub scenario: Option<confmerge_env::ScenarioStamp>,
}

/// Lanes per chunk of the batch-contiguous layout for inference.
pub const CHUNK_LANES: usize = 32;

/// Lanes per chunk when training with `batch_size` trajectories per batch: half a batch (so
/// that two cores share the work), a multiple of 8, at most 128. It depends on the batch size
/// only, never on the thread count, so training is reproducible on any number of threads.
pub fn training_chunk_lanes(batch_size: usize) -> usize {
    batch_size.div_ceil(2).next_multiple_of(8).clamp(8, 128)
}

/// A trajectory encoded for the network once: normalised inputs `[t]` and targets divided by
/// the target scale `[t][L]`, `NaN` where undefined (the mask is made from them when a chunk is
/// built, so the training set is held once, not with a mask beside it).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EncodedTrajectory {
    x: Vec<[f32; INPUT]>,
    target: Vec<f32>,
}

impl EncodedTrajectory {
    /// Encodes `traj` with `norm` for `l_count` candidates.
    pub fn new(norm: &Normalisation, l_count: usize, traj: &Trajectory) -> Self {
        let x = traj.obs.iter().map(|o| norm.encode(o)).collect();
        let target = traj.targets.iter().map(|&y| y / norm.target_scale).collect();
        debug_assert_eq!(traj.targets.len(), traj.steps() * l_count);
        Self { x, target }
    }

    /// Encodes every trajectory (in parallel).
    pub fn encode_all(norm: &Normalisation, l_count: usize, items: &[&Trajectory]) -> Vec<Self> {
        items.par_iter().map(|t| Self::new(norm, l_count, t)).collect()
    }

    /// Number of steps of the trajectory.
    pub fn steps(&self) -> usize {
        self.x.len()
    }

    /// Number of targets that count.
    pub fn num_targets(&self) -> f64 {
        self.target.iter().filter(|y| !y.is_nan()).count() as f64
    }
}

/// Lays out encoded trajectories `items` as a chunk, one lane each.
pub fn build_chunk(l_count: usize, items: &[&EncodedTrajectory], chunk: &mut Chunk<f32>) {
    let steps = items.iter().map(|t| t.steps()).max().unwrap_or(0);
    chunk.reset(items.len(), steps, l_count);
    for (lane, e) in items.iter().enumerate() {
        for t in 0..e.steps() {
            let rows = t * l_count..(t + 1) * l_count;
            let (mut target, mut mask) = ([0.0f32; MAX_CANDIDATES], [0.0f32; MAX_CANDIDATES]);
            for (l, &y) in e.target[rows].iter().enumerate() {
                if !y.is_nan() {
                    (target[l], mask[l]) = (y, 1.0);
                }
            }
            chunk.set_step(lane, t, &e.x[t], &target[..l_count], &mask[..l_count]);
        }
    }
}

impl LstmPredictor {
    /// Number of trainable parameters ([`Layout::total`]).
    pub fn num_params(&self) -> usize {
        self.layout.total
    }

    /// Predictions for many trajectories at once (chunks in parallel), each `steps x L`.
    fn predict_chunks(&self, items: &[&Trajectory]) -> Vec<Vec<f32>> {
        let l_count = self.layout.num_candidates;
        let per_chunk: Vec<Vec<Vec<f32>>> = items
            .par_chunks(CHUNK_LANES)
            .map(|group| {
                let encoded: Vec<EncodedTrajectory> = group
                    .iter()
                    .map(|t| EncodedTrajectory::new(&self.norm, l_count, t))
                    .collect();
                let mut chunk = Chunk::default();
                build_chunk(l_count, &encoded.iter().collect::<Vec<_>>(), &mut chunk);
                let mut ws = Workspace::default();
                forward_chunk(&self.params, &self.layout, &chunk, &mut ws);
                group
                    .iter()
                    .enumerate()
                    .map(|(lane, traj)| {
                        let mut out = Vec::with_capacity(traj.steps() * l_count);
                        for t in 0..traj.steps() {
                            for l in 0..l_count {
                                out.push(ws.output(lane, t, l).max(0.0) * self.norm.target_scale);
                            }
                        }
                        out
                    })
                    .collect()
            })
            .collect();
        per_chunk.into_iter().flatten().collect()
    }
}

impl Predictor for LstmPredictor {
    fn name(&self) -> &str {
        "lstm"
    }

    fn num_candidates(&self) -> usize {
        self.layout.num_candidates
    }

    fn predict(&self, trajectory: &Trajectory) -> Vec<f32> {
        self.predict_chunks(&[trajectory]).pop().unwrap_or_default()
    }

    fn predict_many(&self, items: &[&Trajectory]) -> Vec<Vec<f32>> {
        self.predict_chunks(items)
    }

    fn stream(&self) -> Box<dyn PredictorStream> {
        Box::new(LstmStream::new(std::sync::Arc::new(self.clone())))
    }
}

/// Streaming LSTM state for up to [`MAX_HDVS`] HDVs; buffers are sized at `reset`.
#[derive(Debug)]
pub struct LstmStream {
    model: std::sync::Arc<LstmPredictor>,
    net: BlockStream<f32>,
}

impl LstmStream {
    /// A stream over a shared `model`, holding no HDVs until `reset`.
    pub fn new(model: std::sync::Arc<LstmPredictor>) -> Self {
        let mut net = BlockStream::new(&model.params, &model.layout);
        net.reserve(MAX_HDVS);
        Self { model, net }
    }
}

impl PredictorStream for LstmStream {
    fn reset(&mut self, num_hdvs: usize) {
        assert!(num_hdvs <= MAX_HDVS, "at most {MAX_HDVS} HDVs");
        self.net.reset(num_hdvs);
    }

    fn step(&mut self, obs: &[[f64; HDV_OBS_DIM]], out: &mut [f64]) {
        assert!(obs.len() <= MAX_HDVS, "at most {MAX_HDVS} HDVs");
        self.net.grow(obs.len());
        debug_assert_eq!(obs.len(), self.net.lanes());
        let norm = &self.model.norm;
        for (lane, o) in obs.iter().enumerate() {
            self.net.set_input(lane, &norm.encode(&o.map(|v| v as f32)));
        }
        self.net.step();
        let l_count = self.model.layout.num_candidates;
        for lane in 0..obs.len() {
            for l in 0..l_count {
                let y = self.net.output(lane, l).max(0.0);
                out[lane * l_count + l] = (y * norm.target_scale) as f64;
            }
        }
    }

    fn retire(&mut self, count: usize) {
        self.net.retire(count);
    }
}

/// The kinematic baseline: every HDV keeps its current speed, so its time to candidate `l` is
/// `(p_l - p) / max(v, 0.1 m/s)` (0 once passed).
#[derive(Clone, Debug, PartialEq)]
pub struct ConstantVelocityPredictor {
    /// Positions of the candidates, m, on the same axis as the HDV's own position in `o_n(t)`.
    pub candidates: Vec<f64>,
}

/// Speed floor of the constant-velocity predictor, m/s.
pub const CV_MIN_SPEED: f64 = 0.1;

impl ConstantVelocityPredictor {
    /// The baseline for candidates at `candidates`, m.
    pub fn new(candidates: Vec<f64>) -> Self {
        Self { candidates }
    }

    #[inline]
    fn time_to(&self, l: usize, p: f64, v: f64) -> f64 {
        constant_velocity_time_to(self.candidates[l] - p, v)
    }
}

/// Time to cover `dist` m at speed `v` m/s held (floored at [`CV_MIN_SPEED`]), s; 0 for a
/// point already passed. The constant-velocity predictor's arrival, and the one the planner's
/// kinematic hull holds in its windows.
#[inline]
pub fn constant_velocity_time_to(dist: f64, v: f64) -> f64 {
    (dist / v.max(CV_MIN_SPEED)).max(0.0)
}

impl Predictor for ConstantVelocityPredictor {
    fn name(&self) -> &str {
        "constant-velocity"
    }

    fn num_candidates(&self) -> usize {
        self.candidates.len()
    }

    fn predict(&self, trajectory: &Trajectory) -> Vec<f32> {
        let mut out = Vec::with_capacity(trajectory.steps() * self.candidates.len());
        for o in &trajectory.obs {
            for l in 0..self.candidates.len() {
                out.push(self.time_to(l, o[2] as f64, o[3] as f64) as f32);
            }
        }
        out
    }

    fn stream(&self) -> Box<dyn PredictorStream> {
        Box::new(CvStream(self.clone()))
    }
}

struct CvStream(ConstantVelocityPredictor);

impl PredictorStream for CvStream {
    fn reset(&mut self, _num_hdvs: usize) {}

    fn step(&mut self, obs: &[[f64; HDV_OBS_DIM]], out: &mut [f64]) {
        let l_count = self.0.candidates.len();
        for (n, o) in obs.iter().enumerate() {
            for l in 0..l_count {
                out[n * l_count + l] = self.0.time_to(l, o[2], o[3]);
            }
        }
    }
}

/// Masked mean squared error of predictions against a data set's targets, s².
pub fn masked_mse(data: &Dataset, predictions: &[Vec<f32>]) -> f64 {
    let (mut sse, mut count) = (0.0f64, 0usize);
    for (traj, pred) in data.trajectories.iter().zip(predictions) {
        for (&y, &p) in traj.targets.iter().zip(pred) {
            if !y.is_nan() {
                sse += ((p - y) as f64).powi(2);
                count += 1;
            }
        }
    }
    if count == 0 {
        f64::NAN
    } else {
        sse / count as f64
    }
}

// ----------------------------------------------------------------------------------------------
// Model file format.

/// Identifies the model file format.
pub const MODEL_FORMAT: &str = "confmerge-lstm";
/// Version of the model file format; bumped on any incompatible change (2: the checksum covers
/// the whole content, not the parameters alone).
pub const MODEL_FORMAT_VERSION: u32 = 2;

/// The model file: UTF-8 JSON with these fields. `checksum` is the FNV-1a 64-bit hash (hex) of
/// everything else in it (the parameters' little-endian bytes, the normalisation's, the layout
/// and the scenario), so that a corrupted number is caught even when the JSON still parses: one
/// changed digit of `target_scale` used to pass and give 45% violations.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelFile {
    format: String,
    version: u32,
    num_candidates: usize,
    architecture: String,
    normalisation: Normalisation,
    num_params: usize,
    params: Vec<f32>,
    checksum: String,
    /// The scenario the model was trained on (absent in real-data models and older files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    scenario: Option<confmerge_env::ScenarioStamp>,
}

const ARCHITECTURE: &str = "Linear(8,10)+ReLU,Linear(10,6)+ReLU,LSTMCell(6,6),L x [Linear(6,8)+ReLU,Linear(8,1)+ReLU]";

/// The checksum of a model file's content (every field but the checksum itself).
fn content_checksum(
    num_candidates: usize,
    norm: &Normalisation,
    params: &[f32],
    scenario: Option<&confmerge_env::ScenarioStamp>,
) -> String {
    let floats = norm
        .input_mean
        .iter()
        .chain(&norm.input_std)
        .chain(std::iter::once(&norm.target_scale))
        .chain(params);
    let scenario = scenario.map_or(String::new(), |s| format!("{}:{}", s.name, s.fingerprint));
    let bytes = (num_candidates as u64)
        .to_le_bytes()
        .into_iter()
        .chain(floats.flat_map(|p| p.to_le_bytes()))
        .chain(scenario.into_bytes());
    confmerge_env::fnv1a_hex(bytes)
}

impl LstmPredictor {
    /// Serialises the model (see the format's fields).
    pub fn to_json(&self) -> String {
        let file = ModelFile {
            format: MODEL_FORMAT.into(),
            version: MODEL_FORMAT_VERSION,
            num_candidates: self.layout.num_candidates,
            architecture: ARCHITECTURE.into(),
            normalisation: self.norm.clone(),
            num_params: self.params.len(),
            checksum: content_checksum(
                self.layout.num_candidates,
                &self.norm,
                &self.params,
                self.scenario.as_ref(),
            ),
            params: self.params.clone(),
            scenario: self.scenario.clone(),
        };
        serde_json::to_string(&file).expect("model serialises")
    }

    /// Parses and checks a model; `origin` names the source in errors.
    pub fn from_json(text: &str, origin: &str) -> Result<Self, PredictError> {
        let bad = |reason: String| PredictError::ModelFormat {
            path: origin.to_string(),
            reason,
        };
        let file: ModelFile = serde_json::from_str(text)
            .map_err(|e| bad(format!("not a valid model file (truncated or corrupted?): {e}")))?;
        if file.format != MODEL_FORMAT {
            return Err(bad(format!("format is `{}`, expected `{MODEL_FORMAT}`", file.format)));
        }
        if file.version != MODEL_FORMAT_VERSION {
            return Err(bad(format!(
                "format version {} is not supported (expected {MODEL_FORMAT_VERSION})",
                file.version
            )));
        }
        if file.num_candidates == 0 || file.num_candidates > confmerge_env::MAX_CANDIDATES {
            return Err(bad(format!("invalid number of candidates {}", file.num_candidates)));
        }
        let layout = Layout::new(file.num_candidates);
        if file.params.len() != layout.total || file.num_params != layout.total {
            return Err(bad(format!(
                "expected {} parameters for L = {}, found {}",
                layout.total,
                file.num_candidates,
                file.params.len()
            )));
        }
        if content_checksum(
            file.num_candidates,
            &file.normalisation,
            &file.params,
            file.scenario.as_ref(),
        ) != file.checksum
        {
            return Err(bad("checksum mismatch: the file is corrupted".into()));
        }
        let n = &file.normalisation;
        let finite = file
            .params
            .iter()
            .chain(&n.input_mean)
            .chain(&n.input_std)
            .all(|v| v.is_finite());
        // Out-of-range numbers parse as infinities (`1e39` for an f32): finite, or an error.
        if !finite || n.input_std.iter().any(|&s| s <= 0.0) || !n.target_scale.is_finite() || n.target_scale <= 0.0 {
            return Err(bad("non-finite parameters or invalid normalisation".into()));
        }
        Ok(Self {
            layout,
            params: file.params,
            norm: file.normalisation,
            scenario: file.scenario,
        })
    }

    /// The model's identity: FNV-1a of its file's text (parameters, normalisation, scenario).
    pub fn fingerprint(&self) -> String {
        confmerge_env::fnv1a_hex(self.to_json().into_bytes())
    }

    /// Writes the model atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), PredictError> {
        confmerge_env::write_atomic(path, self.to_json().as_bytes()).map_err(|source| PredictError::Io {
            path: path.display().to_string(),
            source,
        })
    }

    /// Reads and checks a model file written by [`LstmPredictor::save`].
    pub fn load(path: &Path) -> Result<Self, PredictError> {
        let text = std::fs::read_to_string(path).map_err(|source| PredictError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json(&text, &path.display().to_string())
    }
}
