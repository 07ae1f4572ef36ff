//! One 32 x 32 block of a product on the tile layouts: the operands' strips a block
//! reads, where its output goes, and the trait of the kernels that compute it (AMX's
//! tile registers, AVX512-BF16's vector registers).

/// One operand of a block kernel: where its first tile starts and how to step. Pair `q`
/// of row `r` of the tile `kb` (along `K`) of strip `i` (0 or 1) lies at `first +
/// i next + kb k_step + r stride + q`: for a left operand row `r` is an output row and `q`
/// a pair along `K`; for a right one `r` is a pair along `K` and `q` an output column.
#[derive(Clone, Copy)]
pub(super) struct Operand<'a> {
    /// The whole packed operand (the bounds every tile read is checked against).
    pub pairs: &'a [u32],
    /// Offset (in pairs) of the first tile of the block's first 16-row or 16-column strip.
    pub first: usize,
    /// Offset from the first strip's tile to the second strip's.
    pub next: usize,
    /// Row stride of a tile.
    pub stride: usize,
    /// Offset from one tile to the next along `K`.
    pub k_step: usize,
}

impl Operand<'_> {
    /// The one past the last pair any tile of the block reads: 16 rows of 16 pairs.
    pub fn end(&self, k_blocks: usize) -> usize {
        self.first + self.next + (k_blocks - 1) * self.k_step + 15 * self.stride + 16
    }
}

/// One sweep of the micro-kernel along `K`: the block's strips of both operands and the
/// tile blocks to take.
pub(super) struct Sweep<'a> {
    pub a: Operand<'a>,
    pub b: Operand<'a>,
    pub k_blocks: usize,
}

/// Where a block's output tiles start from and go to, in f32 elements: C tile `(i, j)`
/// (`i`, `j` in 0, 1) row `r` is read, 16 values, from `src + (16 i + r) lds + j half`
/// and written back to `c + (16 i + r) ldc + 16 j`.
pub(super) struct BlockIo {
    pub c: *mut f32,
    pub ldc: usize,
    pub src: *const f32,
    pub lds: usize,
    pub half: usize,
}

/// A kernel that computes one 32 x 32 block of a product from the tile layouts:
/// `C[r, n] += sum_q A[r, q] . B[q, n]` over every sweep, each `A` pair (two bf16 values
/// along `K`) times the `B` pair below it, in f32.
pub(super) trait BlockKernel {
    /// This thread's kernel, ready to run blocks. Panics where the CPU lacks it.
    fn start() -> Self;

    /// Loads the block's four C tiles from `io.src`, adds `first`'s and then `second`'s
    /// products to them, and stores them at `io.c` ([`BlockIo`]).
    ///
    /// # Safety
    /// Every tile of both sweeps (16 rows of 16 pairs at its operand's stride, for `kb <
    /// k_blocks`) lies inside its operand's `pairs`; both sweeps have the same strides
    /// and steps; every C tile row that `io` names (16 f32) is valid for reads at `io.src`
    /// and for writes at `io.c`, and no other thread accesses them during the call.
    unsafe fn run(&self, first: &Sweep, second: Option<&Sweep>, io: &BlockIo);
}
