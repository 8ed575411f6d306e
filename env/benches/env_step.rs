//! Speed of the merge world. Throughput is reported per simulated vehicle-second
//! (one step of `dt` seconds with `n` vehicles simulates `n dt` vehicle-seconds), the unit in
//! which DESIGN.md §7 quotes highway-env (about 275 vehicle-s/s) and EnvPool (about 34,000).

use confmerge_env::{MergeEnv, ScenarioConfig};
use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};

const STEPS: u64 = 1000;
/// Accelerate gently, never request the merge: every episode ends in a failed merge and a reset.
const ACTION: [f64; 2] = [0.3, -1.0];

fn run(env: &mut MergeEnv, seed: &mut u64, steps: u64) -> u64 {
    env.run_constant_action(black_box(&ACTION), seed, steps)
        .expect("valid action")
}

fn bench(c: &mut Criterion) {
    // Fix the platoon size so the throughput unit is exact: 1 CAV + 5 HDVs = 6 vehicles.
    let cfg = ScenarioConfig {
        hdv_count_min: 5,
        hdv_count_max: 5,
        ..ScenarioConfig::default()
    };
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
