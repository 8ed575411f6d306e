//! Speed of the merge world. Throughput is reported per simulated vehicle-second
//! (one step of `dt` seconds with `n` vehicles simulates `n dt` vehicle-seconds), the unit in
//! which DESIGN.md §7 quotes highway-env (about 275 vehicle-s/s) and EnvPool (about 34,000).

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
    // 1 CAV + 5 HDVs = 6 vehicles, so the throughput unit is exact.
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
        "env summary: {:.0} env steps/s, {:.0} simulated vehicle-seconds/s = {:.0}x highway-env merge-v0 (275 veh-s/s), {:.1}x EnvPool (34,000 veh-s/s)",
        steps_per_s,
        vehicle_seconds_per_s,
        vehicle_seconds_per_s / 275.0,
        vehicle_seconds_per_s / 34_000.0
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
