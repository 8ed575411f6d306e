//! Elementary functions of the simulator's hot loop, written out rather than called from libm:
//! inline, they spare the call (around which every live floating-point register is saved, all
//! of them being caller-saved on x86-64), and they give the same bits on every platform, where
//! libm implementations may differ in the last bit.

/// `1.5 * 2^52`: adding it to a number of magnitude below `2^51` rounds that number to an integer
/// held in the low mantissa bits.
const ROUND: f64 = 6_755_399_441_055_744.0;
/// `ln 2` split as in fdlibm: the high part has 21 trailing zero bits, so `k * LN2_HI` is exact
/// for every `|k| < 2^21`.
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);

/// `e^x`, within 2 ulp of the correctly rounded value on `[-708, 709]` (arguments outside are
/// clamped to it; NaN gives NaN).
///
/// `e^x = 2^k e^r` with `k = round(x / ln 2)` and `|r| <= ln 2 / 2`; `e^r` is its Taylor series to
/// degree 12 (truncation error below `2e-16` relative), `2^k` is built from its exponent bits.
#[inline]
pub fn exp(x: f64) -> f64 {
    let x = if x < -708.0 { -708.0 } else { x };
    let x = if x > 709.0 { 709.0 } else { x };
    let shifted = x * std::f64::consts::LOG2_E + ROUND;
    let k = shifted - ROUND;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    const C: [f64; 13] = [
        1.0,
        1.0,
        1.0 / 2.0,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
        1.0 / 40_320.0,
        1.0 / 362_880.0,
        1.0 / 3_628_800.0,
        1.0 / 39_916_800.0,
        1.0 / 479_001_600.0,
    ];
    let mut p = C[12];
    let mut j = 12;
    while j > 0 {
        j -= 1;
        p = p * r + C[j];
    }
    // The low bits of `shifted` hold k in two's complement; `k + 1023` is the biased exponent.
    let biased = shifted.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(1023);
    p * f64::from_bits(biased << 52)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Distance in units in the last place between two positive finite numbers.
    fn ulps(a: f64, b: f64) -> u64 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn ln2_split_is_exact_and_sums_to_ln2() {
        assert_eq!(LN2_HI.to_bits() & 0x1f_ffff, 0);
        assert!((LN2_HI + LN2_LO - std::f64::consts::LN_2).abs() <= f64::EPSILON * 0.5);
    }

    #[test]
    fn exp_within_two_ulp_on_the_yielding_range() {
        // The simulator's arguments are -alpha dp² in [-40, 0]: a dense grid of them.
        let mut worst = 0;
        for i in 0..=400_000 {
            let x = -40.0 * i as f64 / 400_000.0;
            worst = worst.max(ulps(exp(x), x.exp()));
        }
        assert!(worst <= 2, "worst error {worst} ulp");
    }

    #[test]
    fn exp_edges() {
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(f64::NAN).is_nan());
        assert_eq!(exp(-1e9), exp(-708.0));
        assert!(exp(1e9).is_finite() && exp(1e9) > 1e307);
        assert!(ulps(exp(-708.0), (-708.0f64).exp()) <= 2);
        assert!(ulps(exp(709.0), 709.0f64.exp()) <= 2);
    }

    proptest! {
        #[test]
        fn exp_within_two_ulp_everywhere(x in -708.0f64..709.0) {
            prop_assert!(ulps(exp(x), x.exp()) <= 2, "x {x}: {} vs {}", exp(x), x.exp());
        }
    }
}
