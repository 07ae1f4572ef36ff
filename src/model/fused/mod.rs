//! The fused CPU engine: GCT-Net block by block (docs/architecture.md, "Blocks"), each
//! pair as row-major matrices through the CPU kernels of `kernels` (grouped by
//! operation), with candle as the loader and the container of inputs and outputs. It has
//! the candle backend's names and files ([`super::candle`]), and passes the same parity
//! tests; here the blocks are fused where the architecture allows (GCET's edge features
//! are never built, norms run inside the products that read them), which makes it the
//! fastest path on a CPU and the default.
//!
//! Reading order: [`nn`] (primitive layers), [`layers`] (ResNet block, AFF, Interaction,
//! cluster/recover), [`gcet`], [`gcgt`], [`ds_block`], [`gctnet`]; then [`oanet`].

pub mod ds_block;
pub mod gcet;
pub mod gcgt;
pub mod gctnet;
// The crate's only unsafe code: SIMD and AMX intrinsics, `gemm` calls on strided views,
// and buffers written before their length is set, each block with its SAFETY contract.
#[allow(unsafe_code)]
pub(crate) mod kernels;
pub mod layers;
pub mod nn;
pub mod oanet;

pub use gctnet::GctNet;
pub use oanet::OaNet;
