//! The vector environment against single environments, and actions against commands.

use confmerge_env::*;

/// The actions (varied accelerations, the merge requested) and the reset seeds of step `step`
/// for `n` environments.
fn step_inputs(step: u64, n: usize) -> (Vec<f64>, Vec<u64>) {
    let actions = (0..n)
        .flat_map(|i| [((step + i as u64) % 7) as f64 / 3.0 - 1.0, 1.0])
        .collect();
    let seeds = (0..n).map(|i| 100 + step * 10 + i as u64).collect();
    (actions, seeds)
}

/// The observations of `singles`, stacked as the vector env stacks its own.
fn stacked(singles: &[MergeEnv]) -> Vec<f32> {
    singles.iter().flat_map(|e| e.observation().to_vec()).collect()
}

#[test]
fn vector_env_steps_like_single_envs_with_next_step_autoreset() {
    let cfg = ScenarioConfig::default();
    let n = 3;
    let mut vec = VecMergeEnv::new(cfg.clone(), n).unwrap();
    let mut singles: Vec<MergeEnv> = (0..n).map(|_| MergeEnv::new(cfg.clone()).unwrap()).collect();
    let mut pending = vec![false; n];
    vec.reset(&[1, 2, 3]).unwrap();
    for (i, e) in singles.iter_mut().enumerate() {
        e.reset(1 + i as u64);
    }
    assert_eq!(
        vec.observations(),
        singles
            .iter()
            .flat_map(|e| e.observation().to_vec())
            .collect::<Vec<_>>()
    );
    let mut resets = 0;
    for step in 0..1500u64 {
        let (actions, seeds) = step_inputs(step, n);
        vec.step(&actions, Some(&seeds)).unwrap();
        for (i, e) in singles.iter_mut().enumerate() {
            if pending[i] {
                e.reset(seeds[i]);
                pending[i] = false;
                resets += 1;
                assert_eq!(vec.rewards()[i], 0.0);
                assert!(!vec.terminated()[i] && !vec.truncated()[i]);
            } else {
                let out = e.step(&actions[2 * i..2 * i + 2]).unwrap();
                pending[i] = out.terminated || out.truncated;
                assert_eq!(vec.rewards()[i], out.reward);
                assert_eq!(
                    (vec.terminated()[i], vec.truncated()[i]),
                    (out.terminated, out.truncated)
                );
                assert_eq!(format!("{:?}", vec.infos()[i]), format!("{:?}", out.info), "NaN-aware");
            }
        }
        assert_eq!(vec.pending_resets(), pending.as_slice());
        assert_eq!(vec.observations(), stacked(&singles).as_slice(), "step {step}");
    }
    assert!(resets > 5, "episodes ended and autoreset ({resets})");
}

#[test]
fn vector_env_steps_like_single_envs_with_same_step_autoreset() {
    let cfg = ScenarioConfig::default();
    let n = 3;
    let mut vec = VecMergeEnv::with_autoreset(cfg.clone(), n, Autoreset::SameStep).unwrap();
    assert_eq!(vec.autoreset(), Autoreset::SameStep);
    let mut singles: Vec<MergeEnv> = (0..n).map(|_| MergeEnv::new(cfg.clone()).unwrap()).collect();
    vec.reset(&[1, 2, 3]).unwrap();
    for (i, e) in singles.iter_mut().enumerate() {
        e.reset(1 + i as u64);
    }
    assert_eq!(
        vec.step(&[0.0; 6], None).unwrap_err(),
        VecEnvError::Seeds { expected: 3, got: 0 }
    );
    let obs_len = singles[0].observation().len();
    let mut ended = 0;
    for step in 0..1500u64 {
        let (actions, seeds) = step_inputs(step, n);
        vec.step(&actions, Some(&seeds)).unwrap();
        assert!(
            vec.pending_resets().iter().all(|&p| !p),
            "nothing waits for the next step"
        );
        for (i, e) in singles.iter_mut().enumerate() {
            let out = e.step(&actions[2 * i..2 * i + 2]).unwrap();
            // The step's reward and flags are the ending episode's.
            assert_eq!(vec.rewards()[i], out.reward);
            assert_eq!(
                (vec.terminated()[i], vec.truncated()[i]),
                (out.terminated, out.truncated)
            );
            let done = out.terminated || out.truncated;
            assert_eq!(vec.ended()[i], done, "step {step} env {i}");
            if done {
                ended += 1;
                let last = &vec.final_observations()[i * obs_len..(i + 1) * obs_len];
                assert_eq!(last, e.observation(), "final observation");
                assert_eq!(format!("{:?}", vec.final_infos()[i]), format!("{:?}", out.info));
                let info = e.reset(seeds[i]);
                assert_eq!(
                    format!("{:?}", vec.infos()[i]),
                    format!("{info:?}"),
                    "the new episode's info"
                );
            } else {
                assert_eq!(format!("{:?}", vec.infos()[i]), format!("{:?}", out.info), "NaN-aware");
            }
        }
        assert_eq!(vec.observations(), stacked(&singles).as_slice(), "step {step}");
    }
    assert!(ended > 5, "episodes ended and reset in the same step ({ended})");
}

#[test]
fn vector_env_errors_change_nothing() {
    let cfg = ScenarioConfig::default();
    assert_eq!(VecMergeEnv::new(cfg.clone(), 0).unwrap_err(), VecEnvError::NoEnvs);
    let mut vec = VecMergeEnv::new(cfg, 2).unwrap();
    assert_eq!(vec.step(&[0.0; 4], None).unwrap_err(), VecEnvError::NotReset);
    assert!(matches!(
        vec.reset(&[1]),
        Err(VecEnvError::Seeds { expected: 2, got: 1 })
    ));
    vec.reset(&[1, 2]).unwrap();
    let before = vec.observations().to_vec();
    assert!(matches!(vec.step(&[0.0; 3], None), Err(VecEnvError::Actions { .. })));
    assert!(matches!(
        vec.step(&[0.0, 0.0, f64::NAN, 0.0], None),
        Err(VecEnvError::Action { env: 1, .. })
    ));
    assert_eq!(vec.observations(), before.as_slice(), "a rejected step moves nothing");
}

#[test]
fn an_episode_through_actions_equals_one_through_commands() {
    // The commands a planner would give: slow down, speed up, merge when past the first
    // candidate (any sequence works; these exercise clipping at both speed limits).
    let cfg = ScenarioConfig::default();
    for seed in 0..20u64 {
        let mut by_command = MergeEnv::new(cfg.clone()).unwrap();
        let mut by_action = MergeEnv::new(cfg.clone()).unwrap();
        by_command.reset(seed);
        by_action.reset(seed);
        for k in 0..600 {
            let u = [-6.0, 3.0, 0.4, -1.3][(k / 25) % 4];
            let merge = by_command.world().cav().p > 205.0 + (seed % 5) as f64 * 20.0;
            let a = command_action(by_action.world(), u, merge);
            let x = by_command.step_command(u, merge).unwrap();
            let y = by_action.step(&a).unwrap();
            assert_eq!(
                (x.terminated, x.truncated),
                (y.terminated, y.truncated),
                "seed {seed} step {k}"
            );
            assert_eq!(
                (x.info.merged, x.info.merge_candidate),
                (y.info.merged, y.info.merge_candidate)
            );
            assert!((x.info.cav_position - y.info.cav_position).abs() < 1e-9);
            assert!((x.reward - y.reward).abs() < 1e-9);
            if x.terminated || x.truncated {
                break;
            }
        }
    }
}
