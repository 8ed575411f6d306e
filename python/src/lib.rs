//! Thin pyo3 layer: conversions and errors only; every piece of logic lives in the Rust crates.

use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use confmerge_bench::{Column, HarnessError, Toolbox};

mod predictor;
use confmerge_env::{render_rgb, Info, MergeEnv, RenderOptions, ScenarioConfig};

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Harness errors as the exceptions a Python user expects: a missing file is `FileNotFoundError`
/// (`OSError`), anything else about the input a `ValueError`.
fn harness_error(e: HarnessError) -> PyErr {
    let missing = match &e {
        HarnessError::Predict(confmerge_predict::PredictError::Io { source, .. }) => {
            source.kind() == std::io::ErrorKind::NotFound
        }
        HarnessError::CalibrationRead { source, .. } => source.kind() == std::io::ErrorKind::NotFound,
        HarnessError::MissingModel { .. } => true,
        _ => false,
    };
    if missing {
        pyo3::exceptions::PyFileNotFoundError::new_err(e.to_string())
    } else if matches!(e, HarnessError::Write { .. }) {
        pyo3::exceptions::PyOSError::new_err(e.to_string())
    } else {
        value_error(e)
    }
}

fn config_from_json(config_json: &str) -> PyResult<ScenarioConfig> {
    ScenarioConfig::from_json_str(config_json).map_err(value_error)
}

fn info_dict<'py>(py: Python<'py>, info: &Info) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("time", info.time)?;
    d.set_item("step", info.step)?;
    d.set_item("merged", info.merged)?;
    // Values that do not exist yet are left out (NaN would make equal infos compare unequal).
    if info.merged {
        d.set_item("merge_time", info.merge_time)?;
        d.set_item("merge_candidate", info.merge_candidate)?;
    }
    if info.settled {
        d.set_item("min_headway", info.min_headway)?;
    }
    d.set_item("violation", info.violation)?;
    d.set_item("collision", info.collision)?;
    d.set_item("failed_merge", info.failed_merge)?;
    d.set_item("settled", info.settled)?;
    d.set_item("cav_position", info.cav_position)?;
    d.set_item("cav_speed", info.cav_speed)?;
    d.set_item("cav_accel", info.cav_accel)?;
    d.set_item("num_hdvs", info.num_hdvs)?;
    let rewards = PyDict::new(py);
    for (name, value) in confmerge_env::RewardTerms::NAMES.iter().zip(info.rewards.values()) {
        rewards.set_item(*name, value)?;
    }
    d.set_item("rewards", rewards)?;
    Ok(d)
}

/// Rows as a dict of columns (numpy arrays; text as lists), one per field (of `EpisodeRow`,
/// `SummaryRow`, `PairedRow`).
fn columns_dict<'py, T: serde::Serialize>(py: Python<'py>, rows: &[T]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (name, column) in confmerge_bench::columns(rows).map_err(value_error)? {
        match column {
            Column::Bool(v) => d.set_item(name, PyArray1::from_vec(py, v))?,
            Column::Int(v) => d.set_item(name, PyArray1::from_vec(py, v))?,
            Column::UInt(v) => d.set_item(name, PyArray1::from_vec(py, v))?,
            Column::Float(v) => d.set_item(name, PyArray1::from_vec(py, v))?,
            Column::Text(v) => d.set_item(name, v)?,
        }
    }
    Ok(d)
}

/// The presentation options from their Python names.
fn env_options(observation: &str, clip_actions: bool) -> PyResult<confmerge_env::EnvOptions> {
    Ok(confmerge_env::EnvOptions {
        observation: confmerge_env::ObservationKind::parse(observation).map_err(value_error)?,
        clip_actions,
    })
}

/// One merge environment (see `confmerge.RampMergeEnv` for the Gymnasium face).
#[pyclass(module = "confmerge._confmerge")]
struct Env {
    inner: MergeEnv,
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (config_json, observation="raw", clip_actions=true))]
    fn new(config_json: &str, observation: &str, clip_actions: bool) -> PyResult<Self> {
        let options = env_options(observation, clip_actions)?;
        Ok(Self {
            inner: MergeEnv::with_options(config_from_json(config_json)?, options).map_err(value_error)?,
        })
    }

    /// Observation shape `(rows, features)`.
    #[getter]
    fn observation_shape(&self) -> (usize, usize) {
        let s = self.inner.observation_space().shape;
        (s[0], s[1])
    }

    /// Symmetric bound of the observation box.
    #[getter]
    fn observation_bound(&self) -> f64 {
        self.inner.observation_space().high
    }

    #[getter]
    fn max_steps(&self) -> usize {
        self.inner.config().max_steps()
    }

    fn reset<'py>(&mut self, py: Python<'py>, seed: u64) -> PyResult<(Bound<'py, PyArray2<f32>>, Bound<'py, PyDict>)> {
        let info = self.inner.reset(seed);
        Ok((self.obs(py)?, info_dict(py, &info)?))
    }

    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<(Bound<'py, PyArray2<f32>>, f64, bool, bool, Bound<'py, PyDict>)> {
        let a = action.as_slice().map_err(value_error)?;
        let out = self.inner.step(a).map_err(|e| match e {
            confmerge_env::ActionError::NeedsReset => PyRuntimeError::new_err(e.to_string()),
            other => value_error(other),
        })?;
        Ok((
            self.obs(py)?,
            out.reward,
            out.terminated,
            out.truncated,
            info_dict(py, &out.info)?,
        ))
    }

    /// A frame (`confmerge_env::render_rgb`), with the plan `policy` made at the step just taken.
    #[pyo3(signature = (width, height, span, show_modes, policy=None))]
    fn render<'py>(
        &self,
        py: Python<'py>,
        width: usize,
        height: usize,
        span: f64,
        show_modes: bool,
        policy: Option<&Policy>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let options = RenderOptions {
            width,
            height,
            span,
            show_modes,
        };
        if let Some(p) = policy {
            check_scenario(&p.config, self)?;
        }
        let overlay = policy.and_then(|p| p.lock().diagnostics().overlay());
        let img = render_rgb(self.inner.world(), &options, overlay.as_ref()).map_err(value_error)?;
        PyArray1::from_vec(py, img).reshape([height, width, 3])
    }
}

impl Env {
    fn obs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let (r, c) = self.observation_shape();
        PyArray1::from_slice(py, self.inner.observation()).reshape([r, c])
    }
}

/// `num_envs` environments stepped together in Rust (`confmerge_env::VecMergeEnv`: rayon, GIL
/// released, NEXT_STEP autoreset).
#[pyclass(module = "confmerge._confmerge")]
struct VecEnv {
    inner: confmerge_env::VecMergeEnv,
}

fn vec_error(e: confmerge_env::VecEnvError) -> PyErr {
    match e {
        confmerge_env::VecEnvError::NotReset => PyRuntimeError::new_err(e.to_string()),
        other => value_error(other),
    }
}

#[pymethods]
impl VecEnv {
    /// `same_step`: Gymnasium's `SAME_STEP` autoreset instead of `NEXT_STEP`.
    #[new]
    #[pyo3(signature = (config_json, num_envs, same_step=false, observation="raw", clip_actions=true))]
    fn new(
        config_json: &str,
        num_envs: usize,
        same_step: bool,
        observation: &str,
        clip_actions: bool,
    ) -> PyResult<Self> {
        let mode = if same_step {
            confmerge_env::Autoreset::SameStep
        } else {
            confmerge_env::Autoreset::NextStep
        };
        let options = env_options(observation, clip_actions)?;
        Ok(Self {
            inner: confmerge_env::VecMergeEnv::with_options(config_from_json(config_json)?, num_envs, mode, options)
                .map_err(vec_error)?,
        })
    }

    /// With `SAME_STEP`: per env, `None`, or the last observation and info of the episode
    /// that ended in the last step (the info as the single env gives it).
    fn final_steps<'py>(&self, py: Python<'py>) -> PyResult<Vec<Option<FinalStep<'py>>>> {
        let s = self.inner.single().observation_space().shape;
        let len = s[0] * s[1];
        let obs = self.inner.final_observations();
        self.inner
            .ended()
            .iter()
            .enumerate()
            .map(|(i, &ended)| {
                if !ended {
                    return Ok(None);
                }
                let o = PyArray1::from_slice(py, &obs[i * len..(i + 1) * len]).reshape([s[0], s[1]])?;
                Ok(Some((o, info_dict(py, &self.inner.final_infos()[i])?)))
            })
            .collect()
    }

    /// Resets env `i` with `seeds[i]`; returns the stacked observations.
    fn reset<'py>(&mut self, py: Python<'py>, seeds: Vec<u64>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        self.inner.reset(&seeds).map_err(vec_error)?;
        self.observations(py)
    }

    /// Steps every env with `actions[i]` (shape `(num_envs, 2)`), resetting with
    /// `reset_seeds[i]` those whose episode ended on the last step. Returns observations,
    /// rewards, terminated, truncated; `info()` gives the infos.
    #[allow(clippy::type_complexity)]
    #[pyo3(signature = (actions, reset_seeds=None))]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f64>,
        reset_seeds: Option<Vec<u64>>,
    ) -> PyResult<(
        Bound<'py, PyArray3<f32>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
    )> {
        let shape = actions.shape();
        let n = self.inner.num_envs();
        if shape != [n, confmerge_env::ACTION_DIM] {
            return Err(PyValueError::new_err(format!(
                "actions must have shape ({n}, 2), got {shape:?}"
            )));
        }
        let a = actions.as_slice().map_err(value_error)?;
        let inner = &mut self.inner;
        py.detach(|| inner.step(a, reset_seeds.as_deref())).map_err(vec_error)?;
        Ok((
            self.observations(py)?,
            PyArray1::from_slice(py, self.inner.rewards()),
            PyArray1::from_slice(py, self.inner.terminated()),
            PyArray1::from_slice(py, self.inner.truncated()),
        ))
    }

    /// Which envs reset on the next step.
    fn pending_resets(&self) -> Vec<bool> {
        self.inner.pending_resets().to_vec()
    }

    /// Infos as a dict of arrays.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let infos = self.inner.infos();
        macro_rules! column {
            ($name:literal, $field:ident) => {
                d.set_item(
                    $name,
                    PyArray1::from_vec(py, infos.iter().map(|i| i.$field).collect()),
                )?;
            };
        }
        column!("time", time);
        column!("step", step);
        column!("merged", merged);
        column!("merge_time", merge_time);
        column!("merge_candidate", merge_candidate);
        column!("min_headway", min_headway);
        column!("violation", violation);
        column!("collision", collision);
        column!("failed_merge", failed_merge);
        column!("settled", settled);
        column!("cav_position", cav_position);
        column!("cav_speed", cav_speed);
        column!("cav_accel", cav_accel);
        column!("num_hdvs", num_hdvs);
        let rewards = PyDict::new(py);
        for (k, name) in confmerge_env::RewardTerms::NAMES.iter().enumerate() {
            rewards.set_item(
                *name,
                PyArray1::from_vec(py, infos.iter().map(|i| i.rewards.values()[k]).collect()),
            )?;
        }
        d.set_item("rewards", rewards)?;
        Ok(d)
    }
}

/// The last observation and info of an episode that ended in a `SAME_STEP` step.
type FinalStep<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyDict>);

impl VecEnv {
    fn observations<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let s = self.inner.single().observation_space().shape;
        PyArray1::from_slice(py, self.inner.observations()).reshape([self.inner.num_envs(), s[0], s[1]])
    }
}

/// The reference model and calibration of the `paper` scenario (command 1's `results/`),
/// embedded so that the wheel works without a checkout (`calibration.bin`: the calibration set,
/// see `CalibrationTable::to_compact`).
const REFERENCE_MODEL: &str = include_str!("../../results/model.json");
const REFERENCE_CALIBRATION: &[u8] = include_bytes!("../../results/calibration.bin");

/// A trained model and its calibration, loaded from a `reproduce` output folder (or the
/// embedded reference when none is given).
#[pyclass(module = "confmerge._confmerge")]
struct Tools {
    inner: Toolbox,
    /// A Python predictor's first error (`with_predictor`); never set for the LSTM.
    errors: predictor::PredictorErrors,
}

#[pymethods]
impl Tools {
    #[new]
    #[pyo3(signature = (model_dir, config_json, shift=false))]
    fn new(model_dir: Option<&str>, config_json: &str, shift: bool) -> PyResult<Self> {
        confmerge_bench::check_threads().map_err(harness_error)?;
        let cfg = config_from_json(config_json)?;
        let inner = match model_dir {
            Some(dir) => Toolbox::load_for(cfg, std::path::Path::new(dir), shift),
            None => Toolbox::from_embedded(cfg, REFERENCE_MODEL, REFERENCE_CALIBRATION, shift),
        };
        Ok(Self {
            inner: inner.map_err(harness_error)?,
            errors: Default::default(),
        })
    }

    /// The tools from a model file's text and a calibration file's bytes (what a `reproduce`
    /// folder holds), checked as `model_dir` loading checks them; for workers that get the
    /// files through Ray's object store. `model_dir` is the folder they were read from (`None`:
    /// the embedded reference files), named in errors.
    #[staticmethod]
    #[pyo3(signature = (model_json, calibration, config_json, shift=false, model_dir=None))]
    fn from_files(
        model_json: &str,
        calibration: &[u8],
        config_json: &str,
        shift: bool,
        model_dir: Option<&str>,
    ) -> PyResult<Self> {
        confmerge_bench::check_threads().map_err(harness_error)?;
        let cfg = config_from_json(config_json)?;
        let inner = match model_dir {
            Some(dir) => {
                let dir = std::path::Path::new(dir);
                let (model, calibration_file) = (dir.join("model.json"), dir.join("calibration.bin"));
                Toolbox::from_bytes(
                    cfg,
                    (model_json, &model.display().to_string()),
                    (calibration, &calibration_file.display().to_string()),
                    shift,
                )
            }
            None => Toolbox::from_embedded(cfg, model_json, calibration, shift),
        };
        Ok(Self {
            inner: inner.map_err(harness_error)?,
            errors: Default::default(),
        })
    }

    /// Tools whose planners predict with `predictor` (a Python `confmerge.Predictor`) and its
    /// `calibration` (`confmerge.calibrate`), in scenario `config_json`; `identity` names the
    /// predictor in fingerprints.
    #[staticmethod]
    fn with_predictor(
        py: Python<'_>,
        predictor: Py<PyAny>,
        calibration: &Calibration,
        config_json: &str,
        identity: &str,
    ) -> PyResult<Self> {
        let cfg = config_from_json(config_json)?;
        let (predictor, errors) = predictor::any_predictor(py, predictor, &cfg, REFERENCE_MODEL)?;
        let inner =
            Toolbox::with_predictor(cfg, predictor, calibration.inner.clone(), identity).map_err(harness_error)?;
        Ok(Self { inner, errors })
    }

    /// Whether policy `name` carries what it learns from one episode into the next (its
    /// episodes then run in seed order within a cell).
    fn learns(&self, name: &str, eps: f64) -> PyResult<bool> {
        Ok(self
            .inner
            .policy_with(name, Some(eps), &[])
            .map_err(harness_error)?
            .learns())
    }

    /// Whether policy `name` reads the simulator's hidden state (the oracle): it cannot run in
    /// another simulator.
    fn privileged(&self, name: &str, eps: f64) -> PyResult<bool> {
        Ok(self
            .inner
            .policy_with(name, Some(eps), &[])
            .map_err(harness_error)?
            .privileged())
    }

    /// Set for a shift study: which scenario the model was made for and where it is deployed.
    #[getter]
    fn shift(&self) -> Option<String> {
        self.inner.shift.clone()
    }

    /// Builds policy `name` at miscoverage `eps` with parameters `params` over its defaults.
    #[pyo3(signature = (name, eps, params=Vec::new()))]
    fn policy(&self, name: &str, eps: f64, params: Vec<(String, f64)>) -> PyResult<Policy> {
        Ok(Policy {
            inner: std::sync::Mutex::new(
                self.inner
                    .policy_with(name, Some(eps), &params)
                    .map_err(harness_error)?,
            ),
            config: self.inner.config.clone(),
            errors: self.errors.clone(),
        })
    }

    /// One episode of policy `name` on episode seed `seed` as a GIF at `path`
    /// (`confmerge_bench::write_episode_video`); returns the frame count and the episode row as JSON.
    #[pyo3(signature = (name, eps, params, seed, path, fps, width, height, span, show_modes))]
    fn video(
        &self,
        py: Python<'_>,
        name: &str,
        eps: f64,
        params: Vec<(String, f64)>,
        seed: u64,
        path: &str,
        fps: f64,
        width: usize,
        height: usize,
        span: f64,
        show_modes: bool,
    ) -> PyResult<(usize, String)> {
        let options = confmerge_bench::VideoOptions {
            render: RenderOptions {
                width,
                height,
                span,
                show_modes,
            },
            fps,
        };
        let tools = &self.inner;
        let (row, frames) = py
            .detach(|| {
                confmerge_bench::write_episode_video(
                    tools,
                    name,
                    Some(eps),
                    &params,
                    seed,
                    &options,
                    std::path::Path::new(path),
                )
            })
            .map_err(harness_error)?;
        self.errors.check()?;
        Ok((frames, serde_json::to_string(&row).expect("serialises")))
    }

    /// An episode of policy `name` in another simulator (`confmerge.highway`) with episode seed
    /// `seed`, from the CAV at `cav` (position, speed) and the HDVs at `hdv_p`, `hdv_v` (front first).
    #[pyo3(signature = (name, eps, params, seed, cav, hdv_p, hdv_v))]
    #[allow(clippy::too_many_arguments)]
    fn external_episode(
        &self,
        name: &str,
        eps: f64,
        params: Vec<(String, f64)>,
        seed: u64,
        cav: (f64, f64),
        hdv_p: Vec<f64>,
        hdv_v: Vec<f64>,
    ) -> PyResult<ExternalEpisode> {
        if self.errors.is_python() {
            return Err(value_error(
                "a Python predictor drives our world's episodes (make_policy, sweep, evaluate), not another simulator's",
            ));
        }
        let policy = self
            .inner
            .policy_with(name, Some(eps), &params)
            .map_err(harness_error)?;
        let eps = if Toolbox::uses_eps(name) { eps } else { f64::NAN };
        let inner = confmerge_bench::ExternalEpisode::with_policy(
            self.inner.config.clone(),
            policy,
            (eps, seed),
            cav,
            (&hdv_p, &hdv_v),
        )
        .map_err(harness_error)?;
        Ok(ExternalEpisode::new(inner))
    }

    /// The fingerprint an agent's cached rows are kept under (`confmerge_bench::agent_fingerprint`).
    fn agent_fingerprint(&self, setup: &str) -> String {
        confmerge_bench::agent_fingerprint(&self.inner, setup)
    }

    /// The scenario's configuration as JSON.
    #[getter]
    fn config_json(&self) -> String {
        serde_json::to_string(&self.inner.config).expect("a config serialises")
    }

    /// A conformal safety shield with the planner of bound `bound` at `eps` as its guard.
    fn shield(&self, bound: &str, eps: f64) -> PyResult<Shield> {
        Ok(Shield {
            inner: std::sync::Mutex::new(self.inner.shield(bound, eps).map_err(harness_error)?),
            config: self.inner.config.clone(),
            errors: self.errors.clone(),
        })
    }

    /// Closed-loop sweep: every policy x eps x `seeds` episodes (rayon, GIL released); the
    /// episode table as a dict of columns, one per field of the Rust `EpisodeRow`.
    fn sweep<'py>(
        &self,
        py: Python<'py>,
        policies: Vec<String>,
        eps: Vec<f64>,
        seeds: Vec<u64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let tools = &self.inner;
        let rows = py.detach(|| confmerge_bench::sweep_episodes(tools, &policies, &eps, &seeds));
        self.errors.check()?;
        columns_dict(py, &rows.map_err(harness_error)?)
    }
}

/// The embedded reference model (text) and calibration (bytes).
#[pyfunction]
fn reference_files(py: Python<'_>) -> (&'static str, Bound<'_, pyo3::types::PyBytes>) {
    (REFERENCE_MODEL, pyo3::types::PyBytes::new(py, REFERENCE_CALIBRATION))
}

/// The registry of policies: name, description, whether it takes eps, and its parameters
/// (name, default, description).
#[pyfunction]
#[allow(clippy::type_complexity)]
fn policies() -> Vec<(String, String, bool, Vec<(String, f64, String)>)> {
    confmerge_baselines::POLICIES
        .iter()
        .map(|p| {
            (
                p.name.to_string(),
                p.description.to_string(),
                p.uses_eps,
                p.params
                    .iter()
                    .map(|q| (q.name.to_string(), q.default, q.description.to_string()))
                    .collect(),
            )
        })
        .collect()
}

/// A merge policy; `act(env)` reads the coordinator's view of `env` (every vehicle's position
/// and speed, as the paper's CAV gets it) and returns the action for `env.step`.
#[pyclass(module = "confmerge._confmerge")]
struct Policy {
    // A policy keeps per-episode state; the mutex makes the object shareable as Python requires.
    inner: std::sync::Mutex<Box<dyn confmerge_baselines::MergePolicy>>,
    /// The scenario it was built for: its model, bounds and buffers are sized for it.
    config: ScenarioConfig,
    /// Its Python predictor's first error, raised after the call that met it.
    errors: predictor::PredictorErrors,
}

impl Policy {
    fn lock(&self) -> std::sync::MutexGuard<'_, Box<dyn confmerge_baselines::MergePolicy>> {
        self.inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn check_env(&self, env: &Env) -> PyResult<()> {
        check_scenario(&self.config, env)
    }
}

#[pymethods]
impl Policy {
    #[getter]
    fn name(&self) -> String {
        self.lock().name()
    }

    /// Starts an episode; call right after `env.reset`.
    fn reset(&mut self, env: &Env) -> PyResult<()> {
        self.check_env(env)?;
        self.lock().reset(&env.inner.world().traffic());
        self.errors.check()
    }

    /// The action `[accel, merge]` in `[-1, 1]` for the current state of `env`.
    /// The env keeps the command beside the action (`MergeEnv::encode_command`): stepping with
    /// this action executes the command exactly, as the Rust harness does.
    fn act<'py>(&mut self, py: Python<'py>, mut env: PyRefMut<'_, Env>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.check_env(&env)?;
        let world = env.inner.world();
        let mut policy = self.lock();
        let privileged = policy.privileged();
        let cmd = policy.act(&world.traffic(), privileged.then_some(world));
        self.errors.check()?;
        Ok(PyArray1::from_slice(
            py,
            &env.inner.encode_command(cmd.accel, cmd.merge, cmd.target),
        ))
    }

    /// Steps where no plan existed so far this episode.
    #[getter]
    fn infeasible_steps(&self) -> usize {
        self.lock().diagnostics().infeasible_steps
    }
}

/// A conformal safety shield (`confmerge_baselines::Shield`): `filter(env, action)` returns the
/// action to execute and whether the shield replaced the agent's.
#[pyclass(module = "confmerge._confmerge")]
struct Shield {
    inner: std::sync::Mutex<confmerge_baselines::Shield>,
    /// The scenario its guard was built for.
    config: ScenarioConfig,
    /// Its guard's Python predictor's first error.
    errors: predictor::PredictorErrors,
}

impl Shield {
    fn lock(&self) -> std::sync::MutexGuard<'_, confmerge_baselines::Shield> {
        self.inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

#[pymethods]
impl Shield {
    /// Starts an episode; call right after `env.reset`.
    fn reset(&mut self, env: &Env) -> PyResult<()> {
        check_scenario(&self.config, env)?;
        self.lock().reset(&env.inner.world().traffic());
        self.errors.check()
    }

    /// The action to execute in place of `action` (`[accel, merge]` in `[-1, 1]`), and whether
    /// the shield replaced it; call once per step, before `env.step`.
    fn filter<'py>(
        &mut self,
        py: Python<'py>,
        mut env: PyRefMut<'_, Env>,
        action: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, bool)> {
        check_scenario(&self.config, &env)?;
        let a = action.as_slice().map_err(value_error)?;
        // Decoded as the env will decode it (clipped unless the env was made strict).
        let (accel, merge, target) = env.inner.decode_command(a).map_err(value_error)?;
        let proposed = confmerge_baselines::Command { accel, merge, target };
        let (cmd, acted) = self.lock().filter(&env.inner.world().traffic(), proposed);
        self.errors.check()?;
        let out = if acted {
            // Kept beside its action, as a policy's command is: executed exactly.
            env.inner.encode_command(cmd.accel, cmd.merge, cmd.target)
        } else {
            [a[0], a[1]]
        };
        Ok((PyArray1::from_slice(py, &out), acted))
    }

    /// Whether its bound learns across episodes (adaptive): its episodes must run in order.
    #[getter]
    fn learns(&self) -> bool {
        self.lock().learns()
    }

    /// Steps the shield replaced so far this episode.
    #[getter]
    fn interventions(&self) -> usize {
        self.lock().diagnostics().shield_interventions
    }
}

/// An outside agent's evaluation over episode seeds: `num_envs` envs, each running the next
/// seed when its episode ends, measured by `confmerge_bench::AgentEpisode` (the harness's rows).
/// The Python loop asks for the running slots' observations and answers with their actions.
#[pyclass(module = "confmerge._confmerge")]
struct Evaluation {
    envs: Vec<Py<Env>>,
    // An episode's shield holds its predictor's state; the mutex makes the object shareable as
    // Python requires (`&mut self` methods reach it without locking).
    slots: std::sync::Mutex<Vec<confmerge_bench::AgentEpisode>>,
    /// Per slot, the index (into `seeds`) of the episode it runs.
    running: Vec<Option<usize>>,
    seeds: Vec<u64>,
    next: usize,
    rows: Vec<Option<confmerge_bench::EpisodeRow>>,
    /// Rows written so far.
    finished: usize,
    /// The shield's Python predictor's first error.
    errors: predictor::PredictorErrors,
    config: ScenarioConfig,
    obs_shape: (usize, usize),
}

#[pymethods]
impl Evaluation {
    /// Agent `name` on `seeds` over `num_envs` envs of scenario `config_json` with the env
    /// options `observation` and `clip_actions`, behind a shield of bound `shield` at `eps` made
    /// from `tools` if given (the tools must be of the same scenario); `eps` is recorded in the
    /// rows (NaN for none).
    #[new]
    #[pyo3(signature = (config_json, name, eps, seeds, num_envs, observation, clip_actions, tools=None, shield=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        config_json: &str,
        name: &str,
        eps: f64,
        seeds: Vec<u64>,
        num_envs: usize,
        observation: &str,
        clip_actions: bool,
        tools: Option<&Tools>,
        shield: Option<&str>,
    ) -> PyResult<Self> {
        confmerge_bench::check_agent_name(name).map_err(harness_error)?;
        if seeds.len() > confmerge_bench::MAX_SEEDS {
            return Err(harness_error(HarnessError::TooManySeeds {
                seeds: seeds.len(),
                limit: confmerge_bench::MAX_SEEDS,
            }));
        }
        if num_envs == 0 || num_envs > confmerge_bench::MAX_AGENT_ENVS {
            return Err(value_error(format!(
                "num_envs must be 1 to {}, got {num_envs}",
                confmerge_bench::MAX_AGENT_ENVS
            )));
        }
        let config = config_from_json(config_json)?;
        let guard = match (shield, tools) {
            (Some(_), None) => {
                return Err(value_error(
                    "a shield needs the tools (model and calibration) it is made from",
                ))
            }
            (Some(bound), Some(tools)) if tools.inner.config == config => Some((bound, &tools.inner)),
            (Some(_), Some(_)) => {
                return Err(value_error(
                    "the shield's tools are of another scenario than the evaluation",
                ))
            }
            (None, _) => None,
        };
        let options = env_options(observation, clip_actions)?;
        let count = num_envs.min(seeds.len()).max(1);
        let mut envs = Vec::with_capacity(count);
        let mut slots = Vec::with_capacity(count);
        for _ in 0..count {
            let env = MergeEnv::with_options(config.clone(), options).map_err(value_error)?;
            envs.push(Py::new(py, Env { inner: env })?);
            let shield = match guard {
                Some((bound, tools)) => Some(tools.shield(bound, eps).map_err(harness_error)?),
                None => None,
            };
            slots.push(confmerge_bench::AgentEpisode::new(name, eps, shield));
        }
        let obs_shape = envs[0].borrow(py).observation_shape();
        Ok(Self {
            running: vec![None; count],
            rows: vec![None; seeds.len()],
            finished: 0,
            errors: tools.map(|t| t.errors.clone()).unwrap_or_default(),
            envs,
            slots: std::sync::Mutex::new(slots),
            seeds,
            next: 0,
            config,
            obs_shape,
        })
    }

    /// The envs, one per slot (a coordinator-view agent reads slot `i` through `envs()[i]`).
    fn envs(&self, py: Python<'_>) -> Vec<Py<Env>> {
        self.envs.iter().map(|e| e.clone_ref(py)).collect()
    }

    /// Starts the next seed in every idle slot; returns the slots that started (an agent with
    /// a `reset(env)` is told of each).
    fn begin(&mut self, py: Python<'_>) -> Vec<usize> {
        let mut started = Vec::new();
        let slots = self.slots.get_mut().unwrap_or_else(|p| p.into_inner());
        for i in 0..slots.len() {
            if self.running[i].is_none() && self.next < self.seeds.len() {
                let mut env = self.envs[i].borrow_mut(py);
                slots[i].start(&mut env.inner, self.seeds[self.next]);
                self.running[i] = Some(self.next);
                self.next += 1;
                started.push(i);
            }
        }
        started
    }

    /// The slots running an episode, in slot order.
    fn active(&self) -> Vec<usize> {
        (0..self.running.len()).filter(|&i| self.running[i].is_some()).collect()
    }

    /// `(seed, step)` of the episode in slot `i` (for error messages).
    fn position(&self, i: usize) -> PyResult<(u64, usize)> {
        let slots = self.slots.lock().unwrap_or_else(|p| p.into_inner());
        let slot = slots.get(i).ok_or_else(|| value_error(format!("no slot {i}")))?;
        Ok((slot.seed(), slot.steps()))
    }

    /// The running slots' observations, `(len(active()), rows, features)`.
    fn observations<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let (r, c) = self.obs_shape;
        let mut out = Vec::with_capacity(self.envs.len() * r * c);
        let mut n = 0;
        for (env, running) in self.envs.iter().zip(&self.running) {
            if running.is_some() {
                out.extend_from_slice(env.borrow(py).inner.observation());
                n += 1;
            }
        }
        PyArray1::from_vec(py, out).reshape([n, r, c])
    }

    /// One step of every running slot with `actions` (`(len(active()), 2)`, in slot order),
    /// checked whole before any env steps; slots whose episode ended start the next seed.
    /// Returns the slots that started a new episode.
    fn step(&mut self, py: Python<'_>, actions: PyReadonlyArray2<'_, f64>) -> PyResult<Vec<usize>> {
        let active = self.active();
        let shape = actions.shape();
        let slots = self.slots.get_mut().unwrap_or_else(|p| p.into_inner());
        if shape != [active.len(), confmerge_env::ACTION_DIM] {
            let (seed, step) = active.first().map_or((0, 0), |&i| (slots[i].seed(), slots[i].steps()));
            return Err(value_error(format!(
                "the agent returned actions of shape {shape:?} at episode seed {seed}, step {step}: expected ({}, {}), one action per running episode",
                active.len(),
                confmerge_env::ACTION_DIM
            )));
        }
        let actions = actions.as_array();
        let row = |k: usize| [actions[[k, 0]], actions[[k, 1]]];
        for (k, &i) in active.iter().enumerate() {
            slots[i]
                .check(&self.envs[i].borrow(py).inner, &row(k))
                .map_err(harness_error)?;
        }
        for (k, &i) in active.iter().enumerate() {
            let mut env = self.envs[i].borrow_mut(py);
            let done = slots[i].step(&mut env.inner, &row(k));
            self.errors.check()?;
            if let Some(done) = done.map_err(harness_error)? {
                let index = self.running[i].take().expect("an active slot runs an episode");
                self.rows[index] = Some(done);
                self.finished += 1;
            }
        }
        Ok(self.begin(py))
    }

    /// Episodes finished so far.
    #[getter]
    fn finished(&self) -> usize {
        self.finished
    }

    /// The rows in seed order, as a table; every episode must have finished.
    fn table(&self) -> PyResult<EpisodeTable> {
        let rows: Option<Vec<_>> = self.rows.iter().cloned().collect();
        Ok(EpisodeTable {
            rows: rows.ok_or_else(|| PyRuntimeError::new_err("the evaluation has episodes still running"))?,
            config: self.config.clone(),
        })
    }
}

/// A calibration set (`confmerge_baselines::CalibrationTable`): the signed residuals of a
/// predictor on calibration episodes, from which every bound is built.
#[pyclass(module = "confmerge._confmerge")]
struct Calibration {
    inner: confmerge_baselines::CalibrationTable,
}

#[pymethods]
impl Calibration {
    /// The reference calibration of the `paper` scenario that ships in the package.
    #[staticmethod]
    fn reference() -> PyResult<Self> {
        let inner = confmerge_baselines::CalibrationTable::from_compact(REFERENCE_CALIBRATION).map_err(|reason| {
            harness_error(HarnessError::Calibration {
                path: "the embedded reference calibration".into(),
                reason,
            })
        })?;
        Ok(Self { inner })
    }

    /// Reads a `calibration.bin` (as `reproduce` and `save` write it).
    #[staticmethod]
    fn load(path: &str) -> PyResult<Self> {
        let inner = confmerge_bench::toolbox::read_calibration(std::path::Path::new(path)).map_err(harness_error)?;
        Ok(Self { inner })
    }

    /// Writes it as `calibration.bin` is written (a temporary file, then a rename).
    fn save(&self, path: &str) -> PyResult<()> {
        confmerge_bench::write_file(std::path::Path::new(path), &self.inner.to_compact()).map_err(harness_error)
    }

    /// Calibration trajectories.
    #[getter]
    fn trajectories(&self) -> usize {
        self.inner.trajectories()
    }

    /// Candidates it scores.
    #[getter]
    fn num_candidates(&self) -> usize {
        self.inner.num_candidates
    }

    /// The checksum of its scores (what the reference calibration's fingerprint holds).
    #[getter]
    fn checksum(&self) -> String {
        self.inner.checksum().to_string()
    }

    /// The scenario it was made for, if stamped.
    #[getter]
    fn scenario(&self) -> Option<String> {
        self.inner.scenario.as_ref().map(|s| s.to_string())
    }
}

/// The split sizes of command 1 with `calibration` calibration and `test` test episodes.
fn split_sizes(calibration: usize, test: usize) -> confmerge_predict::SplitSizes {
    confmerge_predict::SplitSizes {
        calibration,
        test,
        ..Default::default()
    }
}

/// Calibrates the Python predictor `predictor` on `episodes` calibration episodes of scenario
/// `config_json` (`confmerge_bench::calibrate_on_scenario`: the code of `calibration.bin`).
#[pyfunction]
fn calibrate(
    py: Python<'_>,
    predictor: Py<PyAny>,
    config_json: &str,
    episodes: usize,
    pool_min: usize,
) -> PyResult<Calibration> {
    let cfg = config_from_json(config_json)?;
    let (predictor, errors) = predictor::any_predictor(py, predictor, &cfg, REFERENCE_MODEL)?;
    let sizes = split_sizes(episodes, 0);
    let table = py.detach(|| confmerge_bench::calibrate_on_scenario(&cfg, &*predictor, &sizes, pool_min));
    errors.check()?;
    Ok(Calibration {
        inner: table.map_err(harness_error)?,
    })
}

/// Open-loop coverage of the Python predictor `predictor` on `episodes` test episodes of
/// scenario `config_json` under bound `bound` at `eps` from `calibration`
/// (`confmerge_bench::open_loop_coverage`): `(covered, cells, mean_width, infinite_cells)`.
#[pyfunction]
#[pyo3(signature = (predictor, calibration, config_json, episodes, bound, eps))]
fn open_loop_coverage(
    py: Python<'_>,
    predictor: Py<PyAny>,
    calibration: &Calibration,
    config_json: &str,
    episodes: usize,
    bound: &str,
    eps: f64,
) -> PyResult<(usize, usize, f64, usize)> {
    let cfg = config_from_json(config_json)?;
    let kind = confmerge_baselines::BoundKind::from_label(bound, eps).map_err(value_error)?;
    let (predictor, errors) = predictor::any_predictor(py, predictor, &cfg, REFERENCE_MODEL)?;
    let sizes = split_sizes(0, episodes);
    let table = &calibration.inner;
    let cov = py.detach(|| confmerge_bench::open_loop_coverage(&cfg, &*predictor, table, &sizes, kind));
    errors.check()?;
    let cov = cov.map_err(harness_error)?;
    Ok((cov.covered, cov.total, cov.mean_width, cov.infinite_cells))
}

/// The fingerprint an unshielded agent's cached rows are kept under in scenario `config_json`
/// (`confmerge_bench::agent_fingerprint_for_config`: no model is involved).
#[pyfunction]
fn agent_fingerprint_for_config(config_json: &str, setup: &str) -> PyResult<String> {
    Ok(confmerge_bench::agent_fingerprint_for_config(
        &config_from_json(config_json)?,
        setup,
    ))
}

/// The shipped LSTM's closed-loop stream (`LstmPredictor::stream`) with the Python stream's
/// face: `reset(num_hdvs)`, `step(obs) -> times`; for Python predictors built on it.
#[pyclass(module = "confmerge._confmerge")]
struct ReferenceStream {
    inner: std::sync::Mutex<Box<dyn confmerge_predict::PredictorStream>>,
    candidates: usize,
    /// HDVs of the last step (a step may add HDVs, never drop them, until the next reset).
    hdvs: std::sync::atomic::AtomicUsize,
}

#[pymethods]
impl ReferenceStream {
    /// A fresh stream of the model in `model_dir` (default: the reference model in the package).
    #[new]
    #[pyo3(signature = (model_dir=None))]
    fn new(model_dir: Option<&str>) -> PyResult<Self> {
        let model = match model_dir {
            Some(dir) => confmerge_predict::LstmPredictor::load(&std::path::Path::new(dir).join("model.json")),
            None => confmerge_predict::LstmPredictor::from_json(REFERENCE_MODEL, "the embedded reference model"),
        }
        .map_err(|e| harness_error(e.into()))?;
        Ok(Self {
            candidates: confmerge_predict::Predictor::num_candidates(&model),
            inner: std::sync::Mutex::new(confmerge_predict::Predictor::stream(&model)),
            hdvs: 0.into(),
        })
    }

    fn reset(&self, num_hdvs: usize) -> PyResult<()> {
        if num_hdvs > confmerge_env::MAX_HDVS {
            return Err(value_error(format!(
                "num_hdvs must be at most {}, got {num_hdvs}",
                confmerge_env::MAX_HDVS
            )));
        }
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).reset(num_hdvs);
        self.hdvs.store(num_hdvs, std::sync::atomic::Ordering::Relaxed);
        Ok(())
    }

    /// Advances every HDV by one observation (`(n, 8)` float64); their times to arrival `(n, L)`.
    fn step<'py>(&self, py: Python<'py>, obs: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let n = obs.shape()[0];
        if obs.shape()[1] != confmerge_env::HDV_OBS_DIM || n > confmerge_env::MAX_HDVS {
            return Err(value_error(format!(
                "obs must be (n <= {}, {}), got {:?}",
                confmerge_env::MAX_HDVS,
                confmerge_env::HDV_OBS_DIM,
                obs.shape()
            )));
        }
        let before = self.hdvs.load(std::sync::atomic::Ordering::Relaxed);
        if n < before {
            return Err(value_error(format!(
                "obs has {n} HDVs, fewer than the {before} of the last step: HDVs come into view, they never leave a stream (reset to start another)"
            )));
        }
        self.hdvs.store(n, std::sync::atomic::Ordering::Relaxed);
        let view = obs.as_array();
        let rows: Vec<[f64; confmerge_env::HDV_OBS_DIM]> =
            (0..n).map(|i| std::array::from_fn(|j| view[[i, j]])).collect();
        let mut out = vec![0.0; n * self.candidates];
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .step(&rows, &mut out);
        PyArray1::from_vec(py, out).reshape([n, self.candidates])
    }
}

/// An env of another scenario than the one a policy or shield was built for (other candidates,
/// say) would be read with the wrong shapes.
fn check_scenario(built_for: &ScenarioConfig, env: &Env) -> PyResult<()> {
    let theirs = env.inner.config();
    if theirs == built_for {
        return Ok(());
    }
    Err(value_error(format!(
        "the policy was built for scenario {} and the env runs scenario {}: make the policy with the env's config",
        confmerge_env::ScenarioStamp::of(built_for),
        confmerge_env::ScenarioStamp::of(theirs)
    )))
}

/// The split-conformal bound of `scores` at miscoverage `eps` (`inf` when the rank exceeds the count).
#[pyfunction]
fn conformal_bound(scores: PyReadonlyArray1<'_, f64>, eps: f64) -> PyResult<f64> {
    let s = scores.as_slice().map_err(value_error)?;
    if s.iter().any(|v| v.is_nan()) {
        return Err(PyValueError::new_err("scores must not contain NaN"));
    }
    confmerge_baselines::conformal_bound(s, eps).map_err(value_error)
}

/// The named scenarios: (name, Gymnasium name, description, sources).
#[pyfunction]
fn scenarios() -> Vec<(String, String, String, String)> {
    confmerge_env::PRESETS
        .iter()
        .map(|p| {
            (
                p.name.to_string(),
                p.gym_name.to_string(),
                p.description.to_string(),
                p.sources.to_string(),
            )
        })
        .collect()
}

/// The config of scenario `name` (`None`: the default) with the keys of `overrides_json` over
/// it, validated, as JSON.
#[pyfunction]
#[pyo3(signature = (name, overrides_json))]
fn scenario_config_json(name: Option<&str>, overrides_json: &str) -> PyResult<String> {
    let base = match name {
        Some(n) => (confmerge_env::preset(n).map_err(value_error)?.build)(),
        None => ScenarioConfig::default(),
    };
    let cfg = ScenarioConfig::from_json_str_over(&base, overrides_json).map_err(value_error)?;
    Ok(serde_json::to_string(&cfg).expect("serialises"))
}

/// The default scenario config as JSON.
#[pyfunction]
fn default_config_json() -> String {
    serde_json::to_string(&ScenarioConfig::default()).expect("serialises")
}

/// An episode in another simulator (`confmerge_bench::ExternalEpisode`): per step `command()`,
/// the simulator applies it, `advance(...)` with what it reports, until `done`.
#[pyclass(module = "confmerge._confmerge")]
struct ExternalEpisode {
    /// `None` once its trajectories went into a `RecordedData`. A policy keeps per-episode
    /// state; the mutex makes the object shareable as Python requires.
    inner: std::sync::Mutex<Option<confmerge_bench::ExternalEpisode>>,
}

/// Why an `ExternalEpisode` holds nothing.
const GONE: &str = "the episode is gone: its trajectories went into a RecordedData";

impl ExternalEpisode {
    fn new(inner: confmerge_bench::ExternalEpisode) -> Self {
        Self {
            inner: std::sync::Mutex::new(Some(inner)),
        }
    }

    fn with<T>(&self, f: impl FnOnce(&mut confmerge_bench::ExternalEpisode) -> T) -> PyResult<T> {
        let mut guard = self.inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let episode = guard.as_mut().ok_or_else(|| PyRuntimeError::new_err(GONE))?;
        Ok(f(episode))
    }
}

#[pymethods]
impl ExternalEpisode {
    /// A data-collection episode under the behaviour policy of episode `seed` in scenario
    /// `config_json`.
    #[staticmethod]
    fn behaviour(config_json: &str, seed: u64, cav: (f64, f64), hdv_p: Vec<f64>, hdv_v: Vec<f64>) -> PyResult<Self> {
        let cfg = config_from_json(config_json)?;
        let inner = confmerge_bench::ExternalEpisode::with_behaviour(cfg, seed, cav, (&hdv_p, &hdv_v))
            .map_err(harness_error)?;
        Ok(Self::new(inner))
    }

    /// Goes on to the next episode of the same policy (this one must be over; take its row
    /// first): seed `seed` from the given state. What the policy carries across episodes (an
    /// online bound's level) goes on with it; on an error nothing changes.
    fn next_episode(&self, seed: u64, cav: (f64, f64), hdv_p: Vec<f64>, hdv_v: Vec<f64>) -> PyResult<()> {
        self.with(|e| e.next(seed, cav, (&hdv_p, &hdv_v)))?
            .map_err(harness_error)
    }

    /// The command for this step: (acceleration on the ramp, already admissible; merge request;
    /// the CAV's position and speed after the step while on the ramp, else `None`).
    #[allow(clippy::type_complexity)]
    fn command(&self) -> PyResult<(f64, bool, Option<(f64, f64)>)> {
        let (cmd, after) = self
            .with(|e| e.command().map(|c| (c, e.observed().cav_after(c.accel))))?
            .map_err(harness_error)?;
        Ok((cmd.accel, cmd.merge, after))
    }

    /// Ends the step: the merged CAV's (position, speed), every HDV's positions and speeds in
    /// the order first reported, and the simulator's collision flag. Returns the step's events
    /// (merged, failed_merge, collision, settled).
    fn advance(
        &self,
        merged_cav: (f64, f64),
        hdv_p: Vec<f64>,
        hdv_v: Vec<f64>,
        collision: bool,
    ) -> PyResult<(bool, bool, bool, bool)> {
        let e = self
            .with(|e| e.advance(merged_cav, (&hdv_p, &hdv_v), collision))?
            .map_err(harness_error)?;
        Ok((e.merged, e.failed_merge, e.collision, e.settled))
    }

    /// Whether the episode is over.
    #[getter]
    fn done(&self) -> PyResult<bool> {
        self.with(|e| e.done())
    }

    /// The CAV: (position, speed, lane), lane one of `ramp`, `highway`, `exited`.
    #[getter]
    fn cav(&self) -> PyResult<(f64, f64, &'static str)> {
        let c = self.with(|e| e.cav())?;
        let lane = match c.lane {
            confmerge_env::CavLane::Ramp => "ramp",
            confmerge_env::CavLane::Highway => "highway",
            confmerge_env::CavLane::Exited => "exited",
        };
        Ok((c.p, c.v, lane))
    }

    /// The finished measured episode's row as CSV text (header and one line), for
    /// `EpisodeTable.add_csv`.
    fn row_csv(&self) -> PyResult<String> {
        let (done, row) = self.with(|e| (e.done(), e.row()))?;
        match row {
            Some(r) if done => {
                Ok(String::from_utf8(confmerge_bench::to_csv(&[r]).map_err(value_error)?).expect("CSV is UTF-8"))
            }
            Some(_) => Err(PyValueError::new_err("the episode is not over")),
            None => Err(PyValueError::new_err("a data-collection episode has no row")),
        }
    }

    /// The policy's plan events so far: (step, time, feasible, candidate, merge_time,
    /// merge_speed), as `confmerge simulate` writes them (empty for data collection).
    #[allow(clippy::type_complexity)]
    fn plans(&self) -> PyResult<Vec<(usize, f64, bool, i64, f64, f64)>> {
        self.with(|e| {
            e.diagnostics().map_or(Vec::new(), |d| {
                d.plans
                    .iter()
                    .map(|p| (p.step, p.time, p.feasible, p.candidate, p.merge_time, p.merge_speed))
                    .collect()
            })
        })
    }

    /// The measured episode's row so far as a dict of one-element columns (`None` for data
    /// collection).
    fn row<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        match self.with(|e| e.row())? {
            Some(r) => Ok(Some(columns_dict(py, std::slice::from_ref(&r))?)),
            None => Ok(None),
        }
    }
}

/// Rows of measured external episodes, written as a sweep's tables (`write_sweep_tables`).
#[pyclass(module = "confmerge._confmerge")]
struct EpisodeTable {
    rows: Vec<confmerge_bench::EpisodeRow>,
    config: ScenarioConfig,
}

#[pymethods]
impl EpisodeTable {
    #[new]
    fn new(config_json: &str) -> PyResult<Self> {
        Ok(Self {
            rows: Vec::new(),
            config: config_from_json(config_json)?,
        })
    }

    /// Adds rows as CSV text (`ExternalEpisode.row_csv()`, from any process).
    fn add_csv(&mut self, text: &str) -> PyResult<()> {
        let rows: Vec<confmerge_bench::EpisodeRow> = confmerge_bench::from_csv(text.as_bytes()).map_err(value_error)?;
        self.rows.extend(rows);
        Ok(())
    }

    fn __len__(&self) -> usize {
        self.rows.len()
    }

    /// Appends the rows of `other`.
    fn extend(&mut self, other: &EpisodeTable) {
        self.rows.extend(other.rows.iter().cloned());
    }

    /// The rows as CSV text (read back by `add_csv`, in any process).
    fn csv(&self) -> PyResult<String> {
        let bytes = confmerge_bench::to_csv(&self.rows).map_err(value_error)?;
        String::from_utf8(bytes).map_err(value_error)
    }

    /// Appends the rows of agent `name` (eps `eps`) on `seeds` cached in `cache_dir` under
    /// `fingerprint`, if they are there intact; whether they were.
    fn load_cached(&mut self, cache_dir: &str, fingerprint: &str, name: &str, eps: f64, seeds: Vec<u64>) -> bool {
        match confmerge_bench::read_agent_rows(std::path::Path::new(cache_dir), fingerprint, name, eps, &seeds) {
            Some(rows) => {
                self.rows.extend(rows);
                true
            }
            None => false,
        }
    }

    /// Caches the rows (one agent's consecutive episodes) in `cache_dir` under `fingerprint`.
    fn save_cached(&self, cache_dir: &str, fingerprint: &str) -> PyResult<()> {
        confmerge_bench::write_agent_rows(std::path::Path::new(cache_dir), fingerprint, &self.rows)
            .map_err(harness_error)
    }

    /// The rows as a dict of columns, as `sweep` returns them.
    fn columns<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        columns_dict(py, &self.rows)
    }

    /// The summary row of each (policy, eps) cell (`confmerge_bench::summary_rows`, as
    /// `results/summary.csv` has them), as columns.
    fn summary<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let ctx = confmerge_bench::SummaryContext::from_config(&self.config);
        columns_dict(py, &confmerge_bench::summary_rows(&self.rows, &ctx))
    }

    /// Each cell against `reference` (one cell) on the seeds they share
    /// (`confmerge_bench::paired`, as in `results/paired.csv`), as columns.
    fn compare<'py>(&self, py: Python<'py>, reference: &EpisodeTable) -> PyResult<Bound<'py, PyDict>> {
        columns_dict(py, &self.paired_rows(reference)?)
    }

    /// The summary of `reference`'s cells and then these, with the paired rows against
    /// `reference` if given, as Markdown (`confmerge_bench::summary_markdown`, the layout of
    /// `results/summary.md`), then their merge scores (`results/merge_score.md`).
    #[pyo3(signature = (reference=None))]
    fn markdown(&self, reference: Option<&EpisodeTable>) -> PyResult<String> {
        let ctx = confmerge_bench::SummaryContext::from_config(&self.config);
        let mut rows = reference.map_or_else(Vec::new, |r| confmerge_bench::summary_rows(&r.rows, &ctx));
        rows.extend(confmerge_bench::summary_rows(&self.rows, &ctx));
        let paired = match reference {
            Some(r) => self.paired_rows(r)?,
            None => Vec::new(),
        };
        Ok(format!(
            "{}\n{}",
            confmerge_bench::summary_markdown(&rows, &paired),
            confmerge_bench::merge_score_markdown(&rows)
        ))
    }

    /// Writes `episodes.csv`, `summary.csv`, `paired.csv` and `summary.md` into `out` (headed by
    /// `note`); returns the Markdown.
    #[pyo3(signature = (out, note=None))]
    fn write(&self, out: &str, note: Option<&str>) -> PyResult<String> {
        let out = std::path::Path::new(out);
        confmerge_bench::create_dir(out).map_err(harness_error)?;
        let ctx = confmerge_bench::SummaryContext::from_config(&self.config);
        let (_, markdown) =
            confmerge_bench::write_sweep_tables(out, &self.rows, &[], &ctx, note).map_err(harness_error)?;
        Ok(markdown)
    }
}

impl EpisodeTable {
    fn paired_rows(&self, reference: &EpisodeTable) -> PyResult<Vec<confmerge_bench::PairedRow>> {
        let base = confmerge_bench::cell_groups(&reference.rows);
        let [base] = base.as_slice() else {
            return Err(value_error(format!(
                "the reference must be one policy at one eps, got {} cells",
                base.len()
            )));
        };
        Ok(confmerge_bench::cell_groups(&self.rows)
            .iter()
            .map(|cell| confmerge_bench::paired(cell, base))
            .collect())
    }
}

/// Trajectories of data-collection episodes (`confmerge_bench::RecordedData`), saved as the
/// data set file the `confmerge coverage --dataset` trainer reads.
#[pyclass(module = "confmerge._confmerge")]
struct RecordedData {
    inner: confmerge_bench::RecordedData,
}

#[pymethods]
impl RecordedData {
    #[new]
    fn new(config_json: &str) -> PyResult<Self> {
        Ok(Self {
            inner: confmerge_bench::RecordedData::new(&config_from_json(config_json)?),
        })
    }

    /// Takes a finished data-collection episode's trajectories; returns their number.
    fn add(&mut self, episode: &ExternalEpisode) -> PyResult<usize> {
        let mut guard = episode.inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let e = guard.as_ref().ok_or_else(|| PyRuntimeError::new_err(GONE))?;
        // Checked before it is taken: a refused episode stays usable.
        self.inner.check(e).map_err(harness_error)?;
        self.inner.add(guard.take().expect("present")).map_err(harness_error)
    }

    fn __len__(&self) -> usize {
        self.inner.dataset().len()
    }

    /// The data set as JSON text (what `save` writes), to hand to another process.
    fn to_json(&self) -> String {
        serde_json::to_string(self.inner.dataset()).expect("a data set serialises")
    }

    /// Adds the trajectories of a data set's JSON text (`to_json`) of the same scenario.
    fn extend_json(&mut self, text: &str) -> PyResult<()> {
        let other: confmerge_predict::Dataset = serde_json::from_str(text).map_err(value_error)?;
        self.inner.extend(other).map_err(harness_error)
    }

    /// Writes the data set (JSON, atomically).
    fn save(&self, path: &str) -> PyResult<()> {
        self.inner
            .dataset()
            .save(std::path::Path::new(path))
            .map_err(|e| harness_error(e.into()))
    }
}

/// The starting state of episode `seed` of scenario `config_json` in our world: (CAV position,
/// CAV speed, HDV positions, HDV speeds), front of the platoon first.
#[pyfunction]
fn starting_state(config_json: &str, seed: u64) -> PyResult<(f64, f64, Vec<f64>, Vec<f64>)> {
    let s = confmerge_bench::starting_state(&config_from_json(config_json)?, seed).map_err(harness_error)?;
    Ok((s.cav.0, s.cav.1, s.hdv_p, s.hdv_v))
}

#[pymodule]
fn _confmerge(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_class::<Tools>()?;
    m.add_class::<Policy>()?;
    m.add_class::<Shield>()?;
    m.add_class::<ExternalEpisode>()?;
    m.add_class::<RecordedData>()?;
    m.add_class::<EpisodeTable>()?;
    m.add_class::<Evaluation>()?;
    m.add_class::<Calibration>()?;
    m.add_class::<ReferenceStream>()?;
    m.add_function(wrap_pyfunction!(calibrate, m)?)?;
    m.add_function(wrap_pyfunction!(open_loop_coverage, m)?)?;
    m.add_function(wrap_pyfunction!(agent_fingerprint_for_config, m)?)?;
    m.add_function(wrap_pyfunction!(starting_state, m)?)?;
    m.add_function(wrap_pyfunction!(conformal_bound, m)?)?;
    m.add_function(wrap_pyfunction!(policies, m)?)?;
    m.add_function(wrap_pyfunction!(reference_files, m)?)?;
    m.add_function(wrap_pyfunction!(scenarios, m)?)?;
    m.add_function(wrap_pyfunction!(scenario_config_json, m)?)?;
    m.add("ENV_DOC", confmerge_env::ENV_DOC)?;
    m.add("SWEEP_SEED_BASE", confmerge_bench::SWEEP_SEED_BASE)?;
    m.add("MAX_RENDER_SIDE", confmerge_env::MAX_RENDER_SIDE)?;
    m.add("MAX_VEC_ENVS", confmerge_env::MAX_VEC_ENVS)?;
    m.add("CODE_VERSION", confmerge_bench::CODE_VERSION)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(default_config_json, m)?)?;
    Ok(())
}
