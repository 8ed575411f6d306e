//! # confmerge-bench
//!
//! The evaluation harness: closed-loop episodes per policy, rayon-parallel seed sweeps,
//! metrics with Wilson and bootstrap intervals, CSV tables, and the whole reproduction.

pub mod harness;
pub mod plots;
pub mod reproduce;
pub mod speed;
pub mod stats;

pub use harness::*;
pub use reproduce::*;
