//! Speed of the pieces the evaluation is made of: the predictor's streaming step, one training
//! epoch on the paper's 3000 x 150 shape, a planner solve is in `baselines`, the env step in `env`,
//! and one whole closed-loop episode per policy.

// criterion_group! and criterion_main! generate undocumented public functions.
#![allow(missing_docs)]

use criterion::{black_box, criterion_group, criterion_main, Criterion};

use confmerge_baselines::policy_names;
use confmerge_bench::{run_episode, Toolbox};
use confmerge_env::ScenarioConfig;
use confmerge_predict::*;

/// A small trained model and calibration (a few seconds), shared by the benchmarks.
fn toolbox() -> (Toolbox, SimulatedSplits) {
    let cfg = ScenarioConfig::default();
    let sizes = SplitSizes {
        train: 3000,
        calibration: 200,
        test: 20,
        seed: 1,
    };
    let splits = collect_splits(&cfg, &sizes).unwrap();
    let (model, _) = train(
        &splits.train,
        &TrainConfig {
            max_epochs: 3,
            progress: false,
            ..TrainConfig::default()
        },
    )
    .unwrap();
    // As command 1 calibrates, with the platoon maxima the joint bound needs.
    let calibration = confmerge_bench::calibrate(&cfg, &model, &splits.calibration, &sizes, 0).unwrap();
    (Toolbox::trained(cfg, model, calibration), splits)
}

/// The paper's training shape: 3000 trajectories of exactly 150 steps.
fn paper_shape(splits: &SimulatedSplits) -> Dataset {
    let l = splits.train.num_candidates();
    let mut data = splits.train.clone();
    data.trajectories.retain(|t| t.steps() >= 150);
    for t in &mut data.trajectories {
        t.obs.truncate(150);
        t.targets.truncate(150 * l);
    }
    let have = data.trajectories.clone();
    while data.trajectories.len() < 3000 {
        data.trajectories
            .push(have[data.trajectories.len() % have.len()].clone());
    }
    data.trajectories.truncate(3000);
    data
}

fn bench(c: &mut Criterion) {
    let (tools, splits) = toolbox();
    let mut stream = tools.model.stream();
    stream.reset(8);
    let obs: Vec<[f64; 8]> = (0..8)
        .map(|i| splits.test.trajectories[i % splits.test.len()].obs[0].map(|v| v as f64))
        .collect();
    let mut out = vec![0.0; 80];
    let mut g = c.benchmark_group("predictor");
    g.throughput(criterion::Throughput::Elements(8));
    g.bench_function("lstm_stream_step_8_hdvs", |b| {
        b.iter(|| stream.step(black_box(&obs), &mut out))
    });
    g.finish();

    let data = paper_shape(&splits);
    let mut g = c.benchmark_group("train_epoch_3000x150");
    g.sample_size(10);
    for batch in [256usize, 64] {
        g.bench_function(format!("batch_{batch}"), |b| {
            b.iter_custom(|iters| {
                let mut total = std::time::Duration::ZERO;
                for _ in 0..iters {
                    total += std::time::Duration::from_secs_f64(
                        confmerge_predict::train::time_one_epoch(&data, batch).unwrap(),
                    );
                }
                total
            })
        });
    }
    g.finish();

    let mut g = c.benchmark_group("closed_loop_episode");
    g.sample_size(20);
    for name in policy_names() {
        let mut policy = tools.policy(name, 0.1).unwrap();
        let mut seed = 0u64;
        g.bench_function(name, |b| {
            b.iter(|| {
                seed += 1;
                run_episode(&tools.config, policy.as_mut(), 0.1, seed, &mut []).unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
