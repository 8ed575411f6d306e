//! Uncertainty bounds `C^l(t)` per time index and candidate (paper §IV): split conformal,
//! Gaussian and none, and beyond the paper one-sided, joint over drivers and monotone, all from
//! the same calibration set; the [`UncertaintyBound`] interface the planner takes them through;
//! and the registry of bound kinds ([`BOUNDS`]).

use serde::Serialize;
use thiserror::Error;

pub mod adaptive;
pub mod conformal;
pub mod gaussian;
pub mod table;

pub use adaptive::{score_at_level, AdaptiveConformal, ADAPTIVE_GAMMA};
pub use conformal::{conformal_bound, conformal_rank, ConformalRank};
pub use gaussian::{normal_quantile, normal_upper_quantile};
pub use table::{cell_scores, BoundTable, CalibrationTable, Cells, Score, MONOTONE_POOL_MIN};

/// Why a bound cannot be built.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum BoundError {
    /// `eps` is not a finite number strictly between 0 and 1; holds the value given.
    #[error("eps must lie in (0, 1), got {0}")]
    InvalidEps(f64),
    /// Calibration predictions do not match the data set (trajectory count or values per
    /// trajectory), or a split study asks for more trajectories than the pool holds; holds which.
    #[error("calibration predictions do not match the data set: {0}")]
    Shape(String),
    /// An online bound's step size is not a finite number above 0; holds the value given.
    #[error("the step size gamma must be a finite number above 0, got {0}")]
    InvalidStep(f64),
    /// No bound of this name is in [`BOUNDS`]; holds the name asked for.
    #[error("unknown bound `{0}` (known: {known})", known = bound_names())]
    UnknownBound(String),
    /// A bound kind that takes `eps` was built without one; holds its name.
    #[error("bound `{0}` needs eps")]
    MissingEps(String),
    /// The joint bound was asked of a calibration set without platoon maxima (made from one
    /// HDV per episode only).
    #[error(
        "the joint bound needs every HDV of the calibration episodes; this calibration has one per episode (`confmerge reproduce --out DIR` makes one with them)"
    )]
    NoPlatoons,
    /// Pooling asks for more scores per cell than there are calibration trajectories, so no
    /// cell could ever hold them (pooling would silently be off); holds both.
    #[error(
        "pool_min {pool_min} exceeds the {trajectories} calibration trajectories (no cell can hold that many scores)"
    )]
    PoolTooLarge {
        /// The `pool_min` asked for.
        pool_min: usize,
        /// Calibration trajectories available.
        trajectories: usize,
    },
}

/// Checks `eps` and returns it.
pub fn check_eps(eps: f64) -> Result<f64, BoundError> {
    if eps.is_finite() && eps > 0.0 && eps < 1.0 {
        Ok(eps)
    } else {
        Err(BoundError::InvalidEps(eps))
    }
}

/// Which bound.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum BoundKind {
    /// Split conformal at miscoverage `eps`.
    Conformal {
        /// Miscoverage in (0, 1): each cell's margin covers with probability at least `1 - eps`.
        eps: f64,
    },
    /// `z_{1-eps/2}` times the root-mean-square residual of the cell.
    Gaussian {
        /// Miscoverage in (0, 1): the margin uses the normal quantile `z_{1-eps/2}`.
        eps: f64,
    },
    /// `C = 0`.
    None,
    /// Lower and upper margins calibrated separately on the signed residuals, each at `eps / 2`:
    /// an HDV arrives no earlier than `mu - C-` with probability `>= 1 - eps / 2` and no later
    /// than `mu + C+` likewise, so a slot between two HDVs (which needs only the leader's upper
    /// and the follower's lower side) holds with probability `>= 1 - eps`, and so does each
    /// HDV's window `[mu - C-, mu + C+]`.
    OneSided {
        /// Miscoverage in (0, 1) of a slot (split evenly over its two sides).
        eps: f64,
    },
    /// Split conformal on the largest score over the HDVs of a calibration episode in the cell,
    /// one score per episode: every HDV of a new episode in cell `(t, l)` is covered at once
    /// with probability `>= 1 - eps` (episodes, not HDVs, are the exchangeable units).
    Joint {
        /// Miscoverage in (0, 1) of an episode's cell.
        eps: f64,
    },
    /// `max_{t <= s < steps} C(s)` of the conformal bound, calibrated with late cells pooled (at
    /// least [`MONOTONE_POOL_MIN`] scores) so that it is finite: never below the conformal bound
    /// at the same pooling, non-increasing in `t` (Proposition 2's condition), `+inf` beyond the
    /// longest calibration trajectory.
    Monotone {
        /// Miscoverage in (0, 1), as for the conformal bound it dominates.
        eps: f64,
    },
}

impl BoundKind {
    /// The kind's name, as the bound registry ([`BOUNDS`]) and result tables spell it.
    pub fn label(&self) -> String {
        match self {
            BoundKind::Conformal { .. } => "conformal".into(),
            BoundKind::Gaussian { .. } => "gaussian".into(),
            BoundKind::None => "none".into(),
            BoundKind::OneSided { .. } => "one-sided".into(),
            BoundKind::Joint { .. } => "joint".into(),
            BoundKind::Monotone { .. } => "monotone".into(),
        }
    }

    /// The kind named `label` (as [`BoundKind::label`] spells it) at miscoverage `eps` (checked;
    /// ignored by `none`).
    pub fn from_label(label: &str, eps: f64) -> Result<Self, BoundError> {
        let kind = match label {
            "none" => return Ok(BoundKind::None),
            "conformal" => BoundKind::Conformal { eps },
            "gaussian" => BoundKind::Gaussian { eps },
            "one-sided" => BoundKind::OneSided { eps },
            "joint" => BoundKind::Joint { eps },
            "monotone" => BoundKind::Monotone { eps },
            other => return Err(BoundError::UnknownBound(other.to_string())),
        };
        check_eps(eps)?;
        Ok(kind)
    }

    /// The miscoverage `eps`; `None` for [`BoundKind::None`].
    pub fn eps(&self) -> Option<f64> {
        match self {
            BoundKind::Conformal { eps }
            | BoundKind::Gaussian { eps }
            | BoundKind::OneSided { eps }
            | BoundKind::Joint { eps }
            | BoundKind::Monotone { eps } => Some(*eps),
            BoundKind::None => None,
        }
    }
}

/// The margins kept on either side of a predicted arrival `mu`: the HDV is taken to arrive in
/// `[mu - early, mu + late]` (`+inf` on a side: unbounded).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Margin {
    /// How much earlier than predicted the HDV may arrive, s (`>= 0`).
    pub early: f64,
    /// How much later than predicted it may arrive, s (`>= 0`).
    pub late: f64,
}

impl Margin {
    /// The same margin `c` on both sides (the paper's `C`).
    pub const fn symmetric(c: f64) -> Self {
        Self { early: c, late: c }
    }

    /// Whether a true arrival `truth` lies in the window around prediction `predicted`.
    pub fn covers(&self, predicted: f64, truth: f64) -> bool {
        truth >= predicted - self.early && truth <= predicted + self.late
    }

    /// Both sides times `scale` (`>= 0`): a planner's margin scaled as a risk calibration
    /// chooses it. Scale 0 trusts the prediction (`C = 0`, also where the margin is
    /// infinite); an infinite margin stays infinite at any positive scale.
    pub fn scaled(&self, scale: f64) -> Self {
        if scale == 0.0 {
            return Self::symmetric(0.0);
        }
        Self {
            early: self.early * scale,
            late: self.late * scale,
        }
    }

    /// The margin of a prediction `ahead` seconds before its arrival, tapered over `taper`
    /// seconds: each finite side times `min(1, ahead / taper)`, an infinite side left infinite (no
    /// calibration score says how wide it is, however near the arrival). `ahead` below 0, an
    /// arrival predicted overdue, counts as 0: no margin (where the planner has its arrival floor,
    /// the floor then puts the window where the HDV can still arrive; without it, the window is
    /// `delta` either side of the prediction). `taper` 0 (or less) leaves the margin as it is.
    /// `ahead` is the predictor's own time to arrival, so an arrival predicted earlier than
    /// physics allows is tapered on that prediction; tapering on the physically earliest time
    /// instead (`time_at_full_accel`) was tried on the tuning seeds and moved no
    /// `conformal-ltt` cell's success by more than 0.002. The calibration cell (step in
    /// view, candidate) pools predictions at every distance from the candidate, so its quantile is
    /// that of the far ones; an HDV about to arrive errs far less (the planner's margin family;
    /// its risk is calibrated on whole episodes, `PlannerPolicy::with_margin_taper`).
    pub fn tapered(&self, ahead: f64, taper: f64) -> Self {
        if taper <= 0.0 || ahead >= taper {
            return *self;
        }
        let factor = ahead.max(0.0) / taper;
        let side = |c: f64| if c.is_finite() { c * factor } else { c };
        Self {
            early: side(self.early),
            late: side(self.late),
        }
    }

    /// The smallest margin around prediction `predicted` whose window holds both this one and
    /// time `t`: a side grows only as far as `t` lies beyond it; an infinite side stays infinite,
    /// and a NaN `t` or `predicted` leaves the margin as it is. A NaN side stays NaN, so that the
    /// planner still refuses it. The planner's kinematic hull
    /// (`PlannerPolicy::with_kinematic_horizon`) stretches a window this way to hold an HDV's
    /// constant-speed arrival.
    pub fn stretched_to(&self, predicted: f64, t: f64) -> Self {
        // `f64::max` ignores a NaN operand: a NaN `t` or `predicted` changes no side, and a NaN
        // side is kept as it is, not replaced by the stretch.
        let side = |c: f64, reach: f64| if c.is_nan() { c } else { c.max(reach) };
        Self {
            early: side(self.early, predicted - t),
            late: side(self.late, t - predicted),
        }
    }

    /// The larger side: the symmetric margin that contains this window.
    pub fn envelope(&self) -> f64 {
        self.early.max(self.late)
    }
}

/// A prediction whose truth became known: HDV `hdv`'s arrival at candidate `candidate`,
/// predicted at time index `t` (steps since the HDV was first observed) as `predicted`
/// (absolute time, s) with the bound's window `margin` of that moment, happened at `truth`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Label {
    /// Time index `t` the prediction was made at (the row of `C^l(t)` it was planned with).
    pub t: usize,
    /// Candidate `l` whose arrival was predicted.
    pub candidate: usize,
    /// Index `n` of the HDV in the platoon, front first.
    pub hdv: usize,
    /// Predicted absolute arrival time `mu_n^l`, s.
    pub predicted: f64,
    /// Observed absolute arrival time `tau_n^l`, s.
    pub truth: f64,
    /// The window the bound gave this prediction when it was made (an online bound's level
    /// moves, so whether the prediction was covered is decided by this, not by today's level).
    pub margin: Margin,
}

impl Label {
    /// Whether the window the prediction was made with held the truth.
    pub fn covered(&self) -> bool {
        self.margin.covers(self.predicted, self.truth)
    }
}

/// The margins `C^l(t)` a planner keeps around a predicted arrival, and what a bound may learn.
///
/// A bound calibrated once implements [`UncertaintyBound::window`] only. An online bound
/// ([`AdaptiveConformal`]) also answers [`UncertaintyBound::learns`] with `true`;
/// the policy then keeps every prediction it makes and, when an HDV's arrival at a candidate
/// becomes known, reports each prediction of that arrival through
/// [`UncertaintyBound::observe`] (labels arrive late: an arrival is known only when it
/// happens). Neither the planner nor the harness changes for such a bound.
pub trait UncertaintyBound: Send {
    /// The margins of cell `(t, l)`, s: each `>= 0`, `+inf` where no finite margin is justified.
    fn window(&self, t: usize, l: usize) -> Margin;
    /// The margins of cells `(t, 0)` to `(t, out.len() - 1)`, each [`UncertaintyBound::window`]'s,
    /// in one call: a planner reads a row per HDV each step, and a call through the trait object
    /// per cell was 3% of a sweep's instructions (callgrind).
    fn window_row(&self, t: usize, out: &mut [Margin]) {
        for (l, m) in out.iter_mut().enumerate() {
            *m = self.window(t, l);
        }
    }
    /// `C^l(t)` of a symmetric bound (the larger side of [`UncertaintyBound::window`]).
    fn margin(&self, t: usize, l: usize) -> f64 {
        self.window(t, l).envelope()
    }
    /// Whether the bound learns from labels (the policy records predictions only then).
    fn learns(&self) -> bool {
        false
    }
    /// A new episode starts (an online bound may keep what it learnt across episodes).
    fn start_episode(&mut self) {}
    /// A prediction's truth became known.
    fn observe(&mut self, _label: &Label) {}
}

/// A shared bound that learns nothing (a calibrated table shared by every policy of a sweep).
impl<T: UncertaintyBound + Sync> UncertaintyBound for std::sync::Arc<T> {
    #[inline]
    fn window(&self, t: usize, l: usize) -> Margin {
        (**self).window(t, l)
    }
    #[inline]
    fn window_row(&self, t: usize, out: &mut [Margin]) {
        (**self).window_row(t, out)
    }
}

/// How a [`BoundSpec`] builds its bound: from `eps` (`None` for kinds without it) and the
/// calibration scores.
pub type BuildBound = fn(eps: Option<f64>, table: &CalibrationTable) -> Result<Box<dyn UncertaintyBound>, BoundError>;

/// One kind of bound in the registry: its name (on the command line, in tables and in Python),
/// whether it takes `eps`, and how it is built from calibration scores.
#[derive(Clone, Copy)]
pub struct BoundSpec {
    /// Registry name, as written on the command line, in tables and in Python.
    pub name: &'static str,
    /// One-line summary of the bound, for help texts.
    pub description: &'static str,
    /// Whether the bound takes a miscoverage `eps` (`build` fails with
    /// [`BoundError::MissingEps`] without one).
    pub uses_eps: bool,
    /// Whether its margins are ever nonzero (coverage means something only then).
    pub keeps_margin: bool,
    /// Builds the bound at `eps` (`None` for kinds without it).
    pub build: BuildBound,
}

impl std::fmt::Debug for BoundSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BoundSpec").field("name", &self.name).finish()
    }
}

fn needs_eps(name: &str, eps: Option<f64>) -> Result<f64, BoundError> {
    eps.ok_or_else(|| BoundError::MissingEps(name.to_string()))
}

/// Every bound kind, in the order tables list them. Adding one: an entry here.
pub const BOUNDS: &[BoundSpec] = &[
    BoundSpec {
        name: "conformal",
        description: "split conformal per time index and candidate (paper eq. (12))",
        uses_eps: true,
        keeps_margin: true,
        build: |eps, table| {
            let eps = needs_eps("conformal", eps)?;
            Ok(Box::new(table.bound(BoundKind::Conformal { eps })?))
        },
    },
    BoundSpec {
        name: "gaussian",
        description: "z_{1-eps/2} times the cell's root-mean-square residual",
        uses_eps: true,
        keeps_margin: true,
        build: |eps, table| {
            let eps = needs_eps("gaussian", eps)?;
            Ok(Box::new(table.bound(BoundKind::Gaussian { eps })?))
        },
    },
    BoundSpec {
        name: "one-sided",
        description: "lower and upper margins from signed scores, each at eps/2 (a slot holds with 1 - eps)",
        uses_eps: true,
        keeps_margin: true,
        build: |eps, table| {
            let eps = needs_eps("one-sided", eps)?;
            Ok(Box::new(table.bound(BoundKind::OneSided { eps })?))
        },
    },
    BoundSpec {
        name: "joint",
        description: "conformal on each calibration episode's largest score: every HDV covered at once",
        uses_eps: true,
        keeps_margin: true,
        build: |eps, table| {
            let eps = needs_eps("joint", eps)?;
            Ok(Box::new(table.bound(BoundKind::Joint { eps })?))
        },
    },
    BoundSpec {
        name: "monotone",
        description: "max over later steps of the (pooled) conformal bound: non-increasing (Proposition 2)",
        uses_eps: true,
        keeps_margin: true,
        build: |eps, table| {
            let eps = needs_eps("monotone", eps)?;
            Ok(Box::new(table.bound(BoundKind::Monotone { eps })?))
        },
    },
    BoundSpec {
        name: "adaptive",
        description:
            "conformal at a level moved online by each known arrival (adaptive conformal inference, delayed labels)",
        uses_eps: true,
        keeps_margin: true,
        build: |eps, table| {
            let eps = needs_eps("adaptive", eps)?;
            Ok(Box::new(AdaptiveConformal::new(eps, ADAPTIVE_GAMMA, table)?))
        },
    },
    BoundSpec {
        name: "none",
        description: "no margin (C = 0): the naive planner",
        uses_eps: false,
        keeps_margin: false,
        build: |_, table| Ok(Box::new(table.bound(BoundKind::None)?)),
    },
];

/// The registry entry of bound `name`.
pub fn bound_spec(name: &str) -> Result<&'static BoundSpec, BoundError> {
    BOUNDS
        .iter()
        .find(|b| b.name == name)
        .ok_or_else(|| BoundError::UnknownBound(name.to_string()))
}

/// The names of every bound kind, comma separated (for help texts and errors).
pub fn bound_names() -> String {
    BOUNDS.iter().map(|b| b.name).collect::<Vec<_>>().join(", ")
}

#[cfg(test)]
mod tests {
    use super::Margin;
    use proptest::prelude::*;

    /// A side: finite (0 to 10 s) or infinite (a cell with too few scores).
    fn side() -> impl Strategy<Value = f64> {
        prop_oneof![4 => 0.0..10.0f64, 1 => Just(f64::INFINITY)]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(500))]

        /// A tapered margin is the margin times `ahead / taper` on each finite side, never wider,
        /// the same from `taper` seconds ahead on, infinite where it was, and no narrower the
        /// further ahead the arrival is.
        #[test]
        fn a_taper_shrinks_finite_sides_in_proportion_to_the_time_ahead(
            early in side(), late in side(), ahead in -5.0..20.0f64, later in 0.0..5.0f64, taper in 0.5..15.0f64,
        ) {
            let m = Margin { early, late };
            let t = m.tapered(ahead, taper);
            let factor = (ahead / taper).clamp(0.0, 1.0);
            for (got, was) in [(t.early, early), (t.late, late)] {
                prop_assert!(got <= was);
                if was.is_finite() {
                    prop_assert!((got - was * factor).abs() <= 1e-12 * was.max(1.0), "{got} vs {was} x {factor}");
                } else {
                    prop_assert!(got.is_infinite());
                }
            }
            let further = m.tapered(ahead + later, taper);
            prop_assert!(further.early >= t.early && further.late >= t.late);
            prop_assert_eq!(m.tapered(taper + later, taper), m);
            prop_assert_eq!(m.tapered(ahead, 0.0), m);
        }

        /// A window stretched to a time holds that time and the window it was, is the window
        /// itself where that already held the time, and is no wider than it must be: each side
        /// is the old one or reaches exactly to the time.
        #[test]
        fn a_stretched_window_is_the_smallest_that_holds_the_time(
            early in side(), late in side(), predicted in 0.0..60.0f64, t in -10.0..70.0f64,
        ) {
            let m = Margin { early, late };
            let s = m.stretched_to(predicted, t);
            // To rounding: `predicted - (predicted - t)` may differ from `t` in the last bit.
            let slack = 1e-12 * predicted.abs().max(t.abs()).max(1.0);
            prop_assert!(
                t >= predicted - s.early - slack && t <= predicted + s.late + slack,
                "{s:?} around {predicted} misses {t}"
            );
            prop_assert!(s.early >= early && s.late >= late);
            if m.covers(predicted, t) {
                prop_assert_eq!(s, m);
            }
            prop_assert!(s.early == early || s.early == predicted - t);
            prop_assert!(s.late == late || s.late == t - predicted);
            prop_assert_eq!(m.stretched_to(predicted, f64::NAN), m);
            prop_assert_eq!(m.stretched_to(f64::NAN, t), m);
            let nan_early = Margin { early: f64::NAN, late }.stretched_to(predicted, t);
            prop_assert!(nan_early.early.is_nan() && nan_early.late >= late);
            let nan_late = Margin { early, late: f64::NAN }.stretched_to(predicted, t);
            prop_assert!(nan_late.late.is_nan() && nan_late.early >= early);
        }
    }
}
