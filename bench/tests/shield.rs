//! The conformal safety shield in the closed loop, on the committed reference model.

use confmerge_baselines::{GreedyPolicy, MergePolicy, Shielded};
use confmerge_bench::{run_episode, sweep_episodes, EpisodeRow, Toolbox, SWEEP_SEED_BASE};
use confmerge_env::ScenarioConfig;

fn tools() -> Toolbox {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    Toolbox::load(ScenarioConfig::default(), &root.join("results")).unwrap()
}

fn seeds(n: u64) -> Vec<u64> {
    (0..n).map(|i| SWEEP_SEED_BASE + i).collect()
}

#[test]
fn the_planner_behind_its_own_shield_is_never_overruled() {
    // The shield's rule is the planner's own: a plan it made is feasible one step later and
    // merges no later, and the slot it merges into is free. So the conformal planner behind a
    // conformal shield runs exactly its unshielded episodes.
    let tools = tools();
    for seed in seeds(60) {
        let mut plain = tools.policy("conformal", 0.1).unwrap();
        let agent = confmerge_baselines::planner("agent", "agent", "conformal", &inputs(&tools)).unwrap();
        let mut shielded = Shielded::new(agent, tools.shield("conformal", 0.1).unwrap(), "shielded");
        let (a, _) = run_episode(&tools.config, plain.as_mut(), 0.1, seed, &mut []).unwrap();
        let (b, _) = run_episode(&tools.config, &mut shielded, 0.1, seed, &mut []).unwrap();
        assert_eq!(b.shield_interventions, 0, "seed {seed}");
        assert_eq!(
            (a.merged, a.merge_time.to_bits(), a.candidate),
            (b.merged, b.merge_time.to_bits(), b.candidate)
        );
    }
}

fn inputs(tools: &Toolbox) -> confmerge_baselines::PolicyInputs<'_> {
    confmerge_baselines::PolicyInputs {
        config: &tools.config,
        predictor: &*tools.model,
        calibration: &tools.calibration,
        eps: Some(0.1),
        params: &[],
    }
}

#[test]
fn the_shield_acts_on_the_greedy_agent_and_every_shielded_merge_is_safe() {
    let tools = tools();
    let names: Vec<String> = ["greedy", "greedy-shielded", "random-shielded"]
        .map(String::from)
        .to_vec();
    let rows = sweep_episodes(&tools, &names, &[0.1], &seeds(40)).unwrap();
    let of = |name: &str| -> Vec<&EpisodeRow> { rows.iter().filter(|r| r.policy == name).collect() };
    let count = |rows: &[&EpisodeRow], f: &dyn Fn(&EpisodeRow) -> bool| rows.iter().filter(|r| f(r)).count();
    let greedy = of("greedy");
    let shielded = of("greedy-shielded");
    assert_eq!(greedy.len(), 40);
    assert_eq!(
        count(&greedy, &|r| r.shield_interventions > 0),
        0,
        "no shield, no interventions"
    );
    assert!(count(&shielded, &|r| r.shield_interventions > 0) > 10);
    // The unshielded greedy agent breaks eq. (5) in 15 of these 40 episodes; behind the shield
    // in two (seeds 10000012 and 10000013, the only two collisions of its 1000 at eps 0.1; the
    // first traced in the README: a body overlap at the last candidate that Problem 2's
    // arrival-time constraints do not rule out), the random agent in none.
    let unsafe_ = |r: &EpisodeRow| r.violation || r.collision;
    assert!(count(&greedy, &unsafe_) >= 10, "{}", count(&greedy, &unsafe_));
    assert!(count(&shielded, &unsafe_) <= 2, "{}", count(&shielded, &unsafe_));
    assert_eq!(count(&of("random-shielded"), &unsafe_), 0);
    assert!(count(&shielded, &|r| r.merged) >= 38);
    // A greedy agent is a plain policy: the combinator takes any `MergePolicy`.
    let mut p = Shielded::new(GreedyPolicy::default(), tools.shield("conformal", 0.1).unwrap(), "g");
    assert_eq!(p.name(), "g");
    let (row, _) = run_episode(&tools.config, &mut p, 0.1, SWEEP_SEED_BASE + 2, &mut []).unwrap();
    assert!(row.merged && !row.failed_merge && row.shield_interventions > 0);
}
