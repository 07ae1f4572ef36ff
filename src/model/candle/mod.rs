//! The GCT-Net forward graph in candle ops (Guo et al., "Graph Context Transformation
//! Learning for Progressive Correspondence Pruning", AAAI 2024), block by block as
//! `docs/architecture.md` describes it, on any candle device: the CPU, and CUDA or Metal with
//! the `cuda` or `metal` feature.
//!
//! This is the readable, architecture-shaped path; the fused CPU engine ([`super::fused`]) is the
//! fast one behind the same names (`Gcet`, `ResNetBlock`, ...), and both pass the same
//! parity tests. Each module is built with `new(vb, ..)` from a [`candle_nn::VarBuilder`]
//! rooted at its checkpoint prefix (the checkpoint's own key names, no mapping) and applied
//! with `forward`. Features are `[B, C, N]`, the kNN graph's edges `[B, 2C, N k]`. Batch
//! norms are folded on the host at load; the kNN is one matrix product and a top-k; norms
//! take two passes; nothing inside the network comes back to the host.
//!
//! ```no_run
//! use candle_core::{DType, Device, Tensor};
//! # fn main() -> gctnet::Result<()> {
//! let weights = gctnet::Weights::open("gctnet.safetensors")?;
//! let cfg = weights.config()?.clone();
//! let device = Device::Cpu; // or Device::new_cuda(0)? with the `cuda` feature
//! let net = weights.build_on(DType::F32, &device, |vb| {
//!     gctnet::model::candle::GctNet::new(vb, &cfg)
//! })?;
//! let x = Tensor::zeros((1, 2000, 4), DType::F32, &device)?;
//! let out = net.forward(&x, &gctnet::Trace::off())?;
//! # Ok(()) }
//! ```
//!
//! Reading order: [`nn`], [`layers`], [`gcet`], [`gcgt`], [`ds_block`], [`gctnet`]; then
//! [`oanet`].

pub mod ds_block;
pub mod gcet;
pub mod gcgt;
pub mod gctnet;
pub mod layers;
pub mod nn;
pub mod oanet;

pub use gctnet::GctNet;
pub use oanet::OaNet;
