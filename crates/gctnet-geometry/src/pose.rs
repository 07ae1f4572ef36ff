//! Relative pose from an essential matrix with OpenCV `recoverPose` semantics,
//! docs/architecture.md, "Pose, as the authors' evaluation computes it".
//!
//! Decomposition as `cv::decomposeEssentialMat` (SVD, sign-fixed `U` and `V`,
//! `R1 = U W V^T`, `R2 = U W^T V^T`, `t = u_2`), then for each of the four candidates
//! linear (DLT) triangulation against `P0 = [I | 0]` and the cheirality test of
//! `cv::recoverPose`: `Q_z Q_w > 0`, and both depths in `(0, 50)`. The candidate
//! with the most such points wins, ties going to the earlier one in the order
//! `(R1, t), (R2, t), (R1, -t), (R2, -t)`.

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3, Vector4};

use super::eight_point::{check_finite_corr, check_per_correspondence};
use super::svd::{smallest_right_singular_vector, svd3};
use super::{Correspondence, GeometryError};

/// `recoverPose`'s default `distanceThresh`: points farther than this (in units of
/// the unit baseline) are treated as at infinity and do not vote.
pub const DISTANCE_THRESHOLD: f64 = 50.0;

/// The evaluation decomposes only when at least this many correspondences are selected.
pub const EVALUATION_MIN_POINTS: usize = 5;

/// A relative pose: a point `X1` in camera 1 maps to `X2 = r X1 + t` in camera 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation from camera 1 to camera 2.
    pub r: Matrix3<f64>,
    /// Translation (unit length when recovered from E).
    pub t: Vector3<f64>,
}

impl Pose {
    /// The essential matrix of this pose, `[t]_x R`, which satisfies `x2^T E x1 = 0`.
    pub fn essential(&self) -> Matrix3<f64> {
        self.t.cross_matrix() * self.r
    }
}

/// The outcome of [`recover_pose`].
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct RecoveredPose {
    /// The winning candidate, `t` of unit length.
    pub pose: Pose,
    /// How many correspondences pass the cheirality test for `pose` (within the input mask).
    pub inliers: usize,
    /// Per correspondence: inside the input mask and in front of both cameras, nearer
    /// than [`DISTANCE_THRESHOLD`].
    pub mask: Vec<bool>,
}

fn check_finite_e(e: &Matrix3<f64>) -> Result<(), GeometryError> {
    match e.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(GeometryError::NonFinite {
            array: "essential matrix (column-major)",
            index,
        }),
        None => Ok(()),
    }
}

/// The four pose candidates of `e` in OpenCV's order: `(R1, t), (R2, t), (R1, -t), (R2, -t)`.
///
/// `e` need not be an exact essential matrix (the eight-point output is not): like
/// OpenCV, only its singular vectors are used. Which rotation is `R1` and the sign of
/// `t` depend on the SVD's sign choices, which differ between SVD implementations;
/// the set of candidates does not. Errors on non-finite input or a zero matrix.
pub fn decompose_essential(e: &Matrix3<f64>) -> Result<[Pose; 4], GeometryError> {
    check_finite_e(e)?;
    let (mut u, s, mut v) = svd3(e);
    if s[0] == 0.0 {
        return Err(GeometryError::Degenerate {
            what: "essential matrix is zero".into(),
        });
    }
    if u.determinant() < 0.0 {
        u = -u;
    }
    if v.determinant() < 0.0 {
        v = -v;
    }
    let w = Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let r1 = u * w * v.transpose();
    let r2 = u * w.transpose() * v.transpose();
    let t: Vector3<f64> = u.column(2).into_owned();
    Ok([
        Pose { r: r1, t },
        Pose { r: r2, t },
        Pose { r: r1, t: -t },
        Pose { r: r2, t: -t },
    ])
}

/// Linear triangulation as `cv::triangulatePoints`: rows `x P_2 - P_0`, `y P_2 - P_1`
/// for both views, homogeneous solution = right singular vector of the smallest
/// singular value (scale and sign arbitrary).
fn triangulate(p1: &Matrix3x4<f64>, x1: [f64; 2], x2: [f64; 2]) -> Vector4<f64> {
    let p0 = Matrix3x4::<f64>::identity();
    let mut a = Matrix4::<f64>::zeros();
    for (j, (p, x)) in [(&p0, x1), (p1, x2)].into_iter().enumerate() {
        for k in 0..4 {
            a[(2 * j, k)] = x[0] * p[(2, k)] - p[(0, k)];
            a[(2 * j + 1, k)] = x[1] * p[(2, k)] - p[(1, k)];
        }
    }
    smallest_right_singular_vector(&a)
}

/// `recoverPose`'s cheirality test of one point for one candidate.
fn in_front(p1: &Matrix3x4<f64>, c: &Correspondence) -> bool {
    let q = triangulate(p1, [c[0], c[1]], [c[2], c[3]]);
    // Depth sign in camera 1 without dividing (the homogeneous sign is arbitrary);
    // every comparison is false for NaN, as OpenCV's element-wise masks are.
    q[2] * q[3] > 0.0 && {
        let x = q / q[3];
        let z2 = (p1 * x)[2];
        x[2] < DISTANCE_THRESHOLD && z2 > 0.0 && z2 < DISTANCE_THRESHOLD
    }
}

/// Relative pose from `e` and camera-normalised correspondences, as `cv::recoverPose`
/// with identity intrinsics and `distanceThresh = 50`.
///
/// With `mask`, only correspondences marked `true` can count (OpenCV ANDs its input
/// mask into each candidate's). The returned mask marks the winner's points in front.
/// Errors on empty input, a mask of the wrong length, non-finite values or a zero `e`.
pub fn recover_pose(
    e: &Matrix3<f64>,
    corr: &[Correspondence],
    mask: Option<&[bool]>,
) -> Result<RecoveredPose, GeometryError> {
    let [c1, c2, c3, c4] = recover_pose_candidates(e, corr, mask)?;
    // OpenCV's `good1 >= good2 && ...` chain: the earliest of the largest counts wins.
    let mut best = c1;
    for c in [c2, c3, c4] {
        if c.inliers > best.inliers {
            best = c;
        }
    }
    Ok(best)
}

/// All four candidates of [`decompose_essential`] with their cheirality counts and
/// masks, in OpenCV's order; [`recover_pose`] returns the first with the largest count.
/// Useful to see how clear the decision was (a tie is decided by order alone).
pub fn recover_pose_candidates(
    e: &Matrix3<f64>,
    corr: &[Correspondence],
    mask: Option<&[bool]>,
) -> Result<[RecoveredPose; 4], GeometryError> {
    if corr.is_empty() {
        return Err(GeometryError::TooFewPoints { needed: 1, got: 0 });
    }
    if let Some(m) = mask {
        if m.len() != corr.len() {
            return Err(GeometryError::LengthMismatch {
                what: "mask",
                expected: corr.len(),
                got: m.len(),
            });
        }
    }
    check_finite_corr(corr)?;
    Ok(decompose_essential(e)?.map(|pose| {
        let mut p1 = Matrix3x4::<f64>::zeros();
        p1.fixed_view_mut::<3, 3>(0, 0).copy_from(&pose.r);
        p1.set_column(3, &pose.t);
        let mask: Vec<bool> = corr
            .iter()
            .enumerate()
            .map(|(i, c)| mask.is_none_or(|mk| mk[i]) && in_front(&p1, c))
            .collect();
        RecoveredPose {
            pose,
            inliers: mask.iter().filter(|&&b| b).count(),
            mask,
        }
    }))
}

/// The authors' evaluation pose (docs/architecture.md, "Pose, as the authors' evaluation
/// computes it"): keep the correspondences whose `ed` is at most the value at ascending
/// sorted position `max(1, N / 10)`, and if at least five are kept, [`recover_pose`] on
/// those alone.
///
/// "At most" is the authors' `scores >= np.sort(scores)[::-1][num_top]` with
/// `scores = -ed`, so position `max(1, N / 10)` itself is kept (and any ties with it):
/// with ties at that value (exact zeros in noise-free data) a strict test would keep
/// fewer than the ~10 % intended, possibly none.
/// `Ok(None)` is the protocol's failed pair (fewer than five kept, including `N < 2` where
/// that position does not exist). The returned mask is over the kept subset, in
/// input order, as OpenCV returns it for the subset it was given.
pub fn evaluation_pose(
    e: &Matrix3<f64>,
    corr: &[Correspondence],
    ed: &[f64],
) -> Result<Option<RecoveredPose>, GeometryError> {
    check_per_correspondence("ed", ed, corr.len())?;
    let k = (corr.len() / 10).max(1);
    if k >= corr.len() {
        return Ok(None);
    }
    let mut sorted = ed.to_vec();
    sorted.sort_by(f64::total_cmp);
    let th = sorted[k];
    let kept: Vec<Correspondence> = corr
        .iter()
        .zip(ed)
        .filter(|(_, &d)| d <= th)
        .map(|(c, _)| *c)
        .collect();
    if kept.len() < EVALUATION_MIN_POINTS {
        return Ok(None);
    }
    recover_pose(e, &kept, None).map(Some)
}
