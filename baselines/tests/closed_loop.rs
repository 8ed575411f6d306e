//! Closed-loop smoke tests: the two behaviours of the paper's Fig. 4, and the oracle's safety.

use confmerge_baselines::*;
use confmerge_env::{CavLane, DriverMode, DriverParams, MergeEnv, ScenarioConfig, World};

fn quiet_config() -> ScenarioConfig {
    ScenarioConfig::noise_free(3)
}

fn driver(v0: f64, altruism: f64) -> DriverParams {
    DriverParams::typical(v0, altruism)
}

/// Runs `policy` on a world until the merge settles; returns (slot, merge record).
fn run(world: &mut World, policy: &mut dyn MergePolicy) -> (usize, MergeRecord) {
    policy.reset(&world.traffic());
    for _ in 0..600 {
        let cmd = policy.act(&world.traffic(), policy.privileged().then_some(&*world));
        world.step(cmd.accel, cmd.merge);
        if let Some(rec) = world.merge_record() {
            if rec.settled {
                return (world.traffic().cav_slot, rec);
            }
        }
        assert_ne!(world.cav().lane, CavLane::Exited, "failed merge");
    }
    panic!("no merge");
}

use confmerge_env::MergeRecord;

/// HDV 2 starts just ahead of the CAV: when it yields, the CAV merges in front of it; when it
/// does not, the CAV merges behind it (the two columns of the paper's Fig. 4).
fn fig4_slot(altruism: f64) -> usize {
    let cfg = quiet_config();
    let mut world = World::new(cfg.clone()).unwrap();
    world.reset(1);
    world.set_state((0.0, 20.0), &[(200.0, 28.0), (5.0, 28.0), (-120.0, 28.0)]);
    world.set_drivers(
        &[driver(28.0, 0.0), driver(28.0, altruism), driver(28.0, 0.0)],
        DriverMode::Attentive,
    );
    let mut oracle = OraclePolicy::new(PlannerLimits::from_config(&cfg));
    let (slot, rec) = run(&mut world, &mut oracle);
    assert!(rec.min_headway > cfg.delta, "headway {}", rec.min_headway);
    slot
}

#[test]
fn yielding_and_selfish_hdv_give_the_two_fig4_behaviours() {
    assert_eq!(fig4_slot(0.0), 2, "selfish HDV 2: the CAV merges behind it");
    assert_eq!(fig4_slot(4.0), 1, "yielding HDV 2: the CAV merges in front of it");
}

#[test]
fn oracle_never_violates_the_headway() {
    let cfg = ScenarioConfig::default();
    let mut oracle = OraclePolicy::new(PlannerLimits::from_config(&cfg));
    let mut env = MergeEnv::new(cfg).unwrap();
    let mut merged = 0;
    for seed in 0..60 {
        env.reset(seed);
        oracle.reset(&env.world().traffic());
        loop {
            let world = env.world();
            let cmd = oracle.act(&world.traffic(), Some(world));
            let out = env.step_command(cmd.accel, cmd.merge).unwrap();
            if out.terminated || out.truncated {
                assert!(!out.info.collision, "seed {seed}: collision");
                assert!(!out.info.violation, "seed {seed}: headway {}", out.info.min_headway);
                merged += out.info.merged as usize;
                break;
            }
        }
    }
    assert!(merged >= 55, "the oracle merged only {merged} of 60");
}
