//! GCT-Net, block by block as `docs/architecture.md` describes it (Guo et al., "Graph Context
//! Transformation Learning for Progressive Correspondence Pruning", AAAI 2024), and OANet
//! (Zhang et al., ICCV 2019; `docs/oanet.md`), in two backends with one set of names, side
//! by side with the same files (`nn`, `layers`, `gcet`, `gcgt`, `ds_block`, `gctnet`,
//! `oanet`):
//!
//! - [`candle`]: the forward graph in candle ops, on any candle device (CPU, CUDA, Metal);
//!   the architecture-shaped page to read first.
//! - [`fused`]: the fused CPU engine, per-pair row-major matrices through its own kernels
//!   (grouped by operation), with candle as the loader and the container of inputs and
//!   outputs; the fastest on a CPU and the default ([`GctNet`] is its network).
//!
//! This module holds what both share, one file per concern: the configurations
//! ([`Config`], [`OaNetConfig`], and [`Architecture`], which of them a file holds), the checks every input passes ([`degeneracy`] and the rest of `input`),
//! the checkpoint's key paths (`keys`), batch-norm folding (`batch_norm`), parameters
//! read on the host (`host`), the constants (`constants`), the output types
//! ([`ForwardOutput`], [`DsOutput`]), the geometric step after the network
//! (`geometric_step`), what surrounds the network in fundamental-matrix mode
//! ([`normalise_pixel_pairs`], [`unnormalise_fundamental`]), and the inspection path
//! ([`Trace`]). Nothing here imports from
//! either backend; the backends import from here, and from `crate::error` and
//! `crate::geometry`.
//!
//! Layout: point features are `[B, C, N]` (the checkpoint's `[B, C, N, 1]` without the
//! unit axis), graph features `[B, 2C, N * k]`. Every module is built from a
//! [`candle_nn::VarBuilder`] rooted at its checkpoint prefix, so tensors are looked up by
//! the checkpoint's own key names (`ds_0.gc.mlp1.left.4.weight`).

mod batch_norm;
pub mod candle;
mod config;
pub(crate) mod constants;
mod fundamental;
pub mod fused;
mod geometric_step;
mod host;
mod input;
mod keys;
mod output;
mod trace;

pub use config::{
    Architecture, Config, OaNetConfig, MAX_CONFIG_COUNT, MAX_POINTS, MAX_SIDE_CHANNELS,
};
pub use constants::{MIN_DISTINCT_POINTS, PIXEL_LIKE_MAGNITUDE};
pub use fundamental::{
    normalise_pixel_pairs, unnormalise_fundamental, ImageTransforms, NormalisedPair,
};
pub use fused::kernels::{amx_available, keep_freed_memory, Bf16Kernel, Kernels, Terms};
pub use fused::{GctNet, OaNet};
pub use input::degeneracy;
pub use output::{DsOutput, ForwardOutput};
pub use trace::Trace;
