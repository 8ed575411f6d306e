//! Errors of the evaluation harness, with their sources.

use confmerge_baselines::{BoundError, PolicyError};

/// Errors of the harness.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Bound(#[from] BoundError),
    #[error(transparent)]
    Env(#[from] confmerge_env::EnvError),
    #[error(transparent)]
    Predict(#[from] confmerge_predict::PredictError),
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot make {path}: {reason}")]
    Render { path: String, reason: String },
    #[error("cannot read the calibration {path}: {source}")]
    CalibrationRead {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a valid calibration file: {source}")]
    CalibrationParse {
        path: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {reason}")]
    Calibration { path: String, reason: String },
}
