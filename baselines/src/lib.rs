//! # confmerge-baselines
//!
//! Uncertainty bounds (split conformal, Gaussian, none, one-sided, joint, monotone), the safe merging planner of the
//! paper's Problem 2, and the merge policies built from them.

pub mod bounds;
pub mod evaluation;
pub mod planner;
pub mod policies;

pub use bounds::{
    bound_spec, check_eps, conformal_bound, conformal_rank, AdaptiveConformal, BoundError, BoundKind, BoundSpec,
    BoundTable, CalibrationTable, Label, Margin, Score, UncertaintyBound, ADAPTIVE_GAMMA, BOUNDS,
};
pub use evaluation::{coverage, Coverage};
pub use planner::{plan, Plan, PlanError, PlanRequest, PlannerLimits};
pub use policies::{
    execute, missed_target, policy_names, policy_spec, Command, Decision, Diagnostics, GapAcceptancePolicy,
    HeadwayPolicy, MergePolicy, OraclePolicy, ParamSpec, PlannerPolicy, PolicyError, PolicyInputs, PolicySpec,
    SlotNeighbour, POLICIES,
};
