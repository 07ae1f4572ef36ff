//! Matrix products with bf16 operands and f32 accumulation: on Intel AMX tiles where the
//! CPU and the operating system provide them (`tdpbf16ps`), and otherwise as a portable
//! emulation that rounds both operands to bf16 and multiplies them in f32 through the
//! ordinary product. A product of two bf16 values is exact in f32 (8 + 8 significant bits),
//! so the two kernels compute the same sums of the same exact terms and differ only in the
//! order of the f32 additions.
//!
//! Rounding is to nearest, ties to even, as PyTorch's and OpenVINO's f32 -> bf16 casts
//! round. The weights are rounded and laid out once, at load ([`Bf16Weight`]); the
//! activations are rounded as they are packed, inside each product.
//!
//! Layouts (all zero-padded; a tile is 16 rows of 64 bytes, read at any row stride):
//! - weights, packed at load as whole tiles, 1 KiB each, contiguous: as a left operand
//!   `W [O, I]`, tile `(mb, kb)` holds rows `16 mb ..`, columns `32 kb ..`, row-major; as a
//!   right operand `W^T [I, O]`, in the pair-interleaved (VNNI) layout `tdpbf16ps` reads:
//!   tile `(nb, kb)` row `p` holds, for the 16 columns `16 nb ..`, the pairs
//!   `(W^T[32 kb + 2p, n], W^T[32 kb + 2p + 1, n])`. Tiles are ordered `mb`- (`nb`-)
//!   major, `O` padded to a multiple of 32.
//! - activations, converted inside each product in one streaming pass: as a right operand,
//!   row `p` holds the pairs of rows `2p, 2p + 1` across all columns (the VNNI layout, a
//!   tile is 16 of its rows at the matrix's stride); as a left operand, the pairs of
//!   consecutive columns, row by row. Converting tile by tile instead read the f32
//!   activation in 512-byte pieces of far-apart rows and was bound by cache misses.
//!
//! Three terms (`Terms::Three`) split each operand into `hi + lo`; each operand then has
//! sections along `K`, and a product is one or two sweeps of the micro-kernel over them.

use rayon::prelude::*;

use super::mat::View;
use super::matmul::matmul_into_with;
use super::param::Real;
use super::scratch::Scratch;
use super::simd::simd;

/// Which kernel computes the bf16 products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Kernel {
    /// Intel AMX tiles (`tdpbf16ps`), f32 accumulation.
    Amx,
    /// Operands rounded to bf16, products in f32 through the ordinary matrix product: the
    /// same values as [`Bf16Kernel::Amx`] up to the order of the f32 additions, on any CPU.
    Emulated,
}

impl Bf16Kernel {
    /// AMX where this CPU has AMX-BF16 and AMX-TILE and the operating system granted the
    /// tile state, the emulation otherwise.
    pub fn best() -> Self {
        if amx_available() {
            Bf16Kernel::Amx
        } else {
            Bf16Kernel::Emulated
        }
    }
}

thread_local! {
    /// The kernel for which the convolutions built on this thread prepare bf16 weights
    /// (`None`: f32 products), set by [`with_bf16_weights`] for the time of a load.
    static LOADING: std::cell::Cell<Option<(Bf16Kernel, Terms)>> =
        const { std::cell::Cell::new(None) };
}

/// Runs `build` (the construction of a network) so that every weight matrix it loads is
/// also prepared for bf16 products by `kernel` with `terms` (`None`: f32 products only,
/// the default). The setting covers this thread for the time of the call; construction
/// is sequential.
pub fn with_bf16_weights<R>(bf16: Option<(Bf16Kernel, Terms)>, build: impl FnOnce() -> R) -> R {
    struct Restore(Option<(Bf16Kernel, Terms)>);
    impl Drop for Restore {
        fn drop(&mut self) {
            LOADING.set(self.0);
        }
    }
    let _restore = Restore(LOADING.replace(bf16));
    build()
}

/// The kernel and terms set by an enclosing [`with_bf16_weights`], if any.
pub fn bf16_weights_kernel() -> Option<(Bf16Kernel, Terms)> {
    LOADING.get()
}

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
enum Part {
    /// `hi(x)`: `x` rounded to bf16.
    Hi,
    /// `lo(x)`: the rounding error `x - hi(x)` (exact in f32), itself rounded to bf16.
    Lo,
}

impl Part {
    /// This part of `x`, in bf16 bits.
    #[inline(always)]
    fn bits(self, x: f32) -> u16 {
        match self {
            Part::Hi => bf16_bits(x),
            Part::Lo => bf16_bits(x - round_bf16(x)),
        }
    }

    /// This part of `x`, widened to f32 (exactly).
    #[inline(always)]
    fn of(self, x: f32) -> f32 {
        f32::from_bits((self.bits(x) as u32) << 16)
    }
}

/// How many bf16 products stand for one f32 product.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Terms {
    /// `hi(a) hi(b)`: both operands rounded to bf16 (8 significant bits).
    One,
    /// `hi(a) hi(b) + hi(a) lo(b) + lo(a) hi(b)`: each operand as the sum of two bf16
    /// values (16 significant bits), the product's terms down to `2^-16` of it; the
    /// dropped `lo(a) lo(b)` is below `2^-16` of the product.
    Three,
}

impl Terms {
    /// The parts of the left and of the right operand, section by section along `K`: the
    /// product is the sum over sections of `part_a(A) part_b(B)`.
    fn parts(self) -> (&'static [Part], &'static [Part]) {
        match self {
            Terms::One => (&[Part::Hi], &[Part::Hi]),
            Terms::Three => (
                &[Part::Hi, Part::Hi, Part::Lo],
                &[Part::Hi, Part::Lo, Part::Hi],
            ),
        }
    }
}

impl Terms {
    /// The AMX layout of the same terms: the weight's sections, the activation's
    /// sections, and the sweeps along `K` as `(first weight section, sections)`, each
    /// sweep pairing weight sections from its first with the activation's from section 0.
    /// Three terms convert `hi(x)` once: `[hi(w), hi(w)] . [hi(x), lo(x)]`, then
    /// `[lo(w)] . [hi(x)]`.
    fn tile_parts(self) -> (&'static [Part], &'static [Part], &'static [(usize, usize)]) {
        match self {
            Terms::One => (&[Part::Hi], &[Part::Hi], &[(0, 1)]),
            Terms::Three => (
                &[Part::Hi, Part::Hi, Part::Lo],
                &[Part::Hi, Part::Lo],
                &[(0, 2), (2, 1)],
            ),
        }
    }
}

/// Two bf16 values as one 32-bit pair, `lo` in the low half (the VNNI order).
#[inline(always)]
fn pair(part: Part, lo: f32, hi: f32) -> u32 {
    part.bits(lo) as u32 | (part.bits(hi) as u32) << 16
}

/// The vector form of the packing's conversions (AVX-512F and BW, which every AMX CPU
/// has): the same bits as [`Part::bits`] and [`pair`], 16 lanes at a time.
#[cfg(target_arch = "x86_64")]
mod vector {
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

/// Whether the vector conversions can run (detected once).
fn has_avx512bw() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

const TILE_ROWS: usize = 16;
/// bf16 values per tile row (64 bytes).
const TILE_K: usize = 32;
/// u32 pairs per tile (16 rows of 16 pairs).
const TILE_PAIRS: usize = 256;
/// The micro-kernel's output block: 2 x 2 tiles.
const BLOCK: usize = 32;

fn round_up(v: usize, to: usize) -> usize {
    v.div_ceil(to) * to
}

/// Tile blocks along `K` of one operand section.
fn k_blocks_of(k: usize) -> usize {
    k.div_ceil(TILE_K).max(1)
}

/// Packs the strided left operand `a [M, K]` into `pairs` as tiles (see the module's
/// layout), one section of `K` tile blocks per part, reusing the allocation. Returns the
/// tile blocks along the whole (sectioned) `K`.
fn pack_a_into(pairs: &mut Vec<u32>, a: View<f32>, parts: &[Part]) -> usize {
    let (m, k) = (a.rows, a.cols);
    let kb1 = k_blocks_of(k);
    let k_blocks = kb1 * parts.len();
    let m_pad = round_up(m.max(1), BLOCK);
    pairs.clear();
    pairs.resize(m_pad * k_blocks * TILE_K / 2, 0);
    let at = |r: usize, c: usize| a.data[r * a.rs as usize + c * a.cs as usize];
    let vector = has_avx512bw();
    simd(
        #[inline(always)]
        || {
            for (si, &part) in parts.iter().enumerate() {
                for r in 0..m {
                    let (mb, row) = (r / TILE_ROWS, r % TILE_ROWS);
                    for kb in 0..kb1 {
                        let tile = (mb * k_blocks + si * kb1 + kb) * TILE_PAIRS + row * 16;
                        let dst = &mut pairs[tile..tile + 16];
                        let c0 = kb * TILE_K;
                        if a.cs == 1 && c0 + TILE_K <= k {
                            let src = &a.data[r * a.rs as usize + c0..][..TILE_K];
                            #[cfg(target_arch = "x86_64")]
                            if vector {
                                // SAFETY: `vector` is true only with AVX-512F and BW.
                                unsafe {
                                    vector::pairs_of_row(
                                        dst.try_into().expect("16 pairs"),
                                        src.try_into().expect("32 lanes"),
                                        part,
                                    )
                                };
                                continue;
                            }
                            for (d, s) in dst.iter_mut().zip(src.chunks_exact(2)) {
                                *d = pair(part, s[0], s[1]);
                            }
                        } else {
                            for (q, d) in dst.iter_mut().enumerate() {
                                let (c, c1) = (c0 + 2 * q, c0 + 2 * q + 1);
                                let lo = if c < k { at(r, c) } else { 0.0 };
                                let hi = if c1 < k { at(r, c1) } else { 0.0 };
                                *d = pair(part, lo, hi);
                            }
                        }
                    }
                }
            }
        },
    );
    k_blocks
}

/// Packs the strided right operand `b [K, N]`, columns `n0 .. n0 + width` (`width` a
/// multiple of 32; columns past `N` are zero), into `pairs` in the VNNI layout, one
/// section of `K` tile blocks per part. Returns the tile blocks along the sectioned `K`.
fn pack_b_into(
    pairs: &mut Vec<u32>,
    b: View<f32>,
    n0: usize,
    width: usize,
    parts: &[Part],
) -> usize {
    let (k, n) = (b.rows, b.cols);
    let kb1 = k_blocks_of(k);
    let k_blocks = kb1 * parts.len();
    pairs.clear();
    pairs.resize(width * k_blocks * TILE_K / 2, 0);
    let valid = n.saturating_sub(n0).min(width);
    let at = |r: usize, c: usize| b.data[r * b.rs as usize + c * b.cs as usize];
    let vector = has_avx512bw();
    simd(
        #[inline(always)]
        || {
            for (si, &part) in parts.iter().enumerate() {
                for kp in 0..k.div_ceil(2) {
                    let (r0, r1) = (2 * kp, 2 * kp + 1);
                    let (kb, p) = (si * kb1 + r0 / TILE_K, (r0 % TILE_K) / 2);
                    for nb in 0..width / 16 {
                        let c0 = nb * 16;
                        if c0 >= valid {
                            break;
                        }
                        let tile = (nb * k_blocks + kb) * TILE_PAIRS + p * 16;
                        let dst = &mut pairs[tile..tile + 16];
                        if b.cs == 1 && c0 + 16 <= valid && r1 < k {
                            let s0 = &b.data[r0 * b.rs as usize + n0 + c0..][..16];
                            let s1 = &b.data[r1 * b.rs as usize + n0 + c0..][..16];
                            #[cfg(target_arch = "x86_64")]
                            if vector {
                                // SAFETY: `vector` is true only with AVX-512F and BW.
                                unsafe {
                                    vector::pairs_of_rows(
                                        dst.try_into().expect("16 lanes"),
                                        s0.try_into().expect("16 lanes"),
                                        s1.try_into().expect("16 lanes"),
                                        part,
                                    )
                                };
                                continue;
                            }
                            for ((d, &lo), &hi) in dst.iter_mut().zip(s0).zip(s1) {
                                *d = pair(part, lo, hi);
                            }
                        } else {
                            for (j, d) in dst.iter_mut().enumerate() {
                                let c = c0 + j;
                                if c < valid {
                                    let lo = at(r0, n0 + c);
                                    let hi = if r1 < k { at(r1, n0 + c) } else { 0.0 };
                                    *d = pair(part, lo, hi);
                                }
                            }
                        }
                    }
                }
            }
        },
    );
    k_blocks
}

/// A weight matrix `W [O, I]` prepared at load for bf16 products, by the kernel and the
/// number of terms chosen then: as AMX tiles (`W` as a left operand for `W x`, `W^T` as
/// a right operand for `x^T W^T`), or as its bf16 parts in f32 for the emulation.
#[derive(Debug, Clone)]
pub struct Bf16Weight {
    rows: usize,
    cols: usize,
    terms: Terms,
    form: Form,
}

#[derive(Debug, Clone)]
enum Form {
    Amx {
        /// `W` as left operand tiles.
        left: Vec<u32>,
        /// `W^T [I, O]` in the VNNI layout.
        right_t: Vec<u32>,
    },
    /// `[O, S I]`: the parts of `W` as the left operand, sections side by side, and as
    /// the right operand (`W^T`'s parts, stored transposed).
    Emulated { left: Vec<f32>, right_t: Vec<f32> },
}

impl Bf16Weight {
    /// Prepares the row-major `w [rows, cols]` for `kernel` with `terms`.
    pub fn new(w: &[f32], rows: usize, cols: usize, kernel: Bf16Kernel, terms: Terms) -> Self {
        assert_eq!(w.len(), rows * cols, "weight shape");
        let dense = View::dense(w, rows, cols);
        let (a_parts, b_parts) = terms.parts();
        let form = match kernel {
            Bf16Kernel::Amx => {
                let (w_parts, _, _) = terms.tile_parts();
                let mut left = Vec::new();
                pack_a_into(&mut left, dense, w_parts);
                let mut right_t = Vec::new();
                pack_b_into(
                    &mut right_t,
                    dense.t(),
                    0,
                    round_up(rows.max(1), BLOCK),
                    w_parts,
                );
                Form::Amx { left, right_t }
            }
            Bf16Kernel::Emulated => Form::Emulated {
                left: sections_along_cols(dense, a_parts).to_vec(),
                right_t: sections_along_cols(dense, b_parts).to_vec(),
            },
        };
        Self {
            rows,
            cols,
            terms,
            form,
        }
    }

    /// `dst += W x` for `x [cols, L]`, `dst` dense `[rows, L]`.
    pub fn left_product(&self, dst: &mut [f32], x: View<f32>, parallel: bool) {
        assert!(
            x.rows == self.cols && dst.len() == self.rows * x.cols && x.fits(),
            "bf16 product operands do not fit"
        );
        let (_, b_parts) = self.terms.parts();
        match &self.form {
            Form::Emulated { left, .. } => {
                let s = b_parts.len();
                let xr = sections_along_rows(x, b_parts);
                let xv = View::dense(&xr, s * x.rows, x.cols);
                let wv = View::dense(left, self.rows, s * self.cols);
                matmul_into_with(dst, wv, xv, true, parallel);
            }
            Form::Amx { left, .. } => {
                let (b, width) = pairs_of_right(x, self.terms.tile_parts().1);
                let dims = (x.rows, x.cols);
                let out = SharedOut::accumulating(dst);
                let b = as_pairs(&b);
                amx_left(&out, self.rows, left, dims, b, width, self.terms, parallel)
            }
        }
    }

    /// `W x + bias` (`bias` per row of the result) for `x [cols, L]`, a new dense `[rows,
    /// L]` matrix with the same bits as [`Bf16Weight::left_product`] onto the bias written
    /// out first. On AMX the tiles start from the bias instead, so the result is written
    /// once and never read (filling it first, then reading it back into the tiles, was a
    /// full extra pass over every output of a bf16 forward).
    pub fn affine(&self, bias: &[f32], x: View<f32>, parallel: bool) -> Vec<f32> {
        assert!(
            x.rows == self.cols && bias.len() == self.rows && x.fits(),
            "bf16 product operands do not fit"
        );
        let (m, n) = (self.rows, x.cols);
        match &self.form {
            Form::Emulated { .. } => {
                let mut dst = super::mat::filled(m, n, |r, _| bias[r]);
                self.left_product(&mut dst, x, parallel);
                dst
            }
            Form::Amx { left, .. } => {
                let (b, width) = pairs_of_right(x, self.terms.tile_parts().1);
                let mut dst: Vec<f32> = Vec::with_capacity(m * n);
                let out = SharedOut {
                    ptr: dst.as_mut_ptr(),
                    len: m * n,
                    init: Some(bias_tiles(bias)),
                };
                amx_left(
                    &out,
                    m,
                    left,
                    (x.rows, n),
                    as_pairs(&b),
                    width,
                    self.terms,
                    parallel,
                );
                // SAFETY: the capacity is m n, and `amx_left` with a bias writes every
                // element of the dense [m, n] result (`run_blocks` visits every 32 x 32
                // block of it and `Tiles::block` stores each block's whole clipped extent),
                // reading none of them.
                unsafe { dst.set_len(m * n) };
                dst
            }
        }
    }

    /// [`Bf16Weight::left_product`] of the `x [cols, n]` whose row `r` `row(r, buf)`
    /// writes into `buf` (`n` long, every element; each row once, in parallel), added to
    /// `dst`, or with `bias` (per row of `dst`) written over `dst` as `bias + W x` (on
    /// AMX the tiles start from the bias and `dst` is never read). On AMX the rows go from
    /// a small per-task buffer straight into the operand's bf16 pairs, and `x` is never
    /// stored in f32; the result has the same bits as `left_product` of the stored `x`
    /// (onto the bias written out). `T` must be f32 (the `T` of the caller's generic code).
    pub fn left_product_of_rows<T: Real>(
        &self,
        dst: &mut [f32],
        bias: Option<&[f32]>,
        n: usize,
        row: impl Fn(usize, &mut [T]) + Sync,
        parallel: bool,
    ) {
        assert!(
            dst.len() == self.rows * n
                && T::as_f32(&[T::zero()]).is_some()
                && bias.is_none_or(|b| b.len() == self.rows),
            "bf16 product operands do not fit"
        );
        let k = self.cols;
        match &self.form {
            Form::Emulated { .. } => {
                if let Some(b) = bias {
                    dst.par_chunks_mut(n.max(1))
                        .zip(b.par_iter())
                        .for_each(|(r, &b)| r.fill(b));
                }
                let mut x = Scratch::<T>::new(k * n);
                x.par_chunks_mut(n.max(1))
                    .enumerate()
                    .for_each(|(r, buf)| row(r, buf));
                let x = T::as_f32(&x).expect("f32 checked above");
                self.left_product(dst, View::dense(x, k, n), parallel);
            }
            Form::Amx { left, .. } => {
                let (b, width) = pairs_of_produced_rows(k, n, self.terms.tile_parts().1, row);
                let b = as_pairs(&b);
                let mut out = SharedOut::accumulating(dst);
                out.init = bias.map(bias_tiles);
                let dims = (k, n);
                amx_left(&out, self.rows, left, dims, b, width, self.terms, parallel)
            }
        }
    }

    /// `dst += x W^T` for `x [L, cols]`, `dst` dense `[L, rows]`.
    pub fn right_product(&self, dst: &mut [f32], x: View<f32>, parallel: bool) {
        assert!(
            x.cols == self.cols && dst.len() == x.rows * self.rows && x.fits(),
            "bf16 product operands do not fit"
        );
        let (a_parts, _) = self.terms.parts();
        match &self.form {
            Form::Emulated { right_t, .. } => {
                let s = a_parts.len();
                let xr = sections_along_cols(x, a_parts);
                let xv = View::dense(&xr, x.rows, s * x.cols);
                let wt = View::dense(right_t, self.rows, s * self.cols).t();
                matmul_into_with(dst, xv, wt, true, parallel);
            }
            Form::Amx { right_t, .. } => {
                amx_right(dst, self.rows, right_t, x, self.terms, parallel)
            }
        }
    }
}

/// `[part_0(x); part_1(x); ..]`: the parts of `x [R, C]` stacked along the rows,
/// `[S R, C]`, dense.
fn sections_along_rows(x: View<f32>, parts: &[Part]) -> Scratch<f32> {
    let (r, c) = (x.rows, x.cols);
    let mut out = Scratch::<f32>::new(parts.len() * r * c);
    out.par_chunks_mut(c.max(1))
        .enumerate()
        .for_each(|(i, row)| part_row(row, x, i % r.max(1), 0, parts[i / r.max(1)]));
    out
}

/// `[part_0(x), part_1(x), ..]`: the parts of `x [R, C]` side by side, `[R, S C]`, dense.
fn sections_along_cols(x: View<f32>, parts: &[Part]) -> Scratch<f32> {
    let (r, c) = (x.rows, x.cols);
    let s = parts.len();
    let mut out = Scratch::<f32>::new(r * s * c);
    out.par_chunks_mut((s * c).max(1))
        .enumerate()
        .for_each(|(i, row)| {
            for (si, sec) in row.chunks_mut(c.max(1)).enumerate() {
                part_row(sec, x, i, 0, parts[si]);
            }
        });
    out
}

/// `dst[j] = part(x[r, c0 + j])`.
fn part_row(dst: &mut [f32], x: View<f32>, r: usize, c0: usize, part: Part) {
    let base = r * x.rs as usize;
    simd(
        #[inline(always)]
        || {
            if x.cs == 1 {
                let src = &x.data[base + c0..base + c0 + dst.len()];
                for (o, &v) in dst.iter_mut().zip(src) {
                    *o = part.of(v);
                }
            } else {
                for (j, o) in dst.iter_mut().enumerate() {
                    *o = part.of(x.data[base + (c0 + j) * x.cs as usize]);
                }
            }
        },
    )
}

/// Columns (or rows) of the output each parallel task computes: a multiple of the
/// 32-wide block.
const CHUNK: usize = 512;

/// One operand of the micro-kernel: where its first tile starts and how to step.
#[derive(Clone, Copy)]
struct Operand<'a> {
    /// The whole packed operand (the bounds every tile read is checked against).
    pairs: &'a [u32],
    /// Offset (in pairs) of the first tile of the block's first 16-row or 16-column strip.
    first: usize,
    /// Offset from the first strip's tile to the second strip's.
    next: usize,
    /// Row stride of a tile.
    stride: usize,
    /// Offset from one tile to the next along `K`.
    k_step: usize,
}

impl Operand<'_> {
    /// The one past the last pair any tile of the block reads: 16 rows of 16 pairs.
    fn end(&self, k_blocks: usize) -> usize {
        self.first + self.next + (k_blocks - 1) * self.k_step + 15 * self.stride + 16
    }
}

/// The activation `x [K, N]` as a right operand: row `r` of the result holds, for every
/// column `n`, the pair of rows `2 r, 2 r + 1` of the section `part` belongs to (pairs
/// past `K` or `N` are zero), `[k_blocks * 16, N padded to 32]`. Rows are converted in
/// parallel, each read and written in order. The pairs are stored as f32 bit patterns in
/// a pooled buffer (only ever moved, never used as floats).
fn pairs_of_right(x: View<f32>, parts: &[Part]) -> (Scratch<f32>, usize) {
    let (k, n) = (x.rows, x.cols);
    let kb1 = k_blocks_of(k);
    let width = round_up(n.max(1), BLOCK);
    let rows = kb1 * parts.len() * 16;
    let mut out = Scratch::<f32>::new(rows * width);
    let vector = has_avx512bw();
    out.par_chunks_mut(width)
        .enumerate()
        .for_each(|(row, dst)| {
            let (part, kp) = (parts[row / (kb1 * 16)], row % (kb1 * 16));
            let (r0, r1) = (2 * kp, 2 * kp + 1);
            if x.cs == 1 && r0 < k {
                let s0 = &x.data[r0 * x.rs as usize..][..n];
                let s1 = (r1 < k).then(|| &x.data[r1 * x.rs as usize..][..n]);
                pair_row(dst, s0, s1, part, vector);
                return;
            }
            let get = |r: usize, c: usize| {
                if r < k && c < n {
                    x.data[r * x.rs as usize + c * x.cs as usize]
                } else {
                    0.0
                }
            };
            simd(
                #[inline(always)]
                || {
                    for (c, d) in dst.iter_mut().enumerate() {
                        *d = f32::from_bits(pair(part, get(r0, c), get(r1, c)));
                    }
                },
            );
        });
    (out, width)
}

/// One row of the right operand's layout: `dst[c] = pair(part, s0[c], s1[c])` for the
/// `s0.len()` columns (`s1` zero when `None`, the last row of an odd `K`), zero after
/// them. `vector` (AVX-512F and BW present) takes 16 columns at a time, with the same bits.
fn pair_row(dst: &mut [f32], s0: &[f32], s1: Option<&[f32]>, part: Part, vector: bool) {
    let n = s0.len();
    let mut c0 = 0;
    #[cfg(target_arch = "x86_64")]
    if let (true, Some(s1)) = (vector, s1) {
        let mut lanes = [0u32; 16];
        while c0 + 16 <= n {
            // SAFETY: `vector` is true only with AVX-512F and BW.
            unsafe {
                vector::pairs_of_rows(
                    &mut lanes,
                    s0[c0..c0 + 16].try_into().expect("16 lanes"),
                    s1[c0..c0 + 16].try_into().expect("16 lanes"),
                    part,
                )
            };
            for (d, &v) in dst[c0..c0 + 16].iter_mut().zip(&lanes) {
                *d = f32::from_bits(v);
            }
            c0 += 16;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = vector;
    simd(
        #[inline(always)]
        || {
            let (head, tail) = dst.split_at_mut(n);
            for (c, d) in head.iter_mut().enumerate().skip(c0) {
                *d = f32::from_bits(pair(part, s0[c], s1.map_or(0.0, |s| s[c])));
            }
            tail.fill(0.0);
        },
    );
}

/// [`pairs_of_right`] of the `x [K, N]` whose row `r` `row(r, buf)` writes into `buf`
/// (`N` long; called once per row, in parallel): each pair of rows is produced into a
/// small per-task buffer and converted from there, so `x` itself is never stored. The
/// same bits as [`pairs_of_right`] of the stored `x`.
fn pairs_of_produced_rows<T: Real>(
    k: usize,
    n: usize,
    parts: &[Part],
    row: impl Fn(usize, &mut [T]) + Sync,
) -> (Scratch<f32>, usize) {
    let kb1 = k_blocks_of(k);
    let width = round_up(n.max(1), BLOCK);
    let section = kb1 * 16 * width;
    let mut out = Scratch::<f32>::new(parts.len() * section);
    let vector = has_avx512bw();
    let convert = |kp: usize, dst: &mut [&mut [f32]]| {
        let (r0, r1) = (2 * kp, 2 * kp + 1);
        if r0 >= k {
            dst.iter_mut().for_each(|d| d.fill(0.0));
            return;
        }
        let mut buf = Scratch::<T>::new(2 * n);
        let (b0, b1) = buf.split_at_mut(n);
        row(r0, b0);
        if r1 < k {
            row(r1, b1);
        }
        let (s0, s1) = (
            T::as_f32(b0).expect("bf16 products take f32"),
            T::as_f32(b1).expect("bf16 products take f32"),
        );
        for (d, &part) in dst.iter_mut().zip(parts) {
            pair_row(d, s0, (r1 < k).then_some(s1), part, vector);
        }
    };
    match out.chunks_mut(section).collect::<Vec<_>>().as_mut_slice() {
        [one] => one
            .par_chunks_mut(width)
            .enumerate()
            .for_each(|(kp, d)| convert(kp, &mut [d])),
        [hi, lo] => hi
            .par_chunks_mut(width)
            .zip(lo.par_chunks_mut(width))
            .enumerate()
            .for_each(|(kp, (h, l))| convert(kp, &mut [h, l])),
        _ => unreachable!("an activation has one or two sections"),
    }
    (out, width)
}

/// The activation `x [M, K]` as a left operand: row `r` holds the pairs of consecutive
/// columns of every section, `[M padded to 32, k_blocks * 16]`, zero past `M` and `K`;
/// stored as [`pairs_of_right`] stores its pairs.
fn pairs_of_left(x: View<f32>, parts: &[Part]) -> (Scratch<f32>, usize) {
    let (m, k) = (x.rows, x.cols);
    let kb1 = k_blocks_of(k);
    let width = kb1 * parts.len() * 16;
    let rows = round_up(m.max(1), BLOCK);
    let mut out = Scratch::<f32>::new(rows * width);
    let vector = has_avx512bw();
    out.par_chunks_mut(width).enumerate().for_each(|(r, dst)| {
        for (si, &part) in parts.iter().enumerate() {
            let sec = &mut dst[si * kb1 * 16..(si + 1) * kb1 * 16];
            if r >= m {
                sec.fill(0.0);
                continue;
            }
            let get = |c: usize| {
                if c < k {
                    x.data[r * x.rs as usize + c * x.cs as usize]
                } else {
                    0.0
                }
            };
            let mut q0 = 0;
            #[cfg(target_arch = "x86_64")]
            if vector && x.cs == 1 {
                let src = &x.data[r * x.rs as usize..][..k];
                let mut lanes = [0u32; 16];
                while 2 * q0 + 32 <= k {
                    // SAFETY: `vector` is true only with AVX-512F and BW.
                    unsafe {
                        vector::pairs_of_row(
                            &mut lanes,
                            src[2 * q0..2 * q0 + 32].try_into().expect("32 lanes"),
                            part,
                        )
                    };
                    for (d, &v) in sec[q0..q0 + 16].iter_mut().zip(&lanes) {
                        *d = f32::from_bits(v);
                    }
                    q0 += 16;
                }
            }
            for (q, d) in sec.iter_mut().enumerate().skip(q0) {
                *d = f32::from_bits(pair(part, get(2 * q), get(2 * q + 1)));
            }
        }
    });
    (out, width)
}

/// The pairs of a buffer that [`pairs_of_right`] or [`pairs_of_left`] filled.
fn as_pairs(v: &[f32]) -> &[u32] {
    // SAFETY: f32 and u32 have the same size and alignment, and every bit pattern is a
    // valid u32.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u32>(), v.len()) }
}

/// `out [M, N] += A x` (or `= bias + A x`, [`SharedOut::init`]) on AMX, `A` packed as
/// tiles at load, `x [K, N]` given as its right-operand pairs `b` (row stride `width`,
/// [`pairs_of_right`]).
#[allow(clippy::too_many_arguments)]
fn amx_left(
    out: &SharedOut,
    m: usize,
    a: &[u32],
    (k, n): (usize, usize),
    b: &[u32],
    width: usize,
    terms: Terms,
    parallel: bool,
) {
    let (w_parts, x_parts, sweeps) = terms.tile_parts();
    let kb1 = k_blocks_of(k);
    let wkb = kb1 * w_parts.len();
    assert!(
        a.len() == round_up(m.max(1), BLOCK) * wkb * TILE_K / 2
            && out.len == m * n
            && out
                .init
                .as_ref()
                .is_none_or(|t| t.len() >= round_up(m.max(1), BLOCK) * 16)
            && width >= round_up(n.max(1), BLOCK)
            && b.len() == kb1 * x_parts.len() * 16 * width,
        "AMX operand layout"
    );
    let left = |r0: usize, section: usize| Operand {
        pairs: a,
        first: ((r0 / TILE_ROWS) * wkb + section * kb1) * TILE_PAIRS,
        next: wkb * TILE_PAIRS,
        stride: 16,
        k_step: TILE_PAIRS,
    };
    let right = |c0: usize, _| Operand {
        pairs: b,
        first: c0,
        next: 16,
        stride: width,
        k_step: 16 * width,
    };
    run_blocks(out, (m, n), kb1, sweeps, true, left, right, parallel);
}

/// `dst [L, O] += x B` on AMX, `x [L, K]` converted here, `B [K, O]` packed at load.
fn amx_right(dst: &mut [f32], o: usize, b: &[u32], x: View<f32>, terms: Terms, parallel: bool) {
    let (w_parts, x_parts, sweeps) = terms.tile_parts();
    let (l, kb1) = (x.rows, k_blocks_of(x.cols));
    let wkb = kb1 * w_parts.len();
    assert!(
        b.len() == round_up(o.max(1), BLOCK) * wkb * TILE_K / 2 && dst.len() == l * o,
        "AMX operand layout"
    );
    let (a, width) = pairs_of_left(x, x_parts);
    let a = as_pairs(&a);
    let dst = SharedOut::accumulating(dst);
    let left = |r0: usize, _| Operand {
        pairs: a,
        first: r0 * width,
        next: 16 * width,
        stride: width,
        k_step: 16,
    };
    let right = |c0: usize, section: usize| Operand {
        pairs: b,
        first: ((c0 / 16) * wkb + section * kb1) * TILE_PAIRS,
        next: wkb * TILE_PAIRS,
        stride: 16,
        k_step: TILE_PAIRS,
    };
    run_blocks(&dst, (l, o), kb1, sweeps, false, left, right, parallel);
}

/// Every 32 x 32 block of `dst [rows, cols] += A B`, summed over `sweeps` (`(first weight
/// section, sections)`, of `kb1` tile blocks each): the operands' strips of a block start
/// at `left(r0, section)` and `right(c0, section)`. In parallel chunks of [`CHUNK`]
/// columns (`by_columns`) or rows, each task on its own tile configuration.
#[allow(clippy::too_many_arguments)]
fn run_blocks<'a>(
    out: &SharedOut,
    (rows, cols): (usize, usize),
    kb1: usize,
    sweeps: &[(usize, usize)],
    by_columns: bool,
    left: impl Fn(usize, usize) -> Operand<'a> + Sync,
    right: impl Fn(usize, usize) -> Operand<'a> + Sync,
    parallel: bool,
) {
    if rows == 0 || cols == 0 {
        return;
    }
    let split = if by_columns { cols } else { rows };
    let task = |chunk: usize| {
        let tiles = Tiles::start();
        let own = (chunk * CHUNK..((chunk + 1) * CHUNK).min(split)).step_by(BLOCK);
        let other = (0..if by_columns { rows } else { cols }).step_by(BLOCK);
        // Blocks in the order of `dst`'s rows, so that consecutive blocks read and write
        // adjacent memory (down a column chunk, each block's rows lie a row stride from
        // the last block's, and the tile loads waited on cache misses).
        let blocks: Vec<(usize, usize)> = if by_columns {
            other
                .flat_map(|r0| own.clone().map(move |c0| (r0, c0)))
                .collect()
        } else {
            own.flat_map(|r0| other.clone().map(move |c0| (r0, c0)))
                .collect()
        };
        for (r0, c0) in blocks {
            let sweep = |&(section, sections): &(usize, usize)| Sweep {
                a: left(r0, section),
                b: right(c0, section),
                k_blocks: sections * kb1,
            };
            let (first, second) = match sweeps {
                [one] => (sweep(one), None),
                [one, two] => (sweep(one), Some(sweep(two))),
                _ => unreachable!("one or two sweeps"),
            };
            // SAFETY: the chunks cover disjoint column (or row) ranges of `dst`, which
            // outlives every task (the parallel loop joins before return).
            unsafe { tiles.block(first, second, out, rows, cols, r0, c0) };
        }
    };
    let chunks = split.div_ceil(CHUNK);
    if parallel && chunks > 1 && rayon::current_num_threads() > 1 {
        (0..chunks).into_par_iter().for_each(task);
    } else {
        (0..chunks).for_each(task);
    }
}

/// One sweep of the micro-kernel along `K`: the block's strips of both operands and the
/// tile blocks to take.
struct Sweep<'a> {
    a: Operand<'a>,
    b: Operand<'a>,
    k_blocks: usize,
}

/// The output matrix of a product, shared by tasks that write disjoint parts of it.
struct SharedOut {
    ptr: *mut f32,
    len: usize,
    /// `None`: the product is added to the matrix's values. `Some(t)`: the matrix is
    /// overwritten, never read, with the product added to a bias given as [`bias_tiles`]
    /// (only for left products, where the bias is per row); it may then be uninitialised.
    init: Option<Vec<f32>>,
}

impl SharedOut {
    /// `dst += ..`.
    fn accumulating(dst: &mut [f32]) -> Self {
        Self {
            ptr: dst.as_mut_ptr(),
            len: dst.len(),
            init: None,
        }
    }
}

/// A per-row bias as tile rows: row `r` of the result holds `bias[r]` 16 times, `[M
/// padded to 32, 16]` (zero past `M`), so that the 16 rows of a C tile load at a 64-byte
/// stride with the bias of each output row in every column.
fn bias_tiles(bias: &[f32]) -> Vec<f32> {
    let mut t = vec![0.0; round_up(bias.len().max(1), BLOCK) * 16];
    for (row, &b) in t.chunks_mut(16).zip(bias) {
        row.fill(b);
    }
    t
}

// SAFETY: tasks holding a `SharedOut` write disjoint elements (the callers' contract), and
// the matrix outlives them.
unsafe impl Sync for SharedOut {}

/// This thread's tile registers, configured for the 16 x 64-byte tiles of the layouts
/// above; released when dropped. Only [`Tiles::start`] creates one, and only after
/// [`amx_available`] returned true.
struct Tiles {
    /// Not `Send`: the tile configuration belongs to the thread that loaded it.
    _thread: std::marker::PhantomData<*const ()>,
}

/// The 64-byte operand of `ldtilecfg`: palette 1, eight tiles of 16 rows x 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl Tiles {
    fn start() -> Self {
        assert!(amx_available(), "AMX tiles used without AMX");
        let mut cfg = TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        };
        for t in 0..8 {
            cfg.colsb[t] = 64;
            cfg.rows[t] = TILE_ROWS as u8;
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AMX-TILE and the OS granted the tile state (checked above);
        // `cfg` is a valid palette-1 configuration (every tile within 16 rows x 64 bytes)
        // read from 64 aligned bytes. `ldtilecfg` writes no memory and no general register.
        unsafe {
            std::arch::asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly));
        }
        Self {
            _thread: std::marker::PhantomData,
        }
    }

    /// `out[r0 .. r0 + 32, c0 .. c0 + 32] += A B` (clipped to `rows x cols`), summed over
    /// `first` and, when given, `second`, in one pass: the output tiles are loaded once,
    /// accumulate both sweeps, and are stored once. In each sweep `a` is the block's two
    /// 16-row strips of the left operand and `b` its two 16-column strips of the right
    /// one, `k_blocks` tiles each; the second sweep has the first's strides and steps.
    ///
    /// With `out.init` the block is not read: the tiles start from the bias of its rows.
    ///
    /// # Safety
    /// `out` must point to a live dense `rows x cols` f32 matrix (`len == rows * cols`)
    /// whose block `[r0 .., c0 ..]` no other thread accesses during the call; with
    /// `out.init` its elements may be uninitialised (they are only written).
    #[allow(clippy::too_many_arguments)]
    unsafe fn block(
        &self,
        first: Sweep,
        second: Option<Sweep>,
        out: &SharedOut,
        rows: usize,
        cols: usize,
        r0: usize,
        c0: usize,
    ) {
        let (a, b) = (first.a, first.b);
        let fits = |s: &Sweep| {
            s.k_blocks > 0
                && s.a.end(s.k_blocks) <= s.a.pairs.len()
                && s.b.end(s.k_blocks) <= s.b.pairs.len()
                && std::ptr::eq(s.a.pairs, a.pairs)
                && std::ptr::eq(s.b.pairs, b.pairs)
                && (s.a.stride, s.a.k_step, s.a.next) == (a.stride, a.k_step, a.next)
                && (s.b.stride, s.b.k_step, s.b.next) == (b.stride, b.k_step, b.next)
        };
        assert!(
            fits(&first)
                && second.as_ref().is_none_or(fits)
                && a.stride >= 16
                && b.stride >= 16
                && out.len == rows * cols
                && r0 < rows
                && c0 < cols
                && out
                    .init
                    .as_ref()
                    .is_none_or(|t| t.len() >= (r0 + BLOCK) * 16),
            "AMX block out of bounds"
        );
        let full = r0 + BLOCK <= rows && c0 + BLOCK <= cols;
        // A partial block goes through a zeroed 32 x 32 copy; a full block (nearly all of
        // them) needs none, and zeroing 4 KiB on the stack per block was a visible share
        // of the tile kernel's time.
        let mut tmp = Vec::new();
        let (c, ldc) = if full {
            // SAFETY: `r0 * cols + c0` < `len` (checked above).
            (unsafe { out.ptr.add(r0 * cols + c0) }, cols * 4)
        } else {
            tmp = vec![0.0f32; BLOCK * BLOCK];
            for r in 0..(rows - r0).min(BLOCK) {
                for j in 0..(cols - c0).min(BLOCK) {
                    tmp[r * BLOCK + j] = match &out.init {
                        Some(t) => t[(r0 + r) * 16],
                        // SAFETY: inside the matrix (clipped above), initialised without
                        // `init`.
                        None => unsafe { *out.ptr.add((r0 + r) * cols + c0 + j) },
                    };
                }
            }
            (tmp.as_mut_ptr(), BLOCK * 4)
        };
        // Where the C tiles start from: the block itself (or `tmp`), or, for a full block
        // with a bias, the bias rows (64-byte stride, the same for both column halves).
        let (src, lds, half) = match (&out.init, full) {
            (Some(t), true) => (t[r0 * 16..].as_ptr(), 64usize, 0usize),
            _ => (c.cast_const(), ldc, 64),
        };
        // The four tiles' first rows: both column halves of rows `0 .. 16`, then of rows
        // `16 .. 32`.
        let (p0, p2) = (src as usize, src as usize + 16 * lds);
        #[cfg(target_arch = "x86_64")]
        // SAFETY: tiles are configured as 16 rows x 64 bytes. Each load reads 16 rows at
        // stride `lds` from its first row: for the block (or `tmp`) its 32 rows of 128
        // bytes (see the main kernel's comment); for the bias, rows `r0 .. r0 + 32` of 64
        // bytes, inside `init` (checked above). Nothing is written and only the tile
        // registers change.
        unsafe {
            std::arch::asm!(
                "tileloadd tmm0, [{p0} + {lds}*1]",
                "tileloadd tmm1, [{p1} + {lds}*1]",
                "tileloadd tmm2, [{p2} + {lds}*1]",
                "tileloadd tmm3, [{p3} + {lds}*1]",
                p0 = in(reg) p0,
                p1 = in(reg) p0 + half,
                p2 = in(reg) p2,
                p3 = in(reg) p2 + half,
                lds = in(reg) lds,
                options(nostack, readonly, preserves_flags),
            );
        }
        let (base_a, base_b) = (a.pairs.as_ptr(), b.pairs.as_ptr());
        // The second sweep's start pointers and tile count (0: none), and both operands'
        // steps along `K` in bytes, read by the kernel from memory.
        let mut plan = [0usize; 7];
        if let Some(s) = &second {
            // SAFETY: offsets inside the operands' slices (the `end` checks above).
            plan[..5].copy_from_slice(&unsafe {
                [
                    base_a.add(s.a.first) as usize,
                    base_a.add(s.a.first + s.a.next) as usize,
                    base_b.add(s.b.first) as usize,
                    base_b.add(s.b.first + s.b.next) as usize,
                    s.k_blocks,
                ]
            });
        }
        plan[5] = a.k_step * 4;
        plan[6] = b.k_step * 4;
        #[cfg(target_arch = "x86_64")]
        // SAFETY: tiles are configured (`Tiles::start`) as 16 rows x 64 bytes (16 pairs).
        // Each tile load reads 16 rows of 16 pairs at its operand's stride, from
        // `first (+ next) + kb k_step` for kb < k_blocks of each sweep: inside the
        // operand's slice by the `end` checks above (the second sweep's pointers, count
        // and both steps come from `plan`, a live local read only). The C tiles are
        // written at `c` with row stride `ldc`: 32 rows of 128 bytes, inside the
        // matrix for a full block (`r0 + 32 <= rows`, `c0 + 32 <= cols`) and inside `tmp`
        // otherwise. No other memory is touched, the stack is not used, and only the
        // named registers change (and the flags). The C tiles hold what the asm block
        // above loaded (no other code touches tile registers).
        unsafe {
            std::arch::asm!(
                "xor {t}, {t}",
                "2:",
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloadd tmm5, [{a1} + {sa}*1]",
                "tileloadd tmm6, [{b0} + {sb}*1]",
                "tileloadd tmm7, [{b1} + {sb}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "add {a0}, [{plan} + 40]",
                "add {a1}, [{plan} + 40]",
                "add {b0}, [{plan} + 48]",
                "add {b1}, [{plan} + 48]",
                "dec {kb}",
                "jnz 2b",
                // The second sweep, once: `t` marks it started.
                "test {t}, {t}",
                "jnz 3f",
                "mov {t}, 1",
                "mov {kb}, [{plan} + 32]",
                "test {kb}, {kb}",
                "jz 3f",
                "mov {a0}, [{plan}]",
                "mov {a1}, [{plan} + 8]",
                "mov {b0}, [{plan} + 16]",
                "mov {b1}, [{plan} + 24]",
                "jmp 2b",
                "3:",
                "tilestored [{c} + {ldc}*1], tmm0",
                "lea {t}, [{c} + 64]",
                "tilestored [{t} + {ldc}*1], tmm1",
                "mov {t}, {ldc}",
                "shl {t}, 4",
                "add {t}, {c}",
                "tilestored [{t} + {ldc}*1], tmm2",
                "add {t}, 64",
                "tilestored [{t} + {ldc}*1], tmm3",
                c = in(reg) c,
                ldc = in(reg) ldc,
                t = out(reg) _,
                plan = in(reg) plan.as_ptr(),
                a0 = inout(reg) base_a.add(a.first) => _,
                a1 = inout(reg) base_a.add(a.first + a.next) => _,
                b0 = inout(reg) base_b.add(b.first) => _,
                b1 = inout(reg) base_b.add(b.first + b.next) => _,
                sa = in(reg) a.stride * 4,
                sb = in(reg) b.stride * 4,
                kb = inout(reg) first.k_blocks => _,
                options(nostack),
            );
        }
        if !full {
            for r in 0..(rows - r0).min(BLOCK) {
                for j in 0..(cols - c0).min(BLOCK) {
                    // SAFETY: inside the matrix (clipped above).
                    unsafe { *out.ptr.add((r0 + r) * cols + c0 + j) = tmp[r * BLOCK + j] };
                }
            }
        }
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the tile state was configured by `start` on this thread (the type is not
        // `Send`); `tilerelease` returns it to the init state and touches nothing else.
        unsafe {
            std::arch::asm!("tilerelease", options(nostack, nomem));
        }
    }
}

/// Whether AMX bf16 products can run here: the CPU reports AMX-BF16 and AMX-TILE
/// (CPUID leaf 7, EDX bits 22 and 24), and Linux granted this process the tile data state
/// (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`, requested once). The
/// environment variable `GCTNET_NO_AMX` (any value) turns it off.
pub fn amx_available() -> bool {
    static READY: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *READY.get_or_init(|| std::env::var_os("GCTNET_NO_AMX").is_none() && detect())
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    // SAFETY: CPUID is present on every x86-64 CPU; leaf 7 exists when leaf 0 reports it.
    // (Newer compilers treat `__cpuid` as safe; the block keeps older ones building.)
    #[allow(unused_unsafe)]
    let leaf7 = unsafe {
        if std::arch::x86_64::__cpuid(0).eax < 7 {
            return false;
        }
        std::arch::x86_64::__cpuid_count(7, 0)
    };
    let (amx_bf16, amx_tile) = (leaf7.edx >> 22 & 1 == 1, leaf7.edx >> 24 & 1 == 1);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    const SYS_ARCH_PRCTL: usize = 158;
    const ARCH_GET_XCOMP_PERM: usize = 0x1022;
    const ARCH_REQ_XCOMP_PERM: usize = 0x1023;
    const XFEATURE_XTILEDATA: usize = 18;
    let request: isize;
    // SAFETY: the raw Linux system call arch_prctl(ARCH_REQ_XCOMP_PERM, 18), which asks
    // the kernel to let this process use the AMX tile data state; it takes two integers,
    // reads and writes no user memory, and clobbers only rax (its result), rcx and r11.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => request,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    if request != 0 {
        return false;
    }
    let mut granted: u64 = 0;
    let status: isize;
    // SAFETY: arch_prctl(ARCH_GET_XCOMP_PERM, &granted) writes the permitted feature mask
    // (8 bytes) to `granted`, a live local; rcx and r11 are clobbered by `syscall`.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => status,
            in("rdi") ARCH_GET_XCOMP_PERM,
            in("rsi") &mut granted as *mut u64,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    status == 0 && granted >> XFEATURE_XTILEDATA & 1 == 1
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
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

    /// `W x` and `x W^T` of the bf16-rounded operands in f64, with the bound on f32
    /// summation error: `K` ulps of the sum of magnitudes.
    fn check(kernel: Bf16Kernel, terms: Terms, o: usize, i: usize, l: usize, transposed_x: bool) {
        let w = data(o * i, 1);
        let xd = data(i * l, 2);
        let weight = Bf16Weight::new(&w, o, i, kernel, terms);
        let (pa, pb) = terms.parts();
        // x [I, L], either dense or the transpose of a dense [L, I].
        let x = if transposed_x {
            View::dense(&xd, l, i).t()
        } else {
            View::dense(&xd, i, l)
        };
        let xv = |r: usize, c: usize| x.data[r * x.rs as usize + c * x.cs as usize];
        let bias = data(o * l, 9);
        let mut left = bias.clone();
        weight.left_product(&mut left, x, true);
        let mut right = bias.clone();
        weight.right_product(&mut right, x.t(), true);
        for oc in 0..o {
            for c in 0..l {
                let (mut sum, mut mag) = (0.0f64, 0.0f64);
                for ic in 0..i {
                    let (wv, x) = (w[oc * i + ic], xv(ic, c));
                    for (a, b) in pa.iter().zip(pb) {
                        let p = a.of(wv) as f64 * b.of(x) as f64;
                        sum += p;
                        mag += p.abs();
                    }
                }
                let bound = (pa.len() * i + 2) as f64 * f32::EPSILON as f64 * (mag + 2.0);
                let want_left = bias[oc * l + c] as f64 + sum;
                let want_right = bias[c * o + oc] as f64 + sum;
                let got_left = left[oc * l + c] as f64;
                let got_right = right[c * o + oc] as f64;
                assert!(
                    (got_left - want_left).abs() <= bound && (got_right - want_right).abs() <= bound,
                    "{kernel:?} {o}x{i}x{l} at ({oc}, {c}): {got_left} / {got_right}, want {want_left} / {want_right}"
                );
            }
        }
    }

    const SHAPES: [(usize, usize, usize); 6] = [
        (128, 128, 300),
        (1, 128, 77),
        (2, 256, 129),
        (33, 40, 31),
        (256, 6, 1000),
        (64, 512, 17),
    ];

    /// Every shape, both term counts, `x` dense and transposed.
    fn check_all(kernel: Bf16Kernel) {
        for (o, i, l) in SHAPES {
            for terms in [Terms::One, Terms::Three] {
                check(kernel, terms, o, i, l, false);
                check(kernel, terms, o, i, l, true);
            }
        }
    }

    /// `left_product_of_rows` against `left_product` of the stored activation: the same
    /// bits, for either kernel and term count, odd and even `K`, `N` not a multiple of 16.
    fn check_rows(kernel: Bf16Kernel) {
        for (o, i, l) in [(128, 128, 300), (33, 41, 77), (2, 256, 1000), (256, 6, 17)] {
            let w = data(o * i, 1);
            // A row producer with work of its own (the activation of a ResNet block).
            let produce = |r: usize, row: &mut [f32]| {
                for (c, v) in row.iter_mut().enumerate() {
                    let x = ((r * 7919 + c * 104729) % 20011) as f32 / 7000.0 - 1.3;
                    *v = (x * 1.7 - 0.2).max(0.0);
                }
            };
            let mut x = vec![0.0f32; i * l];
            x.chunks_mut(l)
                .enumerate()
                .for_each(|(r, row)| produce(r, row));
            for terms in [Terms::One, Terms::Three] {
                let weight = Bf16Weight::new(&w, o, i, kernel, terms);
                let bias = data(o * l, 9);
                let (mut stored, mut produced) = (bias.clone(), bias.clone());
                weight.left_product(&mut stored, View::dense(&x, i, l), true);
                weight.left_product_of_rows(&mut produced, None, l, produce, true);
                let same = stored
                    .iter()
                    .zip(&produced)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{kernel:?} {terms:?} {o}x{i}x{l}: not the same bits");
                // Over the bias rows instead: `dst`'s old values (NaN here) are not read.
                let b = data(o, 4);
                let mut stored: Vec<f32> = (0..o * l).map(|e| b[e / l]).collect();
                weight.left_product(&mut stored, View::dense(&x, i, l), true);
                let mut produced = vec![f32::NAN; o * l];
                weight.left_product_of_rows(&mut produced, Some(&b), l, produce, true);
                let same = stored
                    .iter()
                    .zip(&produced)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(
                    same,
                    "{kernel:?} {terms:?} {o}x{i}x{l}: bias, not the same bits"
                );
            }
        }
    }

    /// `affine` (on AMX, the tiles started from the bias) against `left_product` onto the
    /// bias written out: the same bits, partial blocks included.
    fn check_affine(kernel: Bf16Kernel) {
        for (o, i, l) in [(128, 128, 300), (33, 41, 77), (2, 256, 1000), (256, 6, 17)] {
            let w = data(o * i, 1);
            let x = data(i * l, 2);
            let bias = data(o, 3);
            for terms in [Terms::One, Terms::Three] {
                let weight = Bf16Weight::new(&w, o, i, kernel, terms);
                let mut want: Vec<f32> = (0..o * l).map(|e| bias[e / l]).collect();
                weight.left_product(&mut want, View::dense(&x, i, l), true);
                let got = weight.affine(&bias, View::dense(&x, i, l), true);
                let same = got.len() == want.len()
                    && got
                        .iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{kernel:?} {terms:?} {o}x{i}x{l}: not the same bits");
            }
        }
    }

    #[test]
    fn affine_is_the_product_onto_the_bias() {
        check_affine(Bf16Kernel::Emulated);
    }

    #[test]
    fn produced_rows_are_the_stored_product() {
        check_rows(Bf16Kernel::Emulated);
    }

    #[test]
    fn emulation_is_the_bf16_product() {
        check_all(Bf16Kernel::Emulated);
    }

    // The AMX kernel's tests need a CPU with AMX, so they are ignored by default and
    // reported as such; `.ci/run` runs them (`cargo test --release amx_kernel --
    // --ignored`) where /proc/cpuinfo lists `amx_tile`. Run without AMX they fail.
    fn require_amx() {
        assert!(
            amx_available(),
            "no AMX on this machine: these tests need it"
        );
    }

    #[test]
    #[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
    fn amx_kernel_affine_is_the_product_onto_the_bias() {
        require_amx();
        check_affine(Bf16Kernel::Amx);
    }

    #[test]
    #[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
    fn amx_kernel_produced_rows_are_the_stored_product() {
        require_amx();
        check_rows(Bf16Kernel::Amx);
    }

    #[test]
    #[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
    fn amx_kernel_is_the_bf16_product() {
        require_amx();
        check_all(Bf16Kernel::Amx);
    }

    /// Where AMX runs, it and the emulation agree to the f32 summation-order bound.
    #[test]
    #[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
    fn amx_kernel_agrees_with_the_emulation() {
        require_amx();
        let (o, i, l) = (128, 256, 500);
        let (w, xd) = (data(o * i, 4), data(i * l, 6));
        for terms in [Terms::One, Terms::Three] {
            let x = View::dense(&xd, i, l);
            let run = |kernel| {
                let mut out = vec![0.0f32; o * l];
                Bf16Weight::new(&w, o, i, kernel, terms).left_product(&mut out, x, true);
                out
            };
            let (amx, emulated) = (run(Bf16Kernel::Amx), run(Bf16Kernel::Emulated));
            let worst = amx
                .iter()
                .zip(&emulated)
                .map(|(a, e)| (a - e).abs())
                .fold(0.0, f32::max);
            // Terms are below 1 in magnitude: K of them sum with errors below K ulps of K.
            let bound = (3 * i) as f32 * f32::EPSILON * i as f32;
            assert!(worst <= bound, "{terms:?}: {worst} > {bound}");
        }
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    /// Not part of the suite: interleaved timings of one large product (`mlp1.left.4`'s
    /// shape). `cargo test --release --lib amx::speed -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn product_rates() {
        let (o, i, l) = (256, 256, 27000);
        let w: Vec<f32> = (0..o * i).map(|v| (v % 17) as f32 * 0.01).collect();
        let x: Vec<f32> = (0..i * l).map(|v| (v % 13) as f32 * 0.01).collect();
        let xv = View::dense(&x, i, l);
        let mut dst = vec![0.0f32; o * l];
        let flop = 2.0 * (o * i * l) as f64;
        let kinds: Vec<(&str, Option<Bf16Weight>)> = vec![
            ("f32 gemm", None),
            (
                "amx one",
                Some(Bf16Weight::new(&w, o, i, Bf16Kernel::Amx, Terms::One)),
            ),
            (
                "amx three",
                Some(Bf16Weight::new(&w, o, i, Bf16Kernel::Amx, Terms::Three)),
            ),
        ];
        let t = std::time::Instant::now();
        drop(pairs_of_right(xv, &[Part::Hi]));
        println!(
            "conversion alone: {:.2} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
        for round in 0..3 {
            for (name, p) in &kinds {
                let t = std::time::Instant::now();
                for _ in 0..5 {
                    match p {
                        None => matmul_into_with(&mut dst, View::dense(&w, o, i), xv, true, true),
                        Some(p) => p.left_product(&mut dst, xv, true),
                    }
                }
                let s = t.elapsed().as_secs_f64() / 5.0;
                println!(
                    "round {round} {name}: {:.2} ms, {:.0} GFLOP/s",
                    s * 1e3,
                    flop / s / 1e9
                );
            }
        }
    }
}
