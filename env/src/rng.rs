//! Per-episode random streams.
//!
//! Every episode owns its generators, derived from one `u64` seed, so an episode is a pure
//! function of `(config, seed, actions)` and results do not depend on the thread that ran it.
//! The scenario (initial conditions, driver parameters) and the dynamics (impulses, mode
//! switches) draw from two separate ChaCha8 streams of the same seed. The dynamics draw one
//! number per vehicle and step for the impulse and one per switch of a driver's hidden mode,
//! whose chain does not depend on the traffic, so every policy evaluated on a seed faces the
//! same noise realisation (common random numbers). Vehicles entering upstream during the
//! episode (inflow) draw from streams of their own ([`ENTRANT_STREAM_BASE`]).

use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Stream id of the draws that build the scenario at reset.
pub const SCENARIO_STREAM: u64 = 0;
/// Stream id of the draws made while the episode runs.
pub const DYNAMICS_STREAM: u64 = 1;
/// Stream id of the upstream inflow's arrival times (streams 2 and 3 belong to data
/// collection).
pub const INFLOW_STREAM: u64 = 4;
/// Stream id of the `j`-th inflow vehicle's own draws is `ENTRANT_STREAM_BASE + j`: its
/// speed, gap and driver when it arrives, then its impulses and mode switches. Its noise is a
/// function of its own life, not of when it entered, so the HDVs of the platoon drawn at reset
/// keep the dynamics stream to themselves whatever the inflow does.
pub const ENTRANT_STREAM_BASE: u64 = 1 << 32;

/// A seeded ChaCha8 stream with the few distributions the simulator needs.
#[derive(Clone)]
pub struct EpisodeRng {
    inner: ChaCha8Rng,
    /// The ziggurat's tables, looked up once here rather than at every draw.
    table: &'static Ziggurat,
}

impl std::fmt::Debug for EpisodeRng {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeRng")
            .field("inner", &self.inner)
            .finish_non_exhaustive()
    }
}

/// A uniform on `[0, 1)` that is a pure function of `(seed, a, b, c)` (SplitMix64 of their
/// mix): randomness for events whose occurrence depends on the traffic (an alerted driver's
/// mode switch), drawn without touching the episode's streams, so every other draw of the
/// episode stays the same whatever the policy does.
#[inline]
pub fn counter_uniform(seed: u64, a: u64, b: u64, c: u64) -> f64 {
    let mut z =
        seed ^ a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b.wrapping_mul(0xd1b5_4a32_d192_ed03) ^ c.rotate_left(47);
    for _ in 0..2 {
        z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
    }
    (z >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Failures before the first success of a Bernoulli(`p`) sequence from one uniform `u` (see
/// [`EpisodeRng::failures_before_success`]).
#[inline]
pub fn geometric_from_uniform(p: f64, u: f64) -> u32 {
    if p <= 0.0 {
        return u32::MAX;
    }
    if p >= 1.0 {
        return 0;
    }
    ((1.0 - u).ln() / (1.0 - p).ln()).floor() as u32
}

/// The draws below which `x % span` is exactly uniform on `0..span` (the largest multiple of
/// `span` that fits).
#[inline]
fn rejection_zone(span: u64) -> u64 {
    u64::MAX - (u64::MAX % span)
}

/// Uniform integers in `lo..=hi` made as [`EpisodeRng::int_inclusive`] makes them, value for
/// value from the same stream, with its two divisions (the rejection zone's and the
/// remainder's) done once for the range: for many draws of one range, a bootstrap's resamples
/// say, where the remainder's division was most of the time.
///
/// The remainder is Lemire, Kaser and Kurz's direct computation ("Faster remainder by direct
/// computation", 2019, Theorem 1): with `c = ceil(2^128 / span)`, `x % span` is the high 128
/// bits of `((c x) mod 2^128) span` for every 64-bit `x` and `span`: four multiplications.
#[derive(Clone, Copy, Debug)]
pub struct IntSampler {
    lo: usize,
    span: u64,
    zone: u64,
    /// `ceil(2^128 / span)` modulo 2^128 (0 for a span of 1, whose remainders are 0).
    inverse: u128,
}

impl IntSampler {
    /// Draws in `lo..=hi` (`lo <= hi`).
    pub fn new(lo: usize, hi: usize) -> Self {
        let span = (hi - lo + 1) as u64;
        Self {
            lo,
            span,
            zone: rejection_zone(span),
            // `u128::MAX / span + 1` is the ceiling for every span above 1 (powers of two
            // included); for 1 it wraps to 0, which gives remainder 0.
            inverse: (u128::MAX / span as u128).wrapping_add(1),
        }
    }

    /// `x % span`, without a division.
    #[inline(always)]
    pub fn remainder(&self, x: u64) -> u64 {
        let low = self.inverse.wrapping_mul(x as u128);
        let (low_lo, low_hi) = (low as u64 as u128, (low >> 64) as u64 as u128);
        let span = self.span as u128;
        // The high 128 bits of the 192-bit `low * span`, of which only the top 64 are nonzero.
        ((low_hi * span + ((low_lo * span) >> 64)) >> 64) as u64
    }

    /// The next draw of `rng` in the range: what `rng.int_inclusive(lo, hi)` would return.
    #[inline]
    pub fn draw(&self, rng: &mut EpisodeRng) -> usize {
        self.lo + rng.draw_in_zone(self.zone, |x| self.remainder(x)) as usize
    }
}

impl EpisodeRng {
    /// Stream `stream` of episode `seed`.
    pub fn new(seed: u64, stream: u64) -> Self {
        let mut inner = ChaCha8Rng::seed_from_u64(seed);
        inner.set_stream(stream);
        Self {
            inner,
            table: ziggurat(),
        }
    }

    /// Uniform on `[0, 1)` with 53 random bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.inner.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform on `[lo, hi)`; `lo` when the interval is empty.
    #[inline]
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in `lo..=hi`.
    pub fn int_inclusive(&mut self, lo: usize, hi: usize) -> usize {
        let span = (hi - lo + 1) as u64;
        lo + self.draw_in_zone(rejection_zone(span), |x| x % span) as usize
    }

    /// `rem` of the first draw below `zone`: rejection sampling keeps the draw exactly uniform.
    #[inline(always)]
    fn draw_in_zone(&mut self, zone: u64, rem: impl Fn(u64) -> u64) -> u64 {
        loop {
            let x = self.inner.next_u64();
            if x < zone {
                return rem(x);
            }
        }
    }

    /// `true` with probability `p`.
    #[inline]
    pub fn bernoulli(&mut self, p: f64) -> bool {
        self.uniform() < p
    }

    /// Standard normal by the ziggurat method (Marsaglia and Tsang, 128 layers): one 64-bit
    /// draw and a table comparison in about 99% of calls; the wedges and the tail fall back to
    /// exact rejection steps.
    #[inline]
    pub fn normal(&mut self) -> f64 {
        let bits = self.inner.next_u64();
        // Layer from bits 0-6, sign from bit 7, position from the top 53 bits.
        self.ziggurat(bits, (bits >> 11) as f64 * TWO_POW_M53)
    }

    /// A standard normal from one 32-bit draw in about 99% of calls (the simulator's impulse,
    /// one per vehicle and step): layer from bits 0-6, sign from bit 7 and a 24-bit position,
    /// so the values inside a layer are spaced `2^-24` of its width (below `3e-7`), far below
    /// anything the dynamics can feel; the tail and the wedges are exact as in [`Self::normal`].
    #[inline]
    pub fn normal_from_u32(&mut self) -> f64 {
        let bits = self.inner.next_u32();
        let layer_and_sign = (bits & 0xff) as usize;
        let layer = layer_and_sign & 0x7f;
        let position = bits >> 8;
        // Marsaglia and Tsang's integer test: the same acceptance as `position 2^-24 x[i] <
        // x[i+1]` (the thresholds are found from that very expression), and the same value, as
        // scaling by 2^-24 is exact.
        if position < self.table.inside_u24[layer] {
            return f64::from(position) * self.table.signed_width_u24[layer_and_sign];
        }
        let x = f64::from(position) * TWO_POW_M24 * self.table.x[layer];
        let sign = u64::from(bits & 0x80) << 56;
        f64::from_bits(self.ziggurat_edge(layer, x).to_bits() | sign)
    }

    /// The number of failures before the first success in Bernoulli(`p`) trials (geometric on
    /// `0, 1, 2, ...`, mean `(1 - p) / p`), by inversion; `u32::MAX` when `p = 0` (never).
    /// A two-state chain that switches with probability `p` per step stays this many steps
    /// before its next switch, so drawing it once per switch replaces a uniform per step.
    pub fn failures_before_success(&mut self, p: f64) -> u32 {
        if p <= 0.0 {
            return u32::MAX;
        }
        if p >= 1.0 {
            return 0;
        }
        // ln(1 - U) over ln(1 - p), U on [0, 1): P(K >= k) = (1 - p)^k exactly; `as`
        // saturates, so a huge k becomes u32::MAX (never within any run).
        geometric_from_uniform(p, self.uniform())
    }

    /// The ziggurat step for the layer in bits 0-6 of `bits`, the sign in bit 7 and the uniform
    /// position `u`. The sign is set as a bit: a branch on it would be mispredicted half the time.
    #[inline]
    fn ziggurat(&mut self, bits: u64, u: f64) -> f64 {
        let i = (bits & 0x7f) as usize;
        let sign = (bits & 0x80) << 56;
        let x = u * self.table.x[i];
        if x < self.table.x[i + 1] {
            // Inside the rectangle under the next layer (99% of draws); x >= 0, so the sign bit
            // alone makes it negative.
            return f64::from_bits(x.to_bits() | sign);
        }
        f64::from_bits(self.ziggurat_edge(i, x).to_bits() | sign)
    }

    /// The rare rest of the ziggurat step for layer `i` and candidate `x >= 0`: the tail, the
    /// wedge, or a fresh start with [`EpisodeRng::normal`], whose bits are independent of
    /// everything drawn so far. Returns `|z|`. Out of line, so the hot loop stays small.
    #[cold]
    #[inline(never)]
    fn ziggurat_edge(&mut self, i: usize, x: f64) -> f64 {
        if i == 0 {
            // Tail beyond R: Marsaglia's exact tail method.
            loop {
                let a = -(1.0 - self.uniform()).ln() / ZIGGURAT_R;
                let b = -(1.0 - self.uniform()).ln();
                if 2.0 * b > a * a {
                    return ZIGGURAT_R + a;
                }
            }
        }
        // Wedge: accept with the density's height.
        let z = self.table;
        let y = z.f[i + 1] + self.uniform() * (z.f[i] - z.f[i + 1]);
        if y < (-0.5 * x * x).exp() {
            return x;
        }
        self.normal().abs()
    }
}

const TWO_POW_M53: f64 = 1.0 / (1u64 << 53) as f64;
const TWO_POW_M24: f64 = 1.0 / (1u64 << 24) as f64;

/// Right edge of the base layer of the 128-layer ziggurat for the half-normal density.
const ZIGGURAT_R: f64 = 3.442619855899;
/// Area of each layer.
const ZIGGURAT_V: f64 = 9.91256303526217e-3;

struct Ziggurat {
    /// Layer edges `x[0] = V / f(R)` (the base layer's equivalent width), `x[1] = R`, ...,
    /// `x[128] = 0`.
    x: [f64; 129],
    /// Density `exp(-x²/2)` at the edges.
    f: [f64; 129],
    /// For a 24-bit position `u` in layer `i`: `u < inside_u24[i]` exactly when
    /// `u 2^-24 x[i] < x[i+1]` (inside the rectangle under the next layer).
    inside_u24: [u32; 128],
    /// `x[i] 2^-24` with the sign of bit 7: index `i | sign << 7`.
    signed_width_u24: [f64; 256],
}

fn ziggurat() -> &'static Ziggurat {
    static TABLE: std::sync::OnceLock<Ziggurat> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let density = |x: f64| (-0.5 * x * x).exp();
        let mut x = [0.0; 129];
        let mut f = [0.0; 129];
        x[0] = ZIGGURAT_V / density(ZIGGURAT_R);
        x[1] = ZIGGURAT_R;
        for i in 2..128 {
            x[i] = (-2.0 * (ZIGGURAT_V / x[i - 1] + density(x[i - 1])).ln()).sqrt();
        }
        x[128] = 0.0;
        for i in 0..129 {
            f[i] = density(x[i]);
        }
        f[0] = density(ZIGGURAT_R).min(1.0);
        let mut inside_u24 = [0u32; 128];
        let mut signed_width_u24 = [0.0; 256];
        for i in 0..128 {
            // The smallest position outside the rectangle, by bisection on the float test itself.
            let outside = |u: u32| f64::from(u) * TWO_POW_M24 * x[i] >= x[i + 1];
            let (mut lo, mut hi) = (0u32, 1u32 << 24); // outside(hi) holds: hi 2^-24 = 1 >= x[i+1]/x[i]
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if outside(mid) {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            inside_u24[i] = lo;
            signed_width_u24[i] = x[i] * TWO_POW_M24;
            signed_width_u24[i | 0x80] = -x[i] * TWO_POW_M24;
        }
        Ziggurat {
            x,
            f,
            inside_u24,
            signed_width_u24,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_same_numbers() {
        let mut a = EpisodeRng::new(7, DYNAMICS_STREAM);
        let mut b = EpisodeRng::new(7, DYNAMICS_STREAM);
        for _ in 0..100 {
            assert_eq!(a.normal().to_bits(), b.normal().to_bits());
        }
        let mut c = EpisodeRng::new(7, SCENARIO_STREAM);
        assert_ne!(a.uniform(), c.uniform());
    }

    #[test]
    fn normal_has_unit_moments() {
        let mut rng = EpisodeRng::new(1, 0);
        let n = 200_000;
        let (mut s1, mut s2, mut s4) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let z = rng.normal();
            s1 += z;
            s2 += z * z;
            s4 += z * z * z * z;
        }
        let nf = n as f64;
        assert!((s1 / nf).abs() < 0.01, "mean {}", s1 / nf);
        assert!((s2 / nf - 1.0).abs() < 0.02, "variance {}", s2 / nf);
        assert!((s4 / nf - 3.0).abs() < 0.1, "kurtosis {}", s4 / nf);
    }

    /// The normal's CDF at a few points, against exact values (200,000 draws: standard error
    /// about 0.001).
    #[test]
    fn normal_matches_the_cdf_and_its_tails() {
        let mut rng = EpisodeRng::new(5, 0);
        let n = 400_000;
        // Both samplers: every other draw from each.
        let draws: Vec<f64> = (0..n)
            .map(|k| {
                if k % 2 == 0 {
                    rng.normal()
                } else {
                    rng.normal_from_u32()
                }
            })
            .collect();
        for (x, cdf) in [
            (-2.0, 0.022750131948179),
            (-1.0, 0.158655253931457),
            (0.0, 0.5),
            (0.5, 0.691462461274013),
            (1.5, 0.933192798731142),
            (3.5, 0.999767370920964),
        ] {
            let frac = draws.iter().filter(|&&z| z < x).count() as f64 / n as f64;
            assert!((frac - cdf).abs() < 0.003, "P(Z < {x}) = {frac}, expected {cdf}");
        }
        // The tail beyond R = 3.44 is reached: P(|Z| > R) = 5.8e-4, about 230 of 400,000.
        let tail = draws.iter().filter(|z| z.abs() > 3.442619855899).count();
        assert!((170..300).contains(&tail), "tail count {tail}");
    }

    /// The integer acceptance test and the signed widths give, bit for bit, what the float
    /// ziggurat step gives for the same 32 bits.
    #[test]
    fn the_integer_ziggurat_test_is_the_float_one() {
        let mut a = EpisodeRng::new(21, DYNAMICS_STREAM);
        for _ in 0..200_000 {
            // `b` reads the same 32 bits and then goes on like `a` (rejections draw more).
            let mut b = a.clone();
            let bits = u64::from(b.inner.next_u32());
            let fast = a.normal_from_u32();
            let slow = b.ziggurat(bits, (bits >> 8) as f64 * TWO_POW_M24);
            assert_eq!(fast.to_bits(), slow.to_bits(), "bits {bits:#x}");
        }
        // Every threshold sits exactly at the float test's boundary.
        let z = ziggurat();
        for i in 0..128 {
            let k = z.inside_u24[i];
            assert!(
                k == 0 || f64::from(k - 1) * TWO_POW_M24 * z.x[i] < z.x[i + 1],
                "layer {i}"
            );
            assert!(
                k == 1 << 24 || f64::from(k) * TWO_POW_M24 * z.x[i] >= z.x[i + 1],
                "layer {i}"
            );
        }
    }

    #[test]
    fn the_32_bit_normal_has_unit_moments_and_uncorrelated_draws() {
        let mut rng = EpisodeRng::new(11, DYNAMICS_STREAM);
        let n = 400_000;
        let draws: Vec<f64> = (0..n).map(|_| rng.normal_from_u32()).collect();
        let nf = n as f64;
        let mean = draws.iter().sum::<f64>() / nf;
        let var = draws.iter().map(|z| z * z).sum::<f64>() / nf;
        let kurt = draws.iter().map(|z| z.powi(4)).sum::<f64>() / nf;
        assert!(mean.abs() < 0.008, "mean {mean}");
        assert!((var - 1.0).abs() < 0.015, "variance {var}");
        assert!((kurt - 3.0).abs() < 0.08, "kurtosis {kurt}");
        let lag = draws.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / nf;
        assert!(lag.abs() < 0.008, "lag correlation {lag}");
    }

    /// P(K = 0) = p, P(K >= k) = (1 - p)^k and the mean (1 - p) / p, within 5 standard errors.
    #[test]
    fn failures_before_success_is_geometric() {
        let mut rng = EpisodeRng::new(13, DYNAMICS_STREAM);
        for p in [0.01, 0.05, 0.5] {
            let n = 200_000;
            let draws: Vec<u32> = (0..n).map(|_| rng.failures_before_success(p)).collect();
            let nf = n as f64;
            for k in [0u32, 1, 10, 50] {
                let expected = (1.0 - p).powi(k as i32);
                let frac = draws.iter().filter(|&&d| d >= k).count() as f64 / nf;
                let se = (expected * (1.0 - expected) / nf).sqrt().max(1e-9);
                assert!(
                    (frac - expected).abs() < 5.0 * se,
                    "p {p}: P(K >= {k}) = {frac}, expected {expected}"
                );
            }
            let mean = draws.iter().map(|&d| d as f64).sum::<f64>() / nf;
            let expected = (1.0 - p) / p;
            let se = ((1.0 - p) / (p * p) / nf).sqrt();
            assert!(
                (mean - expected).abs() < 5.0 * se,
                "p {p}: mean {mean}, expected {expected}"
            );
        }
        assert_eq!(rng.failures_before_success(0.0), u32::MAX);
        assert_eq!(rng.failures_before_success(1.0), 0);
    }

    proptest::proptest! {
        /// The sampler's remainder is `%` for any draw and span (spans of every size, 1 and the
        /// powers of two among them), and its draws are `int_inclusive`'s, value for value.
        #[test]
        fn the_sampler_draws_what_int_inclusive_draws(
            x in proptest::prelude::any::<u64>(),
            bits in 0u32..64,
            low in proptest::prelude::any::<u64>(),
            lo in 0usize..1000,
            seed in proptest::prelude::any::<u64>(),
        ) {
            for span in [(low >> bits).max(1), 1 << bits, u64::MAX, u64::MAX - 1, 1, 2, 3, 1000] {
                let sampler = IntSampler::new(0, (span - 1) as usize);
                proptest::prop_assert_eq!(sampler.remainder(x), x % span, "span {}", span);
                proptest::prop_assert_eq!(sampler.remainder(u64::MAX), u64::MAX % span, "span {}", span);
            }
            let hi = lo + (low % 5000) as usize;
            let (mut a, mut b) = (EpisodeRng::new(seed, 7), EpisodeRng::new(seed, 7));
            let sampler = IntSampler::new(lo, hi);
            for _ in 0..100 {
                proptest::prop_assert_eq!(sampler.draw(&mut a), b.int_inclusive(lo, hi));
            }
        }
    }

    #[test]
    fn int_inclusive_covers_range_uniformly() {
        let mut rng = EpisodeRng::new(3, 0);
        let mut counts = [0usize; 6];
        for _ in 0..60_000 {
            counts[rng.int_inclusive(3, 8) - 3] += 1;
        }
        for c in counts {
            assert!((9_400..10_600).contains(&c), "{counts:?}");
        }
    }

    #[test]
    fn counter_uniforms_are_uniform_and_differ_by_every_input() {
        // 100,000 draws over a grid of (hdv, step, k): ten bins within 5 standard errors.
        let mut bins = [0usize; 10];
        let mut n = 0;
        for hdv in 0..10u64 {
            for step in 0..5000u64 {
                for k in 0..2u64 {
                    let u = counter_uniform(42, hdv, step, k);
                    assert!((0.0..1.0).contains(&u));
                    bins[(u * 10.0) as usize] += 1;
                    n += 1;
                }
            }
        }
        let expected = n as f64 / 10.0;
        let se = (expected * 0.9).sqrt();
        for b in bins {
            assert!((b as f64 - expected).abs() < 5.0 * se, "{bins:?}");
        }
        let u = counter_uniform(1, 2, 3, 4);
        for other in [
            counter_uniform(0, 2, 3, 4),
            counter_uniform(1, 3, 3, 4),
            counter_uniform(1, 2, 4, 4),
            counter_uniform(1, 2, 3, 5),
        ] {
            assert_ne!(u, other);
        }
        assert_eq!(u, counter_uniform(1, 2, 3, 4), "a pure function");
    }
}
