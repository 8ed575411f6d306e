//! One planner solve with 8 HDVs and 10 candidates (target: at most 5 µs median).

// criterion_group! and criterion_main! generate undocumented public functions.
#![allow(missing_docs)]

use confmerge_baselines::planner::{plan, PlanRequest, PlannerLimits};
use confmerge_env::ScenarioConfig;
use criterion::{black_box, criterion_group, criterion_main, Criterion};

fn bench(c: &mut Criterion) {
    let lim = PlannerLimits::from_config(&ScenarioConfig::default());
    let cands: Vec<f64> = (0..10).map(|l| 200.0 + 20.0 * l as f64).collect();
    // A platoon of 8 HDVs 1.6 s apart that covers the CAV's natural arrival (about 10 s).
    let mut arrivals = Vec::new();
    let mut margins = Vec::new();
    for n in 0..8 {
        for l in 0..10 {
            arrivals.push(4.0 + 1.6 * n as f64 + 0.75 * l as f64);
            margins.push(confmerge_baselines::Margin::symmetric(0.3 + 0.02 * l as f64));
        }
    }
    let req = PlanRequest {
        now: 0.0,
        p: 0.0,
        v: 20.0,
        candidates: &cands,
        arrivals: &arrivals,
        margins: &margins,
    };
    assert!(plan(&req, &lim).unwrap().is_some());
    c.bench_function("planner_solve_8_hdvs_10_candidates", |b| {
        b.iter(|| plan(black_box(&req), black_box(&lim)))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
