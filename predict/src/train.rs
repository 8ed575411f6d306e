//! Training: masked MSE over every step and candidate, full backpropagation through time over
//! mini-batches of trajectories, Adam, a validation split and early stopping.
//!
//! Deterministic for a given seed on any number of threads: each batch is cut into fixed
//! chunks of [`training_chunk_lanes`] trajectories whose gradients are computed in parallel and summed in
//! chunk order.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

use confmerge_env::EpisodeRng;

use crate::dataset::{Dataset, Normalisation, Trajectory};
use crate::error::PredictError;
use crate::network::{forward_backward_chunk, forward_chunk, init_params, Chunk, Layout, Workspace};
use crate::predictor::{build_chunk, training_chunk_lanes, EncodedTrajectory, LstmPredictor};

/// Training settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Upper bound on the number of passes over the training trajectories.
    pub max_epochs: usize,
    /// Trajectories per mini-batch, one Adam step each; also fixes the chunk size
    /// ([`training_chunk_lanes`]).
    pub batch_size: usize,
    /// Adam step size.
    pub learning_rate: f64,
    /// Stop after this many epochs without a better validation loss.
    pub patience: usize,
    /// Fraction of the training trajectories held out for validation.
    pub validation_fraction: f64,
    /// Global gradient-norm clip (0 disables).
    pub grad_clip: f64,
    /// Seed of the validation split, the initial weights and the batch order.
    pub seed: u64,
    /// Show a progress bar on stderr.
    pub progress: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            max_epochs: 60,
            batch_size: 64,
            learning_rate: 5e-3,
            patience: 8,
            validation_fraction: 0.1,
            grad_clip: 5.0,
            seed: 0,
            progress: true,
        }
    }
}

impl TrainConfig {
    /// Checks every setting against its rule; the error names the first that breaks one.
    pub fn validate(&self) -> Result<(), PredictError> {
        let bad = |field, rule: &str| {
            Err(PredictError::InvalidTrainConfig {
                field,
                rule: rule.to_string(),
            })
        };
        if self.max_epochs == 0 {
            return bad("max_epochs", "must be >= 1");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be >= 1");
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return bad("learning_rate", "must be a finite number > 0");
        }
        if !(0.0..1.0).contains(&self.validation_fraction) {
            return bad("validation_fraction", "must be in [0, 1)");
        }
        if !(self.grad_clip >= 0.0 && self.grad_clip.is_finite()) {
            return bad("grad_clip", "must be a finite number >= 0");
        }
        Ok(())
    }
}

/// What training did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Per epoch: (training MSE, validation MSE), in normalised units.
    pub epochs: Vec<(f64, f64)>,
    /// Epoch (from 0) with the lowest validation MSE; the returned model has its parameters.
    pub best_epoch: usize,
    /// That epoch's validation MSE, normalised units (the training MSE without a validation
    /// split).
    pub best_validation_mse: f64,
    /// Median wall time of one epoch, s (not deterministic; for reports only).
    pub median_epoch_seconds: f64,
}

/// Adam with the usual defaults (beta1 0.9, beta2 0.999, eps 1e-8).
#[derive(Clone, Debug)]
pub struct Adam {
    lr: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    /// An optimiser for `n` parameters with step size `lr`, moments at zero.
    pub fn new(n: usize, lr: f64) -> Self {
        Self {
            lr,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    /// One bias-corrected Adam update of `params` against the gradient `grad`.
    pub fn step(&mut self, params: &mut [f32], grad: &[f32]) {
        let (b1, b2, eps): (f64, f64, f64) = (0.9, 0.999, 1e-8);
        self.t += 1;
        let c1 = 1.0 - b1.powi(self.t);
        let c2 = 1.0 - b2.powi(self.t);
        for i in 0..params.len() {
            let g = grad[i] as f64;
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
            let update = self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
            params[i] -= update as f32;
        }
    }
}

/// Trajectories sorted by length (less padding in a chunk), longest first.
fn by_length<'a>(items: &[&'a EncodedTrajectory]) -> Vec<&'a EncodedTrajectory> {
    let mut sorted = items.to_vec();
    sorted.sort_by_key(|t| std::cmp::Reverse(t.steps()));
    sorted
}

/// Chunks of `lanes` trajectories each, sorted by length.
fn make_chunks(l_count: usize, items: &[&EncodedTrajectory], lanes: usize) -> Vec<Chunk<f32>> {
    by_length(items)
        .chunks(lanes)
        .map(|group| {
            let mut c = Chunk::default();
            build_chunk(l_count, group, &mut c);
            c
        })
        .collect()
}

/// Masked mean squared error (normalised units) of `params` on `chunks`.
pub fn evaluate(params: &[f32], layout: &Layout, chunks: &[Chunk<f32>]) -> f64 {
    let count: f64 = chunks.iter().map(Chunk::num_targets).sum();
    let sse: f64 = chunks
        .par_iter()
        .map_init(Workspace::default, |ws, c| forward_chunk(params, layout, c, ws) as f64)
        .collect::<Vec<_>>()
        .into_iter()
        .sum();
    if count > 0.0 {
        sse / count
    } else {
        f64::NAN
    }
}

/// Gradient of the masked MSE of a batch, written into `grad`; returns the MSE. The batch is
/// sorted by length and cut into chunks of `lanes` trajectories; each chunk is laid out and
/// differentiated in parallel, and the chunk gradients are summed in chunk order.
pub fn batch_gradient(
    params: &[f32],
    layout: &Layout,
    batch: &[&EncodedTrajectory],
    lanes: usize,
    grad: &mut [f32],
) -> f64 {
    batch_gradient_in(params, layout, batch, lanes, grad, &mut BatchScratch::default())
}

/// What [`batch_gradient`] needs per chunk of a batch: the network's workspace, the chunk's
/// trajectories laid out in blocks, and its gradient. Kept from one batch to the next, so that
/// training does not allocate, fault in and zero these buffers for every batch. Blocks this
/// large come from fresh pages of the OS each time until the allocator learns to keep them (in
/// a fresh process, that is): `paper`'s training alone took 0.122-0.127 s an epoch (median)
/// when they were allocated per batch, 0.081-0.082 s since (2-core AMD EPYC); `cargo bench
/// --bench speed -- train_epoch` 82 -> 52-54 ms at batch 256, 53 -> 49-52 ms at 64. Same bits.
#[derive(Debug, Default)]
pub struct BatchScratch {
    slots: Vec<ChunkSlot>,
}

#[derive(Debug, Default)]
struct ChunkSlot {
    ws: Workspace<f32>,
    chunk: Chunk<f32>,
    grad: Vec<f32>,
    sse: f64,
}

/// [`batch_gradient`] with the buffers of `scratch` (the same bits: chunk `c` of every batch
/// uses slot `c`, and each pass overwrites what it reads).
pub fn batch_gradient_in(
    params: &[f32],
    layout: &Layout,
    batch: &[&EncodedTrajectory],
    lanes: usize,
    grad: &mut [f32],
    scratch: &mut BatchScratch,
) -> f64 {
    let l_count = layout.num_candidates;
    let sorted = by_length(batch);
    let count: f64 = sorted.iter().map(|t| t.num_targets()).sum();
    grad.fill(0.0);
    if count == 0.0 {
        return 0.0;
    }
    let scale = (1.0 / count) as f32;
    let chunks = sorted.len().div_ceil(lanes);
    if scratch.slots.len() < chunks {
        scratch.slots.resize_with(chunks, ChunkSlot::default);
    }
    let slots = &mut scratch.slots[..chunks];
    sorted
        .par_chunks(lanes)
        .zip(slots.par_iter_mut())
        .for_each(|(group, slot)| {
            build_chunk(l_count, group, &mut slot.chunk);
            slot.grad.clear();
            slot.grad.resize(layout.total, 0.0);
            slot.sse = forward_backward_chunk(params, layout, &slot.chunk, &mut slot.ws, &mut slot.grad, scale) as f64;
        });
    let mut sse = 0.0;
    for slot in slots.iter() {
        for (a, b) in grad.iter_mut().zip(&slot.grad) {
            *a += b;
        }
        sse += slot.sse;
    }
    sse / count
}

/// Trains the paper's network on `data` (normalisation fitted on it).
pub fn train(data: &Dataset, cfg: &TrainConfig) -> Result<(LstmPredictor, TrainReport), PredictError> {
    cfg.validate()?;
    data.validate()?;
    let l_count = data.num_candidates();
    let layout = Layout::new(l_count);
    let mut rng = EpisodeRng::new(cfg.seed, 0);
    // Validation split by trajectory.
    let mut order: Vec<usize> = (0..data.len()).collect();
    shuffle(&mut order, &mut rng);
    let n_val = ((data.len() as f64) * cfg.validation_fraction).round() as usize;
    let n_val = n_val.min(data.len().saturating_sub(1));
    let (val_idx, train_idx) = order.split_at(n_val);
    let train_set: Vec<&Trajectory> = train_idx.iter().map(|&i| &data.trajectories[i]).collect();
    let val_set: Vec<&Trajectory> = val_idx.iter().map(|&i| &data.trajectories[i]).collect();
    let norm = Normalisation::fit_on(train_set.iter().copied())?;
    let train_set = EncodedTrajectory::encode_all(&norm, l_count, &train_set);
    let val_set = EncodedTrajectory::encode_all(&norm, l_count, &val_set);
    let lanes = training_chunk_lanes(cfg.batch_size);
    let val_chunks = make_chunks(l_count, &val_set.iter().collect::<Vec<_>>(), lanes);
    drop(val_set); // laid out in the chunks

    let mut params = init_params(&layout, || rng.uniform());
    let mut adam = Adam::new(layout.total, cfg.learning_rate);
    let mut grad = vec![0.0f32; layout.total];
    let mut best = (f64::INFINITY, 0usize, params.clone());
    let mut epochs = Vec::new();
    let mut epoch_seconds = Vec::new();
    let bar = EpochBar::new(cfg.progress, cfg.max_epochs);
    let mut batch_order: Vec<usize> = (0..train_set.len()).collect();
    for epoch in 0..cfg.max_epochs {
        let start = Instant::now();
        shuffle(&mut batch_order, &mut rng);
        let ordered: Vec<&EncodedTrajectory> = batch_order.iter().map(|&i| &train_set[i]).collect();
        let step = EpochStep {
            layout: &layout,
            batch_size: cfg.batch_size,
            grad_clip: cfg.grad_clip,
        };
        let train_loss = step.run(&ordered, &mut params, &mut adam, &mut grad);
        let val_loss = if val_chunks.is_empty() {
            train_loss
        } else {
            evaluate(&params, &layout, &val_chunks)
        };
        epoch_seconds.push(start.elapsed().as_secs_f64());
        epochs.push((train_loss, val_loss));
        if val_loss < best.0 {
            best = (val_loss, epoch, params.clone());
        }
        bar.epoch(format!("train {train_loss:.4} val {val_loss:.4} best {:.4}", best.0));
        if epoch - best.1 >= cfg.patience {
            break;
        }
    }
    bar.finish();
    epoch_seconds.sort_by(f64::total_cmp);
    let report = TrainReport {
        best_epoch: best.1,
        best_validation_mse: best.0,
        median_epoch_seconds: epoch_seconds[epoch_seconds.len() / 2],
        epochs,
    };
    Ok((
        LstmPredictor {
            layout,
            params: best.2,
            norm,
            scenario: None,
        },
        report,
    ))
}

/// Runs one epoch over `data` with fixed settings and returns its wall time (benchmarks).
pub fn time_one_epoch(data: &Dataset, batch_size: usize) -> Result<f64, PredictError> {
    let layout = Layout::new(data.num_candidates());
    let norm = Normalisation::fit(data)?;
    let mut rng = EpisodeRng::new(0, 0);
    let mut params = init_params(&layout, || rng.uniform());
    let mut adam = Adam::new(layout.total, 1e-3);
    let mut grad = vec![0.0f32; layout.total];
    let items: Vec<&Trajectory> = data.trajectories.iter().collect();
    let encoded = EncodedTrajectory::encode_all(&norm, data.num_candidates(), &items);
    let items: Vec<&EncodedTrajectory> = encoded.iter().collect();
    let step = EpochStep {
        layout: &layout,
        batch_size,
        grad_clip: TrainConfig::default().grad_clip,
    };
    let start = Instant::now();
    step.run(&items, &mut params, &mut adam, &mut grad);
    Ok(start.elapsed().as_secs_f64())
}

/// One pass over trajectories in the given order: per mini-batch, the gradient of the masked
/// MSE, the norm clip and an Adam step. `train` and the benchmark both run exactly this.
struct EpochStep<'a> {
    layout: &'a Layout,
    batch_size: usize,
    grad_clip: f64,
}

impl EpochStep<'_> {
    /// Returns the mean of the batches' training losses.
    fn run(&self, items: &[&EncodedTrajectory], params: &mut [f32], adam: &mut Adam, grad: &mut [f32]) -> f64 {
        let lanes = training_chunk_lanes(self.batch_size);
        let (mut sse_sum, mut batches) = (0.0, 0usize);
        let mut scratch = BatchScratch::default();
        for batch in items.chunks(self.batch_size) {
            sse_sum += batch_gradient_in(params, self.layout, batch, lanes, grad, &mut scratch);
            clip(grad, self.grad_clip);
            adam.step(params, grad);
            batches += 1;
        }
        sse_sum / batches.max(1) as f64
    }
}

fn clip(grad: &mut [f32], max_norm: f64) {
    if max_norm <= 0.0 {
        return;
    }
    let norm = grad.iter().map(|&g| (g as f64).powi(2)).sum::<f64>().sqrt();
    if norm > max_norm {
        let s = (max_norm / norm) as f32;
        grad.iter_mut().for_each(|g| *g *= s);
    }
}

/// Fisher–Yates shuffle from a seeded stream.
pub fn shuffle<T>(items: &mut [T], rng: &mut EpisodeRng) {
    for i in (1..items.len()).rev() {
        let j = rng.int_inclusive(0, i);
        items.swap(i, j);
    }
}

/// The training progress bar on stderr, one tick per epoch; without the `progress` feature (the
/// Python wheel) it shows nothing.
struct EpochBar {
    #[cfg(feature = "progress")]
    bar: indicatif::ProgressBar,
}

impl EpochBar {
    #[cfg_attr(not(feature = "progress"), allow(unused_variables))]
    fn new(show: bool, epochs: usize) -> Self {
        #[cfg(feature = "progress")]
        {
            let bar = if show {
                let b = indicatif::ProgressBar::new(epochs as u64);
                b.set_style(
                    indicatif::ProgressStyle::with_template("train {bar:30} epoch {pos}/{len} {msg} [{elapsed}]")
                        .expect("valid template"),
                );
                b
            } else {
                indicatif::ProgressBar::hidden()
            };
            Self { bar }
        }
        #[cfg(not(feature = "progress"))]
        Self {}
    }

    #[cfg_attr(not(feature = "progress"), allow(unused_variables))]
    fn epoch(&self, message: String) {
        #[cfg(feature = "progress")]
        {
            self.bar.set_message(message);
            self.bar.inc(1);
        }
    }

    fn finish(&self) {
        #[cfg(feature = "progress")]
        self.bar.finish_and_clear();
    }
}
