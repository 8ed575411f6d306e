//! The guarantees of the bounds beyond the paper, tested statistically through
//! `BoundTable::new` (the code the policies use): over 200 random calibration/test splits of a
//! pool of i.i.d. simulated episodes,
//!
//! - **one-sided** at `eps`: each side covers a test HDV with probability `>= 1 - eps / 2`, so
//!   its window (and any slot's pair of sides) covers with `>= 1 - eps`;
//! - **joint** at `eps`: every HDV of a test episode in a cell is covered at once with
//!   probability `>= 1 - eps`, and at most `1 - eps + 1 / (K + 1)` (`K` calibration episodes);
//! - **monotone**: never below the conformal bound at its pooling, so its coverage is at least
//!   that bound's;
//! - **adaptive** at `eps`: over a stream with delayed labels, exchangeable or shifted, the
//!   long-run miscoverage is `eps + (alpha_1 - alpha_{T+1}) / (gamma T)` exactly (a deterministic
//!   guarantee, checked split by split), which comes within 0.01 of `eps` on a stream of the
//!   test episodes' HDVs whether or not its predictions are shifted.
//!
//! Given the pool, a uniformly random split makes calibration and test exchangeable, so the
//! guarantees hold for the mean over splits; the splits are i.i.d. given the pool, so the
//! standard error of that mean is the splits' standard deviation over `sqrt(200)`. A rank off by
//! one moves coverage by about `1 / (K + 1)`, inside these windows; the exact ranks (off by one,
//! eps not halved, HDVs counted instead of episodes) are checked on constructed data in the unit
//! tests of `bounds/table.rs`, which fail on any of those.

use confmerge_baselines::evaluation::{stream_coverage, Stream};
use confmerge_baselines::{
    AdaptiveConformal, BoundKind, BoundTable, CalibrationTable, UncertaintyBound, ADAPTIVE_GAMMA,
};
use confmerge_env::{EpisodeRng, ScenarioConfig};
use confmerge_predict::{collect_episode, ConstantVelocityPredictor, Dataset, Predictor, Trajectory};

const SPLITS: usize = 200;
const CALIBRATION: usize = 500;
const TEST: usize = 100;

/// One simulated episode: its HDVs, the constant-velocity predictions of each.
struct Episode {
    hdvs: Vec<(Trajectory, Vec<f32>)>,
    /// The HDV that stands for the episode in the per-HDV (i.i.d.) calibration.
    chosen: usize,
}

fn pool() -> (Vec<Episode>, Vec<f64>) {
    let cfg = ScenarioConfig::default();
    let candidates: Vec<f64> = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
    let cv = ConstantVelocityPredictor::new(candidates.clone());
    let episodes = (0..(CALIBRATION + TEST) as u64)
        .map(|seed| {
            let hdvs: Vec<(Trajectory, Vec<f32>)> = collect_episode(&cfg, 7_000 + seed)
                .unwrap()
                .into_iter()
                .map(|t| {
                    let p = cv.predict(&t);
                    (t, p)
                })
                .collect();
            let chosen = EpisodeRng::new(seed, 9).int_inclusive(0, hdvs.len() - 1);
            Episode { hdvs, chosen }
        })
        .collect();
    (episodes, candidates)
}

/// The calibration set of `episodes`: the chosen HDV of each (symmetric bounds pooled at
/// `pool_min`), and every HDV for the joint bound.
fn calibrate(episodes: &[&Episode], candidates: &[f64], pool_min: usize) -> CalibrationTable {
    let data = |trajectories: Vec<Trajectory>| Dataset {
        candidates: candidates.to_vec(),
        dt: 0.1,
        trajectories,
    };
    let chosen = data(episodes.iter().map(|e| e.hdvs[e.chosen].0.clone()).collect());
    let predictions: Vec<Vec<f32>> = episodes.iter().map(|e| e.hdvs[e.chosen].1.clone()).collect();
    let mut table = CalibrationTable::from_predictions_pooled(&chosen, &predictions, pool_min).unwrap();
    let all = data(
        episodes
            .iter()
            .flat_map(|e| e.hdvs.iter().map(|h| h.0.clone()))
            .collect(),
    );
    let all_predictions: Vec<Vec<f32>> = episodes
        .iter()
        .flat_map(|e| e.hdvs.iter().map(|h| h.1.clone()))
        .collect();
    table.add_platoons(&all, &all_predictions).unwrap();
    table
}

/// Mean and standard error over splits of per-split rates.
fn mean_se(rates: &[f64]) -> (f64, f64) {
    let n = rates.len() as f64;
    let mean = rates.iter().sum::<f64>() / n;
    let var = rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

#[test]
fn one_sided_joint_and_monotone_bounds_keep_their_guarantees() {
    let (episodes, candidates) = pool();
    let l_count = candidates.len();
    let mut rng = EpisodeRng::new(41, 3);
    let mut order: Vec<usize> = (0..episodes.len()).collect();
    for eps in [0.1, 0.05] {
        let (mut early, mut late, mut window, mut joint, mut mono, mut conformal) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut joint_upper = Vec::new();
        for _ in 0..SPLITS {
            confmerge_predict::train::shuffle(&mut order, &mut rng);
            let cal: Vec<&Episode> = order[..CALIBRATION].iter().map(|&i| &episodes[i]).collect();
            let table = calibrate(&cal, &candidates, 0);
            let one = BoundTable::new(BoundKind::OneSided { eps }, &table).unwrap();
            let jb = BoundTable::new(BoundKind::Joint { eps }, &table).unwrap();
            let mb = BoundTable::new(BoundKind::Monotone { eps }, &table).unwrap();
            // The conformal bound at the monotone bound's pooling, on the same set.
            let pooled = calibrate(&cal, &candidates, confmerge_baselines::bounds::MONOTONE_POOL_MIN);
            let cb = BoundTable::new(BoundKind::Conformal { eps }, &pooled).unwrap();
            let joint_cells = table.cells(confmerge_baselines::Score::Joint, 0);
            let (mut n, mut c_early, mut c_late, mut c_window, mut c_mono, mut c_conf) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
            let (mut n_joint, mut c_joint, mut upper) = (0.0, 0.0, 0.0);
            for &i in &order[CALIBRATION..CALIBRATION + TEST] {
                let e = &episodes[i];
                // Per HDV: the chosen one (i.i.d. with the calibration HDVs).
                let (traj, pred) = &e.hdvs[e.chosen];
                for t in 0..traj.steps() {
                    for l in 0..l_count {
                        let y = traj.targets[t * l_count + l];
                        if y.is_nan() {
                            continue;
                        }
                        let (mu, y) = (pred[t * l_count + l] as f64, y as f64);
                        let m = one.window(t, l);
                        n += 1.0;
                        c_early += (y >= mu - m.early) as u8 as f64;
                        c_late += (y <= mu + m.late) as u8 as f64;
                        c_window += m.covers(mu, y) as u8 as f64;
                        c_mono += ((y - mu).abs() <= mb.margin(t, l)) as u8 as f64;
                        c_conf += ((y - mu).abs() <= cb.margin(t, l)) as u8 as f64;
                    }
                }
                // Joint: per cell, every HDV of the episode in it.
                let steps = e.hdvs.iter().map(|h| h.0.steps()).max().unwrap();
                for t in 0..steps {
                    for l in 0..l_count {
                        let mut any = false;
                        let mut all = true;
                        for (traj, pred) in &e.hdvs {
                            let Some(&y) = traj.targets.get(t * l_count + l).filter(|y| !y.is_nan()) else {
                                continue;
                            };
                            any = true;
                            all &= ((y - pred[t * l_count + l]).abs() as f64) <= jb.margin(t, l);
                        }
                        if any {
                            n_joint += 1.0;
                            c_joint += all as u8 as f64;
                            // Beyond the table K = 0 (the bound is +inf there).
                            let k = joint_cells.scores.get(t * l_count + l).map_or(0, Vec::len);
                            upper += 1.0 / (k as f64 + 1.0);
                        }
                    }
                }
            }
            early.push(c_early / n);
            late.push(c_late / n);
            window.push(c_window / n);
            mono.push(c_mono / n);
            conformal.push(c_conf / n);
            joint.push(c_joint / n_joint);
            joint_upper.push(upper / n_joint);
        }
        let z = 4.5;
        for (name, rates, floor) in [
            ("early side", &early, 1.0 - eps / 2.0),
            ("late side", &late, 1.0 - eps / 2.0),
            ("one-sided window", &window, 1.0 - eps),
            ("joint", &joint, 1.0 - eps),
        ] {
            let (mean, se) = mean_se(rates);
            eprintln!("eps {eps} {name}: mean coverage {mean:.4} (se {se:.4}, floor {floor})");
            assert!(
                mean >= floor - z * se,
                "eps {eps} {name}: {mean:.4} < {floor} - {z} se ({se:.4})"
            );
        }
        let (mean, se) = mean_se(&joint);
        let slack = joint_upper.iter().sum::<f64>() / joint_upper.len() as f64;
        assert!(
            mean <= 1.0 - eps + slack + z * se,
            "eps {eps} joint: {mean:.4} above 1 - eps + 1/(K+1) = {:.4}: the rank is too high",
            1.0 - eps + slack
        );
        // The monotone bound dominates the conformal bound at its pooling, split by split.
        for (m, c) in mono.iter().zip(&conformal) {
            assert!(m >= c, "eps {eps}: monotone {m} below conformal {c}");
        }
        let (m, _) = mean_se(&mono);
        eprintln!("eps {eps} monotone: mean coverage {m:.4}");
    }
}

#[test]
fn the_adaptive_bound_reaches_nominal_long_run_coverage_with_or_without_shift() {
    let (episodes, candidates) = pool();
    let mut rng = EpisodeRng::new(43, 3);
    let mut order: Vec<usize> = (0..episodes.len()).collect();
    let eps = 0.1;
    let (mut fixed_shifted, mut adaptive_plain, mut adaptive_shifted) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..SPLITS {
        confmerge_predict::train::shuffle(&mut order, &mut rng);
        let cal: Vec<&Episode> = order[..CALIBRATION].iter().map(|&i| &episodes[i]).collect();
        let table = calibrate(&cal, &candidates, 0);
        let test: Vec<&Episode> = order[CALIBRATION..].iter().map(|&i| &episodes[i]).collect();
        // Every HDV of the test episodes, episode by episode: a stream of about 1000 HDVs.
        let data = Dataset {
            candidates: candidates.clone(),
            dt: 0.1,
            trajectories: test.iter().flat_map(|e| e.hdvs.iter().map(|h| h.0.clone())).collect(),
        };
        let plain: Vec<Vec<f32>> = test.iter().flat_map(|e| e.hdvs.iter().map(|h| h.1.clone())).collect();
        // A shift the calibration never saw: every prediction 10% short of what it was.
        let shifted: Vec<Vec<f32>> = plain.iter().map(|p| p.iter().map(|x| 0.9 * x).collect()).collect();
        for (predictions, out) in [(&plain, &mut adaptive_plain), (&shifted, &mut adaptive_shifted)] {
            let mut bound = AdaptiveConformal::new(eps, ADAPTIVE_GAMMA, &table).unwrap();
            let mut stream = Stream::default();
            stream_coverage(&data, predictions, &mut bound, &mut stream);
            let t = stream.labels as f64;
            let misses = (stream.labels - stream.hits) as f64;
            assert_eq!(bound.labels() as f64, t);
            assert_eq!(bound.misses() as f64, misses);
            // The guarantee's identity: alpha_{T+1} = alpha_1 + gamma (T eps - misses).
            let expected = eps + ADAPTIVE_GAMMA * (t * eps - misses);
            assert!(
                (bound.level() - expected).abs() < 1e-6,
                "{} vs {expected}",
                bound.level()
            );
            out.push(1.0 - misses / t);
        }
        let mut fixed = BoundTable::new(BoundKind::Conformal { eps }, &table).unwrap();
        let mut stream = Stream::default();
        stream_coverage(&data, &shifted, &mut fixed, &mut stream);
        fixed_shifted.push(stream.rate());
    }
    let (plain, _) = mean_se(&adaptive_plain);
    let (shifted, _) = mean_se(&adaptive_shifted);
    let (fixed, _) = mean_se(&fixed_shifted);
    eprintln!("adaptive: long-run coverage {plain:.4} unshifted, {shifted:.4} shifted; fixed shifted {fixed:.4}");
    for (name, rates) in [("unshifted", &adaptive_plain), ("shifted", &adaptive_shifted)] {
        let worst = rates.iter().map(|c| (c - (1.0 - eps)).abs()).fold(0.0, f64::max);
        eprintln!("adaptive {name}: worst split {worst:.4} from nominal");
        assert!(worst <= 0.01, "adaptive {name}: a split {worst:.4} from nominal");
    }
    // The shift is real: the fixed bound falls well short of nominal on it.
    assert!(
        fixed < 1.0 - eps - 0.05,
        "fixed bound on the shifted stream: {fixed:.4}"
    );
}
