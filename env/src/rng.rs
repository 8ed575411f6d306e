//! Per-episode random streams.
//!
//! Every episode owns its generators, derived from one `u64` seed, so an episode is a pure
//! function of `(config, seed, actions)` and results do not depend on the thread that ran it.
//! The scenario (initial conditions, driver parameters) and the dynamics (impulses, mode
//! switches) draw from two separate ChaCha8 streams of the same seed; the dynamics draw a fixed
//! number of numbers per vehicle and step, so every policy evaluated on a seed faces the same
//! noise realisation (common random numbers).

use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Stream id of the draws that build the scenario at reset.
pub const SCENARIO_STREAM: u64 = 0;
/// Stream id of the draws made while the episode runs.
pub const DYNAMICS_STREAM: u64 = 1;

/// A seeded ChaCha8 stream with the few distributions the simulator needs.
#[derive(Clone, Debug)]
pub struct EpisodeRng {
    inner: ChaCha8Rng,
    spare_normal: Option<f64>,
}

impl EpisodeRng {
    /// Stream `stream` of episode `seed`.
    pub fn new(seed: u64, stream: u64) -> Self {
        let mut inner = ChaCha8Rng::seed_from_u64(seed);
        inner.set_stream(stream);
        Self {
            inner,
            spare_normal: None,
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
        // Rejection sampling keeps the draw exactly uniform.
        let zone = u64::MAX - (u64::MAX % span);
        loop {
            let x = self.inner.next_u64();
            if x < zone {
                return lo + (x % span) as usize;
            }
        }
    }

    /// `true` with probability `p`.
    #[inline]
    pub fn bernoulli(&mut self, p: f64) -> bool {
        self.uniform() < p
    }

    /// Standard normal by Marsaglia's polar method: one logarithm and one square root per
    /// pair, no trigonometry; the second value of each pair is kept for the next call.
    #[inline]
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        loop {
            let x = 2.0 * self.uniform() - 1.0;
            let y = 2.0 * self.uniform() - 1.0;
            let s = x * x + y * y;
            if s > 0.0 && s < 1.0 {
                let factor = (-2.0 * s.ln() / s).sqrt();
                self.spare_normal = Some(y * factor);
                return x * factor;
            }
        }
    }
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
}
