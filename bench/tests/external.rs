//! An external episode (the coordinator's view of another simulator) fed with our own world's
//! states must measure what `run_episode` measures, bit for bit: the same crossing rule, merge
//! record, settling, meters and row. And its data collection must record what
//! `collect_episode` records.

use confmerge_bench::{run_episode, ExternalEpisode, HarnessError, Toolbox, SWEEP_SEED_BASE};
use confmerge_env::{CavLane, EnvError, ScenarioConfig, World};
use confmerge_predict::Trajectory;

fn tools() -> Toolbox {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    Toolbox::load(ScenarioConfig::default(), &root.join("results")).unwrap()
}

fn start_state(world: &World) -> ((f64, f64), Vec<f64>, Vec<f64>) {
    let s = confmerge_bench::starting_state(world.config(), world.seed()).unwrap();
    let t = world.traffic();
    assert_eq!(
        (s.cav, &s.hdv_p[..], &s.hdv_v[..]),
        ((t.cav.p, t.cav.v), t.hdv_p, t.hdv_v)
    );
    (s.cav, s.hdv_p, s.hdv_v)
}

/// Steps `world` in lock-step with `episode`: the world applies the episode's command, the
/// episode is told what the world did.
fn drive(world: &mut World, episode: &mut ExternalEpisode) {
    while !episode.done() {
        let cmd = episode.command().unwrap();
        world.step(cmd.accel, cmd.merge);
        let t = world.traffic();
        episode
            .advance((t.cav.p, t.cav.v), (t.hdv_p, t.hdv_v), world.collision().is_some())
            .unwrap();
        // On the ramp the episode integrates the CAV itself: the same bits as the world.
        if t.cav.lane == CavLane::Ramp {
            assert_eq!(episode.cav().p.to_bits(), t.cav.p.to_bits());
        }
    }
}

/// Episode `seed`'s data collection in our world and through an external episode fed by it.
fn collected(cfg: &ScenarioConfig, seed: u64) -> (Vec<Trajectory>, Vec<Trajectory>) {
    let reference = confmerge_predict::collect_episode(cfg, seed).unwrap();
    let mut world = World::new(cfg.clone()).unwrap();
    world.reset(seed);
    let (cav, hdv_p, hdv_v) = start_state(&world);
    let mut episode = ExternalEpisode::with_behaviour(cfg.clone(), seed, cav, (&hdv_p, &hdv_v)).unwrap();
    drive(&mut world, &mut episode);
    assert!(episode.row().is_none());
    (reference, episode.into_trajectories().unwrap())
}

#[test]
fn an_external_episode_on_our_world_measures_what_run_episode_measures() {
    let tools = tools();
    let cfg = tools.config.clone();
    let mut merged = 0;
    for policy in ["conformal", "naive", "gap-acceptance"] {
        for seed in (0..25).map(|i| SWEEP_SEED_BASE + i) {
            let (reference, _) =
                run_episode(&cfg, tools.policy(policy, 0.1).unwrap().as_mut(), 0.1, seed, &mut []).unwrap();
            let mut world = World::new(cfg.clone()).unwrap();
            world.reset(seed);
            let (cav, hdv_p, hdv_v) = start_state(&world);
            let mut episode = ExternalEpisode::with_policy(
                cfg.clone(),
                tools.policy(policy, 0.1).unwrap(),
                (0.1, seed),
                cav,
                (&hdv_p, &hdv_v),
            )
            .unwrap();
            drive(&mut world, &mut episode);
            let row = episode.row().unwrap();
            // Rows hold NaN (no merge): compare their CSV text.
            let csv = |r: &confmerge_bench::EpisodeRow| confmerge_bench::to_csv(std::slice::from_ref(r)).unwrap();
            assert_eq!(csv(&row), csv(&reference), "{policy} seed {seed}");
            merged += row.merged as usize;
        }
    }
    assert!(
        merged > 50,
        "only {merged} of 75 episodes merged: the comparison says little"
    );
}

#[test]
fn a_chain_of_external_episodes_is_a_sweep_cell_even_for_a_policy_that_learns() {
    // The online bound carries its level across episodes: `next` keeps the policy, so a cell run
    // episode after episode in seed order gives `sweep_episodes`' rows.
    let tools = tools();
    let cfg = tools.config.clone();
    assert!(tools.policy("adaptive", 0.1).unwrap().learns());
    let seeds: Vec<u64> = (0..30).map(|i| SWEEP_SEED_BASE + i).collect();
    let reference = confmerge_bench::sweep_episodes(&tools, &["adaptive".to_string()], &[0.1], &seeds).unwrap();
    let mut rows = Vec::new();
    let mut episode: Option<ExternalEpisode> = None;
    for &seed in &seeds {
        let mut world = World::new(cfg.clone()).unwrap();
        world.reset(seed);
        let (cav, hdv_p, hdv_v) = start_state(&world);
        let mut ep = match episode.take() {
            None => ExternalEpisode::with_policy(
                cfg.clone(),
                tools.policy("adaptive", 0.1).unwrap(),
                (0.1, seed),
                cav,
                (&hdv_p, &hdv_v),
            )
            .unwrap(),
            Some(mut prev) => {
                // Not over yet (the previous one is done, but a rejected state changes nothing).
                assert!(prev.next(seed, (0.0, 1e3), (&hdv_p, &hdv_v)).is_err());
                prev.next(seed, cav, (&hdv_p, &hdv_v)).unwrap();
                prev
            }
        };
        drive(&mut world, &mut ep);
        rows.push(ep.row().unwrap());
        episode = Some(ep);
    }
    let csv = |r: &[confmerge_bench::EpisodeRow]| confmerge_bench::to_csv(r).unwrap();
    assert_eq!(csv(&rows), csv(&reference));
    // And what it carries shows: fresh policies per episode give other rows.
    let fresh: Vec<_> = seeds
        .iter()
        .map(|&s| {
            run_episode(&cfg, tools.policy("adaptive", 0.1).unwrap().as_mut(), 0.1, s, &mut [])
                .unwrap()
                .0
        })
        .collect();
    assert_ne!(csv(&fresh), csv(&reference));
}

#[test]
fn data_collection_in_an_external_episode_records_what_collect_episode_records() {
    let cfg = ScenarioConfig::default();
    for seed in 0..10 {
        let (reference, got) = collected(&cfg, seed);
        assert!(!got.is_empty());
        assert_eq!(got.len(), reference.len(), "seed {seed}");
        for (a, b) in got.iter().zip(&reference) {
            assert_eq!(a.obs, b.obs, "seed {seed}");
            let bits = |t: &[f32]| t.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a.targets), bits(&b.targets), "seed {seed}");
        }
    }
}

#[test]
fn inflow_vehicles_reported_as_they_appear_are_the_worlds_inflow() {
    // The `inflow` scenario appends HDVs behind the platoon as they enter: reported in that order,
    // the view gives them the world's entry steps and arrivals, for a policy and for data.
    let cfg = (confmerge_env::preset("inflow").unwrap().build)();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let tools = Toolbox::load_for(cfg.clone(), &root.join("results"), true).unwrap();
    let mut grew = false;
    for seed in (0..10).map(|i| SWEEP_SEED_BASE + i) {
        let (reference, _) = run_episode(
            &cfg,
            tools.policy("conformal", 0.1).unwrap().as_mut(),
            0.1,
            seed,
            &mut [],
        )
        .unwrap();
        let mut world = World::new(cfg.clone()).unwrap();
        world.reset(seed);
        let (cav, hdv_p, hdv_v) = start_state(&world);
        let at_start = hdv_p.len();
        let mut episode = ExternalEpisode::with_policy(
            cfg.clone(),
            tools.policy("conformal", 0.1).unwrap(),
            (0.1, seed),
            cav,
            (&hdv_p, &hdv_v),
        )
        .unwrap();
        drive(&mut world, &mut episode);
        grew |= world.num_hdvs() > at_start;
        let csv = |r: &confmerge_bench::EpisodeRow| confmerge_bench::to_csv(std::slice::from_ref(r)).unwrap();
        assert_eq!(csv(&episode.row().unwrap()), csv(&reference), "seed {seed}");
        assert_eq!(episode.observed().traffic().hdv_entry, world.traffic().hdv_entry);
    }
    for seed in 0..5 {
        let (reference, got) = collected(&cfg, seed);
        assert_eq!(got.len(), reference.len(), "seed {seed}");
        assert!(got
            .iter()
            .zip(&reference)
            .all(|(a, b)| a.obs == b.obs && a.vehicle == b.vehicle));
    }
    assert!(grew, "no inflow vehicle entered: the test says nothing");
}

#[test]
fn bad_reports_are_errors() {
    let tools = tools();
    let cfg = tools.config.clone();
    let start = |hdv_p: &[f64], hdv_v: &[f64], cav: (f64, f64)| {
        ExternalEpisode::with_policy(
            cfg.clone(),
            tools.policy("naive", 0.1).unwrap(),
            (0.1, 1),
            cav,
            (hdv_p, hdv_v),
        )
    };
    let observation = |r: Result<_, HarnessError>| matches!(r, Err(HarnessError::Env(EnvError::Observation(_))));
    assert!(
        observation(start(&[10.0, 20.0], &[25.0, 25.0], (0.0, 20.0)).map(|_| ())),
        "platoon out of order"
    );
    assert!(
        observation(start(&[10.0], &[f64::NAN], (0.0, 20.0)).map(|_| ())),
        "NaN speed"
    );
    assert!(
        observation(start(&[10.0], &[25.0, 1.0], (0.0, 20.0)).map(|_| ())),
        "lengths differ"
    );
    assert!(
        observation(start(&[10.0], &[25.0], (0.0, 90.0)).map(|_| ())),
        "CAV speed beyond the limit"
    );
    assert!(
        observation(start(&[10.0], &[25.0], (1e4, 20.0)).map(|_| ())),
        "CAV past the candidates"
    );
    let mut ep = start(&[30.0, 10.0], &[25.0, 25.0], (0.0, 20.0)).unwrap();
    ep.command().unwrap();
    let too_many = vec![1.0; confmerge_env::MAX_HDVS + 1];
    assert!(
        observation(ep.advance((0.0, 0.0), (&too_many, &too_many), false).map(|_| ())),
        "too many"
    );
    assert!(
        observation(ep.advance((0.0, 0.0), (&[32.0], &[25.0]), false).map(|_| ())),
        "a vehicle vanished"
    );
    assert!(observation(
        ep.advance((0.0, 0.0), (&[32.0, f64::INFINITY], &[25.0, 25.0]), false)
            .map(|_| ())
    ));
    ep.advance((0.0, 0.0), (&[32.5, 12.5], &[25.0, 25.0]), false).unwrap();
    assert!(matches!(
        ExternalEpisode::with_policy(
            cfg.clone(),
            tools.policy("oracle", 0.1).unwrap(),
            (0.1, 1),
            (0.0, 20.0),
            (&[10.0], &[25.0])
        ),
        Err(HarnessError::Privileged(_))
    ));
    // A finished episode refuses another step.
    let mut world = World::new(cfg.clone()).unwrap();
    world.reset(3);
    let (cav, hdv_p, hdv_v) = start_state(&world);
    let mut ep = ExternalEpisode::with_policy(
        cfg.clone(),
        tools.policy("naive", 0.1).unwrap(),
        (0.1, 3),
        cav,
        (&hdv_p, &hdv_v),
    )
    .unwrap();
    drive(&mut world, &mut ep);
    assert!(matches!(ep.command(), Err(HarnessError::EpisodeOver)));
}
