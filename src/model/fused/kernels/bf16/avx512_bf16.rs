//! The AVX512-BF16 block kernel: `vdpbf16ps` on vector registers, over the same tile
//! layouts as the AMX kernel, for CPUs with AVX512-BF16 and no AMX (AMD Zen 4 and later,
//! Intel Cooper Lake). Each instruction adds to 16 f32 lanes the products of 16 pairs of
//! bf16 values by 16 others: a C tile row (16 output columns) gains, for one pair `q`
//! along `K`, `A[r, q]` (broadcast) times row `q` of the B tile, exactly the sums that
//! `tdpbf16ps` forms tile by tile.
//!
//! The block is computed eight output rows at a time: 8 rows x 32 columns are 16
//! accumulators, and each pair along `K` loads two B vectors and eight A pairs for 16
//! products, so that the multiplier, not the loads, sets the pace.

use super::block::{BlockIo, BlockKernel, Sweep};
use super::detect::avx512_bf16_available;

/// Output rows per pass over `K`.
const ROWS: usize = 8;

/// The AVX512-BF16 kernel; only [`Vectors::start`] creates one, and only where
/// [`avx512_bf16_available`] returned true.
pub(super) struct Vectors {
    _checked: (),
}

impl BlockKernel for Vectors {
    fn start() -> Self {
        assert!(
            avx512_bf16_available(),
            "AVX512-BF16 kernel used without AVX512-BF16"
        );
        Self { _checked: () }
    }

    unsafe fn run(&self, first: &Sweep, second: Option<&Sweep>, io: &BlockIo) {
        for r in (0..32).step_by(ROWS) {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU has AVX-512F and AVX512-BF16 (`start`); the reads and writes
            // are the caller's (see `rows`).
            unsafe {
                rows(first, second, io, r)
            };
        }
    }
}

/// Rows `r .. r + ROWS` of the block: loaded from `io.src`, every sweep's products added,
/// stored at `io.c`.
///
/// # Safety
/// The CPU must have AVX-512F and AVX512-BF16; `r + ROWS <= 32`, `r` a multiple of
/// `ROWS`; the contract of [`BlockKernel::run`] for the sweeps and `io`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn rows(first: &Sweep, second: Option<&Sweep>, io: &BlockIo, r: usize) {
    use std::arch::x86_64::*;
    // The rows lie in one tile of the left strips: strip `r / 16`, rows from `r % 16`.
    let (strip, row) = (r / 16, r % 16);
    let mut acc = [[_mm512_setzero_ps(); 2]; ROWS];
    for (j, acc) in acc.iter_mut().enumerate() {
        for (h, acc) in acc.iter_mut().enumerate() {
            // SAFETY: C tile (strip, h) row `row + j` is one `io` names at `src`.
            *acc = unsafe { _mm512_loadu_ps(io.src.add((r + j) * io.lds + h * io.half)) };
        }
    }
    for s in std::iter::once(first).chain(second) {
        let (a, b) = (s.a, s.b);
        let a0 = a.first + strip * a.next + row * a.stride;
        let (b0, b1) = (b.first, b.first + b.next);
        for kb in 0..s.k_blocks {
            // SAFETY: every offset below addresses a pair of tile `kb < k_blocks` of the
            // sweep's strips (rows `row .. row + ROWS` of a left tile, rows `0 .. 16` of
            // both right tiles), inside the operands by the caller's contract.
            unsafe {
                let pa = a.pairs.as_ptr().add(a0 + kb * a.k_step);
                let pb0 = b.pairs.as_ptr().add(b0 + kb * b.k_step);
                let pb1 = b.pairs.as_ptr().add(b1 + kb * b.k_step);
                for q in 0..16 {
                    let v0: __m512bh =
                        std::mem::transmute(_mm512_loadu_si512(pb0.add(q * b.stride).cast()));
                    let v1: __m512bh =
                        std::mem::transmute(_mm512_loadu_si512(pb1.add(q * b.stride).cast()));
                    for (j, acc) in acc.iter_mut().enumerate() {
                        let x: __m512bh = std::mem::transmute(_mm512_set1_epi32(
                            *pa.add(j * a.stride + q) as i32,
                        ));
                        acc[0] = _mm512_dpbf16_ps(acc[0], x, v0);
                        acc[1] = _mm512_dpbf16_ps(acc[1], x, v1);
                    }
                }
            }
        }
    }
    for (j, acc) in acc.iter().enumerate() {
        for (h, &acc) in acc.iter().enumerate() {
            // SAFETY: C tile (strip, h) row `row + j` is one `io` names at `c`.
            unsafe { _mm512_storeu_ps(io.c.add((r + j) * io.ldc + 16 * h), acc) };
        }
    }
}
