//! Matrix products with bf16 operands and f32 accumulation: on Intel AMX tiles where the
//! CPU and the operating system provide them (`tdpbf16ps`), with AVX512-BF16 vector
//! instructions (`vdpbf16ps`) on the same operand layouts where the CPU has those, and
//! otherwise as a portable emulation that rounds both operands to bf16 and multiplies them
//! in f32 through the ordinary product. A product of two bf16 values is exact in f32 (8 + 8
//! significant bits), so the three kernels compute the same sums of the same exact terms
//! and differ only in the order of the f32 additions.
//!
//! Rounding is to nearest, ties to even, as PyTorch's and OpenVINO's f32 -> bf16 casts
//! round. The weights are rounded and laid out once, at load ([`Bf16Weight`]); the
//! activations are rounded as they are packed, inside each product.
//!
//! Layouts, read by both the AMX and the AVX512-BF16 kernel (`tiled`; all zero-padded; a
//! tile is 16 rows of 64 bytes, read at any row stride):
//! - weights, packed at load as whole tiles, 1 KiB each, contiguous: as a left operand
//!   `W [O, I]`, tile `(mb, kb)` holds rows `16 mb ..`, columns `32 kb ..`, row-major; as a
//!   right operand `W^T [I, O]`, in the pair-interleaved (VNNI) layout `tdpbf16ps` reads:
//!   tile `(nb, kb)` row `p` holds, for the 16 columns `16 nb ..`, the pairs
//!   `(W^T[32 kb + 2p, n], W^T[32 kb + 2p + 1, n])`. Tiles are ordered `mb`- (`nb`-)
//!   major, `O` padded to a multiple of 32.
//! - activations, converted inside each product in one streaming pass: as a right operand,
//!   row `p` holds the pairs of rows `2p, 2p + 1` across all columns (the VNNI layout, a
//!   tile is 16 of its rows at the matrix's stride, a whole number of blocks and, where
//!   that is a multiple of 512 bytes, a cache line more: `right_width`); as a left
//!   operand, the pairs of
//!   consecutive columns, row by row. Converting tile by tile instead read the f32
//!   activation in 512-byte pieces of far-apart rows and was bound by cache misses.
//!
//! Three terms (`Terms::Three`) split each operand into `hi + lo`; each operand then has
//! sections along `K`, and a product is one or two sweeps of the micro-kernel over them.

mod amx;
mod avx512_bf16;
mod block;
mod detect;
mod emulated;
mod kernel;
mod packing;
mod rounding;
mod tiled;
mod weight;

pub use detect::amx_available;
pub use kernel::{bf16_weights_kernel, with_bf16_weights, Bf16Kernel, Terms};
pub use weight::Bf16Weight;
