//! Speed of the merge world, per simulated vehicle-second (one step of `dt` seconds with `n`
//! vehicles simulates `n dt` vehicle-seconds), on the benchmark scenario (inflow on, every
//! episode merging). The ratio against highway-env is only meaningful measured side by side in
//! the same run: `cargo bench -p confmerge-bench --bench env_vs_highway` (bench profile) and
//! `confmerge env-speed --python PY` (release profile) alternate rounds of both.

// criterion_group! and criterion_main! generate undocumented public functions.
#![allow(missing_docs)]

use confmerge_env::{bench_scenario, MergeEnv, BENCH_ACTION};
use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};

const STEPS: u64 = 1000;

fn run(env: &mut MergeEnv, seed: &mut u64, steps: u64) -> u64 {
    env.run_constant_action(black_box(&BENCH_ACTION), seed, steps)
        .expect("valid action")
}

fn bench(c: &mut Criterion) {
    let cfg = bench_scenario();
    let dt = cfg.dt;
    let mut env = MergeEnv::new(cfg).unwrap();
    let mut seed = 0;
    let mut g = c.benchmark_group("env");
    g.throughput(Throughput::Elements(STEPS));
    g.bench_function("step_x1000_constant_action_with_resets", |b| {
        b.iter(|| run(&mut env, &mut seed, STEPS))
    });
    g.finish();

    // Vehicle-seconds per second, measured once outside criterion's loop for the summary line.
    let start = std::time::Instant::now();
    let mut vs = 0;
    let reps = 2000;
    for _ in 0..reps {
        vs += run(&mut env, &mut seed, STEPS);
    }
    let secs = start.elapsed().as_secs_f64();
    let steps_per_s = (reps as u64 * STEPS) as f64 / secs;
    let vehicle_seconds_per_s = vs as f64 * dt / secs;
    println!(
        "env summary: {steps_per_s:.0} env steps/s, {vehicle_seconds_per_s:.0} simulated vehicle-seconds/s \
         ({:.1} vehicles per step; the ratio to highway-env: cargo bench -p confmerge-bench --bench env_vs_highway)",
        vs as f64 / (reps as u64 * STEPS) as f64
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
