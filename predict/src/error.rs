//! Typed errors of the predictors and data sets.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum PredictError {
    #[error("observation width must be {expected}, got {got}")]
    WrongInputWidth { expected: usize, got: usize },
    #[error("targets must have {expected} values per step ({steps} steps x {candidates} candidates), got {got}")]
    WrongTargetShape {
        expected: usize,
        steps: usize,
        candidates: usize,
        got: usize,
    },
    #[error("non-finite observation in trajectory {trajectory}, step {step}, feature {feature}: {value}")]
    NonFiniteObservation {
        trajectory: usize,
        step: usize,
        feature: usize,
        value: f64,
    },
    #[error("the data set is empty: {0}")]
    EmptyDataset(String),
    #[error("the model has {model} candidates but the data has {data}")]
    CandidateMismatch { model: usize, data: usize },
    #[error("model file {path}: {reason}")]
    ModelFormat { path: String, reason: String },
    #[error("{path}:{line}: {reason}")]
    DataFormat { path: String, line: u64, reason: String },
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid training setting `{field}`: {rule}")]
    InvalidTrainConfig { field: &'static str, rule: String },
    #[error(transparent)]
    Env(#[from] confmerge_env::EnvError),
}
