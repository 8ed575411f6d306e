//! An outside agent's episodes, measured as the harness measures its own policies.
//!
//! A learned agent acts on observations and answers with the env's action encoding; it has no
//! [`MergePolicy`](confmerge_baselines::MergePolicy) to hand to [`run_episode`](crate::run_episode).
//! [`AgentEpisode`] is the harness's side of such an episode: it decodes each action as the env
//! does (clipped by default, refused when strict), passes it through an optional [`Shield`],
//! steps the env with the command and measures the step with the same `StepMeter` and row as
//! `run_episode`, so every column of the agent's [`EpisodeRow`] means what it means for the
//! reference policies. The columns a policy reports of itself (infeasible steps, coverage at the
//! decision, monotone bounds) come from the shield's planner when there is one, and are empty
//! (0, true) for an agent alone: it reports nothing of its plans.

use confmerge_baselines::{Command, Diagnostics, Shield};
use confmerge_env::MergeEnv;

use crate::episode::{episode_row, Author, Ending, EpisodeRow, StepMeter};
use crate::error::HarnessError;
use crate::sweep::{cell_path, read_cell, write_cell, Cell};
use crate::toolbox::Toolbox;

/// Most envs an agent's evaluation steps together (a count from an input never allocates
/// gigabytes).
pub const MAX_AGENT_ENVS: usize = 4096;

/// Longest agent name: it names the agent's rows and its cached files.
pub const MAX_AGENT_NAME: usize = 64;

/// Checks an agent's name: 1 to [`MAX_AGENT_NAME`] letters, digits, `-`, `_`, `.` or `+`, not
/// starting with `.`, so that it is a table label and a file name, never a path.
pub fn check_agent_name(name: &str) -> Result<(), HarnessError> {
    // A name that reads as a number would turn the table's `policy` column into numbers.
    let ok = !name.is_empty()
        && name.len() <= MAX_AGENT_NAME
        && !name.starts_with('.')
        && name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.+".contains(c))
        && name.parse::<f64>().is_err();
    if ok {
        Ok(())
    } else {
        Err(HarnessError::Study(format!(
            "agent name {name:?} must be 1 to {MAX_AGENT_NAME} letters, digits, '-', '_', '.' or '+', not starting with '.' and not a number"
        )))
    }
}

/// The fingerprint an agent's cached rows are kept under: the tools' ([`Toolbox::fingerprint`]:
/// model, calibration, scenario, code) with `setup`, what the agent sees and is behind (its
/// name, shield, observation options). The agent itself is opaque: a changed agent needs
/// another name or another cache folder.
pub fn agent_fingerprint(tools: &Toolbox, setup: &str) -> String {
    confmerge_env::fnv1a_hex(format!("{}\nagent {setup}", tools.fingerprint()).into_bytes())
}

/// [`agent_fingerprint`] for an agent without a shield, which uses no model: the scenario
/// `cfg`, the code ([`crate::CODE_VERSION`]) and `setup`.
pub fn agent_fingerprint_for_config(cfg: &confmerge_env::ScenarioConfig, setup: &str) -> String {
    let scenario = serde_json::to_string(cfg).expect("a config serialises");
    confmerge_env::fnv1a_hex(format!("{scenario}{}\nagent {setup}", crate::CODE_VERSION).into_bytes())
}

/// The rows of agent `name` (eps `eps`) on `seeds` cached in `dir` under `fingerprint`, if a
/// file holds exactly them with a matching checksum (else `None`: run them).
pub fn read_agent_rows(
    dir: &std::path::Path,
    fingerprint: &str,
    name: &str,
    eps: f64,
    seeds: &[u64],
) -> Option<Vec<EpisodeRow>> {
    let cell = Cell {
        policy: name.to_string(),
        eps,
    };
    read_cell(&cell_path(dir, fingerprint, &cell, seeds), fingerprint, &cell, seeds)
}

/// Caches `rows` (one agent, one eps, consecutive episodes) in `dir` under `fingerprint`, as a
/// sweep caches a cell (a temporary file, then a rename; a checksum beside it).
pub fn write_agent_rows(dir: &std::path::Path, fingerprint: &str, rows: &[EpisodeRow]) -> Result<(), HarnessError> {
    let Some(first) = rows.first() else {
        return Ok(());
    };
    check_agent_name(&first.policy)?;
    let cell = Cell {
        policy: first.policy.clone(),
        eps: first.eps,
    };
    let seeds: Vec<u64> = rows.iter().map(|r| r.seed).collect();
    let path = cell_path(dir, fingerprint, &cell, &seeds);
    crate::output::create_dir(path.parent().expect("a cell file has a folder"))?;
    write_cell(&path, fingerprint, rows)
}

/// One slot of an agent's evaluation: the episode running on an env the caller owns.
#[derive(Debug)]
pub struct AgentEpisode {
    name: String,
    eps: f64,
    shield: Option<Shield>,
    /// What an agent alone records of itself: nothing.
    own: Diagnostics,
    seed: u64,
    step: usize,
    meter: StepMeter,
}

impl AgentEpisode {
    /// Episodes of the agent `name` (the `policy` column of its rows), behind `shield` if given,
    /// with `eps` in its rows (the shield's miscoverage; `NaN` for an agent alone).
    pub fn new(name: impl Into<String>, eps: f64, shield: Option<Shield>) -> Self {
        Self {
            name: name.into(),
            eps,
            shield,
            own: Diagnostics::fresh(false),
            seed: 0,
            step: 0,
            meter: StepMeter::new(),
        }
    }

    /// Resets `env` to episode `seed` and starts measuring it.
    pub fn start(&mut self, env: &mut MergeEnv, seed: u64) {
        env.reset(seed);
        if let Some(shield) = &mut self.shield {
            shield.reset(&env.world().traffic());
        }
        self.seed = seed;
        self.step = 0;
        self.meter = StepMeter::new();
    }

    /// The running episode's seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Actions taken so far in the running episode.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// Checks `action` as [`AgentEpisode::step`] would decode it, changing nothing: a batch is
    /// checked whole before any env steps.
    pub fn check(&self, env: &MergeEnv, action: &[f64]) -> Result<(), HarnessError> {
        env.decode(action)
            .map(|_| ())
            .map_err(|source| HarnessError::AgentAction {
                seed: self.seed,
                step: self.step,
                source,
            })
    }

    /// Steps `env` with the agent's `action` (the env's `[accel, merge]` encoding); the episode's
    /// row once it ends. A refused action is [`HarnessError::AgentAction`], naming the seed and
    /// step, and leaves the env as it was.
    pub fn step(&mut self, env: &mut MergeEnv, action: &[f64]) -> Result<Option<EpisodeRow>, HarnessError> {
        let refused = |step, source| HarnessError::AgentAction {
            seed: self.seed,
            step,
            source,
        };
        if env.is_done() {
            return Err(refused(self.step, confmerge_env::ActionError::NeedsReset));
        }
        // A policy's own action (from `MergeEnv::encode_command`) is its command, target and all.
        let (accel, merge, target) = env.decode_command(action).map_err(|e| refused(self.step, e))?;
        let world = env.world();
        let traffic = world.traffic();
        let proposed = Command { accel, merge, target };
        let cmd = match &mut self.shield {
            Some(shield) => shield.filter(&traffic, proposed).0,
            None => proposed,
        };
        let before = world.cav();
        let out = env
            .step_command(cmd.accel, cmd.merge)
            .map_err(|e| refused(self.step, e))?;
        let world = env.world();
        self.meter.record(&cmd, &before, &world.traffic(), world.merge_record());
        self.step += 1;
        if !(out.terminated || out.truncated) {
            return Ok(None);
        }
        let author = Author {
            name: self.name.clone(),
            diagnostics: self.shield.as_ref().map_or(&self.own, Shield::diagnostics),
            eps: self.eps,
            seed: self.seed,
        };
        let ending = Ending::of(world, out.truncated);
        Ok(Some(episode_row(author, &ending, &self.meter, &world.traffic())))
    }
}
