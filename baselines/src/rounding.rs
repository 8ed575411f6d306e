//! `floor` and `ceil` of `f64`, bit for bit the standard ones, inlined.
//!
//! The baseline x86-64 target has no rounding instruction (SSE4.1's `roundsd` is not in it), so
//! `f64::floor` and `f64::ceil` are calls into libm. The planner takes a few per call and the
//! adaptive bound one per window: 1.7% of a `dense-inflow` sweep was `ceil` alone and 1.3% of an
//! `inflow` sweep `floor` (perf).

/// From 2^52 up every double is an integer (and infinities and NaN are their own floor and
/// ceiling: `f64::floor` returns even a signalling NaN as it is, checked in the test).
const ALL_INTEGERS_FROM: f64 = 4_503_599_627_370_496.0;

/// `x.floor()`, bit for bit.
#[inline(always)]
pub fn floor(x: f64) -> f64 {
    if x.abs() < ALL_INTEGERS_FROM {
        let truncated = x as i64 as f64;
        let down = if truncated > x { truncated - 1.0 } else { truncated };
        // `-0.0` stays `-0.0`, as `f64::floor` has it.
        down.copysign(x)
    } else {
        x
    }
}

/// `x.ceil()`, bit for bit.
#[inline(always)]
pub fn ceil(x: f64) -> f64 {
    if x.abs() < ALL_INTEGERS_FROM {
        let truncated = x as i64 as f64;
        let up = if truncated < x { truncated + 1.0 } else { truncated };
        // `-0.5` rounds up to `-0.0`, as `f64::ceil` has it.
        up.copysign(x)
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Both are the standard functions to the bit: on any double (its bits drawn whole, so
        /// NaNs, infinities, zeros of both signs and subnormals come up), on signalling NaNs, and on
        /// values about the integers and halves where rounding is decided.
        #[test]
        fn floor_and_ceil_are_the_standard_ones_bit_for_bit(bits in any::<u64>(), k in -1e6f64..1e6, nudge in -4i64..=4) {
            let near = f64::from_bits((k.round() + 0.5 * (nudge % 2) as f64).to_bits().wrapping_add_signed(nudge));
            let edge = ALL_INTEGERS_FROM - 0.5;
            let signalling = [f64::from_bits(0x7FF0_0000_0000_0001), f64::from_bits(0xFFF0_0000_0000_0001)];
            for x in [f64::from_bits(bits), near, edge, -edge, ALL_INTEGERS_FROM, -0.0, 0.0, -0.5, 0.5, signalling[0], signalling[1]] {
                // Through `black_box`, so that `f64`'s side is computed at run time, not folded.
                let x = std::hint::black_box(x);
                prop_assert_eq!(floor(x).to_bits(), x.floor().to_bits(), "floor of {:e}", x);
                prop_assert_eq!(ceil(x).to_bits(), x.ceil().to_bits(), "ceil of {:e}", x);
            }
        }
    }
}
