//! The CPU kernels of the fused engine: one pair at a time, row-major matrices, matrix
//! products straight into the `gemm` crate (which candle's CPU matmul also uses) with
//! whatever strides the operands have, and fused normalisation and element-wise passes
//! parallel over rows on rayon's pool. Grouped by operation, as llama.cpp's ggml-cpu is;
//! [`simd`] is the one place that picks the vector unit.
//!
//! Why not candle ops: each candle op allocates and makes one pass, and its element-wise
//! pool spin-waits at a barrier per op; on a busy 2-core machine that waiting cost more
//! than the arithmetic (bench/README.md, "Profile").

// Every unsafe block says, in a `// SAFETY:` comment, the contract it relies on and where
// each precondition is checked.
#![warn(clippy::undocumented_unsafe_blocks)]

mod affine;
mod bf16;
mod edges;
mod elementwise;
mod exp;
mod mat;
mod matmul;
mod norm;
mod param;
mod scratch;
mod simd;
mod softmax;
mod topk;

pub use affine::{affine, affine_rows_into, affine_t};
pub use bf16::{
    amx_available, bf16_weights_kernel, with_bf16_weights, Bf16Kernel, Bf16Weight, Terms,
};
pub use edges::{edge_differences, max_over_neighbours, relu_centre_minus_taps, Neighbours};
pub use elementwise::{add_assign, add_relu, relu, zip_apply};
pub use mat::{mats, stack, Mat, View};
pub use matmul::{matmul, matmul_into_with};
pub use norm::{layer_norm_rows, moments, norm_rows, row_means, scale_rows};
pub use param::{Buf, Real};
pub use scratch::{keep_freed_memory, Scratch};
pub use simd::simd;
// For `simd_each!`, which the image matching's SIFT kernels use.
#[cfg(feature = "images")]
pub(crate) use simd::simd_each;
#[cfg(feature = "images")]
pub use simd::{on_avx2, on_avx512, unit as vector_unit, Unit};
pub use softmax::softmax_rows;
pub use topk::top_k_of;

/// The kernels the fused engine runs on this machine, picked at run time: the vector
/// unit of the element-wise kernels, the kernel a bf16 network's products get, and
/// whether the CPU and the OS grant AMX. Its `Display` is the one line CI and the
/// benchmark record (`simd: avx512, bf16: emulated, amx: no`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub struct Kernels {
    /// `avx512`, `avx2` or `baseline`.
    pub simd: &'static str,
    /// What [`Bf16Kernel::best`] picks.
    pub bf16: Bf16Kernel,
    /// [`amx_available`].
    pub amx: bool,
}

impl Kernels {
    /// This machine's.
    pub fn detect() -> Self {
        Self {
            simd: match simd::unit() {
                simd::Unit::Avx512 => "avx512",
                simd::Unit::Avx2 => "avx2",
                simd::Unit::Baseline => "baseline",
            },
            bf16: Bf16Kernel::best(),
            amx: amx_available(),
        }
    }
}

impl std::fmt::Display for Kernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let amx = if self.amx { "yes" } else { "no" };
        let (simd, bf16) = (self.simd, self.bf16.name());
        write!(f, "simd: {simd}, bf16: {bf16}, amx: {amx}")
    }
}

#[cfg(test)]
mod tests {
    /// Which kernels this machine runs, one line for CI's log (`.ci/run` runs it with
    /// `--nocapture`).
    #[test]
    fn kernels_report() {
        println!("kernels: {}", super::Kernels::detect());
    }
}
