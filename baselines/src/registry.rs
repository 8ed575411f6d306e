//! The policy registry: one entry per policy (name, description, parameters, builder), read by
//! the harness, the CLI and Python. It sits above the policies and the shield, which know
//! nothing of it.

use serde::Serialize;

use confmerge_predict::Predictor;

use crate::clearance::{Clearance, DEFAULT_GATE_REACTION};
use crate::planner::PlannerLimits;
use crate::policies::{GapAcceptancePolicy, HeadwayPolicy, MergePolicy, OraclePolicy, PlannerPolicy, PolicyError};
use crate::shield::{GreedyPolicy, RandomPolicy, Shield, Shielded};

/// A numeric parameter of a policy.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ParamSpec {
    /// Name used in `name = value` overrides (command line, Python).
    pub name: &'static str,
    /// Value used when no override is given.
    pub default: f64,
    /// Meaning and unit, for help texts.
    pub description: &'static str,
}

/// What a policy is built from.
#[derive(Clone, Copy)]
pub struct PolicyInputs<'a> {
    /// The scenario: planner limits, candidate positions, `delta`.
    pub config: &'a confmerge_env::ScenarioConfig,
    /// The trained arrival-time predictor.
    pub predictor: &'a dyn Predictor,
    /// Calibration scores the planner policies build their bounds from.
    pub calibration: &'a crate::bounds::CalibrationTable,
    /// Miscoverage, given exactly to the policies whose spec `uses_eps`.
    pub eps: Option<f64>,
    /// Values of the spec's `params`, in its order (defaults filled in).
    pub params: &'a [f64],
}

impl std::fmt::Debug for PolicyInputs<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyInputs")
            .field("eps", &self.eps)
            .field("params", &self.params)
            .finish()
    }
}

/// One policy in the registry.
#[derive(Clone, Copy)]
pub struct PolicySpec {
    /// Registry name, as written on the command line, in result tables and in Python.
    pub name: &'static str,
    /// One-line summary of the policy, for help texts and Python's registry listing.
    pub description: &'static str,
    /// Whether it takes a miscoverage `eps` (the sweep runs it once per eps).
    pub uses_eps: bool,
    /// Whether it keeps an uncertainty margin (its coverage at the decision means something).
    pub keeps_margin: bool,
    /// Whether it reads the simulator's state (an upper bound, not a deployable policy).
    pub privileged: bool,
    /// A stand-in for a learned agent (greedy, random; with or without the safety shield):
    /// swept in the shield study, not among the merge policies of the main tables.
    pub agent: bool,
    /// Its numeric parameters, in the order [`PolicyInputs::params`] holds their values.
    pub params: &'static [ParamSpec],
    /// Builds the policy from `inputs` (parameter values filled in by [`PolicySpec::param_values`]).
    pub build: fn(&PolicyInputs<'_>) -> Result<Box<dyn MergePolicy>, PolicyError>,
}

impl std::fmt::Debug for PolicySpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicySpec").field("name", &self.name).finish()
    }
}

/// The parameters of every planner policy of the registry: the clearance gate
/// ([`PlannerPolicy::with_gate`]) and its reaction time, the margin scale
/// ([`PlannerPolicy::with_margin_scale`]), the plan's clearance
/// ([`PlannerPolicy::with_plan_clearance`]), the arrival floor
/// ([`PlannerPolicy::with_arrival_floor`]), the slot headway
/// ([`PlannerPolicy::with_slot_headway`]), the merge speed margin
/// ([`PlannerPolicy::with_merge_speed_margin`]), the margin taper
/// ([`PlannerPolicy::with_margin_taper`]) and the kinematic horizon
/// ([`PlannerPolicy::with_kinematic_horizon`]); by default the paper's planner unchanged.
const PLANNER_PARAMS: &[ParamSpec] = &[
    ParamSpec {
        name: "gate",
        default: 0.0,
        description: "1: start a lane change only with the RSS clearance to the new leader and follower on measured states; 0: no gate",
    },
    ParamSpec {
        name: "gate_reaction",
        default: DEFAULT_GATE_REACTION,
        description: "the RSS distance's reaction time rho (gate and plan clearance), s",
    },
    ParamSpec {
        name: "margin_scale",
        default: 1.0,
        description: "factor on every margin of the bound (0 trusts the predictions, 1 the bound as calibrated)",
    },
    ParamSpec {
        name: "clearance",
        default: 0.0,
        description: "1: plans keep the RSS clearance at the lane change (HDVs placed from their bounds at their speeds); 0: eq. (5) only",
    },
    ParamSpec {
        name: "arrival_floor",
        default: 0.0,
        description: "1: no predicted arrival earlier than the HDV can reach the candidate at hdv_accel_limit (windows cut or moved to start there); 0: the predictor's arrivals as they are",
    },
    ParamSpec {
        name: "slot_headway",
        default: 0.0,
        description: "a slot between consecutive HDVs is planned only where their measured headway (front to front, over the follower's speed) is at least this factor times 2 delta; 0: every slot",
    },
    ParamSpec {
        name: "merge_speed_margin",
        default: 0.0,
        description: "with clearance = 1, plans merge this far inside the merge speeds that keep the clearance, where they can, m/s; 0: the energy-optimal speed among them",
    },
    ParamSpec {
        name: "margin_taper",
        default: 0.0,
        description: "an arrival predicted less than this far ahead, s, has its margins times (time ahead / margin_taper); 0: margins as calibrated",
    },
    ParamSpec {
        name: "kinematic_horizon",
        default: 0.0,
        description: "an HDV that reaches a candidate within this many seconds at its current speed has its window there stretched to hold that constant-speed arrival, s; 0: the bound's windows as they are",
    },
];

/// The space-safe planner's `slot_headway` ([`PlannerPolicy::with_slot_headway`]): a little
/// more than the `2 delta` of eq. (5) itself, measured now. Chosen on tuning seeds 30000000
/// onwards (neither the test seeds nor Learn-then-Test's calibration seeds). First, without the
/// merge speed margin, with Learn-then-Test run on 200 of them per setting: of the factors 0,
/// 1.0, 1.1, 1.2 and 1.3, 1.0 gave its choice the smallest mean merge time summed over the six
/// presets at eps 0.1 and 0.05. Then, with the margin, by the targets on two blocks of
/// 1000 (`confmerge risk --first-seed 30000000` and `30001000`): 1.05 met as many (preset, eps)
/// cells as 1.0 on the first (12 of 18) and more on the second (12 against 11), faster both
/// times, with `dense` at eps 0.1 0.972 / 0.973 against 0.958 / 0.959 (`docs/safe-in-space.md`).
pub const DEFAULT_SLOT_HEADWAY: f64 = 1.05;

/// The space-safe planner's `merge_speed_margin` ([`PlannerPolicy::with_merge_speed_margin`]),
/// m/s. Merging at the edge of the speeds that keep the clearance, the plan holds only while
/// the follower comes no nearer than its bound put it; 1 m/s more of the CAV's speed takes
/// about `v / b` = 6 m (a quarter of a second at 25 m/s) off the follower's RSS distance.
/// Chosen on tuning seeds 30000000 onwards (neither the test seeds nor Learn-then-Test's):
/// `confmerge risk` on 1000 of them in every preset (the slot headway at 1.0 then), of the
/// margins 0, 1, 2, 3 and 4 m/s, 1 brought the most (preset, eps) cells to the targets
/// (success 0.98, 0.97 in `dense-inflow`, and episode risk at most eps): 12 of 18 against 8 at
/// 0, 11 at 2 and 10 at 3 and 4 (`docs/safe-in-space.md`).
pub const DEFAULT_MERGE_SPEED_MARGIN: f64 = 1.0;

/// The space-safe planner's `margin_taper` ([`PlannerPolicy::with_margin_taper`]), s: margins
/// of arrivals predicted less than this far ahead shrink in proportion. Chosen on tuning seeds
/// 30000000 onwards (neither the test seeds nor Learn-then-Test's calibration seeds) by the
/// issue's targets: `confmerge risk --first-seed 30000000 --param margin_taper=h` in every
/// preset, of the tapers 0, 5, 8, 12, 20 and 30 s, 12 brought the most (preset, eps) cells to
/// success 0.98 (0.97 in `dense-inflow`) with episode risk at most eps: 15 of 18 against 13
/// without, 14 at 5 and 8, 13 at 20 and 30; on a second block (`--first-seed 30001000`) 15
/// against 13 again (`docs/safe-in-space.md`).
pub const DEFAULT_MARGIN_TAPER: f64 = 12.0;

/// The space-safe planner's `kinematic_horizon` ([`PlannerPolicy::with_kinematic_horizon`]), s:
/// an HDV that reaches a candidate within 2 s at its current speed (40-60 m at the speeds of
/// the presets) has its window there stretched to hold that arrival. Chosen on tuning seeds
/// 30000000 onwards (neither the test seeds nor Learn-then-Test's calibration seeds) by the
/// issue's targets: `confmerge risk --first-seed 30000000` in every preset, of the horizons 0,
/// 1, 2, 3 and 4 s, 2 brought as many (preset, eps) cells to success 0.98 (0.97 in
/// `dense-inflow`) with episode risk at most eps as none (15 of 18; 13 at 1, 3 and 4), on a
/// second block (`--first-seed 30001000`) 15 as none, and cut the episode risk at eps 0.1 six to
/// eighteen times in the five presets where it was above 1% (`docs/safe-in-space.md`).
pub const DEFAULT_KINEMATIC_HORIZON: f64 = 2.0;

/// [`PLANNER_PARAMS`] with the gate on.
const GATED_PLANNER_PARAMS: &[ParamSpec] = &[
    ParamSpec {
        default: 1.0,
        ..PLANNER_PARAMS[0]
    },
    PLANNER_PARAMS[1],
    PLANNER_PARAMS[2],
    PLANNER_PARAMS[3],
    PLANNER_PARAMS[4],
    PLANNER_PARAMS[5],
    PLANNER_PARAMS[6],
    PLANNER_PARAMS[7],
    PLANNER_PARAMS[8],
];

/// [`PLANNER_PARAMS`] with the gate, the plan's clearance and the arrival floor on, the slot
/// headway at [`DEFAULT_SLOT_HEADWAY`] and the merge speed margin at
/// [`DEFAULT_MERGE_SPEED_MARGIN`], the margin taper at [`DEFAULT_MARGIN_TAPER`] and the
/// kinematic horizon at [`DEFAULT_KINEMATIC_HORIZON`]: the space-safe planner.
const SPACE_SAFE_PARAMS: &[ParamSpec] = &[
    GATED_PLANNER_PARAMS[0],
    PLANNER_PARAMS[1],
    PLANNER_PARAMS[2],
    ParamSpec {
        default: 1.0,
        ..PLANNER_PARAMS[3]
    },
    ParamSpec {
        default: 1.0,
        ..PLANNER_PARAMS[4]
    },
    ParamSpec {
        default: DEFAULT_SLOT_HEADWAY,
        ..PLANNER_PARAMS[5]
    },
    ParamSpec {
        default: DEFAULT_MERGE_SPEED_MARGIN,
        ..PLANNER_PARAMS[6]
    },
    ParamSpec {
        default: DEFAULT_MARGIN_TAPER,
        ..PLANNER_PARAMS[7]
    },
    ParamSpec {
        default: DEFAULT_KINEMATIC_HORIZON,
        ..PLANNER_PARAMS[8]
    },
];

/// The planner policy named `name` with the bound kind `bound` of the bound registry and the
/// switches of its parameters ([`PLANNER_PARAMS`] order; `params`, the policy's own list, gives
/// the defaults of values `inputs` leaves out).
fn planner_from_registry(
    name: &str,
    bound: &str,
    params: &[ParamSpec],
    inputs: &PolicyInputs<'_>,
) -> Result<Box<dyn MergePolicy>, PolicyError> {
    // Values in `PLANNER_PARAMS` order; a caller that builds `PolicyInputs` by hand with fewer
    // gets the rest from `params`, the policy's own defaults (not the paper planner's).
    let [gate, reaction, scale, clearance, floor, slot_headway, speed_margin, taper, horizon] =
        [0, 1, 2, 3, 4, 5, 6, 7, 8].map(|i| inputs.params.get(i).copied().unwrap_or(params[i].default));
    let range = |param: &str, value: f64, expected: &'static str| PolicyError::ParamRange {
        policy: name.to_string(),
        param: param.to_string(),
        value,
        expected,
    };
    for (param, value) in [("gate", gate), ("clearance", clearance), ("arrival_floor", floor)] {
        if value != 0.0 && value != 1.0 {
            return Err(range(param, value, "0 (off) or 1 (on)"));
        }
    }
    if !(reaction.is_finite() && reaction >= 0.0) {
        return Err(range("gate_reaction", reaction, "a finite time >= 0 s"));
    }
    let mut policy = planner(name, name, bound, inputs)?
        .with_margin_scale(scale)?
        .with_slot_headway(slot_headway)?
        .with_merge_speed_margin(speed_margin)?
        .with_margin_taper(taper)?
        .with_kinematic_horizon(horizon)?;
    let distance = Clearance::from_config(inputs.config, reaction);
    if gate == 1.0 {
        policy = policy.with_gate(distance);
    }
    if clearance == 1.0 {
        policy = policy.with_plan_clearance(distance);
    }
    if floor == 1.0 {
        policy = policy.with_arrival_floor(inputs.config.hdv_accel_limit)?;
    }
    Ok(Box::new(policy))
}

/// The planner labelled `label` with bound kind `bound`, for policy `policy` (named in errors).
pub fn planner(
    label: &str,
    policy: &str,
    bound: &str,
    inputs: &PolicyInputs<'_>,
) -> Result<PlannerPolicy, PolicyError> {
    let spec = crate::bounds::bound_spec(bound)?;
    let eps = if spec.uses_eps {
        Some(inputs.eps.ok_or_else(|| PolicyError::MissingEps(policy.to_string()))?)
    } else {
        None
    };
    Ok(PlannerPolicy::new(
        label,
        inputs.predictor,
        (spec.build)(eps, inputs.calibration)?,
        spec.keeps_margin,
        PlannerLimits::from_config(inputs.config),
    ))
}

fn candidate_positions(cfg: &confmerge_env::ScenarioConfig) -> Vec<f64> {
    (0..cfg.num_candidates).map(|l| cfg.candidate_position(l)).collect()
}

/// Every policy, in the order sweeps run and tables list them. Adding one: its type above and
/// an entry here.
pub const POLICIES: &[PolicySpec] = &[
    PolicySpec {
        name: "conformal",
        description: "the paper's planner (Problem 2) with split-conformal margins: the reference",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: false,
        params: PLANNER_PARAMS,
        build: |inputs| planner_from_registry("conformal", "conformal", PLANNER_PARAMS, inputs),
    },
    PolicySpec {
        name: "conformal-gated",
        description: "the paper's planner with split-conformal margins behind the clearance gate (RSS distance at the lane change)",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: false,
        params: GATED_PLANNER_PARAMS,
        build: |inputs| planner_from_registry("conformal-gated", "conformal", GATED_PLANNER_PARAMS, inputs),
    },
    PolicySpec {
        name: "conformal-rss",
        description: "the paper's planner safe in space: split-conformal margins, plans that keep the RSS clearance at the lane change, and the gate",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: false,
        params: SPACE_SAFE_PARAMS,
        build: |inputs| planner_from_registry("conformal-rss", "conformal", SPACE_SAFE_PARAMS, inputs),
    },
    PolicySpec {
        name: "naive",
        description: "the same planner trusting the predictions (C = 0)",
        uses_eps: false,
        keeps_margin: false,
        privileged: false,
        agent: false,
        params: PLANNER_PARAMS,
        build: |inputs| planner_from_registry("naive", "none", PLANNER_PARAMS, inputs),
    },
    PolicySpec {
        name: "gaussian",
        description: "the same planner with Gaussian margins z_{1-eps/2} sigma",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: false,
        params: PLANNER_PARAMS,
        build: |inputs| planner_from_registry("gaussian", "gaussian", PLANNER_PARAMS, inputs),
    },
    PolicySpec {
        name: "one-sided",
        description: "the same planner with one-sided conformal margins (leader late, follower early; eps/2 each)",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: false,
        params: PLANNER_PARAMS,
        build: |inputs| planner_from_registry("one-sided", "one-sided", PLANNER_PARAMS, inputs),
    },
    PolicySpec {
        name: "joint",
        description: "the same planner with margins joint over an episode's HDVs (all covered at once)",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: false,
        params: PLANNER_PARAMS,
        build: |inputs| planner_from_registry("joint", "joint", PLANNER_PARAMS, inputs),
    },
    PolicySpec {
        name: "monotone",
        description: "the same planner with the running maximum of the pooled conformal bound (Proposition 2)",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: false,
        params: PLANNER_PARAMS,
        build: |inputs| planner_from_registry("monotone", "monotone", PLANNER_PARAMS, inputs),
    },
    PolicySpec {
        name: "adaptive",
        description: "the same planner with conformal margins at a level learnt online from known arrivals (ACI)",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: false,
        params: PLANNER_PARAMS,
        build: |inputs| planner_from_registry("adaptive", "adaptive", PLANNER_PARAMS, inputs),
    },
    PolicySpec {
        name: "oracle",
        description: "plans on the true arrivals from rollouts of the simulator (privileged)",
        uses_eps: false,
        keeps_margin: false,
        privileged: true,
        agent: false,
        params: &[],
        build: |inputs| Ok(Box::new(OraclePolicy::new(PlannerLimits::from_config(inputs.config)))),
    },
    PolicySpec {
        name: "gap-acceptance",
        description: "constant-velocity predictions; merges where every headway exceeds delta + margin",
        uses_eps: false,
        keeps_margin: false,
        privileged: false,
        agent: false,
        params: &[ParamSpec {
            name: "margin",
            default: 0.5,
            description: "accepted headway above delta, s",
        }],
        build: |inputs| {
            Ok(Box::new(GapAcceptancePolicy::new(
                candidate_positions(inputs.config),
                inputs.config.delta + inputs.params[0],
            )))
        },
    },
    PolicySpec {
        name: "headway",
        description: "no predictions; merges into the gap alongside once both observed time headways reach min_gap / 2",
        uses_eps: false,
        keeps_margin: false,
        privileged: false,
        agent: false,
        params: &[ParamSpec {
            name: "min_gap",
            default: 3.0,
            description: "smallest accepted gap (both time headways together), s",
        }],
        build: |inputs| Ok(Box::new(HeadwayPolicy::new(inputs.params[0]))),
    },
    PolicySpec {
        name: "greedy",
        description: "stand-in agent: full acceleration, merges at the first candidate with any gap",
        uses_eps: false,
        keeps_margin: false,
        privileged: false,
        agent: true,
        params: &[],
        build: |_| Ok(Box::new(GreedyPolicy::default())),
    },
    PolicySpec {
        name: "greedy-shielded",
        description: "the greedy agent behind the conformal safety shield",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: true,
        params: &[],
        build: |inputs| shielded(GreedyPolicy::default(), "greedy-shielded", inputs),
    },
    PolicySpec {
        name: "random",
        description: "stand-in agent: uniform random acceleration, merge requested with probability 1/2",
        uses_eps: false,
        keeps_margin: false,
        privileged: false,
        agent: true,
        params: &[],
        build: |_| Ok(Box::new(RandomPolicy::default())),
    },
    PolicySpec {
        name: "random-shielded",
        description: "the random agent behind the conformal safety shield",
        uses_eps: true,
        keeps_margin: true,
        privileged: false,
        agent: true,
        params: &[],
        build: |inputs| shielded(RandomPolicy::default(), "random-shielded", inputs),
    },
];

/// `agent` behind the conformal safety shield at the inputs' eps.
fn shielded<P: MergePolicy + 'static>(
    agent: P,
    name: &str,
    inputs: &PolicyInputs<'_>,
) -> Result<Box<dyn MergePolicy>, PolicyError> {
    let shield = Shield::new(planner("conformal", name, "conformal", inputs)?);
    Ok(Box::new(Shielded::new(agent, shield, name)))
}

/// The registry entry of policy `name`.
pub fn policy_spec(name: &str) -> Result<&'static PolicySpec, PolicyError> {
    POLICIES
        .iter()
        .find(|p| p.name == name)
        .ok_or_else(|| PolicyError::Unknown {
            name: name.to_string(),
            known: policy_names().join(", "),
        })
}

/// Every policy's name, in registry order.
pub fn policy_names() -> Vec<&'static str> {
    POLICIES.iter().map(|p| p.name).collect()
}

/// The merge policies of the main tables: every policy but the agents of the shield study.
pub fn merge_policy_names() -> Vec<&'static str> {
    POLICIES.iter().filter(|p| !p.agent).map(|p| p.name).collect()
}

/// The shield study's agents, each without and with the shield.
pub fn agent_policy_names() -> Vec<&'static str> {
    POLICIES.iter().filter(|p| p.agent).map(|p| p.name).collect()
}

impl PolicySpec {
    /// The values of this policy's parameters: the defaults, overridden by `given`
    /// (`name = value` pairs); an unknown name or a non-finite value is an error.
    pub fn param_values(&self, given: &[(String, f64)]) -> Result<Vec<f64>, PolicyError> {
        let mut values: Vec<f64> = self.params.iter().map(|p| p.default).collect();
        for (k, (name, value)) in given.iter().enumerate() {
            if given[..k].iter().any(|(earlier, _)| earlier == name) {
                return Err(PolicyError::RepeatedParam {
                    policy: self.name.into(),
                    param: name.clone(),
                });
            }
            let Some(i) = self.params.iter().position(|p| p.name == name) else {
                return Err(PolicyError::UnknownParam {
                    policy: self.name.into(),
                    param: name.clone(),
                    known: self.params.iter().map(|p| p.name).collect::<Vec<_>>().join(", "),
                });
            };
            if !value.is_finite() {
                return Err(PolicyError::BadParam {
                    policy: self.name.into(),
                    param: name.clone(),
                    value: *value,
                });
            }
            values[i] = *value;
        }
        Ok(values)
    }
}
