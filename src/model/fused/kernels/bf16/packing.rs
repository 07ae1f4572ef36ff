//! The operand layouts of the AMX tile kernel (see the module doc of `bf16`): weights
//! packed as whole tiles at load, activations converted to bf16 pairs inside each product
//! in one streaming pass.

use rayon::prelude::*;

use super::detect::has_avx512bw;
use super::rounding::{pair, vector, Part};
use crate::model::fused::kernels::mat::View;
use crate::model::fused::kernels::param::Real;
use crate::model::fused::kernels::scratch::Scratch;
use crate::model::fused::kernels::simd::simd;

/// Rows of a tile.
pub(super) const TILE_ROWS: usize = 16;
/// bf16 values per tile row (64 bytes).
pub(super) const TILE_K: usize = 32;
/// u32 pairs per tile (16 rows of 16 pairs).
pub(super) const TILE_PAIRS: usize = 256;
/// The micro-kernel's output block: 2 x 2 tiles.
pub(super) const BLOCK: usize = 32;

/// `v` rounded up to a multiple of `to`.
pub(super) fn round_up(v: usize, to: usize) -> usize {
    v.div_ceil(to) * to
}

/// The row stride, in pairs, of an activation `[K, n]` as a right operand: `n` padded to
/// whole blocks, and by one cache line (16 pairs) more where that is a multiple of 128
/// pairs (`n` = 500, 1000, 27 000, ...). A tile reads 16 rows of 64 bytes at this stride,
/// and the AVX512-BF16 kernel reads a block's strip (two lines a row) once per eight
/// output rows. At a multiple of 512 bytes those rows fall in at most 16 of a 64-set L1
/// cache's sets (at a multiple of 1 KB in 8), whose 12 ways hold fewer lines than the
/// strip of a long `K`, so they evict each other between those reads; an odd number of
/// cache lines spreads them over every set (the kernel's loop alone on a `[128, 1024]`
/// operand: 1.2-1.6x faster; the whole product at `n` = 1000, with the conversion:
/// 4-10 %).
pub(super) fn right_width(n: usize) -> usize {
    let width = round_up(n.max(1), BLOCK);
    if width.is_multiple_of(128) {
        width + 16
    } else {
        width
    }
}

/// Tile blocks along `K` of one operand section.
pub(super) fn k_blocks_of(k: usize) -> usize {
    k.div_ceil(TILE_K).max(1)
}

/// Packs the strided left operand `a [M, K]` into `pairs` as tiles (see the module's
/// layout), one section of `K` tile blocks per part, reusing the allocation. Returns the
/// tile blocks along the whole (sectioned) `K`.
pub(super) fn pack_a_into(pairs: &mut Vec<u32>, a: View<f32>, parts: &[Part]) -> usize {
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
pub(super) fn pack_b_into(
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

/// The activation `x [K, N]` as a right operand: row `r` of the result holds, for every
/// column `n`, the pair of rows `2 r, 2 r + 1` of the section `part` belongs to (pairs
/// past `K` or `N` are zero), `[k_blocks * 16, right_width(N)]`. Rows are converted in
/// parallel, each read and written in order. The pairs are stored as f32 bit patterns in
/// a pooled buffer (only ever moved, never used as floats).
pub(super) fn pairs_of_right(x: View<f32>, parts: &[Part]) -> (Scratch<f32>, usize) {
    let (k, n) = (x.rows, x.cols);
    let kb1 = k_blocks_of(k);
    let width = right_width(n);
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
pub(super) fn pairs_of_produced_rows<T: Real>(
    k: usize,
    n: usize,
    parts: &[Part],
    row: impl Fn(usize, &mut [T]) + Sync,
) -> (Scratch<f32>, usize) {
    let kb1 = k_blocks_of(k);
    let width = right_width(n);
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
pub(super) fn pairs_of_left(x: View<f32>, parts: &[Part]) -> (Scratch<f32>, usize) {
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
pub(super) fn as_pairs(v: &[f32]) -> &[u32] {
    // SAFETY: f32 and u32 have the same size and alignment, and every bit pattern is a
    // valid u32.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u32>(), v.len()) }
}
