//! The hot loops allocate nothing: the environment step, the planner solve and the streaming
//! predictor step, counted with a global allocator that tallies every allocation.
// A counting allocator has to implement `GlobalAlloc`, an unsafe trait; it only forwards to
// the system allocator.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use confmerge_baselines::planner::{plan, PlanRequest, PlannerLimits};
use confmerge_env::{MergeEnv, ScenarioConfig};
use confmerge_predict::network::{init_params, Layout as NetLayout};
use confmerge_predict::{LstmPredictor, Normalisation, Predictor};

struct Counting;

thread_local! {
    /// Allocations made by this thread. Counted per thread: other threads of the process (the
    /// test harness's own) may allocate while a loop is measured, and a global count took those
    /// in once (seen in CI on a loaded machine: "the streaming predictor allocated 4 times"; the
    /// loops under test run on one thread and do not allocate when run alone). A `const`
    /// thread local without a destructor needs no allocation of its own.
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // `try_with`: a thread being torn down may allocate after its locals are gone.
        let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations this thread makes while running `f` (the hot loops under test run on it alone).
fn allocations_during(f: impl FnOnce()) -> usize {
    let before = ALLOCATIONS.with(Cell::get);
    f();
    ALLOCATIONS.with(Cell::get) - before
}

/// Allocations of up to 300 steps of `env` from seed 3 with `action(k)` at step `k`.
fn stepping_allocations(env: &mut MergeEnv, action: impl Fn(usize) -> [f64; 2]) -> usize {
    env.reset(3);
    allocations_during(|| {
        for k in 0..300 {
            if env.is_done() {
                break;
            }
            env.step(&action(k)).unwrap();
        }
    })
}

#[test]
fn hot_loops_do_not_allocate() {
    let cfg = ScenarioConfig::default();
    let mut env = MergeEnv::new(cfg.clone()).unwrap();
    let n = stepping_allocations(&mut env, |k| {
        [((k % 7) as f64 - 3.0) / 3.0, if k > 100 { 1.0 } else { -1.0 }]
    });
    assert_eq!(n, 0, "MergeEnv::step allocated {n} times");

    // The kinematics observation, and clipped out-of-range actions, allocate nothing either.
    let kinematics = confmerge_env::EnvOptions {
        observation: confmerge_env::ObservationKind::Kinematics,
        ..confmerge_env::EnvOptions::default()
    };
    let mut env = MergeEnv::with_options(cfg.clone(), kinematics).unwrap();
    let n = stepping_allocations(&mut env, |k| {
        [((k % 7) as f64 - 3.0) / 2.0, if k > 100 { 3.0 } else { -3.0 }]
    });
    assert_eq!(n, 0, "MergeEnv::step (kinematics, clipped actions) allocated {n} times");

    // With inflow, vehicles entering mid-episode fit the buffers sized at construction.
    let inflow = confmerge_env::preset("inflow").map(|p| (p.build)()).unwrap();
    let mut env = MergeEnv::new(inflow).unwrap();
    env.reset(4);
    let before = env.world().num_hdvs();
    let n = allocations_during(|| {
        while !env.is_done() {
            env.step(&[-0.5, -1.0]).unwrap();
        }
    });
    assert!(env.world().num_hdvs() > before + 5, "inflow vehicles entered");
    assert_eq!(n, 0, "MergeEnv::step with inflow allocated {n} times");

    let lim = PlannerLimits::from_config(&cfg);
    let cands: Vec<f64> = (0..10).map(|l| 200.0 + 20.0 * l as f64).collect();
    let arrivals: Vec<f64> = (0..80)
        .map(|i| 4.0 + 1.6 * (i / 10) as f64 + 0.75 * (i % 10) as f64)
        .collect();
    let margins = vec![confmerge_baselines::Margin::symmetric(0.4); 80];
    let req = PlanRequest {
        now: 0.0,
        p: 0.0,
        v: 20.0,
        candidates: &cands,
        arrivals: &arrivals,
        margins: &margins,
    };
    let n = allocations_during(|| {
        for _ in 0..100 {
            std::hint::black_box(plan(&req, &lim).unwrap());
        }
    });
    assert_eq!(n, 0, "the planner allocated {n} times");

    let layout = NetLayout::new(10);
    let mut rng = confmerge_env::EpisodeRng::new(0, 0);
    let model = LstmPredictor {
        layout,
        params: init_params(&layout, || rng.uniform()),
        norm: Normalisation {
            input_mean: [0.0; 8],
            input_std: [1.0; 8],
            target_scale: 10.0,
        },
        scenario: None,
    };
    let mut stream = model.stream();
    stream.reset(8);
    let obs = [[1.0; 8]; 8];
    let mut out = vec![0.0; 80];
    let n = allocations_during(|| {
        for _ in 0..100 {
            stream.step(&obs, &mut out);
        }
    });
    assert_eq!(n, 0, "the streaming predictor allocated {n} times");
}
