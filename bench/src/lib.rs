//! # confmerge-bench
//!
//! The evaluation harness: closed-loop episodes per policy, rayon-parallel seed sweeps,
//! metrics with Wilson and bootstrap intervals, CSV tables, and the whole reproduction.

pub mod episode;
pub mod error;
pub mod output;
pub mod plots;
pub mod reproduce;
pub mod run_info;
pub mod speed;
pub mod stats;
pub mod studies;
pub mod summary;
pub mod sweep;
pub mod tables;
pub mod toolbox;

pub use episode::{decision_coverage, run_episode, DecisionCoverage, EpisodeRow, TimingRow};
pub use error::HarnessError;
pub use output::{columns, create_dir, to_csv, write_csv, write_file, Column};
pub use reproduce::{reproduce, ReproduceConfig, ReproduceOutput, FIGURE_SEED};
pub use studies::{ngsim_study, open_loop_study, resampled_coverage, test_mse, DEFAULT_NGSIM, RESPLITS};
pub use summary::{
    cell_groups, paired, paired_rows, realised_headway, summarise, summary_rows, PairedRow, SummaryContext, SummaryRow,
    PAIRED_REFERENCES,
};
pub use sweep::{cell_path, cells, run_cell, sweep, sweep_episodes, Cell, SWEEP_SEED_BASE};
pub use tables::{
    coverage_bins, open_loop_markdown, summary_markdown, write_sweep_tables, CoverageBinRow, CoverageRow,
    CoverageStepRow, ResampledRow, StageTimes,
};
pub use toolbox::{Toolbox, CODE_VERSION};
