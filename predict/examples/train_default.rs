//! Collects the default simulated splits, trains the LSTM and compares its test MSE with the
//! constant-velocity predictor: `cargo run --release -p confmerge-predict --example train_default`.

use confmerge_env::ScenarioConfig;
use confmerge_predict::*;
use std::time::Instant;

fn main() -> Result<(), PredictError> {
    let cfg = ScenarioConfig::default();
    let start = Instant::now();
    let splits = collect_splits(&cfg, &SplitSizes::default())?;
    println!(
        "collected {} / {} / {} trajectories (max {} steps) in {:.2} s",
        splits.train.len(),
        splits.calibration.len(),
        splits.test.len(),
        splits.train.max_steps(),
        start.elapsed().as_secs_f64()
    );
    let start = Instant::now();
    let (model, report) = train(&splits.train, &TrainConfig::default())?;
    println!(
        "trained {} epochs (best {}) in {:.2} s, median {:.3} s/epoch, best val MSE {:.4} (normalised)",
        report.epochs.len(),
        report.best_epoch,
        start.elapsed().as_secs_f64(),
        report.median_epoch_seconds,
        report.best_validation_mse
    );
    let cv = ConstantVelocityPredictor::new(splits.test.candidates.clone());
    let lstm_mse = masked_mse(&splits.test, &model.predict_dataset(&splits.test)?);
    let cv_mse = masked_mse(&splits.test, &cv.predict_dataset(&splits.test)?);
    println!("test MSE: lstm {lstm_mse:.4} s^2, constant-velocity {cv_mse:.4} s^2");
    Ok(())
}
