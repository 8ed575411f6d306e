//! Predictors written in Python, as `confmerge_predict::Predictor`s: conversions only.
//!
//! A Python predictor (`confmerge.Predictor`) has `stream()`, which returns an object with
//! `reset(num_hdvs)` and `step(obs) -> times`: the Rust `Predictor::stream` and
//! `PredictorStream` one to one. `obs` is `(n, 8)` float64, the `o_n(t)` of every HDV in view;
//! `times` is `(n, L)`, each HDV's predicted time to arrival at each candidate, s. The trait has
//! no error path (the LSTM cannot fail), so the first Python exception or bad output is kept in
//! [`PredictorErrors`] and raised by the binding's call once Rust returns; the predictions of a
//! failed stream are 0 until then.

use std::sync::{Arc, Mutex};

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

use confmerge_env::{HDV_OBS_DIM, MAX_HDVS};
use confmerge_predict::{Predictor, PredictorStream, Trajectory};

/// The first error of a Python predictor's calls, shared by the predictor and its streams.
#[derive(Clone, Debug, Default)]
pub(crate) struct PredictorErrors(Arc<Mutex<Option<PyErr>>>, bool);

impl PredictorErrors {
    /// Marks the slot as a Python predictor's (or not).
    pub(crate) fn mark_python(&mut self, python: bool) {
        self.1 = python;
    }

    /// Whether the predictor is written in Python.
    pub(crate) fn is_python(&self) -> bool {
        self.1
    }

    fn record(&self, e: PyErr) {
        let mut slot = self.0.lock().unwrap_or_else(|p| p.into_inner());
        slot.get_or_insert(e);
    }

    fn failed(&self) -> bool {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).is_some()
    }

    /// Raises the recorded error, if any (and clears it).
    pub(crate) fn check(&self) -> PyResult<()> {
        match self.0.lock().unwrap_or_else(|p| p.into_inner()).take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

/// A `confmerge.Predictor` object seen from Rust.
#[derive(Debug)]
pub(crate) struct PyPredictor {
    object: Py<PyAny>,
    name: String,
    candidates: usize,
    pub(crate) errors: PredictorErrors,
}

impl PyPredictor {
    /// `object` predicting for `candidates` candidates (the scenario's), named by its `name`
    /// attribute or its class.
    pub(crate) fn new(py: Python<'_>, object: Py<PyAny>, candidates: usize) -> PyResult<Self> {
        let bound = object.bind(py);
        if !bound.hasattr("stream")? {
            return Err(pyo3::exceptions::PyTypeError::new_err(format!(
                "a predictor has stream() (returning an object with reset(num_hdvs) and step(obs)); got {}",
                bound.get_type().name()?
            )));
        }
        let name = match bound.getattr("name") {
            Ok(n) if !n.is_none() => n.str()?.to_string(),
            _ => bound.get_type().name()?.to_string(),
        };
        Ok(Self {
            object,
            name,
            candidates,
            errors: PredictorErrors::default(),
        })
    }

    fn open_stream(&self) -> PyStream {
        let object = Python::attach(|py| match self.object.call_method0(py, "stream") {
            Ok(s) => Some(s),
            Err(e) => {
                self.errors.record(e);
                None
            }
        });
        PyStream {
            object,
            candidates: self.candidates,
            errors: self.errors.clone(),
            flat: Vec::new(),
        }
    }
}

impl Predictor for PyPredictor {
    fn name(&self) -> &str {
        &self.name
    }

    fn num_candidates(&self) -> usize {
        self.candidates
    }

    fn predict(&self, trajectory: &Trajectory) -> Vec<f32> {
        self.predict_many(&[trajectory]).pop().unwrap_or_default()
    }

    /// The trajectories in batches of at most [`MAX_HDVS`] (a stream's limit), each batch on a
    /// fresh stream, one stream step per time step: a trajectory that has ended repeats its last
    /// observation, and its outputs are dropped.
    fn predict_many(&self, items: &[&Trajectory]) -> Vec<Vec<f32>> {
        items
            .chunks(MAX_HDVS)
            .flat_map(|batch| self.predict_batch(batch))
            .collect()
    }

    fn stream(&self) -> Box<dyn PredictorStream> {
        Box::new(self.open_stream())
    }
}

impl PyPredictor {
    fn predict_batch(&self, items: &[&Trajectory]) -> Vec<Vec<f32>> {
        let l_count = self.candidates;
        let mut out: Vec<Vec<f32>> = items.iter().map(|t| Vec::with_capacity(t.steps() * l_count)).collect();
        let longest = items.iter().map(|t| t.steps()).max().unwrap_or(0);
        if items.is_empty() || longest == 0 {
            return out;
        }
        let mut stream = self.open_stream();
        stream.reset(items.len());
        let mut obs = vec![[0.0f64; HDV_OBS_DIM]; items.len()];
        let mut times = vec![0.0f64; items.len() * l_count];
        for t in 0..longest {
            for (o, item) in obs.iter_mut().zip(items) {
                let row = item.obs[t.min(item.steps().saturating_sub(1))];
                *o = row.map(f64::from);
            }
            stream.step(&obs, &mut times);
            for (n, item) in items.iter().enumerate() {
                if t < item.steps() {
                    out[n].extend(times[n * l_count..(n + 1) * l_count].iter().map(|&x| x as f32));
                }
            }
        }
        out
    }
}

/// One episode's stream of a Python predictor.
struct PyStream {
    /// `None` when `stream()` raised (recorded).
    object: Option<Py<PyAny>>,
    candidates: usize,
    errors: PredictorErrors,
    /// The observations as one row-major buffer, reused from step to step.
    flat: Vec<f64>,
}

impl PyStream {
    fn call_step(
        &mut self,
        py: Python<'_>,
        object: &Py<PyAny>,
        obs: &[[f64; HDV_OBS_DIM]],
        out: &mut [f64],
    ) -> PyResult<()> {
        self.flat.clear();
        self.flat.extend(obs.iter().flatten());
        let array = PyArray1::from_slice(py, &self.flat).reshape([obs.len(), HDV_OBS_DIM])?;
        let result = object.call_method1(py, "step", (array,))?;
        let not_times = |got: String| {
            pyo3::exceptions::PyValueError::new_err(format!(
                "the predictor's step() must return a ({}, {}) array of times, got {got}",
                obs.len(),
                self.candidates,
            ))
        };
        let numpy = py.import("numpy")?;
        let kind = result.bind(py).get_type().name()?.to_string();
        let converted = numpy
            .call_method1("ascontiguousarray", (result, numpy.getattr("float64")?))
            .map_err(|_| not_times(kind))?;
        let times: PyReadonlyArray2<'_, f64> = converted
            .extract()
            .map_err(|_| not_times(converted.getattr("shape").map_or("?".into(), |s| format!("shape {s}"))))?;
        if times.shape() != [obs.len(), self.candidates] {
            return Err(pyo3::exceptions::PyValueError::new_err(format!(
                "the predictor's step() returned shape {:?} for {} HDVs: expected ({}, {}), one time per HDV and candidate",
                times.shape(),
                obs.len(),
                obs.len(),
                self.candidates
            )));
        }
        let values = times.as_slice()?;
        if let Some(bad) = values.iter().position(|v| !v.is_finite()) {
            return Err(pyo3::exceptions::PyValueError::new_err(format!(
                "the predictor's step() returned {} for HDV {} at candidate {}: predictions must be finite",
                values[bad],
                bad / self.candidates,
                bad % self.candidates
            )));
        }
        out[..values.len()].copy_from_slice(values);
        Ok(())
    }
}

impl PredictorStream for PyStream {
    fn reset(&mut self, num_hdvs: usize) {
        if let Some(object) = &self.object {
            Python::attach(|py| {
                if let Err(e) = object.call_method1(py, "reset", (num_hdvs,)) {
                    self.errors.record(e);
                }
            });
        }
    }

    fn step(&mut self, obs: &[[f64; HDV_OBS_DIM]], out: &mut [f64]) {
        let count = obs.len() * self.candidates;
        out[..count].fill(0.0);
        let Some(object) = self.object.take() else {
            return;
        };
        if !self.errors.failed() {
            Python::attach(|py| {
                if let Err(e) = self.call_step(py, &object, obs, out) {
                    out[..count].fill(0.0);
                    self.errors.record(e);
                }
            });
        }
        self.object = Some(object);
    }
}

/// The predictor `object` stands for in scenario `cfg`: a Python `confmerge.Predictor`, or the
/// name of a built-in one, `"constant-velocity"` or `"lstm"` (the reference model, from
/// `reference_model`); with the slot its Python errors are kept in.
pub(crate) fn any_predictor(
    py: Python<'_>,
    object: Py<PyAny>,
    cfg: &confmerge_env::ScenarioConfig,
    reference_model: &str,
) -> PyResult<(Arc<dyn Predictor>, PredictorErrors)> {
    if let Ok(name) = object.extract::<String>(py) {
        let built: Arc<dyn Predictor> = match name.as_str() {
            "constant-velocity" => Arc::new(confmerge_predict::ConstantVelocityPredictor::new(
                (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect(),
            )),
            "lstm" => Arc::new(
                confmerge_predict::LstmPredictor::from_json(reference_model, "the embedded reference model")
                    .map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?,
            ),
            other => {
                return Err(pyo3::exceptions::PyValueError::new_err(format!(
                "unknown built-in predictor {other:?}: \"constant-velocity\" or \"lstm\", or an object with stream()"
            )))
            }
        };
        return Ok((built, PredictorErrors::default()));
    }
    let predictor = PyPredictor::new(py, object, cfg.num_candidates)?;
    let mut errors = predictor.errors.clone();
    errors.mark_python(true);
    Ok((Arc::new(predictor), errors))
}
