//! The AMX tile kernel: `tdpbf16ps` on 2 x 2 output tiles per 32 x 32 block, over the
//! operands `packing` lays out, in parallel chunks of the output, each task on its own
//! tile configuration.

use std::marker::PhantomData;
use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::detect::amx_available;
use super::kernel::Terms;
use super::packing::{
    as_pairs, k_blocks_of, pairs_of_left, pairs_of_produced_rows, pairs_of_right, round_up, BLOCK,
    TILE_K, TILE_PAIRS, TILE_ROWS,
};
use crate::model::fused::kernels::mat::View;
use crate::model::fused::kernels::param::Real;

/// `dst += W x` for `x [K, N]`, `dst` dense `[rows, N]`, `W` packed as left tiles.
pub(super) fn left_product(
    dst: &mut [f32],
    rows: usize,
    left: &[u32],
    x: View<f32>,
    terms: Terms,
    parallel: bool,
) {
    let (b, width) = pairs_of_right(x, terms.tile_parts().1);
    let dims = (x.rows, x.cols);
    let out = SharedOut::new(dst, None);
    let b = as_pairs(&b);
    amx_left(&out, rows, left, dims, b, width, terms, parallel)
}

/// `W x + bias` for `x [K, N]`, a new dense `[bias.len(), N]` matrix: the tiles start from
/// the bias, so the result is written once and never read.
pub(super) fn affine(
    bias: &[f32],
    left: &[u32],
    x: View<f32>,
    terms: Terms,
    parallel: bool,
) -> Vec<f32> {
    let (m, n) = (bias.len(), x.cols);
    let (b, width) = pairs_of_right(x, terms.tile_parts().1);
    let mut dst: Vec<f32> = Vec::with_capacity(m * n);
    let out = SharedOut::over_bias(&mut dst.spare_capacity_mut()[..m * n], bias);
    amx_left(
        &out,
        m,
        left,
        (x.rows, n),
        as_pairs(&b),
        width,
        terms,
        parallel,
    );
    drop(out);
    // SAFETY: the capacity is m n, and `amx_left` with a bias writes every
    // element of the dense [m, n] result (`run_blocks` visits every 32 x 32
    // block of it and `Tiles::block` stores each block's whole clipped extent),
    // reading none of them.
    unsafe { dst.set_len(m * n) };
    dst
}

/// `dst += W x`, or with `bias` `dst = bias + W x` (`dst` then never read), for the
/// `x [K, n]` whose row `r` `row(r, buf)` writes into `buf`; `(rows, K)` is `W`'s shape.
#[allow(clippy::too_many_arguments)]
pub(super) fn left_product_of_rows<T: Real>(
    dst: &mut [f32],
    bias: Option<&[f32]>,
    (rows, k): (usize, usize),
    left: &[u32],
    n: usize,
    row: impl Fn(usize, &mut [T]) + Sync,
    terms: Terms,
    parallel: bool,
) {
    let (b, width) = pairs_of_produced_rows(k, n, terms.tile_parts().1, row);
    let b = as_pairs(&b);
    let out = SharedOut::new(dst, bias);
    let dims = (k, n);
    amx_left(&out, rows, left, dims, b, width, terms, parallel)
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
pub(super) fn right_product(
    dst: &mut [f32],
    o: usize,
    b: &[u32],
    x: View<f32>,
    terms: Terms,
    parallel: bool,
) {
    let (w_parts, x_parts, sweeps) = terms.tile_parts();
    let (l, kb1) = (x.rows, k_blocks_of(x.cols));
    let wkb = kb1 * w_parts.len();
    assert!(
        b.len() == round_up(o.max(1), BLOCK) * wkb * TILE_K / 2 && dst.len() == l * o,
        "AMX operand layout"
    );
    let (a, width) = pairs_of_left(x, x_parts);
    let a = as_pairs(&a);
    let dst = SharedOut::new(dst, None);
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

/// The output matrix of a product, shared by tasks that write disjoint parts of it, for
/// as long as the slice it was made from is borrowed (`'a`).
struct SharedOut<'a> {
    ptr: *mut f32,
    len: usize,
    /// `None`: the product is added to the matrix's values. `Some(t)`: the matrix is
    /// overwritten, never read, with the product added to a bias given as [`bias_tiles`]
    /// (only for left products, where the bias is per row); it may then be uninitialised.
    init: Option<Vec<f32>>,
    _slice: PhantomData<&'a mut [f32]>,
}

impl<'a> SharedOut<'a> {
    /// `dst += ..`, or with `bias`, `dst = bias + ..` (`dst` is then never read).
    fn new(dst: &'a mut [f32], bias: Option<&[f32]>) -> Self {
        Self {
            ptr: dst.as_mut_ptr(),
            len: dst.len(),
            init: bias.map(bias_tiles),
            _slice: PhantomData,
        }
    }

    /// `dst = bias + ..` into memory not yet initialised (written, never read).
    fn over_bias(dst: &'a mut [MaybeUninit<f32>], bias: &[f32]) -> Self {
        Self {
            ptr: dst.as_mut_ptr().cast::<f32>(),
            len: dst.len(),
            init: Some(bias_tiles(bias)),
            _slice: PhantomData,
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

// SAFETY: a `SharedOut` is a `&'a mut [f32]` split among tasks: it cannot outlive the
// slice (`'a`), and the tasks sharing it write disjoint elements (`run_blocks` gives each
// task its own column or row range; `Tiles::block`'s contract).
unsafe impl Sync for SharedOut<'_> {}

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
        let (base_a, base_b) = (a.pairs.as_ptr(), b.pairs.as_ptr());
        // What the kernel reads from memory (the general registers are too few for all of
        // it), by byte offset: [0] [8] [16] [24] the second sweep's start pointers (`a`'s
        // two strips, then `b`'s), [32] its tile count (0: none), [40] [48] both operands'
        // steps along `K` in bytes, [56] [64] the first rows the C tiles load from (rows
        // `0 .. 16`, then `16 .. 32`, of the left column half), [72] the offset of the
        // right column half, [80] the C tiles' load stride.
        let mut plan = [0usize; 11];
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
        plan[7] = src as usize;
        plan[8] = src as usize + 16 * lds;
        plan[9] = half;
        plan[10] = lds;
        #[cfg(target_arch = "x86_64")]
        // SAFETY: tiles are configured (`Tiles::start`) as 16 rows x 64 bytes (16 pairs,
        // or 16 f32). The block loads the four C tiles, runs both sweeps on them and
        // stores them, so no tile register is assumed to keep a value from another asm
        // block (tile registers cannot be named as operands). Each C tile load reads 16
        // rows at stride `lds` from its first row (`plan` [56] to [80]): for the block (or
        // `tmp`) its 32 rows of 128 bytes, inside the matrix for a full block (`r0 + 32 <=
        // rows`, `c0 + 32 <= cols`) and inside `tmp` otherwise; for the bias, rows `r0 ..
        // r0 + 32` of 64 bytes, inside `init` (checked above). Each operand tile load
        // reads 16 rows of 16 pairs at its operand's stride, from `first (+ next) + kb
        // k_step` for kb < k_blocks of each sweep: inside the operand's slice by the `end`
        // checks above (the second sweep's pointers, count and both steps come from
        // `plan`, a live local read only). The C tiles are stored at `c` with row stride
        // `ldc`: the same 32 rows of 128 bytes of the matrix or `tmp`. No other memory is
        // touched, the stack is not used, and only the named registers change (and the
        // flags).
        unsafe {
            std::arch::asm!(
                // The C tiles: both column halves of rows `0 .. 16`, then of `16 .. 32`.
                "mov {t}, [{plan} + 56]",
                "mov {lds}, [{plan} + 80]",
                "tileloadd tmm0, [{t} + {lds}*1]",
                "add {t}, [{plan} + 72]",
                "tileloadd tmm1, [{t} + {lds}*1]",
                "mov {t}, [{plan} + 64]",
                "tileloadd tmm2, [{t} + {lds}*1]",
                "add {t}, [{plan} + 72]",
                "tileloadd tmm3, [{t} + {lds}*1]",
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
                lds = out(reg) _,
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
