//! The constant-time-headway merger: built from the registry, merges on an empty road at the
//! first candidate, waits for a gap in the Fig. 4 world and keeps its headways.

use confmerge_baselines::*;
use confmerge_env::{DriverMode, DriverParams, ScenarioConfig, World};
use confmerge_predict::ConstantVelocityPredictor;

mod common;
use common::run_counting_misses;

fn build(cfg: &ScenarioConfig, params: &[(String, f64)]) -> Box<dyn MergePolicy> {
    let spec = policy_spec("headway").unwrap();
    let values = spec.param_values(params).unwrap();
    let calibration = CalibrationTable::new(cfg.num_candidates, 0, Vec::new(), Vec::new()).unwrap();
    let predictor = ConstantVelocityPredictor::new(vec![200.0; cfg.num_candidates]);
    (spec.build)(&PolicyInputs {
        config: cfg,
        predictor: &predictor,
        calibration: &calibration,
        eps: None,
        params: &values,
    })
    .unwrap()
}

#[test]
fn registry_entry_with_its_parameter() {
    let spec = policy_spec("headway").unwrap();
    assert!(!spec.uses_eps && !spec.keeps_margin);
    assert_eq!(spec.param_values(&[]).unwrap(), vec![3.0]);
    assert_eq!(spec.param_values(&[("min_gap".into(), 4.0)]).unwrap(), vec![4.0]);
    assert!(matches!(
        spec.param_values(&[("gap".into(), 4.0)]),
        Err(PolicyError::UnknownParam { .. })
    ));
    assert!(policy_names().contains(&"headway"));
}

#[test]
fn merges_at_the_first_candidate_on_an_empty_road() {
    let cfg = ScenarioConfig::noise_free(1);
    let mut world = World::new(cfg.clone()).unwrap();
    world.reset(3);
    world.set_state((0.0, 20.0), &[]);
    let (rec, missed) = run_counting_misses(&mut world, build(&cfg, &[]).as_mut());
    assert_eq!(rec.expect("merged").candidate, 0);
    assert_eq!(missed, 0);
}

#[test]
fn waits_for_a_gap_and_keeps_its_headways_in_the_fig4_world() {
    let cfg = ScenarioConfig::noise_free(3);
    for altruism in [0.0, 4.0] {
        let mut world = World::new(cfg.clone()).unwrap();
        world.reset(1);
        world.set_state((0.0, 20.0), &[(200.0, 28.0), (5.0, 28.0), (-120.0, 28.0)]);
        let driver = |a| DriverParams::typical(28.0, a);
        world.set_drivers(&[driver(0.0), driver(altruism), driver(0.0)], DriverMode::Attentive);
        let (rec, missed) = run_counting_misses(&mut world, build(&cfg, &[]).as_mut());
        let rec = rec.unwrap_or_else(|| panic!("altruism {altruism}: no merge"));
        assert_eq!(missed, 0);
        assert!(world.collision().is_none());
        assert!(
            rec.min_headway > cfg.delta,
            "altruism {altruism}: headway {}",
            rec.min_headway
        );
    }
}
