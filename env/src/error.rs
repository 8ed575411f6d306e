//! Typed errors of the merge world.

use thiserror::Error;

/// A configuration field breaks its rule.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum ConfigError {
    #[error("invalid config: `{field}` {rule}")]
    Invalid { field: &'static str, rule: String },
}

/// An action the environment cannot apply.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum ActionError {
    #[error("action must have {expected} components, got {got}")]
    WrongLength { expected: usize, got: usize },
    #[error("action component {index} is not a finite number ({value})")]
    NotFinite { index: usize, value: f64 },
    #[error("action component {index} = {value} lies outside [-1, 1]")]
    OutOfRange { index: usize, value: f64 },
    #[error("step() called before reset() or after the episode ended; call reset()")]
    NeedsReset,
}

/// Any error of the merge world.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum EnvError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Action(#[from] ActionError),
    #[error("cannot parse config: {0}")]
    Parse(String),
    #[error("I/O error: {0}")]
    Io(String),
}
