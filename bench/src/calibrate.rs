//! Split-conformal calibration of any arrival-time predictor, as command 1 calibrates the LSTM.

use confmerge_baselines::{coverage, BoundKind, BoundTable, CalibrationTable, Coverage};
use confmerge_env::{ScenarioConfig, ScenarioStamp};
use confmerge_predict::{collect_platoons, collect_splits, Dataset, PlatoonSplit, Predictor, SplitSizes};

use crate::error::HarnessError;

/// Calibration episodes whose platoons are collected and scored at once (held no longer).
const PLATOON_BATCH: usize = 100;

/// The calibration set of `predictor` on `calibration` (the calibration split of
/// [`collect_splits`] with `sizes`, one HDV per episode): the signed residuals per trajectory,
/// the symmetric bounds' late cells pooled to `pool_min` scores, and the platoon maxima of the
/// same episodes for the bound joint over drivers; stamped with `scenario`. What `reproduce`
/// writes as `calibration.bin`, for a predictor of one's own as for the LSTM (whose fingerprint
/// the caller adds as `model`).
pub fn calibrate(
    scenario: &ScenarioConfig,
    predictor: &dyn Predictor,
    calibration: &Dataset,
    sizes: &SplitSizes,
    pool_min: usize,
) -> Result<CalibrationTable, HarnessError> {
    let mut table =
        CalibrationTable::from_predictions_pooled(calibration, &predictor.predict_dataset(calibration)?, pool_min)?;
    for start in (0..sizes.calibration).step_by(PLATOON_BATCH) {
        let end = (start + PLATOON_BATCH).min(sizes.calibration);
        let platoons = collect_platoons(scenario, sizes, PlatoonSplit::Calibration, start..end)?;
        table.add_platoons(&platoons, &predictor.predict_dataset(&platoons)?)?;
    }
    table.scenario = Some(ScenarioStamp::of(scenario));
    Ok(table)
}

/// [`calibrate`] on the calibration split it collects itself (`sizes.train` is not used: no
/// training data is simulated).
pub fn calibrate_on_scenario(
    scenario: &ScenarioConfig,
    predictor: &dyn Predictor,
    sizes: &SplitSizes,
    pool_min: usize,
) -> Result<CalibrationTable, HarnessError> {
    let splits = collect_splits(
        scenario,
        &SplitSizes {
            train: 0,
            test: 0,
            ..sizes.clone()
        },
    )?;
    calibrate(scenario, predictor, &splits.calibration, sizes, pool_min)
}

/// Checks that `predictor` and `calibration` (a predictor of one's own and its calibration)
/// fit `scenario`: the same candidates, and a calibration made for `scenario` if it says.
pub fn check_fit(
    scenario: &ScenarioConfig,
    predictor: &dyn Predictor,
    calibration: &CalibrationTable,
) -> Result<(), HarnessError> {
    if calibration.num_candidates != scenario.num_candidates || predictor.num_candidates() != scenario.num_candidates {
        return Err(HarnessError::Calibration {
            path: "the calibration given".into(),
            reason: format!(
                "it scores {} candidates, predictor `{}` predicts {} and the scenario has {}",
                calibration.num_candidates,
                predictor.name(),
                predictor.num_candidates(),
                scenario.num_candidates
            ),
        });
    }
    let running = ScenarioStamp::of(scenario);
    match calibration
        .scenario
        .as_ref()
        .filter(|s| s.fingerprint != running.fingerprint)
    {
        Some(made_for) => Err(HarnessError::ScenarioMismatch {
            file: "the calibration given".into(),
            made_for: made_for.clone(),
            running,
        }),
        None => Ok(()),
    }
}

/// Open-loop coverage of `predictor` on the test split of [`collect_splits`] with `sizes` (one
/// HDV of each of `sizes.test` episodes, never seen in calibration) under bound `kind` built
/// from `calibration`: the share of (step, candidate) cells whose interval holds the true
/// arrival, as `results/coverage.csv` counts it.
pub fn open_loop_coverage(
    scenario: &ScenarioConfig,
    predictor: &dyn Predictor,
    calibration: &CalibrationTable,
    sizes: &SplitSizes,
    kind: BoundKind,
) -> Result<Coverage, HarnessError> {
    check_fit(scenario, predictor, calibration)?;
    let splits = collect_splits(
        scenario,
        &SplitSizes {
            train: 0,
            calibration: 0,
            ..sizes.clone()
        },
    )?;
    let predictions = predictor.predict_dataset(&splits.test)?;
    Ok(coverage(
        &splits.test,
        &predictions,
        &BoundTable::new(kind, calibration)?,
    ))
}
