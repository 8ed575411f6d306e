//! # confmerge-baselines
//!
//! Uncertainty bounds (split conformal, Gaussian, none, one-sided, joint, monotone), the safe merging planner of the
//! paper's Problem 2, and the merge policies built from them.

pub mod bounds;
pub mod clearance;
pub mod evaluation;
pub mod planner;
pub mod policies;
pub mod registry;
pub mod rounding;
pub mod shield;

pub use bounds::{
    bound_spec, check_eps, conformal_bound, conformal_rank, AdaptiveConformal, BoundError, BoundKind, BoundSpec,
    BoundTable, CalibrationTable, Label, Margin, Score, UncertaintyBound, ADAPTIVE_GAMMA, BOUNDS,
};
pub use clearance::{Clearance, DEFAULT_GATE_REACTION};
pub use evaluation::{coverage, Coverage};
pub use planner::{plan, slot_is_free, Plan, PlanError, PlanRequest, PlannerLimits};
pub use policies::{
    execute, missed_target, Command, Decision, Diagnostics, GapAcceptancePolicy, HeadwayPolicy, Labelled, MergePolicy,
    OraclePolicy, PlannerPolicy, PolicyError, SlotNeighbour,
};
pub use registry::{
    agent_policy_names, merge_policy_names, planner, policy_names, policy_spec, ParamSpec, PolicyInputs, PolicySpec,
    DEFAULT_KINEMATIC_HORIZON, DEFAULT_MARGIN_TAPER, DEFAULT_MERGE_SPEED_MARGIN, DEFAULT_SLOT_HEADWAY, POLICIES,
};
pub use shield::{GreedyPolicy, RandomPolicy, Shield, Shielded};
