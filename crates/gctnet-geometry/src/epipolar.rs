//! Epipolar distances, docs/architecture.md, "Symmetric epipolar distance".
//!
//! Convention `x2^T E x1 = 0` with homogeneous `x1 = (x1, y1, 1)`, `x2 = (x2, y2, 1)`.

use nalgebra::{Matrix3, Vector3};

use super::Correspondence;

/// The epipolar residual and the two epipolar lines of one correspondence:
/// `(x2^T E x1, E x1, E^T x2)`.
fn lines(p: &Correspondence, e: &Matrix3<f64>) -> (f64, Vector3<f64>, Vector3<f64>) {
    let x1 = Vector3::new(p[0], p[1], 1.0);
    let x2 = Vector3::new(p[2], p[3], 1.0);
    let l2 = e * x1;
    let l1 = e.tr_mul(&x2);
    (x2.dot(&l2), l2, l1)
}

/// The symmetric epipolar distance of docs/architecture.md, one value per correspondence:
/// `(x2^T E x1)^2 * (1 / ((E x1)_0^2 + (E x1)_1^2 + 1e-15) + 1 / ((E^T x2)_0^2 + (E^T x2)_1^2 + 1e-15))`.
///
/// The `1e-15` terms are the authors', so the value is always finite for finite input.
/// It is a squared distance (in normalised image units); the training inlier label and
/// the default inlier test are `ed < 1e-4`.
pub fn symmetric_epipolar_distance(corr: &[Correspondence], e: &Matrix3<f64>) -> Vec<f64> {
    corr.iter()
        .map(|p| {
            let (r, l2, l1) = lines(p, e);
            r * r
                * (1.0 / (l2[0] * l2[0] + l2[1] * l2[1] + 1e-15)
                    + 1.0 / (l1[0] * l1[0] + l1[1] * l1[1] + 1e-15))
        })
        .collect()
}

/// The Sampson distance (first-order geometric error), one value per correspondence:
/// `(x2^T E x1)^2 / ((E x1)_0^2 + (E x1)_1^2 + (E^T x2)_0^2 + (E^T x2)_1^2)`.
///
/// Squared, like the symmetric distance, with no regularising term. When both lines
/// vanish (the point pair is the pair of epipoles) the value is 0 if the residual is 0
/// as well and infinity otherwise, instead of the formula's 0/0.
pub fn sampson_distance(corr: &[Correspondence], e: &Matrix3<f64>) -> Vec<f64> {
    corr.iter().map(|p| sampson_error(p, e)).collect()
}

/// [`sampson_distance`] of one correspondence (the robust scorer's inner loop).
#[inline]
pub(crate) fn sampson_error(p: &Correspondence, e: &Matrix3<f64>) -> f64 {
    let (r, l2, l1) = lines(p, e);
    let num = r * r;
    let den = l2[0] * l2[0] + l2[1] * l2[1] + l1[0] * l1[0] + l1[1] * l1[1];
    if den > 0.0 {
        num / den
    } else if num == 0.0 {
        0.0
    } else {
        f64::INFINITY
    }
}
