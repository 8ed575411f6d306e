//! The split-conformal guarantee, tested statistically: over 200 random calibration/test
//! splits of i.i.d. HDV trajectories, the mean coverage of every cell `(t, l)` lies in
//! `[1 - eps, 1 - eps + 1/(K+1)]` up to Monte-Carlo error, for the LSTM and for the
//! constant-velocity predictor.

use confmerge_baselines::bounds::{cell_scores, conformal_rank};
use confmerge_baselines::evaluation::{nonconformity_scores, split_study, split_study_pooled};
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
            // Every cell with a test point: the window below widens with few of them.
            if st.total == 0.0 {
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

/// Pooling late cells (`K_min = 100`), checked for what it guarantees and measured for what it
/// does not. A pooled cell `(t, l)` is calibrated on the largest score over steps `[t0, t]` of
/// the calibration HDVs not yet arrived at `t0`; its guarantee is that a test HDV not yet
/// arrived at `t0` has its own largest score over those steps covered with probability
/// `>= 1 - eps`. Checked over 200 random splits, pooled cells together (the per-step check's
/// z = 4.5). What it does not guarantee is coverage at `t` of the HDVs still not arrived at
/// `t`: those are the slow ones with the larger errors, and the split study of the per-step
/// scores measures how far below `1 - eps` they fall (printed; the README quotes it). Hence
/// pooling is an option, off by default.
fn check_pooled(name: &str, scores: &[Vec<f64>], l_count: usize) {
    const POOL_MIN: usize = 100;
    let steps = scores.iter().map(|s| s.len()).max().unwrap() / l_count;
    for eps in [0.1, 0.05] {
        let mut rng = confmerge_env::EpisodeRng::new(29, 3);
        let mut order: Vec<usize> = (0..scores.len()).collect();
        let (mut covered, mut total) = (0usize, 0usize);
        for _ in 0..SPLITS {
            confmerge_predict::train::shuffle(&mut order, &mut rng);
            let (cal, rest) = order.split_at(CALIBRATION);
            let views: Vec<&[f64]> = cal.iter().map(|&i| scores[i].as_slice()).collect();
            let (mut cells, from) = cell_scores(&views, steps, l_count, POOL_MIN);
            for l in 0..l_count {
                // The pooled cells of a candidate are a tail `t0 + 1..steps` sharing `t0`.
                let Some(first) = (0..steps).find(|&t| from[t * l_count + l] != t) else {
                    continue;
                };
                let t0 = from[first * l_count + l];
                let bounds: Vec<f64> = (first..steps)
                    .map(|t| {
                        let cell = &mut cells[t * l_count + l];
                        assert!(
                            cell.len() >= POOL_MIN,
                            "{name}: a pooled cell holds only {}",
                            cell.len()
                        );
                        match conformal_rank(cell.len(), eps).unwrap() {
                            None => f64::INFINITY,
                            Some(q) => *cell.select_nth_unstable_by(q - 1, f64::total_cmp).1,
                        }
                    })
                    .collect();
                for &i in &rest[..TEST] {
                    let score = |s: usize| scores[i].get(s * l_count + l).copied().filter(|r| !r.is_nan());
                    let Some(mut largest) = score(t0) else {
                        continue;
                    };
                    for t in t0 + 1..first {
                        largest = score(t).map_or(largest, |r| largest.max(r));
                    }
                    for (t, bound) in (first..steps).zip(&bounds) {
                        largest = score(t).map_or(largest, |r| largest.max(r));
                        total += 1;
                        covered += (largest <= *bound) as usize;
                    }
                }
            }
        }
        let rate = covered as f64 / total as f64;
        // The pooled cells of a split share its calibration draw and its test HDVs, so the
        // standard error is the per-cell one of `check` at the smallest K (K_min).
        let se = ((1.0 - eps) * eps * (1.0 / POOL_MIN as f64 + 1.0 / TEST as f64) / SPLITS as f64).sqrt();
        assert!(
            rate >= 1.0 - eps - 4.5 * se,
            "{name} eps {eps}: pooled maxima covered {rate:.4} < {:.4} ({total} points)",
            1.0 - eps - 4.5 * se
        );
        let per_step = split_study_pooled(scores, l_count, CALIBRATION, TEST, SPLITS, eps, 17, POOL_MIN).unwrap();
        let plain = split_study(scores, CALIBRATION, TEST, SPLITS, eps, 17).unwrap();
        let (mut c, mut n) = (0.0, 0.0);
        for (p, q) in plain.cells.iter().zip(&per_step.cells) {
            if p.total > 0.0 && p.min_k < POOL_MIN {
                c += q.covered;
                n += q.total;
            }
        }
        eprintln!(
            "{name} eps {eps}: pooled maxima covered {rate:.4} over {total} points (guarantee); \
             per-step coverage of the pooled cells {:.4} over {n} points (not guaranteed)",
            c / n
        );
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
    let l_count = pool.num_candidates();
    check_pooled(
        "lstm",
        &nonconformity_scores(pool, &model.predict_dataset(pool).unwrap()),
        l_count,
    );
    check_pooled(
        "constant-velocity",
        &nonconformity_scores(pool, &cv.predict_dataset(pool).unwrap()),
        l_count,
    );
}
