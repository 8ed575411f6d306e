//! The Gaussian bound's quantile: `z_{1-eps/2}` of the standard normal.

/// The standard normal quantile exceeded with probability `tail`: `z` with `P(Z > z) = tail`,
/// accurate for tails far below `f64::EPSILON` (where `normal_quantile(1 - tail)` cannot be
/// asked: `1 - tail` rounds to 1); `+inf` for `tail = 0`.
pub fn normal_upper_quantile(tail: f64) -> f64 {
    if tail <= 0.0 {
        f64::INFINITY
    } else if tail < 0.5 {
        -normal_quantile(tail)
    } else {
        normal_quantile(1.0 - tail)
    }
}

/// Standard normal quantile (Acklam's rational approximation; relative error below 1.2e-9).
pub fn normal_quantile(p: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0, "normal_quantile needs p in (0, 1)");
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.38357751867269e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    if p < 0.02425 {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p > 1.0 - 0.02425 {
        let q = (-2.0 * (1.0 - p).ln()).sqrt();
        -(((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upper_quantile_for_tiny_tails() {
        assert!((normal_upper_quantile(0.025) - 1.959963984540054).abs() < 1e-8);
        // P(Z > z) = erfc(z / sqrt 2) / 2 solved by bisection: 8.5739441 and 37.0657879.
        assert!(
            (normal_upper_quantile(5e-18) - 8.573_944_1).abs() < 1e-4,
            "{}",
            normal_upper_quantile(5e-18)
        );
        assert!(
            (normal_upper_quantile(5e-301) - 37.065_788).abs() < 1e-3,
            "{}",
            normal_upper_quantile(5e-301)
        );
        assert_eq!(normal_upper_quantile(0.0), f64::INFINITY);
        assert!(
            normal_upper_quantile(5e-324).is_finite(),
            "the smallest tail still has a quantile"
        );
    }

    #[test]
    fn normal_quantile_known_values() {
        assert!((normal_quantile(0.975) - 1.959963984540054).abs() < 1e-8);
        assert!((normal_quantile(0.95) - 1.6448536269514722).abs() < 1e-8);
        assert!((normal_quantile(0.995) - 2.5758293035489).abs() < 1e-8);
        assert!((normal_quantile(0.5)).abs() < 1e-12);
        assert!((normal_quantile(0.001) + 3.090232306167813).abs() < 1e-8);
    }
}
