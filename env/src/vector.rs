//! Several merge environments stepped together, in parallel (rayon), with either of
//! Gymnasium's autoreset modes ([`Autoreset`]): `NEXT_STEP` (the default: the step after an
//! episode ends resets that environment with the seed given for it instead of stepping it, its
//! reward 0 and its flags false on that step) or `SAME_STEP` (the step that ends an episode
//! resets the environment at once; its final observation and info are kept apart, as
//! Stable-Baselines3 and CleanRL expect). `gymnasium.make_vec("confmerge/RampMerge-v0")` is
//! this type behind a thin binding.

use rayon::prelude::*;
use thiserror::Error;

use crate::config::ScenarioConfig;
use crate::env::{EnvOptions, Info, MergeEnv, ACTION_DIM};
use crate::error::{ActionError, EnvError};

/// Most environments one [`VecMergeEnv`] steps.
pub const MAX_VEC_ENVS: usize = 4096;

/// What a vector step cannot do; nothing is stepped when it fails.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum VecEnvError {
    /// [`VecMergeEnv::new`] was asked for zero environments.
    #[error("num_envs must be >= 1")]
    NoEnvs,
    /// More environments than [`MAX_VEC_ENVS`] (a count from an input never allocates
    /// gigabytes); holds the number asked for.
    #[error("num_envs must be at most {MAX_VEC_ENVS}, got {0}")]
    TooMany(usize),
    /// The seeds are not one per environment (`got` is 0 when a step must reset an environment
    /// and no reset seeds were given).
    #[error("need {expected} seeds, got {got}")]
    Seeds {
        /// Number of environments.
        expected: usize,
        /// Number of seeds given.
        got: usize,
    },
    /// The actions are not [`ACTION_DIM`] values per environment.
    #[error("actions must have shape ({envs}, {ACTION_DIM}), got {got} values")]
    Actions {
        /// Number of environments.
        envs: usize,
        /// Number of values given (`envs * ACTION_DIM` expected).
        got: usize,
    },
    /// The action of one environment is invalid.
    #[error("env {env}: {source}")]
    Action {
        /// Index of that environment.
        env: usize,
        /// What is wrong with its action.
        #[source]
        source: ActionError,
    },
    /// [`VecMergeEnv::step`] was called before the first [`VecMergeEnv::reset`].
    #[error("step() called before reset(); call reset() first")]
    NotReset,
    /// The environments cannot be built (invalid scenario).
    #[error(transparent)]
    Env(#[from] EnvError),
}

/// When a vector environment resets an environment whose episode ended (Gymnasium's
/// `AutoresetMode`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Autoreset {
    /// On the next step, instead of stepping it.
    #[default]
    NextStep,
    /// In the step that ended the episode; the final observation and info are kept apart
    /// ([`VecMergeEnv::final_observations`], [`VecMergeEnv::final_infos`]).
    SameStep,
}

/// `n` environments of one scenario, stepped together.
#[derive(Clone, Debug)]
pub struct VecMergeEnv {
    autoreset: Autoreset,
    /// With [`Autoreset::SameStep`]: which environments ended (and were reset) in the last step,
    /// with their last observation and info before the reset.
    ended: Vec<bool>,
    final_observations: Vec<f32>,
    final_infos: Vec<Info>,
    envs: Vec<MergeEnv>,
    needs_reset: Vec<bool>,
    started: bool,
    infos: Vec<Info>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    observations: Vec<f32>,
}

impl VecMergeEnv {
    /// `num_envs` environments of scenario `cfg` (validated), with `NEXT_STEP` autoreset.
    pub fn new(cfg: ScenarioConfig, num_envs: usize) -> Result<Self, VecEnvError> {
        Self::with_autoreset(cfg, num_envs, Autoreset::NextStep)
    }

    /// [`VecMergeEnv::new`] with autoreset mode `autoreset`.
    pub fn with_autoreset(cfg: ScenarioConfig, num_envs: usize, autoreset: Autoreset) -> Result<Self, VecEnvError> {
        Self::with_options(cfg, num_envs, autoreset, EnvOptions::default())
    }

    /// [`VecMergeEnv::with_autoreset`] with every environment presented as `options` say.
    pub fn with_options(
        cfg: ScenarioConfig,
        num_envs: usize,
        autoreset: Autoreset,
        options: EnvOptions,
    ) -> Result<Self, VecEnvError> {
        if num_envs == 0 {
            return Err(VecEnvError::NoEnvs);
        }
        if num_envs > MAX_VEC_ENVS {
            return Err(VecEnvError::TooMany(num_envs));
        }
        let env = MergeEnv::with_options(cfg, options)?;
        let obs_len = env.observation().len();
        let info = env.info();
        Ok(Self {
            autoreset,
            ended: vec![false; num_envs],
            final_observations: vec![0.0; num_envs * obs_len],
            final_infos: vec![info; num_envs],
            envs: vec![env; num_envs],
            needs_reset: vec![false; num_envs],
            started: false,
            infos: vec![info; num_envs],
            rewards: vec![0.0; num_envs],
            terminated: vec![false; num_envs],
            truncated: vec![false; num_envs],
            observations: vec![0.0; num_envs * obs_len],
        })
    }

    /// Number of environments `n`.
    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// The first environment (every one has the same scenario and spaces).
    pub fn single(&self) -> &MergeEnv {
        &self.envs[0]
    }

    /// Resets environment `i` with `seeds[i]`.
    pub fn reset(&mut self, seeds: &[u64]) -> Result<(), VecEnvError> {
        self.check_seeds(seeds)?;
        for (i, env) in self.envs.iter_mut().enumerate() {
            self.infos[i] = env.reset(seeds[i]);
            self.needs_reset[i] = false;
            self.rewards[i] = 0.0;
            self.terminated[i] = false;
            self.truncated[i] = false;
            self.ended[i] = false;
        }
        self.started = true;
        self.gather_observations();
        Ok(())
    }

    /// Which environments the next step resets (their episode ended on the last step).
    pub fn pending_resets(&self) -> &[bool] {
        &self.needs_reset
    }

    /// Steps environment `i` with row `i` of `actions` (row-major `(n, 2)`). With `NEXT_STEP`,
    /// an environment whose episode ended on the last step is reset with `reset_seeds[i]`
    /// instead (`reset_seeds` is needed then); with `SAME_STEP`, one whose episode ends in this
    /// step is reset right after it with `reset_seeds[i]` (needed on every step: the seed each
    /// would use; only those of ended episodes are used). Every action is checked before
    /// anything moves, so an error changes no state.
    pub fn step(&mut self, actions: &[f64], reset_seeds: Option<&[u64]>) -> Result<(), VecEnvError> {
        let n = self.envs.len();
        if !self.started {
            return Err(VecEnvError::NotReset);
        }
        if actions.len() != n * ACTION_DIM {
            return Err(VecEnvError::Actions {
                envs: n,
                got: actions.len(),
            });
        }
        let any_reset = self.needs_reset.iter().any(|&r| r);
        let seeds = match reset_seeds {
            Some(s) => {
                self.check_seeds(s)?;
                s
            }
            None if any_reset || self.autoreset == Autoreset::SameStep => {
                return Err(VecEnvError::Seeds { expected: n, got: 0 })
            }
            None => &[],
        };
        for (i, row) in actions.chunks_exact(ACTION_DIM).enumerate() {
            if !self.needs_reset[i] {
                self.envs[i]
                    .decode(row)
                    .map_err(|source| VecEnvError::Action { env: i, source })?;
            }
        }
        let same_step = self.autoreset == Autoreset::SameStep;
        let obs_len = self.envs[0].observation().len();
        self.envs
            .par_iter_mut()
            .zip(self.needs_reset.par_iter_mut())
            .zip(actions.par_chunks_exact(ACTION_DIM))
            .zip(self.infos.par_iter_mut())
            .zip(self.rewards.par_iter_mut())
            .zip(self.terminated.par_iter_mut().zip(self.truncated.par_iter_mut()))
            .zip(
                self.ended
                    .par_iter_mut()
                    .zip(self.final_infos.par_iter_mut())
                    .zip(self.final_observations.par_chunks_exact_mut(obs_len)),
            )
            .enumerate()
            .for_each(
                |(i, ((((((env, reset), row), info), reward), (term, trunc)), ((ended, final_info), final_obs)))| {
                    *ended = false;
                    if *reset {
                        *reset = false;
                        *info = env.reset(seeds[i]);
                        (*reward, *term, *trunc) = (0.0, false, false);
                    } else {
                        let out = env.step(row).expect("actions were checked and no env is done");
                        let done = out.terminated || out.truncated;
                        (*info, *reward, *term, *trunc) = (out.info, out.reward, out.terminated, out.truncated);
                        if done && same_step {
                            *ended = true;
                            final_obs.copy_from_slice(env.observation());
                            *final_info = out.info;
                            *info = env.reset(seeds[i]);
                        } else {
                            *reset = done;
                        }
                    }
                },
            );
        self.gather_observations();
        Ok(())
    }

    /// Stacked observations, row-major `(n, 1 + obs_vehicles, 4)`.
    pub fn observations(&self) -> &[f32] {
        &self.observations
    }

    /// Reward of each environment in the last step (0 for one that was reset in it).
    pub fn rewards(&self) -> &[f64] {
        &self.rewards
    }

    /// Whether each environment's episode terminated in the last step (false for one that was
    /// reset in it).
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }

    /// Whether each environment's episode hit the time limit in the last step (false for one
    /// that was reset in it).
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// The info of every environment after the last reset or step (with `SAME_STEP`, that of
    /// the new episode for one that ended in the step).
    pub fn infos(&self) -> &[Info] {
        &self.infos
    }

    /// The autoreset mode.
    pub fn autoreset(&self) -> Autoreset {
        self.autoreset
    }

    /// With `SAME_STEP`: which environments ended their episode in the last step (and were
    /// reset in it); always false with `NEXT_STEP`.
    pub fn ended(&self) -> &[bool] {
        &self.ended
    }

    /// With `SAME_STEP`: the last observation of each episode that ended in the last step, rows
    /// as in [`VecMergeEnv::observations`] (stale for the others).
    pub fn final_observations(&self) -> &[f32] {
        &self.final_observations
    }

    /// With `SAME_STEP`: the last info of each episode that ended in the last step (stale for
    /// the others).
    pub fn final_infos(&self) -> &[Info] {
        &self.final_infos
    }

    fn check_seeds(&self, seeds: &[u64]) -> Result<(), VecEnvError> {
        if seeds.len() == self.envs.len() {
            Ok(())
        } else {
            Err(VecEnvError::Seeds {
                expected: self.envs.len(),
                got: seeds.len(),
            })
        }
    }

    fn gather_observations(&mut self) {
        let len = self.envs[0].observation().len();
        for (env, out) in self.envs.iter().zip(self.observations.chunks_exact_mut(len)) {
            out.copy_from_slice(env.observation());
        }
    }
}
