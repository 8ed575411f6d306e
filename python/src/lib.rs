//! Thin pyo3 layer: conversions and errors only; every piece of logic lives in the Rust crates.

use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;

use confmerge_bench::{Column, HarnessError, Toolbox};
use confmerge_env::{render_rgb, Info, MergeEnv, ScenarioConfig};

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
    Ok(d)
}

/// One merge environment (see `confmerge.RampMergeEnv` for the Gymnasium face).
#[pyclass(module = "confmerge._confmerge")]
struct Env {
    inner: MergeEnv,
}

#[pymethods]
impl Env {
    #[new]
    fn new(config_json: &str) -> PyResult<Self> {
        Ok(Self {
            inner: MergeEnv::new(config_from_json(config_json)?).map_err(value_error)?,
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

    fn render<'py>(&self, py: Python<'py>, width: usize, height: usize) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let img = render_rgb(self.inner.world(), width, height);
        PyArray1::from_vec(py, img).reshape([height, width, 3])
    }

    fn obs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let (r, c) = self.observation_shape();
        PyArray1::from_slice(py, self.inner.observation()).reshape([r, c])
    }
}

/// `num_envs` environments stepped together in Rust (rayon, GIL released), autoreset on the
/// step after an episode ends (Gymnasium's NEXT_STEP mode).
#[pyclass(module = "confmerge._confmerge")]
struct VecEnv {
    envs: Vec<MergeEnv>,
    needs_reset: Vec<bool>,
    seeds: Vec<u64>,
    infos: Vec<Info>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

#[pymethods]
impl VecEnv {
    #[new]
    fn new(config_json: &str, num_envs: usize) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be >= 1"));
        }
        let env = MergeEnv::new(config_from_json(config_json)?).map_err(value_error)?;
        Ok(Self {
            envs: vec![env; num_envs],
            needs_reset: vec![false; num_envs],
            seeds: vec![0; num_envs],
            infos: Vec::with_capacity(num_envs),
            rewards: vec![0.0; num_envs],
            terminated: vec![false; num_envs],
            truncated: vec![false; num_envs],
        })
    }

    /// Resets env `i` with `seeds[i]`; returns the stacked observations.
    fn reset<'py>(&mut self, py: Python<'py>, seeds: Vec<u64>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        if seeds.len() != self.envs.len() {
            return Err(PyValueError::new_err(format!(
                "need {} seeds, got {}",
                self.envs.len(),
                seeds.len()
            )));
        }
        self.infos.clear();
        for (i, env) in self.envs.iter_mut().enumerate() {
            self.infos.push(env.reset(seeds[i]));
            self.needs_reset[i] = false;
        }
        self.observations(py)
    }

    /// Steps every env with `actions[i]` (shape `(num_envs, 2)`). Returns observations,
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
        let n = self.envs.len();
        if let Some(s) = reset_seeds {
            if s.len() != n {
                return Err(PyValueError::new_err(format!("need {n} reset seeds, got {}", s.len())));
            }
            self.seeds = s;
        }
        let shape = actions.shape();
        if shape != [n, confmerge_env::ACTION_DIM] {
            return Err(PyValueError::new_err(format!(
                "actions must have shape ({n}, 2), got {shape:?}"
            )));
        }
        let a = actions.as_slice().map_err(value_error)?.to_vec();
        // Validate everything before stepping anything, so an error changes no state.
        for (i, row) in a.chunks_exact(2).enumerate() {
            if !self.needs_reset[i] {
                confmerge_env::decode_action(self.envs[i].config(), row)
                    .map_err(|e| value_error(format!("env {i}: {e}")))?;
            }
        }
        let envs = &mut self.envs;
        let needs_reset = &mut self.needs_reset;
        let seeds = &mut self.seeds;
        let results: Vec<(Info, f64, bool, bool)> = py.detach(|| {
            envs.par_iter_mut()
                .zip(needs_reset.par_iter_mut())
                .zip(seeds.par_iter_mut())
                .zip(a.par_chunks_exact(2))
                .map(|(((env, reset), seed), row)| {
                    if *reset {
                        *reset = false;
                        let info = env.reset(*seed);
                        (info, 0.0, false, false)
                    } else {
                        let out = env.step(row).expect("validated");
                        *reset = out.terminated || out.truncated;
                        (out.info, out.reward, out.terminated, out.truncated)
                    }
                })
                .collect()
        });
        self.infos.clear();
        for (i, (info, r, te, tr)) in results.into_iter().enumerate() {
            self.infos.push(info);
            self.rewards[i] = r;
            self.terminated[i] = te;
            self.truncated[i] = tr;
        }
        Ok((
            self.observations(py)?,
            PyArray1::from_slice(py, &self.rewards),
            PyArray1::from_slice(py, &self.terminated),
            PyArray1::from_slice(py, &self.truncated),
        ))
    }

    /// Which envs reset on the next step.
    fn pending_resets(&self) -> Vec<bool> {
        self.needs_reset.clone()
    }

    /// Infos as a dict of arrays.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        macro_rules! column {
            ($name:literal, $field:ident) => {
                d.set_item(
                    $name,
                    PyArray1::from_vec(py, self.infos.iter().map(|i| i.$field).collect()),
                )?;
            };
        }
        column!("time", time);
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
        Ok(d)
    }

    fn observations<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let s = self.envs[0].observation_space().shape;
        let mut flat = Vec::with_capacity(self.envs.len() * s[0] * s[1]);
        for e in &self.envs {
            flat.extend_from_slice(e.observation());
        }
        PyArray1::from_vec(py, flat).reshape([self.envs.len(), s[0], s[1]])
    }
}

/// A trained model and its calibration, loaded from a `reproduce` output folder.
#[pyclass(module = "confmerge._confmerge")]
struct Tools {
    inner: Toolbox,
}

#[pymethods]
impl Tools {
    #[new]
    fn new(model_dir: &str, config_json: &str) -> PyResult<Self> {
        let cfg = config_from_json(config_json)?;
        Ok(Self {
            inner: Toolbox::load(cfg, std::path::Path::new(model_dir)).map_err(harness_error)?,
        })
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
        let rows = py
            .detach(|| confmerge_bench::sweep_episodes(tools, &policies, &eps, &seeds))
            .map_err(harness_error)?;
        let d = PyDict::new(py);
        for (name, column) in confmerge_bench::columns(&rows).map_err(value_error)? {
            match column {
                Column::Bool(v) => d.set_item(name, PyArray1::from_vec(py, v))?,
                Column::Int(v) => d.set_item(name, PyArray1::from_vec(py, v))?,
                Column::Float(v) => d.set_item(name, PyArray1::from_vec(py, v))?,
                Column::Text(v) => d.set_item(name, v)?,
            }
        }
        Ok(d)
    }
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
}

impl Policy {
    fn lock(&self) -> std::sync::MutexGuard<'_, Box<dyn confmerge_baselines::MergePolicy>> {
        self.inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

#[pymethods]
impl Policy {
    #[getter]
    fn name(&self) -> String {
        self.lock().name()
    }

    /// Starts an episode; call right after `env.reset`.
    fn reset(&mut self, env: &Env) {
        self.lock().reset(&env.inner.world().traffic());
    }

    /// The action `[accel, merge]` in `[-1, 1]` for the current state of `env`.
    fn act<'py>(&mut self, py: Python<'py>, env: &Env) -> Bound<'py, PyArray1<f64>> {
        let world = env.inner.world();
        let mut policy = self.lock();
        let privileged = policy.privileged();
        let cmd = policy.act(&world.traffic(), privileged.then_some(world));
        let a = confmerge_env::encode_accel(world.config(), world.admissible_cav_accel(world.cav().v, cmd.accel));
        PyArray1::from_vec(py, vec![a, if cmd.merge { 1.0 } else { -1.0 }])
    }

    /// Steps where no plan existed so far this episode.
    #[getter]
    fn infeasible_steps(&self) -> usize {
        self.lock().diagnostics().infeasible_steps
    }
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

/// The default scenario config as JSON.
#[pyfunction]
fn default_config_json() -> String {
    serde_json::to_string(&ScenarioConfig::default()).expect("serialises")
}

#[pymodule]
fn _confmerge(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_class::<Tools>()?;
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(conformal_bound, m)?)?;
    m.add_function(wrap_pyfunction!(policies, m)?)?;
    m.add_function(wrap_pyfunction!(default_config_json, m)?)?;
    Ok(())
}
