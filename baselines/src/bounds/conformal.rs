//! The split-conformal bound (paper eq. (12)): the `q`-th smallest calibration score with
//! `q = ceil((K + 1)(1 - eps))` in exact integer arithmetic.

use super::{check_eps, BoundError};

/// `eps` as the exact decimal fraction `num / 10^digits` a user wrote (the shortest decimal that
/// round-trips to the same `f64`), so that `0.1` means one tenth, not `0.1000000000000000055…`.
fn decimal_fraction(eps: f64) -> (u128, u128) {
    let text = format!("{eps}");
    let (int_part, frac_part) = text.split_once('.').unwrap_or((&text, ""));
    debug_assert_eq!(int_part, "0");
    let digits = frac_part.len() as u32;
    let num: u128 = if frac_part.is_empty() {
        0
    } else {
        frac_part.parse().expect("digits")
    };
    (num, 10u128.pow(digits))
}

/// The conformal rank `q = ceil((K + 1)(1 - eps))`, computed in exact integer arithmetic.
/// `None` when `q > K` (the bound is `+inf`; it is never clamped to the largest score).
pub fn conformal_rank(k: usize, eps: f64) -> Result<Option<usize>, BoundError> {
    let eps = check_eps(eps)?;
    let (num, den) = decimal_fraction(eps);
    let total = (k as u128 + 1) * (den - num);
    let q = total.div_ceil(den) as usize;
    Ok((q <= k).then_some(q))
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
