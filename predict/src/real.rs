//! The scalar type of the network (`f32` for training and inference, `f64` for the
//! finite-difference gradient check) and the arithmetic on a block of lanes (`Simd`).

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, Mul, Neg, Sub};

/// Trajectories advanced together: eight `f32` fill one AVX register.
pub const BLOCK: usize = 8;

/// One value per trajectory of a block, as stored in memory.
pub type Lanes<R> = [R; BLOCK];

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
    /// Additive identity, 0.
    const ZERO: Self;
    /// Multiplicative identity, 1.
    const ONE: Self;
    /// Conversion from `f64` (rounded to nearest for `f32`).
    fn from_f64(x: f64) -> Self;
    /// Exact conversion to `f64`.
    fn to_f64(self) -> f64;
    /// `e^x`; for `f32` the vectorisable [`fast_exp`].
    fn exp(self) -> Self;
    /// Hyperbolic tangent; for `f32` `1 - 2 / (e^{2x} + 1)` with [`fast_exp`].
    fn tanh(self) -> Self;
    #[inline(always)]
    /// `x` where `x > 0`, else 0 (NaN gives 0).
    fn relu(self) -> Self {
        if self > Self::ZERO {
            self
        } else {
            Self::ZERO
        }
    }
    #[inline(always)]
    /// Logistic function `1 / (1 + e^{-x})`.
    fn sigmoid(self) -> Self {
        Self::ONE / (Self::ONE + (-self).exp())
    }
    /// The fastest `Simd` for this type on this build, usable when [`Real::fast_available`].
    type Fast: Simd<Self>;
    /// Whether this CPU can run [`Real::Fast`].
    fn fast_available() -> bool;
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
    #[cfg(target_arch = "x86_64")]
    type Fast = simd::avx::Avx;
    #[cfg(not(target_arch = "x86_64"))]
    type Fast = Lanes<f32>;
    fn fast_available() -> bool {
        #[cfg(target_arch = "x86_64")]
        return std::arch::is_x86_feature_detected!("avx2");
        #[cfg(not(target_arch = "x86_64"))]
        return false;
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
    type Fast = Lanes<f64>;
    fn fast_available() -> bool {
        false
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

/// Lane arithmetic. The module is crate-private, so `Simd` cannot be named, and its methods not
/// called, outside this crate: `Avx` values are only ever made inside the AVX2-compiled kernels
/// (see `network::chunk_pass`), which is what makes the intrinsics sound.
pub(crate) mod simd {
    use super::{Lanes, Real, BLOCK};

    /// Arithmetic on the lanes of a block, lane by lane; every operation is the IEEE operation of
    /// [`Real`] on each lane, so that all implementations give the same bits. Two implementations:
    /// [`Lanes`] itself (portable, loops the compiler may vectorise) and, on x86-64, `Avx` (AVX
    /// intrinsics, chosen at run time).
    pub trait Simd<R: Real>: Copy {
        fn splat(v: R) -> Self;
        fn load(a: &Lanes<R>) -> Self;
        fn store(self, a: &mut Lanes<R>);
        fn add(self, o: Self) -> Self;
        fn sub(self, o: Self) -> Self;
        fn mul(self, o: Self) -> Self;
        fn div(self, o: Self) -> Self;
        /// [`Real::relu`].
        fn relu(self) -> Self;
        /// `self` where `a > 0`, else 0 (the ReLU derivative mask).
        fn where_positive(self, a: Self) -> Self;
        fn sigmoid(self) -> Self;
        fn tanh(self) -> Self;
        /// Every lane compares equal to 0.
        fn is_zero(self) -> bool;
        #[inline(always)]
        fn zero() -> Self {
            Self::splat(R::ZERO)
        }
        /// `self + a x`.
        #[inline(always)]
        fn mul_add_scalar(self, a: R, x: Self) -> Self {
            self.add(Self::splat(a).mul(x))
        }
        /// `self + x y`.
        #[inline(always)]
        fn mul_add(self, x: Self, y: Self) -> Self {
            self.add(x.mul(y))
        }
    }

    /// `f` on every lane: the portable implementation's one loop. (A closure is fine here; it is
    /// only the AVX path that must avoid them, as they keep the intrinsics from inlining.)
    #[inline(always)]
    fn each<R: Real>(a: Lanes<R>, f: impl Fn(R) -> R) -> Lanes<R> {
        let mut out = a;
        for k in 0..BLOCK {
            out[k] = f(a[k]);
        }
        out
    }

    /// `f` on every pair of lanes.
    #[inline(always)]
    fn each_pair<R: Real>(a: Lanes<R>, b: Lanes<R>, f: impl Fn(R, R) -> R) -> Lanes<R> {
        let mut out = a;
        for k in 0..BLOCK {
            out[k] = f(a[k], b[k]);
        }
        out
    }

    impl<R: Real> Simd<R> for Lanes<R> {
        #[inline(always)]
        fn splat(v: R) -> Self {
            [v; BLOCK]
        }
        #[inline(always)]
        fn load(a: &Lanes<R>) -> Self {
            *a
        }
        #[inline(always)]
        fn store(self, a: &mut Lanes<R>) {
            *a = self;
        }
        #[inline(always)]
        fn add(self, o: Self) -> Self {
            each_pair(self, o, |x, y| x + y)
        }
        #[inline(always)]
        fn sub(self, o: Self) -> Self {
            each_pair(self, o, |x, y| x - y)
        }
        #[inline(always)]
        fn mul(self, o: Self) -> Self {
            each_pair(self, o, |x, y| x * y)
        }
        #[inline(always)]
        fn div(self, o: Self) -> Self {
            each_pair(self, o, |x, y| x / y)
        }
        #[inline(always)]
        fn relu(self) -> Self {
            each(self, R::relu)
        }
        #[inline(always)]
        fn where_positive(self, a: Self) -> Self {
            each_pair(self, a, |x, a| if a > R::ZERO { x } else { R::ZERO })
        }
        #[inline(always)]
        fn sigmoid(self) -> Self {
            each(self, R::sigmoid)
        }
        #[inline(always)]
        fn tanh(self) -> Self {
            each(self, R::tanh)
        }
        #[inline(always)]
        fn is_zero(self) -> bool {
            self.iter().all(|&v| v == R::ZERO)
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    pub mod avx {
        //! Eight `f32` in an AVX register. The intrinsics need AVX and AVX2; this crate creates
        //! `Avx` values only inside functions compiled with `#[target_feature(enable = "avx2")]`,
        //! which it calls only after `is_x86_feature_detected!("avx2")` (see `network::chunk_pass`).
        //! That invariant is what makes every `unsafe` block below sound.
        use super::Simd;
        use crate::real::{Lanes, BLOCK};
        use std::arch::x86_64::*;

        #[derive(Clone, Copy, Debug)]
        pub struct Avx(__m256);

        const _: () = assert!(BLOCK == 8, "one AVX register holds eight f32");

        impl Avx {
            #[inline(always)]
            fn bits(self) -> __m256i {
                unsafe { _mm256_castps_si256(self.0) }
            }

            /// The vector form of [`super::fast_exp`], operation for operation.
            #[inline(always)]
            fn exp(self) -> Self {
                const ROUND: f32 = 12_582_912.0;
                const LN2_HI: f32 = 0.693_145_75;
                const LN2_LO: f32 = 1.428_606_8e-6;
                let s = Self::splat;
                // max/min return their second operand for NaN, so NaN passes through as in the scalar.
                let x =
                    Self(unsafe { _mm256_min_ps(_mm256_set1_ps(88.0), _mm256_max_ps(_mm256_set1_ps(-87.0), self.0)) });
                let shifted = x.mul(s(std::f32::consts::LOG2_E)).add(s(ROUND));
                let k = shifted.sub(s(ROUND));
                let r = x.sub(k.mul(s(LN2_HI))).sub(k.mul(s(LN2_LO)));
                let mut p = s(1.0 / 720.0);
                for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
                    p = s(c).add(r.mul(p));
                }
                let biased = unsafe {
                    _mm256_add_epi32(
                        _mm256_sub_epi32(shifted.bits(), _mm256_set1_epi32(ROUND.to_bits() as i32)),
                        _mm256_set1_epi32(127),
                    )
                };
                let scale = Self(unsafe { _mm256_castsi256_ps(_mm256_slli_epi32::<23>(biased)) });
                p.mul(scale)
            }
        }

        impl Simd<f32> for Avx {
            #[inline(always)]
            fn splat(v: f32) -> Self {
                Self(unsafe { _mm256_set1_ps(v) })
            }
            #[inline(always)]
            fn load(a: &Lanes<f32>) -> Self {
                // SAFETY (and below): reads/writes exactly the eight floats of `a`.
                Self(unsafe { _mm256_loadu_ps(a.as_ptr()) })
            }
            #[inline(always)]
            fn store(self, a: &mut Lanes<f32>) {
                unsafe { _mm256_storeu_ps(a.as_mut_ptr(), self.0) }
            }
            #[inline(always)]
            fn add(self, o: Self) -> Self {
                Self(unsafe { _mm256_add_ps(self.0, o.0) })
            }
            #[inline(always)]
            fn sub(self, o: Self) -> Self {
                Self(unsafe { _mm256_sub_ps(self.0, o.0) })
            }
            #[inline(always)]
            fn mul(self, o: Self) -> Self {
                Self(unsafe { _mm256_mul_ps(self.0, o.0) })
            }
            #[inline(always)]
            fn div(self, o: Self) -> Self {
                Self(unsafe { _mm256_div_ps(self.0, o.0) })
            }
            #[inline(always)]
            fn relu(self) -> Self {
                // x > 0 ? x : 0, NaN -> 0: maxps returns its second operand (0) when unordered.
                Self(unsafe { _mm256_max_ps(self.0, _mm256_setzero_ps()) })
            }
            #[inline(always)]
            fn where_positive(self, a: Self) -> Self {
                Self(unsafe { _mm256_and_ps(self.0, _mm256_cmp_ps::<_CMP_GT_OQ>(a.0, _mm256_setzero_ps())) })
            }
            #[inline(always)]
            fn sigmoid(self) -> Self {
                let negated = Self(unsafe { _mm256_xor_ps(self.0, _mm256_set1_ps(-0.0)) });
                Self::splat(1.0).div(Self::splat(1.0).add(negated.exp()))
            }
            #[inline(always)]
            fn tanh(self) -> Self {
                let e = Self::splat(2.0).mul(self).exp();
                Self::splat(1.0).sub(Self::splat(2.0).div(e.add(Self::splat(1.0))))
            }
            #[inline(always)]
            fn is_zero(self) -> bool {
                unsafe { _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_EQ_OQ>(self.0, _mm256_setzero_ps())) == 0xff }
            }
        }
    }
}

pub(crate) use simd::Simd;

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
        // The sigmoid against 1 / (1 + e^-x) in f64 over [-30, 30], and its saturation.
        let mut worst_sigmoid = 0.0f64;
        for i in -3000..=3000 {
            let x = i as f32 * 0.01;
            let exact = 1.0 / (1.0 + (-(x as f64)).exp());
            worst_sigmoid = worst_sigmoid.max((<f32 as Real>::sigmoid(x) as f64 - exact).abs());
        }
        assert!(worst_sigmoid < 3e-7, "sigmoid absolute error {worst_sigmoid:e}");
        assert_eq!(<f32 as Real>::sigmoid(0.0), 0.5);
        let low = <f32 as Real>::sigmoid(-100.0);
        assert!((0.0..1e-30).contains(&low), "{low}");
        assert_eq!(<f32 as Real>::sigmoid(100.0), 1.0);
        assert!(fast_exp(f32::NAN).is_nan());
    }
}
