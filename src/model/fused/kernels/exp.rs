//! `e^x` in f32 as a polynomial, so that the loops of softmax and sigmoid vectorise.

/// `e^x` in f32 without a library call, so that loops over it vectorise (softmax and
/// sigmoid evaluate ~9 million of them per N = 2000 forward pass). Cody and Waite's
/// reduction `x = n ln 2 + r`, `|r| <= ln 2 / 2`, and Cephes' degree-6 polynomial for
/// `e^r`; within 2 ulp of the exact value (tested). Below `ln(2^-126)` it returns 0 and
/// above 88.37 infinity, where the exact result is a subnormal or within 1.4x of
/// `f32::MAX`: in a softmax (arguments <= 0) and a sigmoid those are the same answer.
/// f64 keeps the library's `exp`, which its 1e-9 parity with PyTorch is measured against.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LO: f32 = -87.336_55;
    const HI: f32 = 88.37;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(LO, HI);
    let t = xc * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.500_000_06;
    let y = p * (r * r) + r + 1.0;
    // 2^n from the integer in t's low mantissa bits (a float-to-int cast would not
    // vectorise: Rust's saturating `as` is per lane).
    let two_n = f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23);
    let e = y * two_n;
    if x < LO {
        0.0
    } else if x > HI {
        f32::INFINITY
    } else {
        e
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in units in the last place between two finite positive f32.
    fn ulps(a: f32, b: f32) -> u32 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn exp_f32_is_within_two_ulp_of_the_exact_value() {
        let (lo, hi) = (-87.336_55f32, 88.37f32);
        let steps = 1 << 21;
        let mut worst = (0, 0.0f32);
        for i in 0..=steps {
            let x = lo + (hi - lo) * (i as f32 / steps as f32);
            let exact = (x as f64).exp() as f32;
            let d = ulps(exp_f32(x), exact);
            if d > worst.0 {
                worst = (d, x);
            }
        }
        assert!(worst.0 <= 2, "{} ulp at x = {}", worst.0, worst.1);
        assert_eq!(exp_f32(0.0), 1.0);
        assert_eq!(exp_f32(-1000.0), 0.0);
        assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_f32(100.0), f32::INFINITY);
    }
}
