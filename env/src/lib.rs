//! # confmerge-env
//!
//! The merge world of *Safe Merging in Mixed Traffic with Confidence* (Bang, Dave and
//! Malikopoulos): a CAV with double-integrator dynamics on an on-ramp, a platoon of human
//! drivers (IDM with an altruism term, a hidden Markov mode and random impulses) on the
//! highway, `L` merge candidates, collision detection and the eq. (5) safety record; and the
//! Gym-shaped [`MergeEnv`] over it. Pure Rust, deterministic per seed.

pub mod config;
pub mod driver;
pub mod env;
pub mod error;
pub mod io;
pub mod math;
pub mod observed;
pub mod presets;
pub mod record;
pub mod render;
pub mod rng;
pub mod vector;
pub mod world;

pub use config::{
    ScenarioConfig, MAX_ACCEL, MAX_CANDIDATES, MAX_HDVS, MAX_PLATOON, MAX_SPEED, MAX_STEPS, MAX_TIME_LIMIT, MIN_DT,
};
pub use driver::{DriverMode, DriverParams};
pub use env::{
    bench_scenario, clip_action, command_action, decode_action, encode_accel, round_time, BoxSpace, EncodedCommand,
    EnvOptions, Info, MergeEnv, ObservationKind, RewardTerms, StepOutcome, ACTION_DIM, BENCH_ACTION, ENV_DOC,
    KINEMATICS_FEATURES, OBS_FEATURES,
};
pub use error::{ActionError, ConfigError, EnvError};
pub use io::{fnv1a, fnv1a_hex, open_lines, write_atomic, LineLimited, MAX_LINE_BYTES};
pub use observed::ObservedTraffic;
pub use presets::{preset, preset_names, Preset, ScenarioStamp, PRESETS};
pub use record::{PlanEvent, RecordRow, Recording};
pub use render::{render_rgb, NeighbourWindow, PlanOverlay, RenderOptions, MAX_RENDER_SIDE};
pub use rng::{EpisodeRng, IntSampler};
pub use vector::{Autoreset, VecEnvError, VecMergeEnv, MAX_VEC_ENVS};
pub use world::{
    admissible_cav_accel, cav_position_after, crossing_time, reaches, CavLane, CavState, Collision, MergeRecord,
    StepEvents, Traffic, World, CROSSING_TOLERANCE, HDV_OBS_DIM, MISSING_NEIGHBOUR_GAP,
};
