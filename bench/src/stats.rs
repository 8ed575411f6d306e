//! Interval estimates, quantiles and the exact McNemar test.

use confmerge_env::{EpisodeRng, IntSampler};

/// The `q`-quantile of a non-empty list, interpolated linearly between order statistics
/// (Hyndman and Fan's type 7, numpy's default), so readers can check it with `np.quantile`.
/// Infinite values sort last and are returned as they are.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let h = (v.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    if lo == hi || v[lo] == v[hi] {
        v[lo]
    } else {
        v[lo] + (h - lo as f64) * (v[hi] - v[lo])
    }
}

/// The median of a non-empty list (the mean of the middle two for an even length).
pub fn median(values: &[f64]) -> f64 {
    quantile(values, 0.5)
}

/// Two-sided exact McNemar p-value for paired binary outcomes: `b` pairs where only the first
/// is positive, `c` where only the second is. Under the null each discordant pair goes either
/// way with probability 1/2, so the p-value is `min(1, 2 P(X <= min(b, c)))`, `X ~ Bin(b + c, 1/2)`.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    if b + c == 0 {
        return 1.0;
    }
    (2.0 * binomial_cdf(b.min(c), b + c, 0.5)).min(1.0)
}

/// `P(X <= k)` for `X ~ Bin(n, p)`, `p` in `[0, 1]`: the pmf in logs, summed from 0, exact
/// enough and free of over- and underflow (the binomial tests of McNemar and Learn-then-Test).
pub fn binomial_cdf(k: usize, n: usize, p: f64) -> f64 {
    if k >= n || p <= 0.0 {
        return 1.0;
    }
    if p >= 1.0 {
        return 0.0;
    }
    let (ln_p, ln_q) = (p.ln(), (-p).ln_1p());
    let ln_odds = ln_p - ln_q;
    let mut log_pmf = n as f64 * ln_q;
    let mut tail = 0.0;
    for i in 0..=k {
        tail += log_pmf.exp();
        log_pmf += ((n - i) as f64).ln() - ((i + 1) as f64).ln() + ln_odds;
    }
    tail.min(1.0)
}

/// Wilson score interval at 95% for `k` successes in `n` trials.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959963984540054;
    let (n, p) = (n as f64, k as f64 / n as f64);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Resamples of every bootstrap.
pub const RESAMPLES: usize = 2000;

/// Percentile bootstrap 95% interval of the mean ([`RESAMPLES`] resamples, seeded).
pub fn bootstrap_mean(values: &[f64], seed: u64) -> (f64, f64) {
    Bootstrap::new(seed, 0).mean_interval(values)
}

/// The bootstraps of one seed, those of lists of one length from resamples drawn once.
///
/// A bootstrap of `n` values at seed `s` draws the same `RESAMPLES x n` indices whatever the
/// values are, and the cells of a sweep all have as many episodes: four of a cell's seven
/// bootstraps are of lists of every episode (all merge times, scores, and per reference the
/// violation differences), so over some thirty cells a summary drew the same indices a hundred
/// times (the draws and their division were nine tenths of writing a sweep's tables). Lists of
/// the shared length read the drawn indices; the others draw their own, one resample at a time.
/// Either way each resample's mean is the same sum in the same order, so the intervals are the
/// same bits.
#[derive(Clone, Debug)]
pub struct Bootstrap {
    seed: u64,
    /// The length the drawn indices are for (0: none drawn).
    shared_len: usize,
    /// `RESAMPLES` rows of `shared_len` indices.
    shared: Vec<u32>,
}

/// Longest list whose resamples [`Bootstrap`] keeps drawn (16 MB of indices).
const MAX_SHARED_LEN: usize = 2000;

impl Bootstrap {
    /// Bootstraps at `seed`, with the resamples of lists of `shared_len` values drawn once (none
    /// for 0, or a length above `MAX_SHARED_LEN`, 2000).
    pub fn new(seed: u64, shared_len: usize) -> Self {
        let shared_len = if shared_len <= MAX_SHARED_LEN { shared_len } else { 0 };
        let mut shared = vec![0u32; RESAMPLES * shared_len];
        if shared_len > 0 {
            draw_indices(
                &IntSampler::new(0, shared_len - 1),
                &mut EpisodeRng::new(seed, 7),
                &mut shared,
            );
        }
        Self {
            seed,
            shared_len,
            shared,
        }
    }

    /// The percentile bootstrap 95% interval of the mean of `values`.
    pub fn mean_interval(&self, values: &[f64]) -> (f64, f64) {
        let n = values.len();
        if n == 0 {
            return (f64::NAN, f64::NAN);
        }
        let mean = |picks: &[u32]| picks.iter().map(|&i| values[i as usize]).sum::<f64>() / n as f64;
        let mut means: Vec<f64> = if n == self.shared_len {
            self.shared.chunks_exact(n).map(mean).collect()
        } else {
            let mut rng = EpisodeRng::new(self.seed, 7);
            let pick = IntSampler::new(0, n - 1);
            let mut picks = vec![0u32; n];
            (0..RESAMPLES)
                .map(|_| {
                    draw_indices(&pick, &mut rng, &mut picks);
                    mean(&picks)
                })
                .collect()
        };
        means.sort_by(f64::total_cmp);
        // The 2.5% and 97.5% points of the sorted means (50th and 1950th of 2000).
        (means[RESAMPLES / 40], means[RESAMPLES - 1 - RESAMPLES / 40])
    }
}

/// `picks` filled with the next draws of `pick`: `int_inclusive`'s, without its division per
/// draw. As `u32`, half the memory of `usize`: no list here has 2^32 values (32 GB of them).
fn draw_indices(pick: &IntSampler, rng: &mut EpisodeRng, picks: &mut [u32]) {
    for p in picks {
        *p = pick.draw(rng) as u32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_and_even_lists() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
    }

    #[test]
    fn quantiles_match_numpy() {
        // np.quantile([1, 2, 3, 4, 10], [0, 0.01, 0.05, 0.5, 0.9, 1]) = 1, 1.04, 1.2, 3, 7.6, 10
        let v = [10.0, 2.0, 4.0, 1.0, 3.0];
        for (q, want) in [
            (0.0, 1.0),
            (0.01, 1.04),
            (0.05, 1.2),
            (0.5, 3.0),
            (0.9, 7.6),
            (1.0, 10.0),
        ] {
            assert!((quantile(&v, q) - want).abs() < 1e-12, "q {q}: {}", quantile(&v, q));
        }
        assert_eq!(quantile(&[1.0, f64::INFINITY], 1.0), f64::INFINITY);
        assert_eq!(quantile(&[f64::INFINITY, f64::INFINITY], 0.5), f64::INFINITY);
    }

    #[test]
    fn mcnemar_known_values() {
        // scipy.stats.binomtest(1, 10, 0.5).pvalue = 0.021484375 (= 22 / 1024)
        assert!((mcnemar_exact(1, 9) - 22.0 / 1024.0).abs() < 1e-12);
        assert!((mcnemar_exact(9, 1) - 22.0 / 1024.0).abs() < 1e-12);
        // b = c: no evidence either way.
        assert_eq!(mcnemar_exact(5, 5), 1.0);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // 0 vs 6: 2 / 64.
        assert!((mcnemar_exact(0, 6) - 2.0 / 64.0).abs() < 1e-12);
        // Large counts stay finite: binomtest(400, 1000).pvalue = 2.7e-10.
        let p = mcnemar_exact(400, 600);
        assert!(p > 1e-10 && p < 5e-10, "{p}");
    }

    #[test]
    fn wilson_known_value() {
        let (lo, hi) = wilson(10, 100);
        assert!((lo - 0.0552).abs() < 1e-3 && (hi - 0.1744).abs() < 1e-3, "{lo} {hi}");
        assert_eq!(wilson(0, 0), (0.0, 1.0));
    }

    /// The intervals are those of the bootstrap as it was first written (`int_inclusive` drawn
    /// inside each resample's sum), whether a list's resamples are shared or drawn for it.
    #[test]
    fn shared_and_own_resamples_give_the_first_bootstrap_bit_for_bit() {
        let first = |values: &[f64], seed: u64| {
            let mut rng = EpisodeRng::new(seed, 7);
            let mut means: Vec<f64> = (0..2000)
                .map(|_| {
                    let s: f64 = (0..values.len())
                        .map(|_| values[rng.int_inclusive(0, values.len() - 1)])
                        .sum();
                    s / values.len() as f64
                })
                .collect();
            means.sort_by(f64::total_cmp);
            (means[50], means[1949])
        };
        let mut rng = EpisodeRng::new(5, 0);
        for (n, seed) in [(1, 11), (2, 11), (37, 3), (1000, 11), (999, 11)] {
            let values: Vec<f64> = (0..n).map(|_| rng.range(-50.0, 60.0)).collect();
            let want = first(&values, seed);
            let bits = |(lo, hi): (f64, f64)| (lo.to_bits(), hi.to_bits());
            assert_eq!(bits(bootstrap_mean(&values, seed)), bits(want), "n {n}");
            assert_eq!(
                bits(Bootstrap::new(seed, n).mean_interval(&values)),
                bits(want),
                "n {n}, shared"
            );
            assert_eq!(
                bits(Bootstrap::new(seed, n + 1).mean_interval(&values)),
                bits(want),
                "n {n}, other shared"
            );
        }
        assert!(Bootstrap::new(11, 10).mean_interval(&[]).0.is_nan());
    }

    #[test]
    fn bootstrap_brackets_the_mean() {
        let v: Vec<f64> = (0..200).map(|i| (i % 10) as f64).collect();
        let (lo, hi) = bootstrap_mean(&v, 1);
        assert!(lo < 4.5 && hi > 4.5 && hi - lo < 1.0);
    }
}
