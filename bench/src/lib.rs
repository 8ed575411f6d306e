//! # confmerge-bench
//!
//! The evaluation harness: closed-loop episodes per policy, rayon-parallel seed sweeps,
//! metrics with Wilson and bootstrap intervals, CSV tables, and the whole reproduction.

//! Without the default feature `cli` the crate is the harness alone (episodes, sweeps,
//! summaries, tables): what the Python binding needs, without clap, plotters, png or indicatif.
//! With it: figures, the open-loop studies, the whole reproduction and the `confmerge` command.

pub mod agent;
pub mod calibrate;
pub mod episode;
pub mod error;
pub mod external;
pub mod output;
#[cfg(feature = "cli")]
pub mod plots;
#[cfg(feature = "cli")]
pub mod reproduce;
pub mod risk;
pub mod run_info;
pub mod speed;
pub mod stats;
#[cfg(feature = "cli")]
pub mod studies;
pub mod summary;
pub mod sweep;
pub mod tables;
pub mod toolbox;
pub mod video;

pub use agent::{
    agent_fingerprint, agent_fingerprint_for_config, check_agent_name, read_agent_rows, write_agent_rows, AgentEpisode,
    MAX_AGENT_ENVS, MAX_AGENT_NAME,
};
pub use calibrate::{calibrate, calibrate_on_scenario, open_loop_coverage};
pub use episode::{
    cav_at_fault, cav_at_fault_in_view, decision_coverage, merge_score, run_episode, ComfortMeter, CourtesyMeter,
    DecisionCoverage, EpisodeObserver, EpisodeRow, TimingRow, COMFORT_ACCEL, COMFORT_JERK, HARD_BRAKE, JERK_WINDOW,
    SCORE_WEIGHTS,
};
pub use error::HarnessError;
pub use external::{starting_state, ExternalEpisode, RecordedData, StartingState};
pub use output::{columns, create_dir, from_csv, to_csv, write_csv, write_file, Column};
#[cfg(feature = "cli")]
pub use reproduce::{
    reproduce, reproduce_suite, scenario_dir, sweep_with_bar, ReproduceConfig, ReproduceOutput, FIGURE_SEED,
    SHIFT_CASES,
};
pub use risk::{
    fixed_sequence, learn_then_test, ltt_policy, RiskChoice, RiskPlanner, RiskStudy, RiskTest, DEFAULT_RISK_DELTA,
    DEFAULT_RISK_EPISODES, DEFAULT_SCALES, LTT_POLICY, RISK_SEED_BASE,
};
#[cfg(feature = "cli")]
pub use studies::{
    deployed_coverage, ngsim_study, open_loop_study, recording_study, resampled_coverage, test_mse, RecordingStudy,
    DEFAULT_NGSIM,
};
pub use summary::{
    cell_groups, merge_score_markdown, paired, paired_rows, realised_headway, summarise, summary_markdown,
    summary_rows, PairedRow, SummaryContext, SummaryRow, PAIRED_REFERENCES,
};
pub use sweep::{
    cell_path, cells, check_sweep, check_threads, run_cell, run_policy_episodes, sweep, sweep_episodes,
    sweep_reporting, Cell, MAX_SEEDS, MAX_THREADS, SWEEP_SEED_BASE,
};
pub use tables::{
    coverage_bins, open_loop_markdown, write_sweep_tables, CoverageBinRow, CoverageRow, CoverageStepRow, ResampledRow,
    StageTimes, RESPLITS,
};
pub use toolbox::{Toolbox, CODE_VERSION};
pub use video::{write_episode_video, FrameGrabber, GifRecorder, VideoOptions};
