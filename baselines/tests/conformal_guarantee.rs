//! The split-conformal guarantee, tested statistically: over 200 random calibration/test
//! splits of i.i.d. HDV trajectories, the mean coverage of every cell `(t, l)` lies in
//! `[1 - eps, 1 - eps + 1/(K+1)]` up to Monte-Carlo error, for the LSTM and for the
//! constant-velocity predictor.

use confmerge_baselines::bounds::{nonconformity_scores, split_study};
use confmerge_env::ScenarioConfig;
use confmerge_predict::*;

const SPLITS: usize = 200;
const CALIBRATION: usize = 500;
const TEST: usize = 100;

fn check(name: &str, scores: &[Vec<f64>]) {
    for eps in [0.1, 0.05] {
        let stats = split_study(scores, CALIBRATION, TEST, SPLITS, eps, 17).unwrap().cells;
        let (mut cov, mut tot, mut checked, mut slack) = (0.0, 0.0, 0, 0.0);
        for (cell, st) in stats.iter().enumerate() {
            if st.total < 100.0 {
                continue;
            }
            let mean = st.covered / st.total;
            // Per split the coverage varies through the calibration draw (variance about
            // eps(1-eps)/K) and the test draw (eps(1-eps)/n); the mean over the splits divides by
            // their number. z = 4.5 keeps the family of a few thousand cells safe (Bonferroni).
            let per_split_tests = st.total / SPLITS as f64;
            let se = ((1.0 - eps) * eps * (1.0 / st.min_k as f64 + 1.0 / per_split_tests) / SPLITS as f64).sqrt();
            let lo = 1.0 - eps - 4.5 * se;
            let hi = 1.0 - eps + 1.0 / (st.min_k as f64 + 1.0) + 4.5 * se;
            assert!(
                mean >= lo && mean <= hi,
                "{name} eps {eps} cell {cell}: mean coverage {mean:.4} outside [{lo:.4}, {hi:.4}] (K >= {})",
                st.min_k
            );
            cov += st.covered;
            tot += st.total;
            slack += st.total / (st.min_k as f64 + 1.0);
            checked += 1;
        }
        let overall = cov / tot;
        assert!(checked > 100, "{name}: only {checked} cells checked");
        let upper = 1.0 - eps + slack / tot;
        assert!(
            overall >= 1.0 - eps - 0.002 && overall <= upper + 0.002,
            "{name} eps {eps}: overall {overall:.4} outside [{:.4}, {upper:.4}]",
            1.0 - eps
        );
        eprintln!("{name} eps {eps}: {checked} cells, overall mean coverage {overall:.4}");
    }
}

#[test]
fn mean_coverage_per_cell_is_within_the_conformal_bounds() {
    let cfg = ScenarioConfig::default();
    let sizes = SplitSizes {
        train: 600,
        calibration: CALIBRATION + TEST,
        test: 0,
        seed: 99,
    };
    let splits = collect_splits(&cfg, &sizes).unwrap();
    let pool = &splits.calibration; // one HDV per episode: i.i.d.
    let (model, _) = train(
        &splits.train,
        &TrainConfig {
            max_epochs: 5,
            progress: false,
            ..TrainConfig::default()
        },
    )
    .unwrap();
    let cv = ConstantVelocityPredictor::new(pool.candidates.clone());
    check(
        "lstm",
        &nonconformity_scores(pool, &model.predict_dataset(pool).unwrap()),
    );
    check(
        "constant-velocity",
        &nonconformity_scores(pool, &cv.predict_dataset(pool).unwrap()),
    );
}
