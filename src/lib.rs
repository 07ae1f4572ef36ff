//! gctnet: GCT-Net inference in Rust.
//!
//! GCT-Net (Guo et al., "Graph Context Transformation Learning for Progressive
//! Correspondence Pruning", AAAI 2024) tells inliers from outliers among putative two-view
//! matches and estimates the essential matrix. This crate runs a converted checkpoint
//! with no Python at run time.
//!
//! - [`Pruner`] (in [`api`]): load once, prune many; what a matcher calls.
//! - [`model`]: the network, one module per block family of the architecture spec, in two
//!   backends: [`model::fused`], the fused CPU engine, and [`model::candle`], the same
//!   graph in candle ops for any candle device (select with [`Backend`]).
//! - [`geometry`]: eight-point, epipolar distances, pose with OpenCV `recoverPose`
//!   semantics, pose-error metrics; f64, no candle.
//! - [`weights`]: checked safetensors loading; [`io`]: `.npy`/`.npz`.
//! - [`matching`] (feature `images`, on by default): SIFT keypoints and nearest-neighbour
//!   matches from two images, the network's input; drawing of the result.
//! - [`dataset`]: evaluation sets with ground truth (OANet-format HDF5, `.npz` pairs);
//!   [`eval`]: the paper's metrics over them, per method.
//!
//! ```text
//! cargo run --release -- testdata/motorcycle/pairs.npy
//! ```
#![warn(missing_docs)]
// Unsafe code lives only in the fused engine's kernels (`model::fused::kernels`), where
// every block states its contract.
#![deny(unsafe_code)]
pub mod api;
#[cfg(feature = "eval")]
pub mod dataset;
pub mod error;
#[cfg(feature = "eval")]
pub mod eval;
pub mod io;
#[cfg(feature = "images")]
pub mod matching;
pub mod model;
pub mod weights;

/// Two-view geometry (the `gctnet-geometry` crate): eight-point, five-point, the robust
/// stage, pose and metrics; f64, no candle.
pub use gctnet_geometry as geometry;

/// The tensor crate of the API's tensor-level entry points, re-exported so that callers
/// use the same version.
pub use candle_core;
/// The linear-algebra crate of the geometry's matrices, re-exported likewise.
pub use nalgebra;

pub use api::{
    device, Backend, EpipolarModel, FundamentalOutcome, Matches, Network, NetworkOutput, Options,
    PoseFrom, Precision, Pruned, Pruner, PrunerBuilder, WithSideChannels,
};
pub use error::{
    ConfigError, DataError, DatasetError, DatasetErrorKind, Error, GeometryStage, InputError,
    Result, Unsupported, WeightsError,
};
pub use geometry::{
    robust_essential, robust_fundamental, Guidance, Intrinsics, RobustEstimate, RobustFundamental,
    RobustOptions, SprtPolicy,
};
pub use model::{
    keep_freed_memory, Architecture, Config, ForwardOutput, GctNet, OaNet, OaNetConfig, Trace,
};
pub use weights::Weights;
