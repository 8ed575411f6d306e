//! Typed errors of the predictors and data sets.

use thiserror::Error;

/// Any error of the predictors, the data sets and their loaders, the model file or training.
#[derive(Debug, Error)]
pub enum PredictError {
    /// A flat observation array ([`crate::Trajectory::from_flat`]) does not have
    /// [`confmerge_env::HDV_OBS_DIM`] values per step.
    #[error("observation width must be {expected}, got {got}")]
    WrongInputWidth {
        /// The required width, [`confmerge_env::HDV_OBS_DIM`].
        expected: usize,
        /// The width given.
        got: usize,
    },
    /// A trajectory's targets are not `steps x L` values.
    #[error("targets must have {expected} values per step ({steps} steps x {candidates} candidates), got {got}")]
    WrongTargetShape {
        /// The required number of targets, `steps * candidates`.
        expected: usize,
        /// Number of observed steps of the trajectory.
        steps: usize,
        /// Number of candidates `L` of the data set.
        candidates: usize,
        /// Number of targets the trajectory has.
        got: usize,
    },
    /// An observation holds a NaN or an infinity.
    #[error("non-finite observation in trajectory {trajectory}, step {step}, feature {feature}: {value}")]
    NonFiniteObservation {
        /// Index of the trajectory in its data set.
        trajectory: usize,
        /// Step of the trajectory (time index `t`).
        step: usize,
        /// Index of the offending entry of `o_n(t)`, `0..HDV_OBS_DIM`.
        feature: usize,
        /// The offending value.
        value: f64,
    },
    /// An observation entry is finite but beyond [`crate::dataset::MAX_OBSERVATION`] in
    /// magnitude (a unit or parsing mistake).
    #[error("observation out of range in trajectory {trajectory}, step {step}, feature {feature}: {value} (|value| must be at most 1e6)")]
    ObservationOutOfRange {
        /// Index of the trajectory in its data set.
        trajectory: usize,
        /// Step of the trajectory.
        step: usize,
        /// Index of the offending entry of `o_n(t)`.
        feature: usize,
        /// The offending value.
        value: f64,
    },
    /// A target (time to arrival, s) is negative, infinite or beyond
    /// [`crate::dataset::MAX_TARGET`]; a reached candidate is masked with `NaN` (`null`).
    #[error("target out of range in trajectory {trajectory}, step {step}, candidate {candidate}: {value} s (a time to arrival in 0..=86400 s, or null once reached)")]
    TargetOutOfRange {
        /// Index of the trajectory in its data set.
        trajectory: usize,
        /// Step of the trajectory.
        step: usize,
        /// Candidate index.
        candidate: usize,
        /// The offending value.
        value: f64,
    },
    /// Nothing to work on: a data set without trajectories, no observations or targets to fit a
    /// normalisation on, or a recording with no rows or no vehicle reaching an arrival point; the
    /// text says which.
    #[error("the data set is empty: {0}")]
    EmptyDataset(String),
    /// A predictor is applied to a data set over a different number of candidates.
    #[error("the model has {model} candidates but the data has {data}")]
    CandidateMismatch {
        /// Number of candidates `L` the predictor predicts.
        model: usize,
        /// Number of candidates `L` of the data set.
        data: usize,
    },
    /// A model file cannot be used: not valid JSON, wrong format or version, a parameter count
    /// that does not match `L`, a checksum mismatch or an invalid normalisation.
    #[error("model file {path}: {reason}")]
    ModelFormat {
        /// The file (or other origin) the model was read from.
        path: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A recording (CSV) is malformed: a missing column, a value that is not a finite number,
    /// frames that do not increase, rows not grouped by vehicle.
    #[error("{path}:{line}: {reason}")]
    DataFormat {
        /// The file.
        path: String,
        /// Line of the file, 1-based (1 is the header; 0 when the file cannot be opened).
        line: u64,
        /// What is wrong with it.
        reason: String,
    },
    /// Reading or writing a model file failed.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A [`crate::TrainConfig`] setting breaks its rule.
    #[error("invalid training setting `{field}`: {rule}")]
    InvalidTrainConfig {
        /// Name of the setting, as in the config file.
        field: &'static str,
        /// The rule it breaks, e.g. `must be >= 1`.
        rule: String,
    },
    /// The simulator rejected the scenario configuration while collecting data.
    #[error(transparent)]
    Env(#[from] confmerge_env::EnvError),
}
