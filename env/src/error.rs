//! Typed errors of the merge world.

use thiserror::Error;

/// A configuration field breaks its rule.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum ConfigError {
    /// Field `field` breaks `rule` (reported by [`ScenarioConfig::validate`](crate::ScenarioConfig::validate)).
    #[error("invalid config: `{field}` {rule}")]
    Invalid {
        /// Name of the offending field, as spelled in a config file.
        field: &'static str,
        /// The rule it breaks, e.g. `must be > 0`.
        rule: String,
    },
}

/// An action the environment cannot apply.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum ActionError {
    /// The action does not have [`ACTION_DIM`](crate::ACTION_DIM) components.
    #[error("action must have {expected} components, got {got}")]
    WrongLength {
        /// Number of components required.
        expected: usize,
        /// Number of components given.
        got: usize,
    },
    /// A component is NaN or infinite (for a decoded command, index 0 is the acceleration).
    #[error("action component {index} is not a finite number ({value})")]
    NotFinite {
        /// Index of the offending component.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// A finite component lies outside `[-1, 1]`.
    #[error("action component {index} = {value} lies outside [-1, 1]")]
    OutOfRange {
        /// Index of the offending component.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// A step was asked for while no episode runs: before the first reset or after the episode ended.
    #[error("step() called before reset() or after the episode ended; call reset()")]
    NeedsReset,
}

/// Any error of the merge world.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum EnvError {
    /// The scenario configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// An action was rejected.
    #[error(transparent)]
    Action(#[from] ActionError),
    /// A config text cannot be parsed (bad syntax, unknown key, wrong type) or a config file has
    /// neither a `.toml` nor a `.json` extension; holds the message.
    #[error("cannot parse config: {0}")]
    Parse(String),
    /// A config file's values break a rule ([`ConfigError::Invalid`], with the file named).
    #[error("invalid config in {path}: `{field}` {rule}")]
    InvalidInFile {
        /// The file, as given.
        path: String,
        /// Name of the offending field, as spelled in the file.
        field: &'static str,
        /// The rule it breaks, e.g. `must be > 0`.
        rule: String,
    },
    /// A config file cannot be read; holds the path and the system's message.
    #[error("I/O error: {0}")]
    Io(String),
    /// No preset has this name.
    #[error("unknown scenario `{name}` (known: {known})")]
    UnknownPreset {
        /// The name given.
        name: String,
        /// The presets there are.
        known: String,
    },
    /// A frame size outside the renderer's limits per side (`MIN_RENDER_SIDE..=MAX_RENDER_SIDE`,
    /// carried here so that this module needs nothing of the renderer).
    #[error("render size {width} x {height} is outside {min}..={max} pixels per side")]
    RenderSize {
        /// Width asked for.
        width: usize,
        /// Height asked for.
        height: usize,
        /// Smallest side.
        min: usize,
        /// Largest side.
        max: usize,
    },
    /// An observation kind that does not exist.
    #[error("unknown observation kind `{0}` (known: raw, kinematics)")]
    UnknownObservation(String),
    /// A rendered stretch of road outside the renderer's `RENDER_SPAN_RANGE`.
    #[error("render span {span} m is outside {lo}..={hi} m")]
    RenderSpan {
        /// Span asked for, m.
        span: f64,
        /// Shortest span, m.
        lo: f64,
        /// Longest span, m.
        hi: f64,
    },
    /// An observed state of another simulator that the coordinator's view cannot take (see
    /// [`crate::ObservedTraffic`]): holds what is wrong with it.
    #[error("observed traffic rejected: {0}")]
    Observation(String),
}
