//! # confmerge-predict
//!
//! Arrival-time predictors for the merge problem: the paper's LSTM encoder–decoder (§III),
//! trained with a hand-written forward and backward pass, and the constant-velocity baseline;
//! data sets built from simulated episodes (and, in [`ngsim`], from real recordings).

pub mod dataset;
pub mod error;
pub mod exid;
pub mod network;
pub mod ngsim;
pub mod predictor;
pub mod real;
pub mod train;

pub use dataset::{
    collect_dataset, collect_episode, collect_platoons, collect_splits, BehaviourPolicy, Dataset, Normalisation,
    PlatoonSplit, SimulatedSplits, SplitSizes, Trajectory, TrajectoryRecorder,
};
pub use error::PredictError;
pub use network::Layout;
pub use predictor::{
    constant_velocity_time_to, masked_mse, ConstantVelocityPredictor, LstmPredictor, Predictor, PredictorStream,
};
pub use train::{train, TrainConfig, TrainReport};
