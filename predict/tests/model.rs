//! Training, streaming, persistence and bad input of the predictors.

use confmerge_env::ScenarioConfig;
use confmerge_predict::*;

fn small_splits() -> SimulatedSplits {
    let sizes = SplitSizes {
        train: 300,
        calibration: 40,
        test: 40,
        seed: 5,
    };
    collect_splits(&ScenarioConfig::default(), &sizes).unwrap()
}

fn quick_train(data: &Dataset) -> LstmPredictor {
    let cfg = TrainConfig {
        max_epochs: 6,
        progress: false,
        ..TrainConfig::default()
    };
    train(data, &cfg).unwrap().0
}

#[test]
fn splits_have_requested_sizes_masks_and_disjoint_episodes() {
    let s = small_splits();
    assert_eq!(s.train.len(), 300);
    assert_eq!(s.calibration.len(), 40);
    assert_eq!(s.test.len(), 40);
    let train_eps: std::collections::HashSet<u64> = s.train.trajectories.iter().map(|t| t.source).collect();
    assert!(s
        .calibration
        .trajectories
        .iter()
        .all(|t| !train_eps.contains(&t.source)));
    for t in &s.train.trajectories {
        t.validate(0, 10).unwrap();
        // Once a candidate is masked (passed), it stays masked.
        for l in 0..10 {
            let col: Vec<bool> = (0..t.steps()).map(|k| t.targets[k * 10 + l].is_nan()).collect();
            if let Some(first) = col.iter().position(|&m| m) {
                assert!(col[first..].iter().all(|&m| m), "mask reopens");
            }
        }
        // Unmasked time-to-arrival decreases by dt per step.
        for k in 1..t.steps() {
            for l in 0..10 {
                let (a, b) = (t.targets[(k - 1) * 10 + l], t.targets[k * 10 + l]);
                if !a.is_nan() && !b.is_nan() {
                    assert!((a - b - 0.1).abs() < 1e-4);
                }
            }
        }
    }
}

#[test]
fn training_is_deterministic_and_reduces_the_loss() {
    let s = small_splits();
    let cfg = TrainConfig {
        max_epochs: 4,
        patience: 10,
        progress: false,
        ..TrainConfig::default()
    };
    let (a, ra) = train(&s.train, &cfg).unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let (b, _) = one.install(|| train(&s.train, &cfg)).unwrap();
    assert_eq!(a.params, b.params, "training must not depend on the thread count");
    let first = ra.epochs[0].1;
    assert!(ra.best_validation_mse < first, "{:?}", ra.epochs);
}

/// The stream (its own gate and head order, for speed) does each lane's arithmetic operation for
/// operation as the batch pass does: the same bits, not merely close.
#[test]
fn streaming_is_batch_prediction_bit_for_bit() {
    let s = small_splits();
    let model = quick_train(&s.train);
    let items: Vec<&Trajectory> = s.test.trajectories.iter().take(3).collect();
    let batch = model.predict_many(&items);
    let steps = items.iter().map(|t| t.steps()).min().unwrap();
    let mut stream = model.stream();
    stream.reset(3);
    let mut out = vec![0.0; 3 * 10];
    for k in 0..steps {
        let obs: Vec<[f64; 8]> = items.iter().map(|t| t.obs[k].map(|v| v as f64)).collect();
        stream.step(&obs, &mut out);
        for (n, pred) in batch.iter().enumerate() {
            for l in 0..10 {
                let (a, b) = (out[n * 10 + l], pred[k * 10 + l] as f64);
                assert_eq!(a, b, "step {k} hdv {n} l {l}");
            }
        }
    }
}

/// A network with random weights: the streaming arithmetic does not care whether it learnt.
fn random_model() -> LstmPredictor {
    let layout = network::Layout::new(10);
    let mut rng = confmerge_env::EpisodeRng::new(7, 0);
    LstmPredictor {
        layout,
        params: network::init_params(&layout, || rng.uniform()),
        norm: Normalisation {
            input_mean: [0.0; 8],
            input_std: [30.0; 8],
            target_scale: 10.0,
        },
        scenario: None,
    }
}

#[test]
fn a_stream_takes_hdvs_that_come_into_view_and_retires_cleared_ones() {
    // HDV k observes `obs(k, t)`; HDVs 9 and 10 come into view at steps 5 and 12. Each one's
    // predictions must be those of a stream that saw only it, from its first observation on
    // (bit for bit: the lanes of a block are independent), whether or not the first block of
    // eight was retired meanwhile.
    let model = random_model();
    let obs = |k: usize, t: usize| -> [f64; 8] {
        let x = (k * 31 + t * 7) as f64;
        [x.sin() * 50.0, 25.0, x.cos() * 40.0, 24.0, -30.0, 23.0, 10.0, 20.0]
    };
    let entry = |k: usize| match k {
        9 => 5,
        10 => 12,
        _ => 0,
    };
    let steps = 20;
    let run_shared = |retire_at: Option<usize>| {
        let mut stream = model.stream();
        stream.reset(9);
        let mut out = vec![0.0; 11 * 10];
        let mut per_step = Vec::new();
        for t in 0..steps {
            let n = (0..11).filter(|&k| entry(k) <= t).count();
            let rows: Vec<[f64; 8]> = (0..n).map(|k| obs(k, t - entry(k))).collect();
            if retire_at == Some(t) {
                stream.retire(8);
            }
            stream.step(&rows, &mut out[..n * 10]);
            per_step.push(out[..n * 10].to_vec());
        }
        per_step
    };
    let alone = |k: usize| {
        let mut stream = model.stream();
        stream.reset(1);
        let mut out = vec![0.0; 10];
        (entry(k)..steps)
            .map(|t| {
                stream.step(&[obs(k, t - entry(k))], &mut out);
                out.clone()
            })
            .collect::<Vec<_>>()
    };
    for (shared, retired) in [(run_shared(None), false), (run_shared(Some(14)), true)] {
        for k in [0, 7, 8, 9, 10] {
            for (i, want) in alone(k).iter().enumerate() {
                let t = entry(k) + i;
                if retired && k < 8 && t >= 14 {
                    continue; // retired: stale by design
                }
                assert_eq!(&shared[t][k * 10..(k + 1) * 10], &want[..], "hdv {k} step {t}");
            }
        }
    }
}

#[test]
fn constant_velocity_predicts_distance_over_speed() {
    let cv = ConstantVelocityPredictor::new(vec![100.0, 120.0]);
    let t = Trajectory::from_flat(&[0.0, 0.0, 60.0, 20.0, 0.0, 0.0, 0.0, 0.0], 8, vec![0.0, 0.0]).unwrap();
    let p = cv.predict(&t);
    assert_eq!(p, vec![2.0, 3.0]);
}

#[test]
fn save_load_roundtrip_and_corruption_errors() {
    let s = small_splits();
    let model = quick_train(&s.train);
    let dir = std::env::temp_dir().join(format!("confmerge-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.json");
    model.save(&path).unwrap();
    let loaded = LstmPredictor::load(&path).unwrap();
    assert_eq!(loaded, model);

    let text = std::fs::read_to_string(&path).unwrap();
    let truncated = &text[..text.len() / 2];
    let err = LstmPredictor::from_json(truncated, "t").unwrap_err().to_string();
    assert!(err.contains("truncated or corrupted"), "{err}");
    // Change one digit of the parameters: still valid JSON, caught by the checksum.
    let at = text.find("\"params\":[").unwrap() + 12;
    let mut bytes = text.into_bytes();
    let pos = (at..bytes.len())
        .find(|&i| bytes[i].is_ascii_digit() && bytes[i] != b'7')
        .unwrap();
    bytes[pos] = b'7';
    let err = LstmPredictor::from_json(std::str::from_utf8(&bytes).unwrap(), "c")
        .unwrap_err()
        .to_string();
    assert!(err.contains("checksum"), "{err}");
    // The checksum covers the normalisation too: one changed digit of target_scale is caught,
    // and an out-of-range number (parsed as an f32 infinity) is refused even with a matching
    // checksum.
    let text = model.to_json();
    let at = text.find("\"target_scale\":").unwrap() + "\"target_scale\":".len();
    let mut bytes = text.clone().into_bytes();
    bytes[at] = if bytes[at] == b'9' { b'8' } else { b'9' };
    let err = LstmPredictor::from_json(std::str::from_utf8(&bytes).unwrap(), "n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("checksum"), "{err}");
    let mut huge = model.clone();
    huge.norm.target_scale = f32::INFINITY;
    assert!(
        LstmPredictor::from_json(&huge.to_json(), "h").is_err(),
        "an infinite scale is refused"
    );
    let end = text[at..].find([',', '}']).unwrap() + at;
    let spliced = format!("{}1e39{}", &text[..at], &text[end..]);
    assert!(LstmPredictor::from_json(&spliced, "s").is_err(), "1e39 is refused");
    let err = LstmPredictor::load(&dir.join("missing.json")).unwrap_err();
    assert!(matches!(err, PredictError::Io { .. }));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_gives_typed_errors() {
    assert!(matches!(
        Trajectory::from_flat(&[0.0; 14], 7, vec![]),
        Err(PredictError::WrongInputWidth { expected: 8, got: 7 })
    ));
    let mut s = small_splits();
    s.train.trajectories[3].obs[2][5] = f32::NAN;
    let err = train(
        &s.train,
        &TrainConfig {
            progress: false,
            ..TrainConfig::default()
        },
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            PredictError::NonFiniteObservation {
                trajectory: 3,
                step: 2,
                feature: 5,
                ..
            }
        ),
        "{err}"
    );
    // Finite but meaningless values: a position of 1e30 m, a negative or infinite time to
    // arrival. Each names the trajectory, step and entry.
    let mut s = small_splits();
    s.train.trajectories[1].obs[4][2] = 1e30;
    assert!(matches!(
        s.train.validate(),
        Err(PredictError::ObservationOutOfRange {
            trajectory: 1,
            step: 4,
            feature: 2,
            ..
        })
    ));
    for bad in [-1e9_f32, -0.5, f32::INFINITY, 1e6] {
        let mut s = small_splits();
        s.train.trajectories[2].targets[3 * 10 + 7] = bad;
        match s.train.validate() {
            Err(PredictError::TargetOutOfRange {
                trajectory: 2,
                step: 3,
                candidate: 7,
                value,
            }) => assert_eq!(value, bad as f64),
            other => panic!("{bad}: {other:?}"),
        }
    }
    let empty = Dataset {
        candidates: vec![1.0],
        dt: 0.1,
        trajectories: vec![],
    };
    assert!(matches!(
        train(&empty, &TrainConfig::default()),
        Err(PredictError::EmptyDataset(_))
    ));
    let model = quick_train(&small_splits().train);
    let other = Dataset {
        candidates: vec![1.0, 2.0],
        dt: 0.1,
        trajectories: vec![],
    };
    assert!(matches!(
        model.predict_dataset(&other),
        Err(PredictError::CandidateMismatch { model: 10, data: 2 })
    ));
}

#[test]
fn a_data_set_must_be_recorded_on_the_scenario_it_is_deployed_in() {
    let cfg = confmerge_env::ScenarioConfig::default();
    let data = small_splits().train;
    data.check_scenario(&cfg, "d.json").unwrap();
    let mut other_dt = data.clone();
    other_dt.dt = 1e300;
    let err = other_dt.check_scenario(&cfg, "d.json").unwrap_err().to_string();
    assert!(err.contains("d.json") && err.contains("dt is 1e300"), "{err}");
    let mut shifted = data.clone();
    shifted.candidates.iter_mut().for_each(|c| *c += 1000.0);
    let err = shifted.check_scenario(&cfg, "d.json").unwrap_err().to_string();
    assert!(err.contains("candidates are [1200.0"), "{err}");
    let mut fewer = data;
    fewer.candidates.pop();
    assert!(fewer.check_scenario(&cfg, "d.json").is_err());
}

/// Training keeps each chunk's buffers from batch to batch (`BatchScratch`): over batches of
/// different sizes (so slots are reused by chunks of other lengths, and some stay idle), every
/// gradient and loss is the same bits as with fresh buffers.
#[test]
fn kept_batch_buffers_give_the_gradients_of_fresh_ones() {
    use confmerge_predict::network::init_params;
    use confmerge_predict::predictor::EncodedTrajectory;
    use confmerge_predict::train::{batch_gradient, batch_gradient_in, BatchScratch};
    let s = small_splits();
    let l_count = s.train.num_candidates();
    let layout = Layout::new(l_count);
    let mut rng = confmerge_env::EpisodeRng::new(3, 0);
    let params = init_params(&layout, || rng.uniform());
    let norm = Normalisation::fit(&s.train).unwrap();
    let items: Vec<&Trajectory> = s.train.trajectories.iter().collect();
    let encoded = EncodedTrajectory::encode_all(&norm, l_count, &items);
    let all: Vec<&EncodedTrajectory> = encoded.iter().collect();
    let mut scratch = BatchScratch::default();
    let (mut kept, mut fresh) = (vec![0.0f32; layout.total], vec![0.0f32; layout.total]);
    let mut start = 0;
    for size in [64, 20, 97, 8, 64, 33] {
        let batch = &all[start..start + size];
        start += size;
        let a = batch_gradient_in(&params, &layout, batch, 32, &mut kept, &mut scratch);
        let b = batch_gradient(&params, &layout, batch, 32, &mut fresh);
        assert_eq!(a.to_bits(), b.to_bits(), "loss, batch of {size}");
        assert!(
            kept.iter().zip(&fresh).all(|(x, y)| x.to_bits() == y.to_bits()),
            "gradient, batch of {size}"
        );
        assert!(
            kept.iter().any(|&g| g != 0.0),
            "a gradient that is all zero proves nothing"
        );
    }
}
