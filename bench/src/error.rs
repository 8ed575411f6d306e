//! Errors of the evaluation harness, with their sources.

use confmerge_baselines::{BoundError, PolicyError};

/// Errors of the harness.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    #[error(transparent)]
    /// A policy cannot be built (unknown name or parameter, missing eps).
    Policy(#[from] PolicyError),
    #[error(transparent)]
    /// A bound cannot be built (invalid eps, mismatched calibration data).
    Bound(#[from] BoundError),
    #[error(transparent)]
    /// The scenario is invalid.
    Env(#[from] confmerge_env::EnvError),
    #[error(transparent)]
    /// A model or data file cannot be read, or training failed.
    Predict(#[from] confmerge_predict::PredictError),
    #[error("cannot write {path}: {source}")]
    /// An output file or folder cannot be written.
    Write {
        /// The file or folder.
        path: String,
        #[source]
        /// Why the write failed.
        source: std::io::Error,
    },
    #[error("cannot make {path}: {reason}")]
    /// A figure cannot be drawn.
    Render {
        /// The PNG file.
        path: String,
        /// The plotting library's message.
        reason: String,
    },
    #[error("no model.json in {dir}: make one with `confmerge reproduce --out {dir}` (`--quick` for a small one in seconds)")]
    /// The folder holds no model (a newcomer's first error: say what makes one).
    MissingModel {
        /// The folder given.
        dir: String,
    },
    #[error("cannot read the calibration {path}: {source}")]
    /// The calibration file cannot be read (missing, unreadable).
    CalibrationRead {
        /// The calibration file.
        path: String,
        #[source]
        /// Why it cannot be read.
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    /// The calibration table is inconsistent or does not fit the model or scenario.
    Calibration {
        /// The calibration file.
        path: String,
        /// How it is inconsistent.
        reason: String,
    },
    /// A model or calibration file was made for another scenario than the one of this run.
    #[error("{file} was made for scenario {made_for}, but this run's scenario is {running}; pass --shift (Python: shift=True) to deploy it there as a shift study")]
    ScenarioMismatch {
        /// The file.
        file: String,
        /// The scenario it was made for.
        made_for: confmerge_env::ScenarioStamp,
        /// The scenario of this run.
        running: confmerge_env::ScenarioStamp,
    },
    /// The same policy or eps given twice.
    #[error("{0} is given twice")]
    Duplicate(String),
    /// A study cannot run on the data given (too few vehicles, say); holds why.
    #[error("{0}")]
    Study(String),
    /// An output would replace an input (or another output of the same run).
    #[error("{output} would overwrite {input}: choose another output")]
    OverwritesInput {
        /// The output's path.
        output: String,
        /// The file it would replace (an input, or another output).
        input: String,
    },
    /// A label that is not a plain name (it would place outputs elsewhere than `--out`).
    #[error("{what} `{name}` must be a plain name: letters, digits, `-`, `_` and `.`, not starting with `.`, at most 64 characters")]
    NotAName {
        /// What the name names (`--label`, ...).
        what: String,
        /// The name given.
        name: String,
    },
    /// More seeds than a sweep cell may have.
    #[error("{seeds} seeds per cell exceed the limit of {limit}")]
    TooManySeeds {
        /// Seeds asked for.
        seeds: usize,
        /// The limit.
        limit: usize,
    },
    /// More worker threads than the harness starts.
    #[error("RAYON_NUM_THREADS = {threads} exceeds the limit of {limit} threads")]
    TooManyThreads {
        /// Threads asked for.
        threads: usize,
        /// The limit.
        limit: usize,
    },
    /// Another sweep is writing into the same folder.
    #[error("{out} is being written by another sweep (process {owner}); wait for it or use another --out (if no sweep runs, remove {lock})")]
    Locked {
        /// The output folder.
        out: String,
        /// The process that holds the lock.
        owner: String,
        /// The lock file.
        lock: String,
    },
    /// The folder holds a sweep with other settings, whose tables this one would overwrite.
    #[error("{out} holds a sweep with other settings ({theirs}); this one has {mine}: use another --out")]
    OtherSweep {
        /// The output folder.
        out: String,
        /// The settings recorded there.
        theirs: String,
        /// This sweep's settings.
        mine: String,
    },
    /// A privileged policy (it reads the simulator's hidden state) asked to run in another
    /// simulator.
    #[error("policy `{0}` reads our world's hidden state and cannot run in another simulator")]
    Privileged(String),
    /// A step asked of an external episode that is over.
    #[error("the episode is over: start another")]
    EpisodeOver,
    /// A video that cannot be made as asked (frame rate, file type, encoder).
    #[error("video: {0}")]
    Video(String),
    /// An outside agent's action that the env refuses (NaN, the wrong length, or outside
    /// `[-1, 1]` when clipping is off), at the episode seed and step where it came.
    #[error("the agent's action at episode seed {seed}, step {step}: {source}")]
    AgentAction {
        /// The episode seed.
        seed: u64,
        /// The step (0 = the first action of the episode).
        step: usize,
        #[source]
        /// What is wrong with the action.
        source: confmerge_env::ActionError,
    },
}
