//! Two-view geometry in f64 with nalgebra: everything after the network.
//!
//! Implements ARCHITECTURE.md § Geometry: the weighted eight-point solve that turns
//! the network's last logits into an essential matrix, the symmetric epipolar
//! distance used for verification and inlier decisions, and (in later files) the
//! relative pose with OpenCV `recoverPose` semantics and the evaluation metrics.
//!
//! All coordinates are camera-normalised (`K^-1 [u, v, 1]`); the convention is
//! `x2^T E x1 = 0`. Nothing here depends on candle.

mod eight_point;
mod epipolar;
mod svd;

pub use eight_point::{
    eight_point_from_logits, network_weights, project_to_essential, weighted_eight_point,
};
pub use epipolar::{sampson_distance, symmetric_epipolar_distance};

/// (x1, y1, x2, y2): camera-normalised coordinates of one correspondence, image 1 then 2.
pub type Correspondence = [f64; 4];

/// Why a geometric computation could not produce a result.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// Fewer usable points than the method needs (for the eight-point solve, points
    /// with a non-zero weight).
    #[error("too few points: needed at least {needed}, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    /// Two inputs that must have one entry per correspondence differ in length.
    #[error(
        "length mismatch: {what} has {got} entries, expected {expected} (one per correspondence)"
    )]
    LengthMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A NaN or infinity in an input array.
    #[error("non-finite value in {array} at index {index}")]
    NonFinite { array: &'static str, index: usize },
    /// A weight below zero; the eight-point system needs `w >= 0`.
    #[error("negative weight {value} at index {index}")]
    NegativeWeight { index: usize, value: f64 },
    /// Every weight is zero, so the eight-point system is empty.
    #[error("all {count} weights are zero")]
    AllWeightsZero { count: usize },
    /// A decomposition (eigen, SVD) did not converge or produced unusable values.
    #[error("degenerate input: {what}")]
    Degenerate { what: String },
}
