//! Episodes in a simulator this project did not write (highway-env, driven from the Python
//! package): the other simulator moves its vehicles and reports them each step; the harness
//! keeps the coordinator's view ([`ObservedTraffic`]), asks the policy for its command and
//! measures the episode into the same [`EpisodeRow`] as [`crate::run_episode`]; or, for data
//! collection, drives the CAV by the behaviour policy and records the HDVs' trajectories.

use confmerge_baselines::{Command, MergePolicy};
use confmerge_env::{CavState, ObservedTraffic, ScenarioConfig, StepEvents, World};
use confmerge_predict::{BehaviourPolicy, Dataset, Trajectory, TrajectoryRecorder};

use crate::episode::{episode_row, Author, Ending, StepMeter};
use crate::{EpisodeRow, HarnessError};

/// The starting state of episode `seed` in our world for scenario `cfg`: the CAV's position
/// and speed on the ramp and the platoon's positions and speeds (front first). Another
/// simulator that starts from it runs the same episode's traffic under its own drivers.
pub fn starting_state(cfg: &ScenarioConfig, seed: u64) -> Result<StartingState, HarnessError> {
    let mut world = World::new(cfg.clone()).map_err(confmerge_env::EnvError::from)?;
    world.reset(seed);
    let t = world.traffic();
    Ok(StartingState {
        cav: (t.cav.p, t.cav.v),
        hdv_p: t.hdv_p.to_vec(),
        hdv_v: t.hdv_v.to_vec(),
    })
}

/// See [`starting_state`].
#[derive(Clone, Debug, PartialEq)]
pub struct StartingState {
    /// The CAV's position and speed.
    pub cav: (f64, f64),
    /// HDV positions, front first, m.
    pub hdv_p: Vec<f64>,
    /// HDV speeds, m/s.
    pub hdv_v: Vec<f64>,
}

/// Who drives the CAV in an external episode.
enum Driver {
    /// A merge policy, measured.
    Policy(Box<dyn MergePolicy>),
    /// The data-collection behaviour policy, whose episodes are recorded.
    Behaviour(Box<(BehaviourPolicy, TrajectoryRecorder)>),
}

/// One episode in another simulator. Per step: [`ExternalEpisode::command`], the other
/// simulator applies it (its ego at [`ExternalEpisode::cav`] on the ramp, its lane change once
/// merged), then [`ExternalEpisode::advance`] with what it reports, until
/// [`ExternalEpisode::done`].
pub struct ExternalEpisode {
    observed: ObservedTraffic,
    driver: Driver,
    eps: f64,
    seed: u64,
    meter: StepMeter,
    pending: Option<Command>,
}

impl std::fmt::Debug for ExternalEpisode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let driver = match &self.driver {
            Driver::Policy(p) => p.name(),
            Driver::Behaviour(..) => "behaviour".into(),
        };
        f.debug_struct("ExternalEpisode")
            .field("driver", &driver)
            .field("seed", &self.seed)
            .field("step", &self.observed.step_index())
            .finish_non_exhaustive()
    }
}

impl ExternalEpisode {
    /// A measured episode of `policy` (at miscoverage `eps`, `NaN` without one) with episode
    /// seed `seed` in scenario `cfg`, starting from the CAV at `cav` (position, speed) on the
    /// ramp and the HDVs at `hdv_p`, `hdv_v` (front first). A privileged policy (the oracle)
    /// reads our world's hidden state and cannot run in another simulator.
    pub fn with_policy(
        cfg: ScenarioConfig,
        mut policy: Box<dyn MergePolicy>,
        (eps, seed): (f64, u64),
        cav: (f64, f64),
        (hdv_p, hdv_v): (&[f64], &[f64]),
    ) -> Result<Self, HarnessError> {
        if policy.privileged() {
            return Err(HarnessError::Privileged(policy.name()));
        }
        let observed = Self::start(cfg, cav, hdv_p, hdv_v)?;
        policy.reset(&observed.traffic());
        Ok(Self {
            observed,
            driver: Driver::Policy(policy),
            eps,
            seed,
            meter: StepMeter::new(),
            pending: None,
        })
    }

    /// Goes on to the next measured episode of the same policy, once this one is over: seed
    /// `seed` from the state `cav`, `hdv_p`, `hdv_v`. The policy is reset for it but keeps what
    /// it carries across episodes (an online bound's level, as a sweep cell's episodes do), so
    /// a cell run episode after episode in seed order gives our sweep's rows for such policies
    /// too. On an error (the episode is not over, a data-collection one, a rejected state)
    /// nothing changes.
    pub fn next(&mut self, seed: u64, cav: (f64, f64), (hdv_p, hdv_v): (&[f64], &[f64])) -> Result<(), HarnessError> {
        if !self.done() {
            return Err(HarnessError::Study("the episode is not over: finish it first".into()));
        }
        let Driver::Policy(policy) = &mut self.driver else {
            return Err(HarnessError::Study(
                "a data-collection episode has no policy to go on with".into(),
            ));
        };
        let observed = Self::start(self.observed.config().clone(), cav, hdv_p, hdv_v)?;
        policy.reset(&observed.traffic());
        self.observed = observed;
        self.seed = seed;
        self.meter = StepMeter::new();
        self.pending = None;
        Ok(())
    }

    /// A data-collection episode under the behaviour policy of episode `seed` (as the world's
    /// data sets are collected), recording the HDVs until every one has passed the last
    /// candidate or the time limit.
    pub fn with_behaviour(
        cfg: ScenarioConfig,
        seed: u64,
        cav: (f64, f64),
        (hdv_p, hdv_v): (&[f64], &[f64]),
    ) -> Result<Self, HarnessError> {
        let behaviour = BehaviourPolicy::new(seed, cfg.num_candidates);
        let observed = Self::start(cfg, cav, hdv_p, hdv_v)?;
        Ok(Self {
            observed,
            driver: Driver::Behaviour(Box::new((behaviour, TrajectoryRecorder::default()))),
            eps: f64::NAN,
            seed,
            meter: StepMeter::new(),
            pending: None,
        })
    }

    fn start(
        cfg: ScenarioConfig,
        cav: (f64, f64),
        hdv_p: &[f64],
        hdv_v: &[f64],
    ) -> Result<ObservedTraffic, HarnessError> {
        let mut observed = ObservedTraffic::new(cfg)?;
        observed.start(cav, hdv_p, hdv_v)?;
        Ok(observed)
    }

    /// The command for the current step (asked of the policy once per step; repeated calls
    /// return the same): the acceleration the CAV gets on the ramp (already within eqs.
    /// (2)-(3)) and whether it merges at the candidate it crosses in this step.
    pub fn command(&mut self) -> Result<Command, HarnessError> {
        if self.done() {
            return Err(HarnessError::EpisodeOver);
        }
        if let Some(cmd) = self.pending {
            return Ok(cmd);
        }
        let traffic = self.observed.traffic();
        let mut cmd = match &mut self.driver {
            Driver::Policy(policy) => policy.act(&traffic, None),
            Driver::Behaviour(collection) => {
                let (behaviour, recorder) = &mut **collection;
                recorder.record(&traffic);
                let (accel, merge) = behaviour.act(&traffic);
                Command {
                    accel,
                    merge,
                    target: None,
                }
            }
        };
        cmd.accel = self.observed.cav_accel_for(cmd.accel);
        self.pending = Some(cmd);
        Ok(cmd)
    }

    /// Ends the step under the pending command with what the other simulator reports after it:
    /// the merged CAV's position and speed (ignored on the ramp), every HDV's (in the order
    /// first reported, new ones appended) and whether it found a collision.
    pub fn advance(
        &mut self,
        merged_cav: (f64, f64),
        (hdv_p, hdv_v): (&[f64], &[f64]),
        collision: bool,
    ) -> Result<StepEvents, HarnessError> {
        let cmd = self.command()?;
        let before = self.observed.cav();
        let events = self
            .observed
            .advance((cmd.accel, cmd.merge), merged_cav, hdv_p, hdv_v, collision)?;
        self.pending = None;
        self.meter
            .record(&cmd, &before, &self.observed.traffic(), self.observed.merge_record());
        Ok(events)
    }

    /// Whether the episode is over: for a measured one when the world's would be (collision,
    /// failed merge, settled record, time limit); for data collection when every HDV has
    /// passed the last candidate or at the time limit.
    pub fn done(&self) -> bool {
        let at_limit = self.observed.step_index() >= self.observed.config().max_steps();
        match self.driver {
            Driver::Policy(_) => self.observed.terminated() || at_limit,
            Driver::Behaviour(..) => self.observed.all_hdvs_cleared() || at_limit,
        }
    }

    /// The CAV's state: where the other simulator places its ego while on the ramp.
    pub fn cav(&self) -> CavState {
        self.observed.cav()
    }

    /// The coordinator's view.
    pub fn observed(&self) -> &ObservedTraffic {
        &self.observed
    }

    /// What the measured episode's policy recorded so far (its plan events among them); `None`
    /// for data collection.
    pub fn diagnostics(&self) -> Option<&confmerge_baselines::Diagnostics> {
        match &self.driver {
            Driver::Policy(policy) => Some(policy.diagnostics()),
            Driver::Behaviour(..) => None,
        }
    }

    /// The measured episode's row (so far, if it is not over). `None` for data collection.
    pub fn row(&self) -> Option<EpisodeRow> {
        let Driver::Policy(policy) = &self.driver else {
            return None;
        };
        let traffic = self.observed.traffic();
        let merge = self.observed.merge_record();
        let ending = Ending {
            merge,
            collision: self.observed.collision(),
            at_fault: self.observed.collision()
                && crate::episode::cav_at_fault_in_view(&traffic, merge.map(|r| r.time)),
            failed_merge: self.observed.failed_merge(),
            truncated: self.observed.truncated(),
        };
        Some(episode_row(
            Author::policy(policy.as_ref(), self.eps, self.seed),
            &ending,
            &self.meter,
            &self.observed.traffic(),
        ))
    }

    /// The recorded HDV trajectories of a data-collection episode (each with the episode seed
    /// as its source); `None` for a measured episode.
    pub fn into_trajectories(self) -> Option<Vec<Trajectory>> {
        match self.driver {
            Driver::Behaviour(collection) => Some(collection.1.finish(&self.observed.traffic(), self.seed)),
            Driver::Policy(_) => None,
        }
    }
}

/// The trajectories of data-collection episodes in another simulator, as a [`Dataset`] over
/// the scenario's candidates and step: what [`Dataset::save`] writes for the trainer.
#[derive(Clone, Debug)]
pub struct RecordedData {
    dataset: Dataset,
}

impl RecordedData {
    /// An empty set for scenario `cfg`.
    pub fn new(cfg: &ScenarioConfig) -> Self {
        Self {
            dataset: Dataset {
                candidates: (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect(),
                dt: cfg.dt,
                trajectories: Vec::new(),
            },
        }
    }

    /// Whether `episode` can be added: a finished data-collection episode of this scenario.
    pub fn check(&self, episode: &ExternalEpisode) -> Result<(), HarnessError> {
        let cfg = episode.observed.config();
        let candidates: Vec<f64> = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
        if cfg.dt != self.dataset.dt || candidates != self.dataset.candidates {
            return Err(HarnessError::Study(
                "the episode is of another scenario than the data set".into(),
            ));
        }
        if matches!(episode.driver, Driver::Policy(_)) {
            return Err(HarnessError::Study("a measured episode records no trajectories".into()));
        }
        if !episode.done() {
            return Err(HarnessError::Study(
                "the episode is not over: its trajectories would be cut short".into(),
            ));
        }
        Ok(())
    }

    /// Adds a finished data-collection episode's trajectories ([`RecordedData::check`]);
    /// returns how many it had.
    pub fn add(&mut self, episode: ExternalEpisode) -> Result<usize, HarnessError> {
        self.check(&episode)?;
        let trajectories = episode.into_trajectories().expect("checked: a data-collection episode");
        let n = trajectories.len();
        self.dataset.trajectories.extend(trajectories);
        Ok(n)
    }

    /// Adds the trajectories of `other` (another process's share, say, possibly none), which
    /// must be over the same candidates and step, each one well formed.
    pub fn extend(&mut self, other: Dataset) -> Result<(), HarnessError> {
        if other.dt != self.dataset.dt || other.candidates != self.dataset.candidates {
            return Err(HarnessError::Study("the data set is of another scenario".into()));
        }
        for (i, t) in other.trajectories.iter().enumerate() {
            t.validate(i, other.num_candidates())?;
        }
        self.dataset.trajectories.extend(other.trajectories);
        Ok(())
    }

    /// The data set so far.
    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }
}
