//! Two-view geometry in f64 with nalgebra: everything after the network.
//!
//! Implements docs/architecture.md, "Geometry": the weighted eight-point solve that turns
//! the network's last logits into an essential matrix, the symmetric epipolar
//! distance used for verification and inlier decisions, the relative pose with
//! OpenCV `recoverPose` semantics, the evaluation metrics (pose errors, mAP,
//! precision / recall / F1), and robust estimation of E and the pose from putative
//! correspondences ([`robust`], built on Nistér's five-point solver); for uncalibrated
//! images, the fundamental matrix from pixels (the seven-point and normalised
//! eight-point solvers).
//!
//! ```
//! use gctnet_geometry::{recover_pose, symmetric_epipolar_distance, weighted_eight_point};
//! # fn demo(corr: &[[f64; 4]], w: &[f64]) -> Result<(), gctnet_geometry::GeometryError> {
//! let e = weighted_eight_point(corr, w)?;
//! let inlier: Vec<bool> = symmetric_epipolar_distance(corr, &e).iter().map(|&d| d < 1e-4).collect();
//! let pose = recover_pose(&e, corr, Some(&inlier))?;
//! println!("R = {}, t = {}, {} points in front", pose.pose.r, pose.pose.t, pose.inliers);
//! # Ok(()) }
//! ```
//!
//! All coordinates are camera-normalised (`K^-1 [u, v, 1]`); the convention is
//! `x2^T E x1 = 0`. Nothing here depends on candle.

mod camera;
mod eight_point;
mod epipolar;
mod fundamental;
mod metrics;
mod pose;
mod refine;
pub mod robust;
mod solutions;
mod svd;

pub use camera::{normalize_correspondences, Intrinsics};
pub use eight_point::{
    eight_point_from_logits, eight_point_system, network_weights, project_to_essential,
    solve_eight_point_system, weighted_eight_point,
};
pub use epipolar::{sampson_distance, symmetric_epipolar_distance};
pub use fundamental::{
    eight_point_fundamental, normalising_transform, seven_point_fundamentals, SevenPointSolutions,
    MAX_SEVEN_POINT_SOLUTIONS,
};
pub use metrics::{
    map_at, median, pose_auc, pose_error, precision_recall_f1, quaternion_from_matrix,
    try_precision_recall_f1, Prf, FAILED_POSE_ERROR,
};
pub use pose::{
    decompose_essential, evaluation_pose, recover_pose, recover_pose_candidates, Pose,
    RecoveredPose, DISTANCE_THRESHOLD, EVALUATION_MIN_POINTS,
};
pub use refine::{refine_pose, Loss, RefineOptions, RefinedPose, MIN_REFINE_POINTS};
pub use robust::{
    essential_from_fundamental, robust_essential, robust_fundamental, Guidance, RobustEstimate,
    RobustFundamental, RobustOptions, SprtPolicy, FUNDAMENTAL_THRESHOLD_PX, SELECTION_FACTOR,
};
pub use solutions::MinimalSolutions;

/// (x1, y1, x2, y2): camera-normalised coordinates of one correspondence, image 1 then 2.
pub type Correspondence = [f64; 4];

/// Why a geometric computation could not produce a result.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GeometryError {
    /// Fewer usable points than the method needs (for the eight-point solve, points
    /// with a non-zero weight).
    #[error("too few points: needed at least {needed}, got {got}")]
    TooFewPoints {
        /// The method's minimum.
        needed: usize,
        /// How many were usable.
        got: usize,
    },
    /// Two inputs that must have one entry per correspondence differ in length.
    #[error(
        "length mismatch: {what} has {got} entries, expected {expected} (one per correspondence)"
    )]
    LengthMismatch {
        /// The array at fault.
        what: &'static str,
        /// The number of correspondences.
        expected: usize,
        /// Its length.
        got: usize,
    },
    /// A NaN or infinity in an input array.
    #[error("non-finite value in {array} at index {index}")]
    NonFinite {
        /// The array at fault.
        array: &'static str,
        /// The entry at fault.
        index: usize,
    },
    /// A weight below zero; the eight-point system needs `w >= 0`.
    #[error("negative weight {value} at index {index}")]
    NegativeWeight {
        /// The entry at fault.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// An inlier probability outside `[0, 1]` ([`robust::Guidance::inlier_probability`]).
    #[error("inlier probability {value} at index {index} is not in [0, 1]")]
    NotAProbability {
        /// The entry at fault.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// Every weight is zero, so the eight-point system is empty.
    #[error("all {count} weights are zero")]
    AllWeightsZero {
        /// How many weights there were.
        count: usize,
    },
    /// An option outside its valid range (robust estimation's threshold, confidence, ...).
    #[error("invalid option: {what} = {value}")]
    InvalidOption {
        /// The option at fault.
        what: &'static str,
        /// Its value.
        value: f64,
    },
    /// A decomposition (eigen, SVD) did not converge or produced unusable values.
    #[error("degenerate input: {what}")]
    Degenerate {
        /// What failed.
        what: String,
    },
}
