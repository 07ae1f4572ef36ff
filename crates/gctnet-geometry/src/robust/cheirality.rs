//! Cheirality: a true pose puts every inlier in front of both cameras. Two uses in the
//! search (both under [`RobustOptions::cheirality`]):
//!
//! - on the minimal sample, a solution must admit a pose with all five points in front
//!   of both cameras ([`sample_in_front`], PoseLib's rule): the oriented epipolar
//!   constraint (Chum, Werner & Matas, ICPR 2004) first, cheap and necessary
//!   (`(e2 x x2) . (E x1)` has one sign over all correspondences that can lie in front of
//!   both cameras, `e2` the epipole in image 2, `e2^T E = 0`), then the depths under the
//!   four decompositions of E. A solution that fails cannot be the true E and is dropped
//!   before it is scored;
//! - the model's score with inliers behind a camera counted as outliers
//!   ([`Scorer::cheiral_score`]): on a near-planar scene, such as a chessboard, the
//!   five-point solutions of a plane's points fit that plane equally well, and only the
//!   true one puts the points in front.
//!
//! [`RobustOptions::cheirality`]: super::RobustOptions::cheirality
//! [`Scorer::cheiral_score`]: super::Scorer::cheiral_score

use nalgebra::{Matrix3, Vector3};

use super::super::{decompose_essential, Correspondence, Pose};

fn rays(p: &Correspondence) -> (Vector3<f64>, Vector3<f64>) {
    (Vector3::new(p[0], p[1], 1.0), Vector3::new(p[2], p[3], 1.0))
}

/// Whether the correspondences satisfy the oriented epipolar constraint of `e` (all
/// `(e2 x x2) . (E x1)` of one sign; zeros agree with either).
pub fn oriented_epipolar<'a>(
    e: &Matrix3<f64>,
    corr: impl IntoIterator<Item = &'a Correspondence>,
) -> bool {
    // e2 is orthogonal to the columns of E (rank two): the largest of their cross
    // products is the best conditioned.
    let (c0, c1, c2) = (e.column(0), e.column(1), e.column(2));
    let e2 = [c0.cross(&c1), c0.cross(&c2), c1.cross(&c2)]
        .into_iter()
        .max_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()))
        .expect("three cross products");
    let mut sign = 0.0;
    for p in corr {
        let (x1, x2) = rays(p);
        let s = e2.cross(&x2).dot(&(e * x1));
        if sign == 0.0 {
            sign = s;
        } else if s * sign < 0.0 {
            return false;
        }
    }
    true
}

/// Whether `pose` puts the correspondence in front of both cameras: the depths `l1`,
/// `l2` of `l2 x2 = l1 R x1 + t`, from its cross products with `x2` and `R x1`, are
/// both positive (no distance limit, unlike [`recover_pose`]).
///
/// [`recover_pose`]: super::super::recover_pose
pub fn in_front(pose: &Pose, p: &Correspondence) -> bool {
    let (x1, x2) = rays(p);
    let rx1 = pose.r * x1;
    let depth1 = -x2.cross(&pose.t).dot(&x2.cross(&rx1));
    let depth2 = rx1.cross(&pose.t).dot(&rx1.cross(&x2));
    depth1 > 0.0 && depth2 > 0.0
}

/// Whether one of the four poses of `e` ([`decompose_essential`]) puts every one of
/// `sample`'s correspondences in front of both cameras (the oriented epipolar constraint
/// [`oriented_epipolar`] is checked first: it is necessary and cheaper).
pub fn sample_in_front(e: &Matrix3<f64>, corr: &[Correspondence], sample: &[usize]) -> bool {
    oriented_epipolar(e, sample.iter().map(|&i| &corr[i]))
        && decompose_essential(e).is_ok_and(|poses| {
            poses
                .iter()
                .any(|pose| sample.iter().all(|&i| in_front(pose, &corr[i])))
        })
}
