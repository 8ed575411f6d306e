//! Closed-loop smoke tests: the two behaviours of the paper's Fig. 4, and the oracle's safety.

mod common;
use common::run_counting_misses;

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

// ---- Plans executed as planned: the command integrated by the world follows the plan. ----

use confmerge_baselines::planner::{plan, PlanRequest};
use confmerge_predict::ConstantVelocityPredictor;
use proptest::prelude::*;

/// A world with no HDVs, the CAV at `(p, v)` on the ramp.
fn empty_world(p: f64, v: f64) -> World {
    let mut world = World::new(quiet_config()).unwrap();
    world.reset(7);
    world.set_state((p, v), &[]);
    world
}

/// A calibration set whose every cell holds 200 HDVs with error `score`, half early, half late,
/// and 200 episodes with that largest error.
fn constant_table(cfg: &ScenarioConfig, score: f32) -> CalibrationTable {
    let cells = cfg.max_steps() * cfg.num_candidates;
    let residuals = (0..200)
        .map(|i| vec![if i % 2 == 0 { score } else { -score }; cells])
        .collect();
    CalibrationTable::new(cfg.num_candidates, 0, residuals, vec![vec![score; cells]; 200]).unwrap()
}

/// The planner policy with constant-velocity predictions and bound `kind` from constant scores.
fn planner_policy(cfg: &ScenarioConfig, kind: BoundKind) -> PlannerPolicy {
    let candidates = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
    let bound = BoundTable::new(kind, &constant_table(cfg, 0.3)).unwrap();
    PlannerPolicy::new(
        kind.label(),
        &ConstantVelocityPredictor::new(candidates),
        Box::new(bound),
        !matches!(kind, BoundKind::None),
        PlannerLimits::from_config(cfg),
    )
}

#[test]
fn empty_highway_merges_at_the_first_candidate_at_the_planned_time() {
    let cfg = quiet_config();
    for v0 in [8.0, 12.0, 16.0, 20.0, 25.0, 30.0] {
        let mut world = empty_world(0.0, v0);
        let mut policy = planner_policy(&cfg, BoundKind::None);
        let (rec, missed) = run_counting_misses(&mut world, &mut policy);
        let planned = policy.diagnostics().plans[0];
        let rec = rec.unwrap_or_else(|| panic!("v0 {v0}: no merge"));
        assert_eq!(planned.candidate, 0, "v0 {v0}");
        assert_eq!(rec.candidate, 0, "v0 {v0}: merged at candidate {}", rec.candidate);
        assert!(
            (rec.time - planned.merge_time).abs() <= cfg.dt + 1e-9,
            "v0 {v0}: planned {} merged {}",
            planned.merge_time,
            rec.time
        );
        assert_eq!(missed, 0, "v0 {v0}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]
    /// Any feasible plan (made against virtual HDVs that push it later, to any candidate),
    /// executed step by step without re-planning, lands on the cubic at every step and merges
    /// at its candidate at its time.
    #[test]
    fn any_feasible_plan_is_executed_as_planned(
        p0 in 0.0f64..180.0,
        v0 in 6.0f64..35.0,
        virtual_hdvs in prop::collection::vec((0.0f64..30.0, 0.0f64..2.0), 0..5),
    ) {
        let cfg = quiet_config();
        let lim = PlannerLimits::from_config(&cfg);
        let mut world = empty_world(p0, v0.min(cfg.cav_v_max));
        let candidates = world.candidates().to_vec();
        let (mut arrivals, mut margins) = (Vec::new(), Vec::new());
        for &(mu, c) in &virtual_hdvs {
            for l in 0..candidates.len() {
                arrivals.push(mu + 0.8 * l as f64);
                margins.push(Margin::symmetric(c));
            }
        }
        let cav = world.cav();
        let req = PlanRequest { now: 0.0, p: cav.p, v: cav.v, candidates: &candidates, arrivals: &arrivals, margins: &margins };
        let Some(p) = plan(&req, &lim).unwrap() else { return Ok(()); };
        for k in 0..p.steps {
            prop_assert!(world.merge_record().is_none(), "merged early, at step {}", k);
            let cmd = execute(&world.traffic(), &p, k);
            let before = world.cav();
            world.step(cmd.accel, cmd.merge);
            prop_assert!(!missed_target(&cmd, &before, &world.cav(), world.candidates(), world.merge_record()), "missed candidate {} at step {}", p.candidate, k);
            // On the plan to the micrometre, but where the speed limit clips a step (the executed
            // speed differs from the cubic's by a dt² on alternate steps): then to the millimetre,
            // and the next step lands on the plan again.
            if k + 1 < p.steps {
                let drift = (world.cav().p - p.position((k + 1) as f64 * cfg.dt)).abs();
                prop_assert!(drift < 1e-3, "step {}: {} m off the plan", k, drift);
            }
        }
        let rec = world.merge_record();
        prop_assert!(rec.is_some(), "no merge after the plan's {} steps (CAV at {}, candidate {} at {})",
            p.steps, world.cav().p, p.candidate, candidates[p.candidate]);
        let rec = rec.unwrap();
        prop_assert_eq!(rec.candidate, p.candidate);
        prop_assert!((rec.time - p.merge_time).abs() < 1e-6, "merged at {} planned {}", rec.time, p.merge_time);
    }
}

/// The Fig. 4 world (noise-free, three attentive HDVs) for HDV 2's altruism.
fn fig4_world(altruism: f64) -> World {
    let mut world = World::new(quiet_config()).unwrap();
    world.reset(1);
    world.set_state((0.0, 20.0), &[(200.0, 28.0), (5.0, 28.0), (-120.0, 28.0)]);
    world.set_drivers(
        &[driver(28.0, 0.0), driver(28.0, altruism), driver(28.0, 0.0)],
        DriverMode::Attentive,
    );
    world
}

#[test]
fn every_policy_family_merges_as_planned_in_the_fig4_world() {
    let cfg = quiet_config();
    let lim = PlannerLimits::from_config(&cfg);
    let candidates: Vec<f64> = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
    for altruism in [0.0, 4.0] {
        let policies: Vec<Box<dyn MergePolicy>> = vec![
            Box::new(planner_policy(&cfg, BoundKind::Conformal { eps: 0.1 })),
            Box::new(planner_policy(&cfg, BoundKind::Gaussian { eps: 0.1 })),
            Box::new(planner_policy(&cfg, BoundKind::None)),
            Box::new(GapAcceptancePolicy::new(candidates.clone(), cfg.delta + 0.5)),
            Box::new(OraclePolicy::new(lim)),
        ];
        for mut policy in policies {
            let name = format!("{} (altruism {altruism})", policy.name());
            let mut world = fig4_world(altruism);
            let (rec, missed) = run_counting_misses(&mut world, policy.as_mut());
            let rec = rec.unwrap_or_else(|| panic!("{name}: no merge"));
            assert_eq!(missed, 0, "{name}: missed planned candidates");
            assert!(world.collision().is_none(), "{name}: collision");
            assert!(rec.min_headway > cfg.delta, "{name}: headway {}", rec.min_headway);
        }
    }
}

// ---- A bound that learns fits the planner unchanged. ----

/// An online bound for the test: margin `base + 0.1 * misses` learnt from delayed labels,
/// recording every label it is told.
struct LearningBound {
    base: f64,
    misses: usize,
    labels: std::sync::Arc<std::sync::Mutex<Vec<Label>>>,
}

impl UncertaintyBound for LearningBound {
    fn window(&self, _t: usize, _l: usize) -> Margin {
        Margin::symmetric(self.base + 0.1 * self.misses as f64)
    }
    fn learns(&self) -> bool {
        true
    }
    fn observe(&mut self, label: &Label) {
        if (label.truth - label.predicted).abs() > self.margin(label.t, label.candidate) {
            self.misses += 1;
        }
        self.labels.lock().unwrap().push(*label);
    }
}

#[test]
fn a_learning_bound_is_told_every_arrival_with_its_predictions() {
    let cfg = quiet_config();
    let labels = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let bound = LearningBound {
        base: 0.2,
        misses: 0,
        labels: labels.clone(),
    };
    let candidates: Vec<f64> = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
    let mut policy = PlannerPolicy::new(
        "learning",
        &ConstantVelocityPredictor::new(candidates),
        Box::new(bound),
        true,
        PlannerLimits::from_config(&cfg),
    );
    let mut world = fig4_world(0.0);
    policy.reset(&world.traffic());
    for _ in 0..cfg.max_steps() {
        let cmd = policy.act(&world.traffic(), None);
        world.step(cmd.accel, cmd.merge);
        if world.all_hdvs_cleared() {
            break;
        }
    }
    // One more step reports the arrivals of the last step.
    policy.act(&world.traffic(), None);
    let labels = labels.lock().unwrap();
    let traffic = world.traffic();
    let dt = cfg.dt;
    for hdv in 0..traffic.num_hdvs() {
        for l in 0..cfg.num_candidates {
            let truth = traffic.arrival(hdv, l).expect("every HDV passed every candidate");
            let mine: Vec<&Label> = labels.iter().filter(|x| x.hdv == hdv && x.candidate == l).collect();
            // One label per step before the arrival was known: steps 0 ..= the arrival's step.
            let known_at = (truth / dt).ceil() as usize;
            assert_eq!(mine.len(), known_at, "HDV {hdv} candidate {l}");
            assert!(mine.iter().enumerate().all(|(k, x)| x.t == k && x.truth == truth));
        }
    }
}

/// The loop with inflow: HDVs that come into view mid-episode get predictions from their entry
/// on (the stream grows), the planner's bookkeeping grows with them, and a learning bound is told
/// each arrival with one label per step since the HDV came into view, its time index counted
/// from the entry (`Traffic::observed_steps`), as the calibration data index it.
#[test]
fn with_inflow_every_hdv_is_predicted_and_labelled_from_its_entry() {
    let cfg = (confmerge_env::preset("inflow").unwrap().build)();
    let candidates: Vec<f64> = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
    let mut checked_entrants = 0;
    for seed in 0..4u64 {
        let labels = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let bound = LearningBound {
            base: 0.2,
            misses: 0,
            labels: labels.clone(),
        };
        let mut policy = PlannerPolicy::new(
            "learning",
            &ConstantVelocityPredictor::new(candidates.clone()),
            Box::new(bound),
            true,
            PlannerLimits::from_config(&cfg),
        );
        let mut world = World::new(cfg.clone()).unwrap();
        world.reset(seed);
        policy.reset(&world.traffic());
        for _ in 0..cfg.max_steps() {
            let cmd = policy.act(&world.traffic(), None);
            world.step(cmd.accel, cmd.merge);
        }
        policy.act(&world.traffic(), None);
        let labels = labels.lock().unwrap();
        let traffic = world.traffic();
        let initial = traffic.hdv_entry.iter().take_while(|&&e| e == 0).count();
        assert!(traffic.num_hdvs() > initial + 5, "seed {seed}: inflow vehicles entered");
        for hdv in 0..traffic.num_hdvs() {
            let entry = traffic.hdv_entry[hdv] as usize;
            for l in 0..cfg.num_candidates {
                let Some(truth) = traffic.arrival(hdv, l).filter(|t| t.is_finite()) else {
                    continue;
                };
                let mine: Vec<&Label> = labels.iter().filter(|x| x.hdv == hdv && x.candidate == l).collect();
                let known_at = (truth / cfg.dt).ceil() as usize;
                assert_eq!(mine.len(), known_at - entry, "seed {seed} HDV {hdv} candidate {l}");
                assert!(
                    mine.iter().enumerate().all(|(k, x)| x.t == k && x.truth == truth),
                    "seed {seed} HDV {hdv}: time index from its entry"
                );
                if hdv >= initial && l == cfg.num_candidates - 1 {
                    checked_entrants += 1;
                }
            }
        }
    }
    assert!(
        checked_entrants > 10,
        "{checked_entrants} inflow vehicles followed to the last candidate"
    );
}

// ---- A policy built with fewer parameter values than it has gets its own defaults. ----

/// `PolicyInputs::params` filled by hand with none of the values is the policy with its own
/// defaults (`conformal-rss`'s gate, plan clearance and arrival floor on), not the paper
/// planner's: every planner of the registry plans the same episode the same way both ways.
#[test]
fn a_planner_built_without_its_values_takes_its_own_defaults() {
    let cfg = quiet_config();
    let candidates: Vec<f64> = (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect();
    let predictor = ConstantVelocityPredictor::new(candidates);
    let calibration = constant_table(&cfg, 0.3);
    for spec in POLICIES
        .iter()
        .filter(|s| s.params.iter().any(|p| p.name == "margin_scale"))
    {
        let defaults = spec.param_values(&[]).unwrap();
        let episode = |params: &[f64]| {
            let inputs = PolicyInputs {
                config: &cfg,
                predictor: &predictor,
                calibration: &calibration,
                eps: Some(0.1),
                params,
            };
            let mut policy = (spec.build)(&inputs).unwrap();
            // A slower HDV just behind the CAV: the plan's clearance moves the merge (with it,
            // at candidate 4 at 7.0 s; without, at candidate 6 at 8.3 s).
            let mut world = World::new(cfg.clone()).unwrap();
            world.reset(1);
            world.set_state((100.0, 20.0), &[(135.0, 25.0), (95.0, 20.0), (60.0, 25.0)]);
            let (rec, _) = run_counting_misses(&mut world, policy.as_mut());
            let diag = policy.diagnostics();
            (
                diag.plans.clone(),
                diag.gate_postponements,
                rec.map(|r| (r.time, r.candidate)),
            )
        };
        let (full, short) = (episode(&defaults), episode(&[]));
        assert!(!full.0.is_empty(), "{}: no plans", spec.name);
        // The episode tells a planner that keeps the clearance in its plans from one that
        // does not (the paper's defaults, which a short `params` used to get).
        let clearance = spec.params.iter().position(|p| p.name == "clearance").unwrap();
        if defaults[clearance] == 1.0 {
            let mut without = defaults.clone();
            without[clearance] = 0.0;
            assert!(episode(&without) != full, "{}: the episode does not tell", spec.name);
        }
        assert!(
            full == short,
            "{}: built without its values it plans otherwise",
            spec.name
        );
    }
}

/// The kinematic hull in the loop, with a predictor that is late near the candidates: the
/// constant-velocity predictor told every candidate is 40 m further on (about 1.5 s late at
/// 27 m/s). The CAV runs beside a selfish HDV 12 m behind it, both at 27 m/s, so the HDV
/// reaches any candidate about 0.45 s after the CAV, less than `delta`. Without the hull the
/// planner, believing the HDV 1.9 s behind, merges in front of it and breaks eq. (5); with it,
/// every window of that HDV within 2 s of its candidate holds its true (constant-speed) arrival,
/// and the merge keeps `delta`. (When written: without, candidate 0 at 1.8 s with a headway of
/// 0.53 s; with, candidate 4 at 4.2 s with 1.07 s.)
#[test]
fn the_kinematic_hull_holds_a_late_predicted_follower_off_the_merge() {
    let cfg = quiet_config();
    let late: Vec<f64> = (0..cfg.num_candidates)
        .map(|l| cfg.candidate_position(l) + 40.0)
        .collect();
    let late_planner = || {
        PlannerPolicy::new(
            "late",
            &ConstantVelocityPredictor::new(late.clone()),
            Box::new(BoundTable::new(BoundKind::None, &constant_table(&cfg, 0.3)).unwrap()),
            false,
            PlannerLimits::from_config(&cfg),
        )
    };
    let merge = |horizon: f64| {
        let mut world = World::new(cfg.clone()).unwrap();
        world.reset(3);
        world.set_state((150.0, 27.0), &[(400.0, 27.0), (138.0, 27.0), (-200.0, 27.0)]);
        world.set_drivers(
            &[driver(27.0, 0.0), driver(27.0, 0.0), driver(27.0, 0.0)],
            DriverMode::Attentive,
        );
        let mut policy = late_planner().with_kinematic_horizon(horizon).unwrap();
        let (_, rec) = run(&mut world, &mut policy);
        rec
    };
    let without = merge(0.0);
    assert!(
        without.min_headway <= cfg.delta,
        "without the hull the late prediction no longer misleads the planner: {without:?}"
    );
    let with = merge(2.0);
    assert!(with.min_headway > cfg.delta, "with the hull: {with:?}");
    assert!(
        late_planner().with_kinematic_horizon(-1.0).is_err(),
        "a negative horizon is refused"
    );
}
