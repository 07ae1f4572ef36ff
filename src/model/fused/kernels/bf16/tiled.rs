//! The products on the tile layouts `packing` lays out, for both kernels that read them:
//! the output in 32 x 32 blocks (2 x 2 tiles of 16 x 16), in parallel chunks, each block
//! computed by a [`BlockKernel`] (AMX's `tdpbf16ps` on tile registers, or AVX512-BF16's
//! `vdpbf16ps` on vector registers) from the same operands, with the same bounds checks.

use std::marker::PhantomData;
use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::amx::Tiles;
use super::avx512_bf16::Vectors;
use super::block::{BlockIo, BlockKernel, Operand, Sweep};
use super::kernel::Terms;
use super::packing::{
    as_pairs, k_blocks_of, pairs_of_left, pairs_of_produced_rows, pairs_of_right, round_up, BLOCK,
    TILE_K, TILE_PAIRS, TILE_ROWS,
};
use crate::model::fused::kernels::mat::View;
use crate::model::fused::kernels::param::Real;

/// The kernels that compute a block from the tile layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum TileKernel {
    /// [`Tiles`]: AMX.
    Amx,
    /// [`Vectors`]: AVX512-BF16.
    Avx512Bf16,
}

/// A [`TileKernel`] started on this thread ([`BlockKernel::start`]).
enum Started {
    Amx(Tiles),
    Avx512Bf16(Vectors),
}

impl Started {
    fn new(kernel: TileKernel) -> Self {
        match kernel {
            TileKernel::Amx => Started::Amx(Tiles::start()),
            TileKernel::Avx512Bf16 => Started::Avx512Bf16(Vectors::start()),
        }
    }

    /// [`BlockKernel::run`] of the started kernel.
    ///
    /// # Safety
    /// That of [`BlockKernel::run`].
    unsafe fn run(&self, first: &Sweep, second: Option<&Sweep>, io: &BlockIo) {
        // SAFETY: the caller's contract is the kernel's.
        unsafe {
            match self {
                Started::Amx(k) => k.run(first, second, io),
                Started::Avx512Bf16(k) => k.run(first, second, io),
            }
        }
    }
}

/// `dst += W x` for `x [K, N]`, `dst` dense `[rows, N]`, `W` packed as left tiles.
pub(super) fn left_product(
    kernel: TileKernel,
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
    tiled_left(kernel, &out, rows, left, dims, b, width, terms, parallel)
}

/// `W x + bias` for `x [K, N]`, a new dense `[bias.len(), N]` matrix: the tiles start from
/// the bias, so the result is written once and never read.
pub(super) fn affine(
    kernel: TileKernel,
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
    tiled_left(
        kernel,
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
    // SAFETY: the capacity is m n, and `tiled_left` with a bias writes every
    // element of the dense [m, n] result (`run_blocks` visits every 32 x 32
    // block of it and `block` stores each block's whole clipped extent),
    // reading none of them.
    unsafe { dst.set_len(m * n) };
    dst
}

/// `dst += W x`, or with `bias` `dst = bias + W x` (`dst` then never read), for the
/// `x [K, n]` whose row `r` `row(r, buf)` writes into `buf`; `(rows, K)` is `W`'s shape.
#[allow(clippy::too_many_arguments)]
pub(super) fn left_product_of_rows<T: Real>(
    kernel: TileKernel,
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
    tiled_left(kernel, &out, rows, left, dims, b, width, terms, parallel)
}

/// Columns (or rows) of the output each parallel task computes: a multiple of the
/// 32-wide block.
const CHUNK: usize = 512;

/// `out [M, N] += A x` (or `= bias + A x`, [`SharedOut::init`]), `A` packed as tiles at
/// load, `x [K, N]` given as its right-operand pairs `b` (row stride `width`,
/// [`pairs_of_right`]).
#[allow(clippy::too_many_arguments)]
fn tiled_left(
    kernel: TileKernel,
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
        "tile operand layout"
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
    run_blocks(
        kernel,
        out,
        (m, n),
        kb1,
        sweeps,
        true,
        left,
        right,
        parallel,
    );
}

/// `dst [L, O] += x B`, `x [L, K]` converted here, `B [K, O]` packed at load.
pub(super) fn right_product(
    kernel: TileKernel,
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
        "tile operand layout"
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
    run_blocks(
        kernel,
        &dst,
        (l, o),
        kb1,
        sweeps,
        false,
        left,
        right,
        parallel,
    );
}

/// Every 32 x 32 block of `dst [rows, cols] += A B`, summed over `sweeps` (`(first weight
/// section, sections)`, of `kb1` tile blocks each): the operands' strips of a block start
/// at `left(r0, section)` and `right(c0, section)`. In parallel chunks of [`CHUNK`]
/// columns (`by_columns`) or rows, each task with its own started `kernel`.
#[allow(clippy::too_many_arguments)]
fn run_blocks<'a>(
    kernel: TileKernel,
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
        let kernel = Started::new(kernel);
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
            unsafe { block(&kernel, first, second, out, rows, cols, r0, c0) };
        }
    };
    let chunks = split.div_ceil(CHUNK);
    if parallel && chunks > 1 && rayon::current_num_threads() > 1 {
        (0..chunks).into_par_iter().for_each(task);
    } else {
        (0..chunks).for_each(task);
    }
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
// task its own column or row range; `block`'s contract).
unsafe impl Sync for SharedOut<'_> {}

/// `out[r0 .. r0 + 32, c0 .. c0 + 32] += A B` (clipped to `rows x cols`), summed over
/// `first` and, when given, `second`, in one pass of `kernel`: the output is loaded once,
/// accumulates both sweeps, and is stored once. In each sweep `a` is the block's two
/// 16-row strips of the left operand and `b` its two 16-column strips of the right one,
/// `k_blocks` tiles each; the second sweep has the first's strides and steps.
///
/// With `out.init` the block is not read: it starts from the bias of its rows.
///
/// # Safety
/// `out` must point to a live dense `rows x cols` f32 matrix (`len == rows * cols`) whose
/// block `[r0 .., c0 ..]` no other thread accesses during the call; with `out.init` its
/// elements may be uninitialised (they are only written).
#[allow(clippy::too_many_arguments)]
unsafe fn block(
    kernel: &Started,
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
        "tile block out of bounds"
    );
    let full = r0 + BLOCK <= rows && c0 + BLOCK <= cols;
    // A partial block goes through a zeroed 32 x 32 copy; a full block (nearly all of
    // them) needs none, and zeroing 4 KiB on the stack per block was a visible share of
    // the tile kernel's time.
    let mut tmp = Vec::new();
    let (c, ldc) = if full {
        // SAFETY: `r0 * cols + c0` < `len` (checked above).
        (unsafe { out.ptr.add(r0 * cols + c0) }, cols)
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
        (tmp.as_mut_ptr(), BLOCK)
    };
    // Where the C tiles start from: the block itself (or `tmp`), or, for a full block
    // with a bias, the bias rows (16 values each, the same for both column halves).
    let (src, lds, half) = match (&out.init, full) {
        (Some(t), true) => (t[r0 * 16..].as_ptr(), 16, 0),
        _ => (c.cast_const(), ldc, 16),
    };
    let io = BlockIo {
        c,
        ldc,
        src,
        lds,
        half,
    };
    // SAFETY: the sweeps' tiles lie inside their operands and share strides and steps
    // (checked above). The C tile rows `io` names are 32 rows of 32 f32 at `c` (and at
    // `src` without a bias): the block of the matrix for a full block (`r0 + 32 <= rows`,
    // `c0 + 32 <= cols`), `tmp` for a partial one; for a full block with a bias, `src`
    // names rows `r0 .. r0 + 32` of `init`, 16 values each (`half` 0), inside it (checked
    // above). The caller keeps other threads off the block.
    unsafe { kernel.run(&first, second.as_ref(), &io) };
    if !full {
        for r in 0..(rows - r0).min(BLOCK) {
            for j in 0..(cols - c0).min(BLOCK) {
                // SAFETY: inside the matrix (clipped above).
                unsafe { *out.ptr.add((r0 + r) * cols + c0 + j) = tmp[r * BLOCK + j] };
            }
        }
    }
}
