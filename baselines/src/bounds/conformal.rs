//! The split-conformal bound (paper eq. (12)): the `q`-th smallest calibration score with
//! `q = ceil((K + 1)(1 - eps))` in exact integer arithmetic.

use super::{check_eps, BoundError};

/// `eps` as the exact decimal a user wrote (the shortest decimal that round-trips to the same
/// `f64`, so that `0.1` means one tenth, not `0.1000000000000000055…`), read once for every
/// rank: a table's cells are thousands, and formatting `eps` for each had been half the cost of
/// building a bound, 6% of a short sweep's instructions (callgrind).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConformalRank {
    /// `eps = digits / 10^places`; `places = 0` where `eps < 10^-20` (then `floor(n eps) = 0`).
    digits: u128,
    places: u32,
}

impl ConformalRank {
    /// The ranks at miscoverage `eps` in `(0, 1)`.
    pub fn new(eps: f64) -> Result<Self, BoundError> {
        let eps = check_eps(eps)?;
        // Display of an f64 never uses an exponent: "0.000…0ddd".
        let text = format!("{eps}");
        let frac = text.split_once('.').map_or("", |(_, f)| f);
        let zeros = frac.bytes().take_while(|&b| b == b'0').count();
        // eps < 10^-zeros; n <= 2^64 < 10^20, so n * eps < 1 when zeros >= 20.
        if zeros >= 20 {
            return Ok(Self { digits: 0, places: 0 });
        }
        // At most 17 significant digits after at most 19 zeros: 10^36 and n * digits fit in u128.
        Ok(Self {
            digits: frac.parse().expect("decimal digits"),
            places: frac.len() as u32,
        })
    }

    /// `floor(n * eps)`, exactly.
    fn floor_times(&self, n: u128) -> u128 {
        n * self.digits / 10u128.pow(self.places)
    }

    /// The conformal rank of `k` scores, `q = ceil((K + 1)(1 - eps)) = (K + 1) - floor((K + 1)
    /// eps)`; `None` when `q > K` (the bound is `+inf`; it is never clamped to the largest score).
    #[inline]
    pub fn of(&self, k: usize) -> Option<usize> {
        let n = k as u128 + 1;
        let q = n - self.floor_times(n);
        (q <= k as u128).then_some(q as usize)
    }
}

/// The conformal rank `q = ceil((K + 1)(1 - eps)) = (K + 1) - floor((K + 1) eps)`, computed in
/// exact integer arithmetic for any `eps` in `(0, 1)`, however many digits it has. `None` when
/// `q > K` (the bound is `+inf`; it is never clamped to the largest score). For many ranks at
/// one `eps`, [`ConformalRank`].
pub fn conformal_rank(k: usize, eps: f64) -> Result<Option<usize>, BoundError> {
    Ok(ConformalRank::new(eps)?.of(k))
}

/// The split-conformal bound from nonconformity scores: the `q`-th smallest, or `+inf`.
pub fn conformal_bound(scores: &[f64], eps: f64) -> Result<f64, BoundError> {
    match conformal_rank(scores.len(), eps)? {
        None => Ok(f64::INFINITY),
        Some(q) => {
            let mut s: Vec<f64> = scores.to_vec();
            let (_, kth, _) = s.select_nth_unstable_by(q - 1, f64::total_cmp);
            Ok(*kth)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bounds::BoundError;

    #[test]
    fn rank_edge_cases_of_the_issue() {
        // K = 9, eps = 0.1: q = ceil(10 * 0.9) = 9 = K, the largest score.
        assert_eq!(conformal_rank(9, 0.1).unwrap(), Some(9));
        // K = 8: q = ceil(9 * 0.9) = ceil(8.1) = 9 > 8: +inf.
        assert_eq!(conformal_rank(8, 0.1).unwrap(), None);
        let scores: Vec<f64> = (1..=9).map(|i| i as f64).collect();
        assert_eq!(conformal_bound(&scores, 0.1).unwrap(), 9.0);
        assert_eq!(conformal_bound(&scores[..8], 0.1).unwrap(), f64::INFINITY);
        assert_eq!(conformal_bound(&[], 0.1).unwrap(), f64::INFINITY);
    }

    #[test]
    fn exact_rank_where_floating_point_fails() {
        // (K+1)(1-eps) is an integer in exact arithmetic; floating point rounds it up.
        for (k, eps, q) in [
            (9usize, 0.1, 9usize),
            (19, 0.05, 19),
            (99, 0.01, 99),
            (499, 0.1, 450),
            (999, 0.3, 700),
        ] {
            assert_eq!(conformal_rank(k, eps).unwrap(), Some(q), "K {k} eps {eps}");
        }
        assert_eq!(conformal_rank(500, 0.1).unwrap(), Some(451));
    }

    #[test]
    fn eps_with_many_digits_keeps_the_exact_rank() {
        // (K+1) eps < 1: q = K + 1 > K, the bound is +inf (it used to overflow the decimal).
        for eps in [1e-40, 5e-324, 1e-20, 1.0e-17] {
            assert_eq!(conformal_rank(1000, eps).unwrap(), None, "eps {eps}");
            assert_eq!(conformal_bound(&[1.0, 2.0, 3.0], eps).unwrap(), f64::INFINITY);
        }
        // (K+1) eps = 1 exactly: q = K.
        assert_eq!(conformal_rank(999_999, 1e-6).unwrap(), Some(999_999));
        assert_eq!(conformal_rank(999_998, 1e-6).unwrap(), None);
        // Seventeen significant digits.
        assert_eq!(conformal_rank(99, 0.12345678901234567).unwrap(), Some(88));
        // The largest K.
        assert_eq!(conformal_rank(usize::MAX - 1, 0.5).unwrap(), Some(usize::MAX / 2 + 1));
    }

    #[test]
    fn ties_and_order() {
        assert_eq!(
            conformal_bound(&[3.0, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 5.0], 0.5).unwrap(),
            2.0
        );
        assert_eq!(conformal_bound(&[2.0; 19], 0.05).unwrap(), 2.0);
    }

    #[test]
    fn eps_outside_unit_interval_is_a_typed_error() {
        for eps in [0.0, 1.0, -0.1, 1.5, f64::NAN] {
            assert!(matches!(conformal_rank(10, eps), Err(BoundError::InvalidEps(_))));
        }
    }
}
