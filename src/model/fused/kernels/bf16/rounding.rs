//! bf16 rounding: f32 -> bf16 to nearest, ties to even, as PyTorch's and OpenVINO's casts
//! round; the `hi + lo` split of an f32 value into two bf16 parts; and the pairs of bf16
//! values the tile layouts hold, with their AVX-512 form (the same bits, 16 lanes at a
//! time).

/// `x` rounded to bf16 (nearest, ties to even), as the upper half of its f32 bits. NaNs
/// stay NaNs (quieted); infinities and values that round past the largest bf16 become
/// infinities.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16;
    let nan = (b >> 16) | 0x40;
    (if x.is_nan() { nan } else { rounded }) as u16
}

/// `x` rounded to bf16 and widened back to f32 (exactly).
#[inline(always)]
pub fn round_bf16(x: f32) -> f32 {
    f32::from_bits((bf16_bits(x) as u32) << 16)
}

/// Which bf16 part of an f32 value an operand section holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Part {
    /// `hi(x)`: `x` rounded to bf16.
    Hi,
    /// `lo(x)`: the rounding error `x - hi(x)` (exact in f32), itself rounded to bf16.
    Lo,
}

impl Part {
    /// This part of `x`, in bf16 bits.
    #[inline(always)]
    pub(super) fn bits(self, x: f32) -> u16 {
        match self {
            Part::Hi => bf16_bits(x),
            Part::Lo => bf16_bits(x - round_bf16(x)),
        }
    }

    /// This part of `x`, widened to f32 (exactly).
    #[inline(always)]
    pub(super) fn of(self, x: f32) -> f32 {
        f32::from_bits((self.bits(x) as u32) << 16)
    }
}

/// Two bf16 values as one 32-bit pair, `lo` in the low half (the VNNI order).
#[inline(always)]
pub(super) fn pair(part: Part, lo: f32, hi: f32) -> u32 {
    part.bits(lo) as u32 | (part.bits(hi) as u32) << 16
}

/// The vector form of the packing's conversions (AVX-512F and BW, which every AMX CPU
/// has): the same bits as [`Part::bits`] and [`pair`], 16 lanes at a time.
#[cfg(target_arch = "x86_64")]
pub(super) mod vector {
    use super::Part;
    use std::arch::x86_64::*;

    /// Per lane, the f32 bits whose upper half is `x` in bf16 ([`super::bf16_bits`]:
    /// round to nearest even, NaNs quieted).
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn round(x: __m512) -> __m512i {
        let b = _mm512_castps_si512(x);
        let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(b), _mm512_set1_epi32(1));
        let r = _mm512_add_epi32(b, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff)));
        let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(x, x);
        let quiet = _mm512_or_si512(b, _mm512_set1_epi32(0x0040_0000));
        _mm512_mask_blend_epi32(nan, r, quiet)
    }

    /// [`round`] of `part(x)`.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn rounded(x: __m512, part: Part) -> __m512i {
        // SAFETY: the same features as this function's.
        let hi = unsafe { round(x) };
        match part {
            Part::Hi => hi,
            Part::Lo => {
                let mask = _mm512_set1_epi32(0xffff_0000u32 as i32);
                let hi_f = _mm512_castsi512_ps(_mm512_and_si512(hi, mask));
                // SAFETY: as above.
                unsafe { round(_mm512_sub_ps(x, hi_f)) }
            }
        }
    }

    /// `dst[j] = pair(part, lo[j], hi[j])` for 16 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX-512F and AVX-512BW.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn pairs_of_rows(dst: &mut [u32; 16], lo: &[f32; 16], hi: &[f32; 16], part: Part) {
        // SAFETY: the arrays hold 16 lanes each; unaligned loads and stores.
        unsafe {
            let a = rounded(_mm512_loadu_ps(lo.as_ptr()), part);
            let b = rounded(_mm512_loadu_ps(hi.as_ptr()), part);
            let v = _mm512_or_si512(
                _mm512_srli_epi32::<16>(a),
                _mm512_and_si512(b, _mm512_set1_epi32(0xffff_0000u32 as i32)),
            );
            _mm512_storeu_si512(dst.as_mut_ptr().cast(), v);
        }
    }

    /// `dst[q] = pair(part, src[2q], src[2q + 1])` for 16 pairs.
    ///
    /// # Safety
    /// The CPU must have AVX-512F and AVX-512BW.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn pairs_of_row(dst: &mut [u32; 16], src: &[f32; 32], part: Part) {
        // SAFETY: `src` holds 32 lanes, `dst` 16; unaligned loads and stores. The
        // permutation takes the upper 16-bit half of every 32-bit lane of `a` then `b`.
        unsafe {
            let a = rounded(_mm512_loadu_ps(src.as_ptr()), part);
            let b = rounded(_mm512_loadu_ps(src.as_ptr().add(16)), part);
            let idx: [i16; 32] = std::array::from_fn(|j| (2 * j + 1) as i16);
            let idx = _mm512_loadu_si512(idx.as_ptr().cast());
            let v = _mm512_permutex2var_epi16(a, idx, b);
            _mm512_storeu_si512(dst.as_mut_ptr().cast(), v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                let h = (i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8;
                (h % 20001) as f32 / 10000.0 - 1.0
            })
            .collect()
    }

    /// Against the `half` crate's conversion, including ties, the largest values and NaN.
    #[test]
    fn rounding_is_nearest_even() {
        let mut xs = data(10000, 3);
        xs.extend([
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            -1.0 - 1.0 / 256.0,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            0.0,
            -0.0,
            1e-40,
            3.0e38,
        ]);
        for x in xs {
            assert_eq!(bf16_bits(x), half::bf16::from_f32(x).to_bits(), "{x}");
        }
        assert_eq!(round_bf16(1.0 + 1.0 / 256.0), 1.0);
        assert_eq!(round_bf16(1.0 + 3.0 / 256.0), 1.0 + 1.0 / 64.0);
        assert!(round_bf16(f32::NAN).is_nan());
        // hi + lo carries 16 significant bits: within 2^-16 of x (relative).
        for x in data(1000, 5) {
            let (hi, lo) = (Part::Hi.of(x), Part::Lo.of(x));
            assert!(((hi + lo) - x).abs() <= x.abs() * 2f32.powi(-16), "{x}");
        }
    }
}
