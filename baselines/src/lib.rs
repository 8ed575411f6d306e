//! # confmerge-baselines
//!
//! Uncertainty bounds (split conformal, Gaussian, none), the safe merging planner of the
//! paper's Problem 2, and the merge policies built from them.

pub mod bounds;
pub mod planner;
pub mod policies;

pub use bounds::{
    check_eps, conformal_bound, conformal_rank, coverage, BoundError, BoundKind, BoundTable, CalibrationTable,
    Coverage, UncertaintyBound,
};
pub use planner::{plan, Plan, PlanError, PlanRequest, PlannerLimits};
pub use policies::*;
