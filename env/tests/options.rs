//! The environment's presentation options: clipped actions, the kinematics observation, the
//! reward's terms.

use confmerge_env::{
    ActionError, EnvOptions, MergeEnv, ObservationKind, RewardTerms, ScenarioConfig, KINEMATICS_FEATURES, OBS_FEATURES,
};

fn env(options: EnvOptions) -> MergeEnv {
    let mut e = MergeEnv::with_options(ScenarioConfig::default(), options).unwrap();
    e.reset(11);
    e
}

#[test]
fn clipped_actions_act_as_the_nearest_valid_one_and_nan_is_still_an_error() {
    let mut clipped = env(EnvOptions::default());
    let mut reference = env(EnvOptions::default());
    for k in 0..80 {
        let wild = [3.0 * (k as f64 / 5.0).sin(), if k > 40 { 7.0 } else { -7.0 }];
        let valid = [wild[0].clamp(-1.0, 1.0), wild[1].clamp(-1.0, 1.0)];
        let a = clipped.step(&wild).unwrap();
        let b = reference.step(&valid).unwrap();
        // Debug text: NaN fields (no merge yet) compare equal as text.
        assert_eq!(format!("{a:?}"), format!("{b:?}"), "step {k}");
        assert_eq!(clipped.observation(), reference.observation());
        if a.terminated || a.truncated {
            break;
        }
    }
    let mut e = env(EnvOptions::default());
    assert!(matches!(
        e.step(&[f64::NAN, 0.0]),
        Err(ActionError::NotFinite { index: 0, .. })
    ));
    assert!(matches!(
        e.step(&[0.0, f64::INFINITY]),
        Err(ActionError::NotFinite { index: 1, .. })
    ));
    assert!(matches!(e.step(&[0.0]), Err(ActionError::WrongLength { .. })));
    let strict = EnvOptions {
        clip_actions: false,
        ..EnvOptions::default()
    };
    assert!(matches!(
        env(strict).step(&[2.0, 0.0]),
        Err(ActionError::OutOfRange { index: 0, .. })
    ));
}

#[test]
fn the_kinematics_observation_is_the_raw_one_relative_scaled_and_clipped() {
    let kin = EnvOptions {
        observation: ObservationKind::Kinematics,
        ..EnvOptions::default()
    };
    let mut k = env(kin);
    let mut r = env(EnvOptions::default());
    let space = k.observation_space();
    assert_eq!(
        space.shape,
        vec![1 + ScenarioConfig::default().obs_vehicles, KINEMATICS_FEATURES]
    );
    assert_eq!((space.low, space.high), (-1.0, 1.0));
    let end = ScenarioConfig::default().merge_section_end();
    for step in 0..120 {
        let (ko, ro) = (k.observation(), r.observation());
        assert!(ko.iter().all(|v| (-1.0..=1.0).contains(v)));
        let cav = &ro[..OBS_FEATURES];
        assert_eq!(ko[0], 1.0);
        let expect = |v: f64, range: f64| (v / range).clamp(-1.0, 1.0) as f32;
        // The raw row holds f32 values, the kinematics row is scaled from the world's f64.
        assert!((ko[1] - expect(cav[1] as f64 - end, 200.0)).abs() < 1e-6, "step {step}");
        assert!((ko[3] - expect(cav[2] as f64, 80.0)).abs() < 1e-6);
        for (kr, rr) in ko[KINEMATICS_FEATURES..]
            .chunks_exact(KINEMATICS_FEATURES)
            .zip(ro[OBS_FEATURES..].chunks_exact(OBS_FEATURES))
        {
            assert_eq!(kr[0], rr[0], "presence");
            if rr[0] == 0.0 {
                assert!(kr.iter().all(|&v| v == 0.0), "an absent row is all zero");
                continue;
            }
            assert!((kr[1] - expect(rr[1] as f64, 200.0)).abs() < 1e-6);
            assert!((kr[3] - expect(rr[2] as f64 - cav[2] as f64, 80.0)).abs() < 1e-6);
            assert_eq!(kr[4], 0.0);
        }
        let a = [0.2, if step > 60 { 1.0 } else { -1.0 }];
        let (x, y) = (k.step(&a).unwrap(), r.step(&a).unwrap());
        assert_eq!(x.reward, y.reward);
        if x.terminated || x.truncated {
            break;
        }
    }
}

#[test]
fn the_reward_terms_add_up_to_the_reward() {
    let mut e = env(EnvOptions::default());
    let (mut total, mut merged) = (0.0, false);
    for step in 0..600 {
        let out = e.step(&[0.5, 1.0]).unwrap();
        let t = out.info.rewards;
        assert_eq!(t.values().iter().sum::<f64>(), out.reward, "step {step}");
        assert_eq!(RewardTerms::NAMES.len(), t.values().len());
        merged |= t.merge > 0.0;
        total += out.reward;
        if out.terminated || out.truncated {
            break;
        }
    }
    assert!(merged && total != 0.0);
    assert_eq!(
        e.reset(3).rewards,
        RewardTerms::default(),
        "a reset's info has no reward"
    );
}

#[test]
fn an_encoded_command_is_executed_exactly_and_other_actions_decode_as_before() {
    use confmerge_env::{MergeEnv, ScenarioConfig};
    let cfg = ScenarioConfig::default();
    let mut by_command = MergeEnv::new(cfg.clone()).unwrap();
    let mut by_action = MergeEnv::new(cfg.clone()).unwrap();
    by_command.reset(3);
    by_action.reset(3);
    // Commands whose encoding rounds: the decoded acceleration differs from them in the last bits.
    let mut rounded = 0;
    for k in 0..200 {
        let u = -2.9 + 0.0291 * k as f64 + 1e-13;
        let action = by_action.encode_command(u, false, Some(1));
        rounded += (confmerge_env::decode_action(&cfg, &action).unwrap().0.to_bits() != u.to_bits()) as usize;
        // The action handed out stands for its command (and candidate) until the next step.
        assert_eq!(by_action.decode_command(&action).unwrap(), (u, false, Some(1)));
        // An action that is not the one handed out decodes plainly, with no candidate.
        let other = [action[0], 1.0];
        assert_eq!(by_action.decode_command(&other).unwrap().2, None);
        by_command.step_command(u, false).unwrap();
        let out = by_action.step(&action).unwrap();
        assert_eq!(by_action.world().cav(), by_command.world().cav(), "step {k}");
        // Used up by the step.
        assert_eq!(by_action.decode_command(&action).unwrap().2, None);
        if out.terminated || out.truncated {
            break;
        }
    }
    assert!(rounded > 0, "the test needs commands that the encoding rounds");
}
