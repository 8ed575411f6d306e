//! What policies are built from: the trained model, its calibration and the scenario.

use std::sync::Arc;

use confmerge_baselines::{
    check_eps, policy_spec, CalibrationTable, Labelled, MergePolicy, PolicyError, PolicyInputs, Shield,
};
use confmerge_env::{ScenarioConfig, ScenarioStamp};
use confmerge_predict::{LstmPredictor, Predictor};

use crate::error::HarnessError;

/// The code an episode's result depends on: the crate version and a hash of the source of
/// every crate of the pipeline and of `Cargo.lock` (made by `build.rs`).
pub const CODE_VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), "+", env!("CONFMERGE_CODE_HASH"));

/// What policies are built from: the trained model and its calibration scores.
#[derive(Clone)]
pub struct Toolbox {
    /// The scenario the policies run in.
    pub config: ScenarioConfig,
    /// The arrival-time predictor: the trained LSTM, or a predictor of one's own
    /// ([`Toolbox::with_predictor`]).
    pub model: Arc<dyn Predictor>,
    /// What identifies the predictor in [`Toolbox::fingerprint`]: the LSTM's model file, or
    /// the identity a predictor of one's own was given.
    pub model_identity: Arc<str>,
    /// Its calibration scores per cell.
    pub calibration: Arc<CalibrationTable>,
    /// Set when the model and calibration were made for another scenario than `config` and
    /// the caller asked for that (a shift study): says which, for the outputs to label.
    pub shift: Option<String>,
}

impl std::fmt::Debug for Toolbox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Toolbox")
            .field("config", &self.config)
            .field("model", &self.model.name())
            .field("calibration", &self.calibration)
            .field("shift", &self.shift)
            .finish_non_exhaustive()
    }
}

/// Reads a `calibration.bin` (as `reproduce` writes it, [`CalibrationTable::to_compact`]); an
/// unreadable or damaged file is an error naming it.
pub fn read_calibration(path: &std::path::Path) -> Result<CalibrationTable, HarnessError> {
    let bytes = std::fs::read(path).map_err(|source| HarnessError::CalibrationRead {
        path: path.display().to_string(),
        source,
    })?;
    CalibrationTable::from_compact(&bytes).map_err(|reason| HarnessError::Calibration {
        path: path.display().to_string(),
        reason,
    })
}

impl Toolbox {
    /// Tools from a model just trained and its calibration, for the scenario they were made in
    /// (no checks: `reproduce` made both).
    pub fn trained(config: ScenarioConfig, model: LstmPredictor, calibration: CalibrationTable) -> Self {
        Self {
            config,
            model_identity: model.to_json().into(),
            model: Arc::new(model),
            calibration: Arc::new(calibration),
            shift: None,
        }
    }

    /// Loads `model.json` and `calibration.bin` from `dir` (as written by `reproduce`), which
    /// must have been made for scenario `config` and for each other.
    pub fn load(config: ScenarioConfig, dir: &std::path::Path) -> Result<Self, HarnessError> {
        Self::load_for(config, dir, false)
    }

    /// [`Toolbox::load`]; with `allow_shift`, a model and calibration made for another scenario
    /// are accepted and the toolbox says so in [`Toolbox::shift`] (a shift study). A
    /// calibration of another model is an error either way.
    pub fn load_for(config: ScenarioConfig, dir: &std::path::Path, allow_shift: bool) -> Result<Self, HarnessError> {
        if !dir.join("model.json").exists() {
            return Err(HarnessError::MissingModel {
                dir: dir.display().to_string(),
            });
        }
        let model = LstmPredictor::load(&dir.join("model.json"))?;
        let calibration = read_calibration(&dir.join("calibration.bin"))?;
        let origin = |file: &str| dir.join(file).display().to_string();
        Self::from_parts(
            config,
            (model, &origin("model.json")),
            (calibration, &origin("calibration.bin")),
            allow_shift,
        )
    }

    /// The reference model and calibration of the `paper` scenario that a build embeds (the
    /// Python wheel): `model.json` and `calibration.bin` (see
    /// [`CalibrationTable::to_compact`]), checked as [`Toolbox::load_for`] checks files.
    pub fn from_embedded(
        config: ScenarioConfig,
        model_json: &str,
        calibration_bin: &[u8],
        allow_shift: bool,
    ) -> Result<Self, HarnessError> {
        Self::from_bytes(
            config,
            (model_json, "the embedded reference model"),
            (calibration_bin, "the embedded reference calibration"),
            allow_shift,
        )
    }

    /// A model file's text and a calibration file's bytes, read elsewhere (the Ray workers get
    /// them through the object store), checked as [`Toolbox::load_for`] checks files; the
    /// `origin`s name where they came from in errors.
    pub fn from_bytes(
        config: ScenarioConfig,
        (model_json, model_origin): (&str, &str),
        (calibration_bin, calibration_origin): (&[u8], &str),
        allow_shift: bool,
    ) -> Result<Self, HarnessError> {
        let model = LstmPredictor::from_json(model_json, model_origin)?;
        let calibration =
            CalibrationTable::from_compact(calibration_bin).map_err(|reason| HarnessError::Calibration {
                path: calibration_origin.into(),
                reason,
            })?;
        Self::from_parts(
            config,
            (model, model_origin),
            (calibration, calibration_origin),
            allow_shift,
        )
    }

    /// Checks that a model and its calibration fit each other and `config` (the scenario they
    /// were made for, unless `allow_shift`); `origin`s name them in errors.
    fn from_parts(
        config: ScenarioConfig,
        (model, model_origin): (LstmPredictor, &str),
        (calibration, calibration_origin): (CalibrationTable, &str),
        allow_shift: bool,
    ) -> Result<Self, HarnessError> {
        let bad = |reason: String| HarnessError::Calibration {
            path: calibration_origin.to_string(),
            reason,
        };
        // The set's own invariants (shapes, finite values, at most MAX_STEPS) are checked when
        // it is read (`CalibrationTable::from_compact`).
        if calibration.num_candidates != model.layout.num_candidates
            || calibration.num_candidates != config.num_candidates
        {
            return Err(bad(format!(
                "calibration has {} candidates, the model {} and the scenario {}",
                calibration.num_candidates, model.layout.num_candidates, config.num_candidates
            )));
        }
        if let Some(made_with) = &calibration.model {
            if *made_with != model.fingerprint() {
                return Err(bad(format!(
                    "it scores the predictions of model {made_with}, but model.json is {}",
                    model.fingerprint()
                )));
            }
        }
        let running = ScenarioStamp::of(&config);
        let mut shift = None;
        for (file, stamp) in [
            (model_origin, &model.scenario),
            (calibration_origin, &calibration.scenario),
        ] {
            if let Some(made_for) = stamp.as_ref().filter(|s| s.fingerprint != running.fingerprint) {
                if !allow_shift {
                    return Err(HarnessError::ScenarioMismatch {
                        file: file.to_string(),
                        made_for: made_for.clone(),
                        running: running.clone(),
                    });
                }
                shift = Some(format!(
                    "shift study: model and calibration made for scenario {made_for}, deployed in scenario {running}"
                ));
            }
        }
        Ok(Self {
            config,
            model_identity: model.to_json().into(),
            model: Arc::new(model),
            calibration: Arc::new(calibration),
            shift,
        })
    }

    /// Tools with a predictor of one's own and its calibration (`calibrate`), for scenario
    /// `config`: the registry's planners then predict with it. The calibration must have the
    /// scenario's candidates and, if stamped, be made for `config`; `identity` names the
    /// predictor in the fingerprint (its version, its weights' hash: what the caches key on).
    pub fn with_predictor(
        config: ScenarioConfig,
        predictor: Arc<dyn Predictor>,
        calibration: CalibrationTable,
        identity: &str,
    ) -> Result<Self, HarnessError> {
        config.validate().map_err(confmerge_env::EnvError::from)?;
        crate::calibrate::check_fit(&config, &*predictor, &calibration)?;
        Ok(Self {
            config,
            model_identity: format!("predictor {} {identity}", predictor.name()).into(),
            model: predictor,
            calibration: Arc::new(calibration),
            shift: None,
        })
    }

    /// Builds policy `name` of the registry ([`confmerge_baselines::POLICIES`]) at miscoverage `eps` (given only to
    /// policies that use it; ignored by the others), with its default parameters.
    pub fn policy(&self, name: &str, eps: f64) -> Result<Box<dyn MergePolicy>, HarnessError> {
        self.policy_with(name, Some(eps), &[])
    }

    /// Builds policy `name` with `eps` (`None` for policies without one) and parameters
    /// `params` (`name = value` pairs over the defaults of its [`confmerge_baselines::PolicySpec`]).
    pub fn policy_with(
        &self,
        name: &str,
        eps: Option<f64>,
        params: &[(String, f64)],
    ) -> Result<Box<dyn MergePolicy>, HarnessError> {
        let spec = policy_spec(name)?;
        let eps = if spec.uses_eps {
            Some(check_eps(eps.ok_or_else(|| PolicyError::MissingEps(name.into()))?)?)
        } else {
            None
        };
        let values = spec.param_values(params)?;
        Ok((spec.build)(&self.inputs(eps, &values))?)
    }

    /// [`Toolbox::policy_with`], named `label` in result rows ([`Labelled`]): a registry
    /// policy with parameters a study chose (the risk calibration's `conformal-ltt`).
    pub fn policy_labelled(
        &self,
        name: &str,
        label: &str,
        eps: Option<f64>,
        params: &[(String, f64)],
    ) -> Result<Box<dyn MergePolicy>, HarnessError> {
        Ok(Box::new(Labelled::new(self.policy_with(name, eps, params)?, label)))
    }

    /// A conformal safety shield ([`Shield`]) whose guard is the planner with bound `bound` (a
    /// name of the bound registry, `BOUNDS`) at miscoverage `eps`.
    pub fn shield(&self, bound: &str, eps: f64) -> Result<Shield, HarnessError> {
        let eps = check_eps(eps)?;
        let guard = confmerge_baselines::planner("shield", "shield", bound, &self.inputs(Some(eps), &[]))?;
        Ok(Shield::new(guard))
    }

    fn inputs<'a>(&'a self, eps: Option<f64>, params: &'a [f64]) -> PolicyInputs<'a> {
        PolicyInputs {
            config: &self.config,
            predictor: &*self.model,
            calibration: &self.calibration,
            eps,
            params,
        }
    }

    /// A fingerprint of everything a sweep cell depends on besides its policy and seeds: the
    /// model, the calibration, the scenario and the code ([`CODE_VERSION`]), so that cached
    /// cells are reused only for exactly these inputs.
    pub fn fingerprint(&self) -> String {
        self.fingerprint_with_code(CODE_VERSION)
    }

    /// [`Toolbox::fingerprint`] for code version `code`.
    pub fn fingerprint_with_code(&self, code: &str) -> String {
        let text = format!(
            "{}{}{}{code}",
            self.model_identity,
            self.calibration.checksum(),
            serde_json::to_string(&self.config).expect("serialises")
        );
        confmerge_env::fnv1a_hex(text.into_bytes())
    }

    /// Whether a policy uses `eps` (the others are run once); unknown names do not.
    pub fn uses_eps(name: &str) -> bool {
        policy_spec(name).is_ok_and(|s| s.uses_eps)
    }
}
