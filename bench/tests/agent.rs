//! An outside agent's episodes (`AgentEpisode`) against the harness's own loop: a policy's
//! commands handed through the env's action encoding give `run_episode`'s rows bit for bit,
//! behind the shield as well; refused actions name the seed and step and change nothing.

use confmerge_baselines::{GreedyPolicy, MergePolicy};
use confmerge_bench::{run_episode, AgentEpisode, EpisodeRow, HarnessError, Toolbox, SWEEP_SEED_BASE};
use confmerge_env::{MergeEnv, ScenarioConfig};

fn tools() -> Toolbox {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    Toolbox::load(ScenarioConfig::default(), &root.join("results")).unwrap()
}

/// One episode of `policy` driven from outside: each command encoded as an action by the env
/// (`encode_command`) and handed to `agent`, as a Python agent around a policy does.
fn drive(agent: &mut AgentEpisode, policy: &mut dyn MergePolicy, cfg: &ScenarioConfig, seed: u64) -> EpisodeRow {
    let mut env = MergeEnv::new(cfg.clone()).unwrap();
    agent.start(&mut env, seed);
    policy.reset(&env.world().traffic());
    loop {
        let world = env.world();
        let cmd = policy.act(&world.traffic(), policy.privileged().then_some(world));
        let action = env.encode_command(cmd.accel, cmd.merge, cmd.target);
        if let Some(row) = agent.step(&mut env, &action).unwrap() {
            return row;
        }
    }
}

/// The row without what a policy reports of itself (an agent reports nothing).
fn measured(r: &EpisodeRow) -> EpisodeRow {
    EpisodeRow {
        policy: String::new(),
        infeasible_steps: 0,
        decision_predictions: 0,
        decision_covered: 0,
        decision_unobserved: 0,
        decision_infinite: 0,
        bounds_monotone: true,
        ..r.clone()
    }
}

#[test]
fn a_policy_driven_through_actions_is_the_harness_episode_bit_for_bit() {
    let tools = tools();
    for name in ["conformal", "naive", "gap-acceptance", "oracle"] {
        for seed in (0..12).map(|i| SWEEP_SEED_BASE + i) {
            let (want, _) = run_episode(
                &tools.config,
                tools.policy(name, 0.1).unwrap().as_mut(),
                0.1,
                seed,
                &mut [],
            )
            .unwrap();
            let mut agent = AgentEpisode::new("agent", 0.1, None);
            let got = drive(
                &mut agent,
                tools.policy(name, 0.1).unwrap().as_mut(),
                &tools.config,
                seed,
            );
            // Bit for bit: `PartialEq` on the rows compares every float exactly (NaN aside,
            // which both spell the same way in the CSV).
            assert_eq!(
                confmerge_bench::to_csv(&[measured(&got)]).unwrap(),
                confmerge_bench::to_csv(&[measured(&want)]).unwrap(),
                "{name} seed {seed}"
            );
            assert_eq!(got.policy, "agent");
        }
    }
}

#[test]
fn an_agent_behind_the_shield_is_the_registrys_shielded_policy() {
    // greedy-shielded is `Shielded<GreedyPolicy>`: the greedy agent's commands through
    // `AgentEpisode` with the same shield give its rows, interventions and diagnostics included.
    let tools = tools();
    for seed in (0..15).map(|i| SWEEP_SEED_BASE + i) {
        let (want, _) = run_episode(
            &tools.config,
            tools.policy("greedy-shielded", 0.1).unwrap().as_mut(),
            0.1,
            seed,
            &mut [],
        )
        .unwrap();
        let mut agent = AgentEpisode::new("greedy-shielded", 0.1, Some(tools.shield("conformal", 0.1).unwrap()));
        let got = drive(&mut agent, &mut GreedyPolicy::default(), &tools.config, seed);
        assert_eq!(
            confmerge_bench::to_csv(&[got]).unwrap(),
            confmerge_bench::to_csv(&[want]).unwrap(),
            "seed {seed}"
        );
    }
}

#[test]
fn refused_actions_name_the_seed_and_step_and_change_nothing() {
    let cfg = ScenarioConfig::default();
    let mut env = MergeEnv::with_options(
        cfg.clone(),
        confmerge_env::EnvOptions {
            clip_actions: false,
            ..Default::default()
        },
    )
    .unwrap();
    let mut agent = AgentEpisode::new("agent", f64::NAN, None);
    agent.start(&mut env, 7);
    assert!(agent.step(&mut env, &[0.0, -1.0]).unwrap().is_none());
    let before = env.world().cav();
    for bad in [vec![f64::NAN, 0.0], vec![0.0, 2.0], vec![0.0]] {
        let err = agent.step(&mut env, &bad).unwrap_err();
        assert!(
            matches!(err, HarnessError::AgentAction { seed: 7, step: 1, .. }),
            "{err}"
        );
        assert!(
            err.to_string()
                .starts_with("the agent's action at episode seed 7, step 1: "),
            "{err}"
        );
        assert!(agent.check(&env, &bad).is_err());
    }
    assert_eq!(env.world().cav(), before);
    assert_eq!(agent.steps(), 1);
}

#[test]
fn agent_names_are_labels_not_paths() {
    for bad in ["", "../up", "a/b", ".hidden", "sp ace", &"x".repeat(65)] {
        assert!(confmerge_bench::check_agent_name(bad).is_err(), "{bad:?}");
    }
    for good in ["ppo", "PPO-shielded_v2.1", "a+b"] {
        confmerge_bench::check_agent_name(good).unwrap();
    }
}
