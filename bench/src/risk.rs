//! Risk calibrated on the decision, not on each prediction: Learn-then-Test.
//!
//! The conformal bound covers each HDV's arrival at each step with probability `1 - eps`; what
//! matters is the *episode*: that it ends without an eq. (5) violation or a collision. The
//! per-prediction guarantee is far stronger than that (the paper's planner at eps 0.1 violates
//! in 0.1% of `paper` episodes) and slow. Learn-then-Test (Angelopoulos, Bates, Candès, Jordan,
//! Lei 2021, "Learn then Test: Calibrating Predictive Algorithms to Achieve Risk Control")
//! chooses the planner's margin scale `lambda` ([`PlannerPolicy::with_margin_scale`]) by
//! hypothesis tests: for each setting `lambda_j`, `H_j: risk(lambda_j) > eps`, with the exact
//! binomial p-value `P(Bin(n, eps) <= k_j)` of the `k_j` lossy episodes out of `n` calibration
//! episodes. Testing in a fixed sequence, from the most conservative setting to the most
//! aggressive, and stopping at the first one not rejected at level `delta` controls the
//! family-wise error at `delta`: with probability at least `1 - delta` over the calibration
//! episodes, every setting declared valid has episode risk `<= eps` on new episodes from the
//! same scenario. Since the guarantee covers every valid setting at once, any of them may be
//! taken: the one with the smallest mean merge time on the calibration episodes (a failed
//! merge counted at the time limit). That is not always the smallest margin: with margins too
//! small the planner chases gaps that close and more of its episodes end without a merge.
//!
//! The calibration episodes are seeds [`RISK_SEED_BASE`]` + i`, disjoint from the sweep's test
//! seeds (`SWEEP_SEED_BASE + i`, `i < MAX_SEEDS`) and from the data-collection seeds (below
//! `SWEEP_SEED_BASE`).
//!
//! [`PlannerPolicy::with_margin_scale`]: confmerge_baselines::PlannerPolicy::with_margin_scale

use serde::Serialize;

use confmerge_baselines::check_eps;

use crate::episode::EpisodeRow;
use crate::error::HarnessError;
use crate::stats::binomial_cdf;
use crate::sweep::run_policy_episodes;
use crate::toolbox::Toolbox;

/// First seed of the risk-calibration episodes (see the module documentation).
pub const RISK_SEED_BASE: u64 = 20_000_000;

/// The margin scales tested, most conservative first: the calibrated bound (1) down to the
/// predictions trusted (0).
pub const DEFAULT_SCALES: &[f64] = &[1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.0];

/// The family-wise error level of the tests: the guarantee holds with probability `1 - delta`.
pub const DEFAULT_RISK_DELTA: f64 = 0.1;

/// Calibration episodes per tested setting.
pub const DEFAULT_RISK_EPISODES: usize = 500;

/// The policy label of the planner the risk calibration chose, in result tables.
pub const LTT_POLICY: &str = "conformal-ltt";

/// One tested setting (a row of `risk.csv`).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct RiskTest {
    /// The episode risk asked for.
    pub eps: f64,
    /// The family-wise error level.
    pub delta: f64,
    /// The margin scale tested.
    pub scale: f64,
    /// Calibration episodes run.
    pub episodes: usize,
    /// Of them, those with an eq. (5) violation or a collision.
    pub losses: usize,
    /// `P(Bin(episodes, eps) <= losses)`: the p-value of `risk > eps`.
    pub p_value: f64,
    /// Rejected at `delta` (and every setting before it was): declared valid.
    pub valid: bool,
    /// Mean merge time over the calibration episodes, a failed merge at the time limit, s:
    /// what the choice among valid settings minimises.
    pub mean_merge_time_all: f64,
    /// Share of the calibration episodes that merged (`NaN` where the count did not say, as
    /// [`fixed_sequence`]'s does not, and in files written before it was recorded): reported,
    /// not part of the choice, whose mean merge time already counts a failure at the limit.
    #[serde(default = "not_recorded")]
    pub success: f64,
    /// The setting the planner [`LTT_POLICY`] runs at this eps: the choice, or the first
    /// setting where none is certified.
    pub chosen: bool,
}

/// What a [`RiskTest`] read from a file without a success column holds there.
fn not_recorded() -> f64 {
    f64::NAN
}

/// What the fixed-sequence test found at one `eps`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RiskChoice {
    /// The episode risk asked for.
    pub eps: f64,
    /// The family-wise error level.
    pub delta: f64,
    /// The settings tested, in order (the sequence stops after the first not rejected).
    pub tests: Vec<RiskTest>,
    /// The valid scale with the smallest mean merge time; `None` when even the first setting was not rejected (no
    /// setting is certified: too few episodes for this `eps`, or a risk above it).
    pub scale: Option<f64>,
}

/// The fixed-sequence Learn-then-Test over `scales` (most conservative first), with `count(scale)`
/// returning the lossy episodes, the episodes run and their mean merge time at that scale.
pub fn fixed_sequence<E>(
    eps: f64,
    delta: f64,
    scales: &[f64],
    mut count: impl FnMut(f64) -> Result<(usize, usize, f64), E>,
) -> Result<RiskChoice, E> {
    let mut tests: Vec<RiskTest> = Vec::new();
    for &s in scales {
        let (losses, episodes, mean_merge_time_all) = count(s)?;
        let p_value = binomial_cdf(losses, episodes, eps);
        let valid = episodes > 0 && p_value <= delta;
        tests.push(RiskTest {
            eps,
            delta,
            scale: s,
            episodes,
            losses,
            p_value,
            valid,
            mean_merge_time_all,
            success: f64::NAN,
            chosen: false,
        });
        if !valid {
            break;
        }
    }
    let scale = tests
        .iter()
        .filter(|t| t.valid)
        .min_by(|a, b| a.mean_merge_time_all.total_cmp(&b.mean_merge_time_all))
        .map(|t| t.scale);
    let run = scale.or(scales.first().copied()).unwrap_or(f64::NAN);
    for t in &mut tests {
        t.chosen = t.scale == run;
    }
    Ok(RiskChoice {
        eps,
        delta,
        tests,
        scale,
    })
}

/// Learn-then-Test for the space-safe planner (`conformal-rss`: clearance in the plan and the gate) in the
/// toolbox's scenario at episode risk `eps`: `episodes` calibration episodes per setting.
pub fn learn_then_test(
    tools: &Toolbox,
    planner: &RiskPlanner,
    eps: f64,
    delta: f64,
    scales: &[f64],
    episodes: usize,
) -> Result<RiskChoice, HarnessError> {
    check_eps(eps)?;
    if !(delta > 0.0 && delta < 1.0) {
        return Err(HarnessError::Study(format!("delta must lie in (0, 1), got {delta}")));
    }
    if scales.is_empty() {
        return Err(HarnessError::Study("no margin scales to test".into()));
    }
    if let Some(&s) = scales.iter().find(|s| !(s.is_finite() && **s >= 0.0)) {
        return Err(HarnessError::Study(format!(
            "margin scales must be finite and >= 0, got {s}"
        )));
    }
    let seeds: Vec<u64> = (0..episodes as u64).map(|i| RISK_SEED_BASE + i).collect();
    let mut success: Vec<f64> = Vec::with_capacity(scales.len());
    let mut choice = fixed_sequence(eps, delta, scales, |scale| {
        let rows = run_policy_episodes(&tools.config, eps, &seeds, &|| ltt_policy(tools, planner, eps, scale))?;
        let ctx = crate::summary::SummaryContext::from_config(&tools.config);
        let time: f64 = rows
            .iter()
            .map(|(r, _)| crate::summary::merge_time_or_limit(r, &ctx))
            .sum();
        let n = rows.len().max(1) as f64;
        success.push(rows.iter().filter(|(r, _)| r.merged).count() as f64 / n);
        Ok::<_, HarnessError>((
            rows.iter().filter(|(r, _)| crate::summary::violated(r)).count(),
            rows.len(),
            time / n,
        ))
    })?;
    for (test, success) in choice.tests.iter_mut().zip(success) {
        test.success = success;
    }
    Ok(choice)
}

/// The planner a risk calibration tunes: `conformal-rss`, with `params` over its defaults
/// (`confmerge risk --param`; say, `merge_speed_margin=0` to calibrate the planner without
/// it). Every parameter but `margin_scale`, which is what the calibration sets.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RiskPlanner {
    params: Vec<(String, f64)>,
}

/// The policy a [`RiskPlanner`] is made from.
const RISK_PLANNER_POLICY: &str = "conformal-rss";

impl RiskPlanner {
    /// `conformal-rss` with `params` over its defaults: each a parameter of it, finite, in
    /// its range, given once, and not `margin_scale` (checked by building it from `tools`
    /// once, before any episode runs).
    pub fn with_params(tools: &Toolbox, params: Vec<(String, f64)>) -> Result<Self, HarnessError> {
        if params.iter().any(|(name, _)| name == "margin_scale") {
            return Err(HarnessError::Study(
                "`margin_scale` is what the risk calibration chooses; leave it out of the planner's parameters".into(),
            ));
        }
        let planner = Self { params };
        planner.policy(tools, LTT_POLICY, 0.1, DEFAULT_SCALES[0])?;
        Ok(planner)
    }

    /// The parameters over `conformal-rss`'s defaults.
    pub fn params(&self) -> &[(String, f64)] {
        &self.params
    }

    /// The planner at `eps` with margin scale `scale`, labelled `label`.
    fn policy(
        &self,
        tools: &Toolbox,
        label: &str,
        eps: f64,
        scale: f64,
    ) -> Result<Box<dyn confmerge_baselines::MergePolicy>, HarnessError> {
        let mut params = self.params.clone();
        params.push(("margin_scale".to_string(), scale));
        tools.policy_labelled(RISK_PLANNER_POLICY, label, Some(eps), &params)
    }
}

/// The planner a risk calibration chose, labelled [`LTT_POLICY`]: `planner` at `eps` with
/// margin scale `scale`.
pub fn ltt_policy(
    tools: &Toolbox,
    planner: &RiskPlanner,
    eps: f64,
    scale: f64,
) -> Result<Box<dyn confmerge_baselines::MergePolicy>, HarnessError> {
    planner.policy(tools, LTT_POLICY, eps, scale)
}

/// One episode's rows, as the sweeps return them.
pub type EpisodeRun = (EpisodeRow, crate::episode::TimingRow);

/// The online variant, for shift: conformal decision theory (Lekeufack, Angelopoulos, Bajcsy,
/// Jordan, Malik 2023, "Conformal Decision Theory: Safe Autonomous Decisions from Imperfect
/// Predictions"). Their parameter is an aggressiveness `lambda`, updated after each decision by
/// `lambda <- lambda + eta (eps - loss)`; ours is the margin scale `theta` (a conservativeness,
/// `theta = -lambda`), updated after each episode by `theta <- max(0, theta + eta (loss - eps))`
/// with `loss` 1 for an episode with an eq. (5) violation or a collision, else 0.
///
/// **The long-run bound.** Summing the updates gives the identity
/// `mean loss = eps + (theta_T - theta_0 - R) / (eta T)` after `T` episodes, where `R >= 0` is
/// what the floor at 0 added back ([`OnlineRisk::floor_credit`]). So
/// `mean loss <= eps + (theta_max - theta_0) / (eta T)` with `theta_max` the largest scale
/// reached, and if every scale at or above some `theta_safe` ends its episodes without loss,
/// `theta` never exceeds `max(theta_0, theta_safe + eta (1 - eps))`: the mean loss exceeds
/// `eps` by at most `O(1 / (eta T))` on any sequence of episodes, shifted or not. No
/// exchangeability is assumed, which is what the offline test needs; in exchange the
/// guarantee is on the long-run average, not on each episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct OnlineRisk {
    /// The episode risk asked for.
    pub eps: f64,
    /// The step size `eta`.
    pub eta: f64,
    /// The scale the rule started from, `theta_0`.
    pub start: f64,
    /// The scale now (the one the next episode runs at).
    pub scale: f64,
    /// The largest scale reached so far, `theta_max`.
    pub highest: f64,
    /// Episodes observed, `T`.
    pub episodes: usize,
    /// Of them, those with a loss.
    pub losses: usize,
    /// Sum of the scales the episodes ran at (for their mean).
    pub scale_sum: f64,
    /// `R`: what the floor at 0 has added back to the scale, summed.
    pub floor_credit: f64,
}

/// The step size of the online rule: a lossy episode raises the scale by `eta (1 - eps)`, a
/// clean one lowers it by `eta eps` (at eps 0.1, 0.045 and 0.005: nine clean episodes undo a
/// lossy one, as the rule's fixed point `mean loss = eps` asks).
pub const DEFAULT_CDT_STEP: f64 = 0.05;

/// The policy label of the planner whose scale the online rule sets, in result tables.
pub const CDT_POLICY: &str = "conformal-cdt";

impl OnlineRisk {
    /// The rule at risk `eps` with step `eta`, starting from scale `start`.
    pub fn new(eps: f64, eta: f64, start: f64) -> Result<Self, HarnessError> {
        check_eps(eps)?;
        if !(eta.is_finite() && eta > 0.0) {
            return Err(HarnessError::Study(format!(
                "the step eta must be finite and > 0, got {eta}"
            )));
        }
        if !(start.is_finite() && start >= 0.0) {
            return Err(HarnessError::Study(format!(
                "the starting margin scale must be finite and >= 0, got {start}"
            )));
        }
        Ok(Self {
            eps,
            eta,
            start,
            scale: start,
            highest: start,
            episodes: 0,
            losses: 0,
            scale_sum: 0.0,
            floor_credit: 0.0,
        })
    }

    /// Records one episode run at [`OnlineRisk::scale`] and moves the scale.
    pub fn observe(&mut self, lossy: bool) {
        let loss = if lossy { 1.0 } else { 0.0 };
        self.episodes += 1;
        self.losses += lossy as usize;
        self.scale_sum += self.scale;
        let next = self.scale + self.eta * (loss - self.eps);
        if next < 0.0 {
            self.floor_credit -= next;
        }
        self.scale = next.max(0.0);
        self.highest = self.highest.max(self.scale);
    }

    /// The share of lossy episodes so far.
    pub fn mean_loss(&self) -> f64 {
        self.losses as f64 / self.episodes.max(1) as f64
    }

    /// The bound on [`OnlineRisk::mean_loss`] the identity gives:
    /// `eps + (theta_max - theta_0) / (eta T)`.
    pub fn bound(&self) -> f64 {
        self.eps + (self.highest - self.start) / (self.eta * self.episodes.max(1) as f64)
    }
}

/// Runs [`CDT_POLICY`] on `seeds` in order at risk `eps`, the online rule starting from scale
/// `start`: each episode at the rule's scale, the rule told its outcome before the next. Returns
/// the rule after the last episode and the episodes.
pub fn online_risk(
    tools: &Toolbox,
    planner: &RiskPlanner,
    eps: f64,
    eta: f64,
    start: f64,
    seeds: &[u64],
) -> Result<(OnlineRisk, Vec<EpisodeRun>), HarnessError> {
    let mut rule = OnlineRisk::new(eps, eta, start)?;
    let mut episodes = Vec::with_capacity(seeds.len());
    for &seed in seeds {
        let mut policy = planner.policy(tools, CDT_POLICY, eps, rule.scale)?;
        let run = crate::episode::run_episode(&tools.config, policy.as_mut(), eps, seed, &mut [])?;
        rule.observe(crate::summary::violated(&run.0));
        episodes.push(run);
    }
    Ok((rule, episodes))
}

/// Refuses test `seeds` among the calibration seeds of a study with `episodes` episodes per
/// setting ([`RISK_SEED_BASE`] onwards): the guarantee is for episodes the calibration has not
/// seen.
pub fn check_test_seeds(seeds: &[u64], episodes: usize) -> Result<(), HarnessError> {
    let calibration = RISK_SEED_BASE..RISK_SEED_BASE.saturating_add(episodes as u64);
    match seeds.iter().find(|s| calibration.contains(s)) {
        Some(seed) => Err(HarnessError::Study(format!(
            "test seed {seed} is a calibration seed ({} to {}): the test episodes must be new to the calibration",
            calibration.start,
            calibration.end - 1
        ))),
        None => Ok(()),
    }
}

/// What [`risk_study`] returns.
#[derive(Clone, Debug)]
pub struct RiskStudy {
    /// The tests, as rows of `risk.csv`.
    pub rows: Vec<RiskTest>,
    /// The online rule after the test seeds, one per eps (rows of `risk_online.csv`).
    pub online: Vec<OnlineRisk>,
    /// The chosen planner's episodes on the test seeds ([`LTT_POLICY`]), then the online
    /// rule's ([`CDT_POLICY`]).
    pub episodes: Vec<EpisodeRun>,
}

/// The risk calibration of a reproduction: [`learn_then_test`] at every eps of `eps_list`
/// (`episodes` calibration episodes per setting), then [`LTT_POLICY`] at the chosen scale
/// (scale 1, `conformal-rss` itself, where none is certified) and [`CDT_POLICY`] starting
/// from it on the test `seeds` ([`deploy_risk_choices`]).
pub fn risk_study(
    tools: &Toolbox,
    planner: &RiskPlanner,
    eps_list: &[f64],
    episodes: usize,
    seeds: &[u64],
) -> Result<RiskStudy, HarnessError> {
    check_test_seeds(seeds, episodes)?;
    let mut rows = Vec::new();
    let mut starts = Vec::new();
    for &eps in eps_list {
        let choice = learn_then_test(tools, planner, eps, DEFAULT_RISK_DELTA, DEFAULT_SCALES, episodes)?;
        starts.push((eps, choice.scale.unwrap_or(DEFAULT_SCALES[0])));
        rows.extend(choice.tests);
    }
    let (online, episodes) = deploy_risk_choices(tools, planner, &starts, seeds)?;
    Ok(RiskStudy { rows, online, episodes })
}

/// The scales chosen in `tests` (the rows of one or more [`learn_then_test`] runs): `(eps,
/// scale)` per eps, in order.
pub fn chosen_scales(tests: &[RiskTest]) -> Vec<(f64, f64)> {
    tests.iter().filter(|t| t.chosen).map(|t| (t.eps, t.scale)).collect()
}

/// Runs, for each `(eps, scale)` of `choices`, [`LTT_POLICY`] at that scale on `seeds`, then
/// [`CDT_POLICY`] on the same seeds in order, its online rule starting from that scale
/// ([`online_risk`]): in the scenario the scales were chosen for, or under shift, in another
/// (the toolbox's). The eps run in parallel, and beside the fixed scales' episodes (each
/// online sequence is one thread's, and there are fewer of them than seeds); each online
/// sequence is sequential, so the rows do not depend on the number of threads. Returns the
/// online rules and the episodes (the fixed scales' first).
pub fn deploy_risk_choices(
    tools: &Toolbox,
    planner: &RiskPlanner,
    choices: &[(f64, f64)],
    seeds: &[u64],
) -> Result<(Vec<OnlineRisk>, Vec<EpisodeRun>), HarnessError> {
    use rayon::prelude::*;
    let (fixed, online) = rayon::join(
        || -> Result<Vec<EpisodeRun>, HarnessError> {
            let mut runs = Vec::new();
            for &(eps, scale) in choices {
                runs.extend(run_policy_episodes(&tools.config, eps, seeds, &|| {
                    ltt_policy(tools, planner, eps, scale)
                })?);
            }
            Ok(runs)
        },
        || -> Result<Vec<(OnlineRisk, Vec<EpisodeRun>)>, HarnessError> {
            choices
                .par_iter()
                .map(|&(eps, start)| online_risk(tools, planner, eps, DEFAULT_CDT_STEP, start, seeds))
                .collect()
        },
    );
    let mut runs = fixed?;
    let online = online?;
    let mut rules = Vec::new();
    for (rule, episodes) in online {
        rules.push(rule);
        runs.extend(episodes);
    }
    Ok((rules, runs))
}

/// [`risk_study`] on the test `seeds` beside a sweep's `episodes` and `timings` (its rows are
/// added to them), then every table of the run into `out`: the sweep's
/// ([`crate::tables::write_sweep_tables`]) and the risk files ([`write_risk`]). Returns the
/// summary rows, the sweep's Markdown and the risk tables' rows (without headers) for a
/// suite's tables. What `confmerge risk` and the reproduction share.
pub fn write_risk_run(
    tools: &Toolbox,
    planner: &RiskPlanner,
    eps_list: &[f64],
    risk_episodes: usize,
    seeds: &[u64],
    out: &std::path::Path,
    episodes: &mut Vec<EpisodeRow>,
    timings: &mut Vec<crate::episode::TimingRow>,
) -> Result<RiskRun, HarnessError> {
    let study = risk_study(tools, planner, eps_list, risk_episodes, seeds)?;
    for (episode, timing) in study.episodes {
        episodes.push(episode);
        timings.push(timing);
    }
    let ctx = crate::summary::SummaryContext::from_config(&tools.config);
    let (summary, markdown) = crate::tables::write_sweep_tables(out, episodes, timings, &ctx, tools.shift.as_deref())?;
    let name = confmerge_env::ScenarioStamp::of(&tools.config).name;
    let risk_markdown = write_risk(out, &name, planner, &study.rows, &study.online, &summary)?;
    Ok(RiskRun {
        risk_markdown,
        risk: risk_table_rows(&name, &study.rows, &summary),
        online: online_table_rows(&name, &study.online, &summary),
        summary,
        markdown,
        tests: study.rows,
    })
}

/// What [`write_risk_run`] returns.
#[derive(Clone, Debug)]
pub struct RiskRun {
    /// The run's summary rows (the sweep's and the risk study's policies).
    pub summary: Vec<crate::summary::SummaryRow>,
    /// The sweep's Markdown table.
    pub markdown: String,
    /// `risk.md`'s text.
    pub risk_markdown: String,
    /// The Learn-then-Test rows of `risk.md`, without the header.
    pub risk: String,
    /// The online rule's rows of `risk.md`, without the header.
    pub online: String,
    /// The settings tested (rows of `risk.csv`).
    pub tests: Vec<RiskTest>,
}

/// The header of the risk tables (`risk.md`, and the suite's `risk_scenarios.md`).
pub const RISK_TABLE_HEADER: &str = "| scenario | eps | delta | tested: scale (losses / episodes, p, mean merge time s, success) | chosen scale | test: violation or collision (95% CI) | collision | merge time s, all | x oracle | success |\n|---|---|---|---|---|---|---|---|---|---|\n";

/// The rows of the risk table for one scenario: per eps, the settings tested (`x` marks the
/// one not rejected) and the one chosen, then what the chosen planner gave on the test seeds
/// beside the oracle (from the run's summary rows).
pub fn risk_table_rows(scenario: &str, rows: &[RiskTest], summary: &[crate::summary::SummaryRow]) -> String {
    let mut out = String::new();
    let oracle = summary.iter().find(|r| r.policy == "oracle");
    let mut eps_seen: Vec<f64> = Vec::new();
    for r in rows {
        if eps_seen.contains(&r.eps) {
            continue;
        }
        eps_seen.push(r.eps);
        let tests: Vec<String> = rows
            .iter()
            .filter(|t| t.eps == r.eps)
            .map(|t| {
                let mark = if t.valid { "" } else { " x" };
                format!(
                    "{} ({}/{}, {:.3}, {:.1}, {:.3}){mark}",
                    t.scale, t.losses, t.episodes, t.p_value, t.mean_merge_time_all, t.success
                )
            })
            .collect();
        let chosen = rows.iter().find(|t| t.eps == r.eps && t.chosen);
        let scale = chosen.map_or("-".to_string(), |t| {
            format!("{}{}", t.scale, if t.valid { "" } else { " (none certified)" })
        });
        let cells = summary_cells(
            summary.iter().find(|s| s.policy == LTT_POLICY && s.eps == Some(r.eps)),
            oracle,
        );
        out.push_str(&format!(
            "| {scenario} | {} | {} | {} | {scale} | {cells} |\n",
            r.eps,
            r.delta,
            tests.join("; ")
        ));
    }
    out
}

/// The header of the online rule's tables (in `risk.md` and the suite's `risk_scenarios.md`).
pub const ONLINE_RISK_TABLE_HEADER: &str = "| scenario | eps | eta | start scale | episodes | realised loss | bound eps + (highest - start) / (eta T) | final scale | highest scale | mean scale | test: violation or collision (95% CI) | collision | merge time s, all | x oracle | success |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";

/// The rows of the online rule's table for one scenario: per eps, the rule after the test
/// seeds, then what [`CDT_POLICY`] gave beside the oracle (from the run's summary rows).
pub fn online_table_rows(scenario: &str, rules: &[OnlineRisk], summary: &[crate::summary::SummaryRow]) -> String {
    let oracle = summary.iter().find(|r| r.policy == "oracle");
    rules
        .iter()
        .map(|r| {
            let cells = summary_cells(
                summary.iter().find(|s| s.policy == CDT_POLICY && s.eps == Some(r.eps)),
                oracle,
            );
            format!(
                "| {scenario} | {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {cells} |\n",
                r.eps,
                r.eta,
                r.start,
                r.episodes,
                r.mean_loss(),
                r.bound(),
                r.scale,
                r.highest,
                r.scale_sum / r.episodes.max(1) as f64
            )
        })
        .collect()
}

/// The test columns of a risk table: violation or collision with its interval, collision,
/// merge time over all episodes, its ratio to the oracle's, success.
fn summary_cells(row: Option<&crate::summary::SummaryRow>, oracle: Option<&crate::summary::SummaryRow>) -> String {
    match row {
        Some(s) => format!(
            "{:.3} [{:.3}, {:.3}] | {:.3} | {:.2} | {} | {:.3}",
            s.violation_rate,
            s.violation_lo,
            s.violation_hi,
            s.collision_rate,
            s.mean_merge_time_all,
            oracle.map_or("-".to_string(), |o| format!(
                "{:.2}",
                s.mean_merge_time_all / o.mean_merge_time_all
            )),
            s.success_rate
        ),
        None => "- | - | - | - | -".to_string(),
    }
}

/// Writes a run's `risk.csv`, `risk_online.csv` and `risk.md` (both tables) into `out`;
/// returns the Markdown.
pub fn write_risk(
    out: &std::path::Path,
    scenario: &str,
    planner: &RiskPlanner,
    rows: &[RiskTest],
    online: &[OnlineRisk],
    summary: &[crate::summary::SummaryRow],
) -> Result<String, HarnessError> {
    // The planner's parameters where they are not conformal-rss's defaults (a reproduction's
    // files are the same as before there was a choice).
    let params = if planner.params().is_empty() {
        String::new()
    } else {
        let list: Vec<String> = planner.params().iter().map(|(k, v)| format!("`{k}={v}`")).collect();
        format!(
            "The calibrated planner: `conformal-rss` with {} (the reference rows keep their defaults).\n\n",
            list.join(", ")
        )
    };
    let markdown = format!(
        "{params}{RISK_TABLE_HEADER}{}\nThe online rule (conformal decision theory), on the test seeds in order:\n\n{ONLINE_RISK_TABLE_HEADER}{}",
        risk_table_rows(scenario, rows, summary),
        online_table_rows(scenario, online, summary)
    );
    crate::output::write_csv(&out.join("risk.csv"), rows)?;
    crate::output::write_csv(&out.join("risk_online.csv"), online)?;
    crate::output::write_file(&out.join("risk.md"), markdown.as_bytes())?;
    Ok(markdown)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Losses of `n` Bernoulli(`risk`) episodes from a seeded stream.
    fn losses(rng: &mut confmerge_env::EpisodeRng, risk: f64, n: usize) -> usize {
        (0..n).filter(|_| rng.bernoulli(risk)).count()
    }

    #[test]
    fn the_sequence_stops_at_the_first_setting_not_rejected() {
        // Risks 0, 0.02, 0.2, 0.0 (a later safe setting is never reached).
        let risks = [(1.0, 0), (0.5, 4), (0.2, 100), (0.0, 0)];
        let choice = fixed_sequence(0.1, 0.1, &[1.0, 0.5, 0.2, 0.0], |s| {
            Ok::<_, ()>((risks.iter().find(|r| r.0 == s).unwrap().1, 500, s))
        })
        .unwrap();
        assert_eq!(choice.tests.len(), 3);
        assert_eq!(choice.scale, Some(0.5));
        assert!(choice.tests[2].p_value > 0.1 && !choice.tests[2].valid);
    }

    #[test]
    fn no_setting_is_certified_when_the_first_fails() {
        let choice = fixed_sequence(0.01, 0.1, &[1.0, 0.0], |_| Ok::<_, ()>((3, 100, 0.0))).unwrap();
        assert_eq!((choice.scale, choice.tests.len()), (None, 1));
    }

    /// The guarantee, checked statistically: scales whose true risk rises past eps; over many
    /// calibration draws, the share whose chosen scale has true risk above eps stays at most
    /// delta (plus three standard errors of the share).
    #[test]
    fn the_chosen_setting_has_risk_at_most_eps_with_probability_one_minus_delta() {
        let (eps, delta, n, trials) = (0.1, 0.1, 200, 2000);
        let scales = [1.0, 0.8, 0.6, 0.4, 0.2, 0.0];
        // Risk at each scale: safe, safe, exactly eps, just above, far above (the hardest case
        // for the test is a setting at or just above eps).
        let risk = |s: f64| [0.01, 0.05, 0.1, 0.11, 0.2, 0.4][scales.iter().position(|&x| x == s).unwrap()];
        let mut rng = confmerge_env::EpisodeRng::new(7, 0);
        let mut bad = 0;
        for _ in 0..trials {
            let choice = fixed_sequence(eps, delta, &scales, |s| {
                Ok::<_, ()>((losses(&mut rng, risk(s), n), n, s))
            })
            .unwrap();
            bad += choice.scale.is_some_and(|s| risk(s) > eps) as usize;
        }
        let share = bad as f64 / trials as f64;
        let tolerance = 3.0 * (delta * (1.0 - delta) / trials as f64).sqrt();
        assert!(
            share <= delta + tolerance,
            "share {share} of draws chose a setting with risk above eps"
        );
        // And the test has power: a setting of risk 0.05 is certified in most draws.
        let mut certified = 0;
        for _ in 0..200 {
            let c = fixed_sequence(eps, delta, &scales, |s| {
                Ok::<_, ()>((losses(&mut rng, risk(s), n), n, s))
            })
            .unwrap();
            certified += c.scale.is_some_and(|s| s <= 0.8) as usize;
        }
        assert!(
            certified > 100,
            "only {certified} of 200 draws certified scale 0.8 (risk 0.05)"
        );
    }

    /// The online rule's identity, exact on constructed loss streams:
    /// `eta * (losses - eps T) = theta_T - theta_0 - R` (dyadic eps and eta, so every sum is
    /// exact in floating point), and the bound it gives holds.
    #[test]
    fn the_online_rule_keeps_its_average_loss_identity() {
        let (eps, eta) = (0.125, 0.0625);
        let streams: [Vec<bool>; 4] = [
            vec![false; 400],                                  // clean: the scale hits the floor
            vec![true; 50],                                    // every episode lossy
            (0..800).map(|i| i % 8 == 0).collect(),            // exactly eps
            (0..640).map(|i| i % 3 == 0 || i > 600).collect(), // above eps, then a burst
        ];
        for stream in &streams {
            for start in [0.0, 0.5, 2.0] {
                let mut rule = OnlineRisk::new(eps, eta, start).unwrap();
                for &lossy in stream {
                    rule.observe(lossy);
                    assert!(rule.scale >= 0.0 && rule.highest >= rule.scale);
                }
                let t = stream.len() as f64;
                let losses = stream.iter().filter(|&&l| l).count() as f64;
                assert_eq!(rule.losses as f64, losses);
                assert_eq!(
                    eta * (losses - eps * t),
                    rule.scale - start - rule.floor_credit,
                    "identity broken for start {start}"
                );
                assert!(rule.mean_loss() <= rule.bound() + 1e-15);
            }
        }
        // A stream exactly at eps from scale 0 never leaves [0, eta]: the bound is eps + 1/T.
        let mut rule = OnlineRisk::new(eps, eta, 0.0).unwrap();
        for i in 0..800 {
            rule.observe(i % 8 == 7);
        }
        assert!(rule.highest <= eta * (1.0 - eps) + 1e-15);
        assert_eq!(rule.mean_loss(), eps);
    }

    /// The long-run guarantee on a closed loop of its own: a loss whose probability falls with
    /// the scale (0.5 at scale 0, 0 from scale 1 on, as a planner whose margins grow safer).
    /// Whatever the start, the average loss after T episodes is at most
    /// `eps + (max(start, 1 + eta) - start) / (eta T)`, and near eps.
    #[test]
    fn the_online_rule_brings_the_average_loss_to_eps() {
        let (eps, eta, t) = (0.1, DEFAULT_CDT_STEP, 20_000);
        let mut rng = confmerge_env::EpisodeRng::new(11, 0);
        for start in [0.0, 1.0, 3.0] {
            let mut rule = OnlineRisk::new(eps, eta, start).unwrap();
            for _ in 0..t {
                let risk = (0.5 * (1.0 - rule.scale)).max(0.0);
                rule.observe(rng.bernoulli(risk));
            }
            let bound = eps + ((1.0 + eta).max(start) - start) / (eta * t as f64);
            assert!(rule.highest <= (1.0 + eta).max(start));
            assert!(rule.mean_loss() <= bound, "{} > {bound}", rule.mean_loss());
            assert!((rule.mean_loss() - eps).abs() < 0.01, "mean loss {}", rule.mean_loss());
        }
        assert!(OnlineRisk::new(eps, 0.0, 1.0).is_err());
        assert!(OnlineRisk::new(eps, eta, -1.0).is_err());
        assert!(OnlineRisk::new(1.5, eta, 1.0).is_err());
    }
}
