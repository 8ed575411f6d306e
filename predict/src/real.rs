//! The scalar type of the network: `f32` for training and inference, `f64` for the
//! finite-difference gradient check.

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, Mul, Neg, Sub};

/// The few operations the network needs.
pub trait Real:
    Copy
    + Debug
    + Default
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + Send
    + Sync
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    fn exp(self) -> Self;
    fn tanh(self) -> Self;
    #[inline(always)]
    fn relu(self) -> Self {
        if self > Self::ZERO {
            self
        } else {
            Self::ZERO
        }
    }
    #[inline(always)]
    fn sigmoid(self) -> Self {
        Self::ONE / (Self::ONE + (-self).exp())
    }
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline(always)]
    fn from_f64(x: f64) -> Self {
        x as f32
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn exp(self) -> Self {
        fast_exp(self)
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        // tanh x = 1 - 2 / (e^{2x} + 1): exact limits ±1 where e^{2x} saturates.
        1.0 - 2.0 / (fast_exp(2.0 * self) + 1.0)
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline(always)]
    fn from_f64(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn exp(self) -> Self {
        f64::exp(self)
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        f64::tanh(self)
    }
}

/// `e^x` for `f32` without a library call, so that loops over lanes vectorise: `x = k ln 2 + r`
/// with `k` rounded by the 1.5·2^23 trick and `r` reduced with a two-part `ln 2` (Cody–Waite),
/// `e^r` by its degree-6 Taylor polynomial (`|r| <= 0.35`; relative error below 3e-7 on the whole
/// range), and `2^k` assembled in the exponent bits. Inputs are clamped to `[-87, 88]`, where
/// `f32` is normal; NaN stays NaN. Only comparisons, arithmetic and bit operations: no
/// float-to-int cast (Rust's saturating `as` would keep the loop scalar).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23
    const LN2_HI: f32 = 0.693_145_75; // exactly representable high part of ln 2
    const LN2_LO: f32 = 1.428_606_8e-6; // ln 2 - LN2_HI
    let x = if x < -87.0 { -87.0 } else { x };
    let x = if x > 88.0 { 88.0 } else { x };
    // The low mantissa bits of `shifted` hold the integer k = round(x log2 e).
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let k = shifted - ROUND;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let biased = shifted.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127);
    p * f32::from_bits(biased << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_and_tanh_match_the_library() {
        let mut worst_exp: f64 = 0.0;
        let mut worst_tanh: f64 = 0.0;
        for i in -200_000..=200_000 {
            let x = i as f32 * 4.3e-4; // [-86, 86]
            let e = fast_exp(x) as f64;
            let r = (x as f64).exp();
            worst_exp = worst_exp.max(((e - r) / r).abs());
            let th = <f32 as Real>::tanh(x / 10.0) as f64;
            worst_tanh = worst_tanh.max((th - ((x / 10.0) as f64).tanh()).abs());
        }
        assert!(worst_exp < 3e-7, "exp relative error {worst_exp:e}");
        assert!(worst_tanh < 3e-7, "tanh absolute error {worst_tanh:e}");
        assert_eq!(fast_exp(-1000.0), fast_exp(-87.0));
        assert!(fast_exp(1000.0).is_finite());
        assert_eq!(<f32 as Real>::tanh(50.0), 1.0);
        assert_eq!(<f32 as Real>::tanh(-50.0), -1.0);
        assert_eq!(
            <f32 as Real>::sigmoid(-100.0),
            0.0_f32.max(<f32 as Real>::sigmoid(-100.0))
        );
        assert!(fast_exp(f32::NAN).is_nan());
    }
}
