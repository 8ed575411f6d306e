//! Upstream inflow: vehicles arrive as a Poisson process at the configured rate, enter only
//! with their spacing to the vehicle ahead, are observed from their entry, and leave the
//! platoon drawn at reset, its impulses included, as it would have been without them.

use confmerge_env::*;

fn inflow(rate: f64) -> ScenarioConfig {
    ScenarioConfig {
        inflow_rate: rate,
        ..ScenarioConfig::default()
    }
}

/// Runs the episode of `seed` with the CAV idling on the ramp (it exits) to the time limit and
/// calls `each` after every step.
fn run(cfg: &ScenarioConfig, seed: u64, mut each: impl FnMut(&World, &StepEvents)) -> World {
    let mut w = World::new(cfg.clone()).unwrap();
    w.reset(seed);
    for _ in 0..cfg.max_steps() {
        let ev = w.step(0.0, false);
        each(&w, &ev);
    }
    w
}

fn entered(w: &World) -> usize {
    w.traffic().hdv_entry.iter().filter(|&&e| e > 0).count()
}

#[test]
fn arrivals_are_poisson_at_the_configured_rate() {
    // Arrivals (entered plus waiting) by the time limit are Poisson(rate * time_limit): the mean
    // within 4.5 standard errors and the dispersion (variance over mean) near 1.
    let cfg = inflow(0.4);
    let mean = cfg.inflow_rate * cfg.time_limit; // 24
    let episodes = 400;
    let counts: Vec<f64> = (0..episodes)
        .map(|s| {
            let w = run(&cfg, 1000 + s, |_, _| {});
            (entered(&w) + w.inflow_waiting() as usize) as f64
        })
        .collect();
    let m = counts.iter().sum::<f64>() / episodes as f64;
    let var = counts.iter().map(|c| (c - m).powi(2)).sum::<f64>() / (episodes - 1) as f64;
    let se = (mean / episodes as f64).sqrt();
    assert!(
        (m - mean).abs() < 4.5 * se,
        "mean arrivals {m}, expected {mean} (se {se})"
    );
    // The sample variance of 400 Poisson(24) counts has a relative sd of about 0.07.
    assert!((0.75..1.3).contains(&(var / m)), "dispersion {}", var / m);
    // Far from capacity almost every arrival has entered (the spacing rule binds rarely).
    let light = inflow(0.1);
    let (mut entered_sum, mut waiting_sum) = (0, 0);
    for s in 0..100 {
        let w = run(&light, 5000 + s, |_, _| {});
        entered_sum += entered(&w);
        waiting_sum += w.inflow_waiting() as usize;
    }
    assert!(entered_sum > 400, "{entered_sum} entered");
    assert!(
        waiting_sum * 20 < entered_sum,
        "{waiting_sum} still waiting of {}",
        entered_sum + waiting_sum
    );
}

#[test]
fn an_entering_vehicle_has_its_spacing_and_is_observed_from_its_entry() {
    let cfg = inflow(0.4);
    let min_spacing = cfg.hdv_speed_min * cfg.hdv_gap_min + cfg.vehicle_length + cfg.idm_jam_distance;
    let mut entries = 0;
    for seed in 0..100 {
        let mut before = 0;
        run(&cfg, seed, |w, ev| {
            let t = w.traffic();
            let n = t.num_hdvs();
            assert!(!ev.collision, "seed {seed}: collision at step {}", t.step);
            if n > before && before > 0 {
                assert_eq!(n, before + 1, "one entry per step");
                entries += 1;
                assert_eq!(t.hdv_entry[n - 1] as usize, t.step);
                assert_eq!(t.observed_steps(n - 1), 0);
                assert_eq!(t.hdv_p[n - 1], cfg.inflow_entry);
                // Entrants join behind the platoon: indices stay in lane order.
                let ahead = t.hdv_p[n - 2];
                assert!(ahead - t.hdv_p[n - 1] >= min_spacing - 1e-9, "seed {seed}: spacing");
                assert!((0..cfg.num_candidates).all(|l| t.arrival(n - 1, l).is_none()));
            }
            assert!(
                t.hdv_p.windows(2).all(|p| p[0] > p[1]),
                "seed {seed}: order at step {}",
                t.step
            );
            before = n;
        });
    }
    assert!(entries > 1000, "{entries} entries");
}

#[test]
fn the_platoon_drawn_at_reset_moves_as_without_inflow() {
    // With the CAV idling (it never merges, so nobody reacts to the CAV in the highway lane),
    // inflow vehicles behind the platoon cannot influence it: every HDV of the platoon takes
    // the same path bit for bit, its impulses and mode switches included.
    for seed in 0..50 {
        let mut paths = Vec::new();
        for rate in [0.0, 0.4] {
            let mut path = Vec::new();
            run(&inflow(rate), seed, |w, _| {
                let t = w.traffic();
                let k = t.hdv_entry.iter().take_while(|&&e| e == 0).count();
                path.extend(t.hdv_p[..k].iter().map(|p| p.to_bits()));
            });
            paths.push(path);
        }
        assert_eq!(paths[0], paths[1], "seed {seed}");
    }
}

#[test]
fn an_inflow_episode_is_the_same_on_one_and_two_threads() {
    let cfg = inflow(0.4);
    let trace = |seed: u64| {
        let mut bits = Vec::new();
        run(&cfg, seed, |w, _| {
            let t = w.traffic();
            bits.extend(t.hdv_p.iter().chain(t.hdv_v).map(|x| x.to_bits()));
        });
        bits
    };
    let on = |threads: usize| {
        use rayon::prelude::*;
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| (0..16u64).into_par_iter().map(trace).collect::<Vec<_>>())
    };
    assert_eq!(on(1), on(2));
    assert_ne!(trace(0), trace(1));
}

#[test]
fn inflow_that_could_overflow_the_buffers_is_rejected() {
    let too_much = ScenarioConfig {
        inflow_rate: 1.5,
        ..ScenarioConfig::default()
    };
    let err = too_much.validate().unwrap_err().to_string();
    assert!(err.contains("inflow_rate"), "{err}");
    let downstream = ScenarioConfig {
        inflow_rate: 0.2,
        inflow_entry: 300.0,
        ..ScenarioConfig::default()
    };
    assert!(downstream.validate().unwrap_err().to_string().contains("inflow_entry"));
    assert!(preset("inflow").is_ok_and(|p| (p.build)().validate().is_ok()));
}
