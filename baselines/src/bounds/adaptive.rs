//! Adaptive conformal inference (Gibbs & Candès, 2021) with delayed labels: the paper's
//! per-cell scores, read at a level `alpha` that moves with every prediction whose truth
//! becomes known, so that the long-run miscoverage of the predictions made tends to `eps` even
//! when the traffic is not the traffic the bound was calibrated on.

use std::sync::Arc;

use super::table::{CalibrationTable, Cells};
use super::{check_eps, BoundError, Label, Margin, UncertaintyBound};

/// Step size `gamma` of the level per label in the registry's `adaptive` bound. Labels come in
/// bursts (every prediction of an HDV's arrival at a candidate becomes known at once, a few
/// hundred of them), so the step is small: a burst of 200 misses at `eps = 0.1` lowers the
/// level by 0.09, and over `T` labels the long-run miscoverage is within
/// `|alpha_{T+1} - alpha_1| / (gamma T)` of `eps`.
pub const ADAPTIVE_GAMMA: f64 = 0.0005;

/// The split-conformal score of a sorted cell at level `alpha`: the `q`-th smallest score with
/// `q = (K + 1) - floor((K + 1) alpha)` (eq. (12) with `eps = alpha`), `+inf` when `q > K` (for
/// every `alpha <= 1 / (K + 1)`, so also for `alpha <= 0`) and `0` when `q < 1` (`alpha >= 1`).
/// The product is floored with a tolerance of `1e-9`, so that a decimal level such as `0.1`
/// gives the exact rank [`super::conformal_rank`] gives.
pub fn score_at_level(sorted: &[f64], alpha: f64) -> f64 {
    let n = sorted.len() as f64 + 1.0;
    let q = n - crate::rounding::floor(n * alpha + 1e-9);
    if q > sorted.len() as f64 {
        f64::INFINITY
    } else if q < 1.0 {
        0.0
    } else {
        sorted[q as usize - 1]
    }
}

/// The paper's symmetric bound with an online level (adaptive conformal inference).
///
/// Cell `(t, l)` gives the conformal score of its calibration scores at level `alpha`
/// ([`score_at_level`]; at `alpha = eps` the conformal bound). Each label, a prediction whose
/// truth became known, moves the level by `gamma (eps - err)`, where `err` is 1 when the window
/// the prediction was *made with* ([`Label::margin`]) missed the truth: a miss widens every
/// later window, a hit narrows it.
///
/// **Guarantee** (deterministic, for any sequence of arrivals, exchangeable or not): after `T`
/// labels, `alpha_{T+1} = alpha_1 + gamma (T eps - misses)`, so the miscoverage of the labelled
/// predictions is `eps + (alpha_1 - alpha_{T+1}) / (gamma T)`. With labels delayed by at most
/// `D` predictions, the level stays in `[-gamma (D + 1), 1 + gamma (D + 1)]` (below 0 every
/// window is `+inf` and nothing is missed; above 1 every window is 0 and only an exact
/// prediction is covered), so the long-run
/// miscoverage is within `(1 + gamma (D + 1)) / (gamma T)` of `eps`: it tends to `eps` however the
/// traffic shifts. What it does not give is the split-conformal guarantee for any one
/// prediction.
///
/// The level is kept across episodes ([`UncertaintyBound::start_episode`] keeps it): the
/// harness runs the episodes of a learning policy one after another in seed order.
#[derive(Clone, Debug)]
pub struct AdaptiveConformal {
    cells: Arc<Cells>,
    steps: usize,
    num_candidates: usize,
    eps: f64,
    gamma: f64,
    alpha: f64,
    labels: u64,
    misses: u64,
}

impl AdaptiveConformal {
    /// Starts at level `eps` on `table`'s absolute scores (its own pooling), stepping `gamma`.
    pub fn new(eps: f64, gamma: f64, table: &CalibrationTable) -> Result<Self, BoundError> {
        let eps = check_eps(eps)?;
        if !(gamma.is_finite() && gamma > 0.0) {
            return Err(BoundError::InvalidStep(gamma));
        }
        Ok(Self {
            cells: table.absolute(),
            steps: table.steps,
            num_candidates: table.num_candidates,
            eps,
            gamma,
            alpha: eps,
            labels: 0,
            misses: 0,
        })
    }

    /// The current level `alpha_t`.
    pub fn level(&self) -> f64 {
        self.alpha
    }

    /// The step size `gamma`.
    pub fn gamma(&self) -> f64 {
        self.gamma
    }

    /// Labels learnt from so far (`T`).
    pub fn labels(&self) -> u64 {
        self.labels
    }

    /// Of them, predictions whose window missed the truth.
    pub fn misses(&self) -> u64 {
        self.misses
    }
}

impl UncertaintyBound for AdaptiveConformal {
    #[inline]
    fn window(&self, t: usize, l: usize) -> Margin {
        if t < self.steps {
            Margin::symmetric(score_at_level(
                &self.cells.scores[t * self.num_candidates + l],
                self.alpha,
            ))
        } else {
            Margin::symmetric(f64::INFINITY)
        }
    }

    fn learns(&self) -> bool {
        true
    }

    fn observe(&mut self, label: &Label) {
        let miss = !label.covered();
        self.labels += 1;
        self.misses += miss as u64;
        self.alpha += self.gamma * (self.eps - miss as u8 as f64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bounds::conformal_rank;

    fn table(scores: &[f64]) -> CalibrationTable {
        // One candidate, one step: every trajectory's residual is one score.
        let residuals = scores.iter().map(|&r| vec![r as f32]).collect();
        CalibrationTable::new(1, 0, residuals, Vec::new()).unwrap()
    }

    #[test]
    fn the_level_reads_exactly_the_conformal_rank() {
        let sorted: Vec<f64> = (1..=499).map(f64::from).collect();
        for (alpha, q) in [(0.1, 450usize), (0.05, 475), (0.5, 250), (0.002, 499), (0.999, 1)] {
            assert_eq!(score_at_level(&sorted, alpha), q as f64, "alpha {alpha}");
            assert_eq!(conformal_rank(499, alpha).unwrap(), Some(q));
        }
        // q = K + 1 > K: +inf (alpha below 1 / (K + 1) and below 0); alpha >= 1: nothing kept.
        for alpha in [0.0019, 0.0, -0.3] {
            assert_eq!(score_at_level(&sorted, alpha), f64::INFINITY, "alpha {alpha}");
        }
        for alpha in [1.0, 1.2] {
            assert_eq!(score_at_level(&sorted, alpha), 0.0, "alpha {alpha}");
        }
        assert_eq!(score_at_level(&[], 0.5), f64::INFINITY);
    }

    #[test]
    fn it_starts_as_the_conformal_bound_and_moves_by_gamma_per_label() {
        let scores: Vec<f64> = (1..=99).map(f64::from).collect();
        let mut bound = AdaptiveConformal::new(0.1, 0.01, &table(&scores)).unwrap();
        // q = 100 - floor(100 * 0.1) = 90.
        assert_eq!(bound.window(0, 0), Margin::symmetric(90.0));
        assert_eq!(bound.window(1, 0), Margin::symmetric(f64::INFINITY));
        let label = |margin: f64, error: f64| Label {
            t: 0,
            candidate: 0,
            hdv: 0,
            predicted: 10.0,
            truth: 10.0 + error,
            margin: Margin::symmetric(margin),
        };
        // A miss widens: alpha = 0.1 + 0.01 (0.1 - 1) = 0.091, q = 100 - 9 = 91.
        bound.observe(&label(90.0, 95.0));
        assert!((bound.level() - 0.091).abs() < 1e-12);
        assert_eq!(bound.window(0, 0), Margin::symmetric(91.0));
        // Coverage is judged by the window the prediction was made with, not today's: 90.5
        // is inside 91 but outside the 90 it was made with.
        bound.observe(&label(90.0, -90.5));
        assert!((bound.level() - 0.082).abs() < 1e-12);
        // A hit narrows: + 0.01 * 0.1.
        bound.observe(&label(90.0, 3.0));
        assert!((bound.level() - 0.083).abs() < 1e-12);
        assert_eq!((bound.labels(), bound.misses()), (3, 2));
    }

    #[test]
    fn the_long_run_miscoverage_is_eps_up_to_the_level_drift() {
        // A stream whose errors grow (a shift the calibration never saw): every identity of the
        // guarantee holds exactly, and the miscoverage comes within the stated bound of eps.
        let scores: Vec<f64> = (1..=199).map(|i| f64::from(i) / 100.0).collect();
        let (eps, gamma) = (0.1, 0.005);
        let mut bound = AdaptiveConformal::new(eps, gamma, &table(&scores)).unwrap();
        let mut rng = confmerge_env::EpisodeRng::new(7, 0);
        let (mut lowest, mut highest) = (eps, eps);
        let total = 20_000u64;
        for i in 0..total {
            let scale = 1.0 + 2.0 * i as f64 / total as f64;
            let error = scale * (rng.uniform() * 2.0 - 1.0) * 2.0;
            let margin = bound.window(0, 0);
            bound.observe(&Label {
                t: 0,
                candidate: 0,
                hdv: 0,
                predicted: 0.0,
                truth: error,
                margin,
            });
            lowest = lowest.min(bound.level());
            highest = highest.max(bound.level());
        }
        let t = bound.labels() as f64;
        let miscoverage = bound.misses() as f64 / t;
        let drift = (eps - bound.level()) / (gamma * t);
        assert!(
            (miscoverage - (eps + drift)).abs() < 1e-9,
            "{miscoverage} vs {}",
            eps + drift
        );
        // Labels are immediate here (D = 0): the level stays in [-gamma, 1 + gamma].
        assert!(lowest >= -gamma && highest <= 1.0 + gamma, "{lowest} {highest}");
        assert!((miscoverage - eps).abs() <= (1.0 + gamma) / (gamma * t));
        // The errors grew beyond the calibration's, so the level ends below where it started
        // (wider windows than the fixed bound's at eps).
        assert!(bound.level() < eps);
    }

    #[test]
    fn a_bad_step_is_a_typed_error() {
        let t = table(&[1.0, 2.0]);
        for gamma in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                AdaptiveConformal::new(0.1, gamma, &t),
                Err(BoundError::InvalidStep(_))
            ));
        }
        assert!(matches!(
            AdaptiveConformal::new(1.5, 0.01, &t),
            Err(BoundError::InvalidEps(_))
        ));
    }
}
