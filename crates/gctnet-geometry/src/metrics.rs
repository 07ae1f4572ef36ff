//! Evaluation metrics, docs/architecture.md, "Pose, as the authors' evaluation
//! computes it": quaternion rotation error, sign-free translation direction error,
//! mAP@X over pairs, and precision / recall / F1 of an inlier mask.

use std::f64::consts::PI;

use nalgebra::{Matrix3, Vector3, Vector4};

use super::{GeometryError, Pose};

/// The `eps` of docs/architecture.md.
const EPS: f64 = 1e-15;

/// Left-to-right sum of products. Near the `eps` floor the errors amplify rounding in
/// this dot product by about `1 / sqrt(loss)`, so the order is fixed (and mirrored in
/// `convert/make_geometry_cases.py`) to reproduce the reference to 1e-9.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).fold(0.0, |s, (x, y)| s + x * y)
}

/// The error the authors' evaluation assigns to a pair without a pose: `(err_q, err_t) = (pi, pi/2)`.
pub const FAILED_POSE_ERROR: (f64, f64) = (PI, PI / 2.0);

/// Unit quaternion `(w, x, y, z)` of a rotation matrix (Shepperd's method: the branch
/// on the largest of `trace` and the diagonal keeps the square root well away from 0).
/// The sign is arbitrary; the errors below use `(q . q_gt)^2`.
pub fn quaternion_from_matrix(r: &Matrix3<f64>) -> Vector4<f64> {
    let (m00, m11, m22) = (r[(0, 0)], r[(1, 1)], r[(2, 2)]);
    let tr = m00 + m11 + m22;
    let q = if tr >= m00 && tr >= m11 && tr >= m22 {
        let s = 2.0 * (1.0 + tr).sqrt();
        Vector4::new(
            0.25 * s,
            (r[(2, 1)] - r[(1, 2)]) / s,
            (r[(0, 2)] - r[(2, 0)]) / s,
            (r[(1, 0)] - r[(0, 1)]) / s,
        )
    } else if m00 >= m11 && m00 >= m22 {
        let s = 2.0 * (1.0 + m00 - m11 - m22).sqrt();
        Vector4::new(
            (r[(2, 1)] - r[(1, 2)]) / s,
            0.25 * s,
            (r[(0, 1)] + r[(1, 0)]) / s,
            (r[(0, 2)] + r[(2, 0)]) / s,
        )
    } else if m11 >= m22 {
        let s = 2.0 * (1.0 + m11 - m00 - m22).sqrt();
        Vector4::new(
            (r[(0, 2)] - r[(2, 0)]) / s,
            (r[(0, 1)] + r[(1, 0)]) / s,
            0.25 * s,
            (r[(1, 2)] + r[(2, 1)]) / s,
        )
    } else {
        let s = 2.0 * (1.0 + m22 - m00 - m11).sqrt();
        Vector4::new(
            (r[(1, 0)] - r[(0, 1)]) / s,
            (r[(0, 2)] + r[(2, 0)]) / s,
            (r[(1, 2)] + r[(2, 1)]) / s,
            0.25 * s,
        )
    };
    q / (dot(q.as_slice(), q.as_slice()).sqrt() + EPS)
}

/// `(err_q, err_t)` in radians, the formulas of docs/architecture.md:
/// `err_q = arccos(1 - 2 max(eps, 1 - (q . q_gt)^2))`,
/// `err_t = arccos(sqrt(1 - max(eps, 1 - (t . t_gt)^2)))`, unit `t`, `eps = 1e-15`.
///
/// As in the authors' code, vectors are normalised as `v / (|v| + eps)`, so a zero `t`
/// gives `err_t = pi/2`. Non-finite input gives NaN, which [`map_at`] never counts as
/// below a threshold (the same as a failure).
pub fn pose_error(est: &Pose, gt: &Pose) -> (f64, f64) {
    let q = quaternion_from_matrix(&est.r);
    let q_gt = quaternion_from_matrix(&gt.r);
    let dq = dot(q.as_slice(), q_gt.as_slice());
    let loss_q = EPS.max(1.0 - dq * dq);
    let err_q = (1.0 - 2.0 * loss_q).acos();
    let unit = |v: &Vector3<f64>| v / (dot(v.as_slice(), v.as_slice()).sqrt() + EPS);
    let dt = dot(unit(&est.t).as_slice(), unit(&gt.t).as_slice());
    let loss_t = EPS.max(1.0 - dt * dt);
    let err_t = (1.0 - loss_t).sqrt().acos();
    if loss_q.is_nan() || loss_t.is_nan() {
        return (f64::NAN, f64::NAN);
    }
    (err_q, err_t)
}

/// mAP@`max_degrees`: the mean over thresholds 5, 10, ..., `max_degrees` degrees of
/// the fraction of pairs with `max(err_q, err_t)` strictly below the threshold (the
/// authors' cumulative `np.histogram` over `[0, 5), [5, 10), ...`).
///
/// `errors` are radians, one pair each, failures as [`FAILED_POSE_ERROR`]; a NaN error
/// is never below a threshold. Thresholds are the multiples of 5 up to `max_degrees`;
/// with none (`max_degrees < 5`) or no pairs the mean is undefined and NaN is returned.
pub fn map_at(errors: &[(f64, f64)], max_degrees: u32) -> f64 {
    let n_th = max_degrees / 5;
    if n_th == 0 || errors.is_empty() {
        return f64::NAN;
    }
    let degrees: Vec<f64> = errors.iter().map(worst_degrees).collect();
    let n = errors.len() as f64;
    let total: f64 = (1..=n_th)
        .map(|k| {
            let th = f64::from(5 * k);
            degrees.iter().filter(|&&d| d < th).count() as f64 / n
        })
        .sum();
    total / f64::from(n_th)
}

/// `max(err_q, err_t)` of one pair in degrees; NaN when either error is NaN.
fn worst_degrees(&(q, t): &(f64, f64)) -> f64 {
    let (dq, dt) = (q * 180.0 / PI, t * 180.0 / PI);
    if dq.is_nan() || dt.is_nan() {
        f64::NAN
    } else {
        dq.max(dt)
    }
}

/// The exact area under the cumulative pose-error curve up to `threshold_degrees`,
/// normalised to `[0, 1]`, as SuperGlue-style papers report AUC@5/10/20.
///
/// The curve joins `(0, 0)` and, for each pair in order of `max(err_q, err_t)` `e`, the
/// point `(e, share of pairs with an error up to e)` by straight lines, and runs flat
/// from the last error below the threshold to the threshold (trapezoidal integration,
/// no binning). `errors` are radians as in [`map_at`]; a NaN error is never recalled.
/// With no pairs or a threshold that is not positive the area is undefined: NaN.
pub fn pose_auc(errors: &[(f64, f64)], threshold_degrees: f64) -> f64 {
    if errors.is_empty() || threshold_degrees.is_nan() || threshold_degrees <= 0.0 {
        return f64::NAN;
    }
    let mut worst: Vec<f64> = errors
        .iter()
        .map(|e| {
            let d = worst_degrees(e);
            if d.is_nan() {
                f64::INFINITY
            } else {
                d
            }
        })
        .collect();
    worst.sort_by(f64::total_cmp);
    let n = worst.len() as f64;
    let (mut area, mut x0, mut y0) = (0.0, 0.0, 0.0);
    for (i, &x) in worst.iter().enumerate() {
        if x >= threshold_degrees {
            break;
        }
        let y = (i + 1) as f64 / n;
        area += (x - x0) * (y0 + y) / 2.0;
        (x0, y0) = (x, y);
    }
    area += (threshold_degrees - x0) * y0;
    area / threshold_degrees
}

/// The median of the values (the mean of the middle two for an even count), as
/// `np.median` computes it; NaN for no values or when any value is NaN.
pub fn median(values: &[f64]) -> f64 {
    if values.is_empty() || values.iter().any(|v| v.is_nan()) {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        (v[m - 1] + v[m]) / 2.0
    }
}

/// Precision, recall and F1 of a predicted inlier mask against labels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prf {
    /// True positives over predicted positives.
    pub precision: f64,
    /// True positives over labelled positives.
    pub recall: f64,
    /// Harmonic mean of the two.
    pub f1: f64,
}

/// Precision `TP / predicted`, recall `TP / labelled`, `F1 = 2PR / (P + R)`.
///
/// Each 0/0 is defined as 0 (nothing predicted: precision 0; no positive label:
/// recall 0; both 0: F1 0), so an empty prediction never scores. Slices of different
/// lengths cannot be compared: every field is then NaN; [`try_precision_recall_f1`]
/// reports that as an error instead.
pub fn precision_recall_f1(predicted: &[bool], labels: &[bool]) -> Prf {
    try_precision_recall_f1(predicted, labels).unwrap_or(Prf {
        precision: f64::NAN,
        recall: f64::NAN,
        f1: f64::NAN,
    })
}

/// [`precision_recall_f1`] that rejects slices of different lengths.
pub fn try_precision_recall_f1(predicted: &[bool], labels: &[bool]) -> Result<Prf, GeometryError> {
    if predicted.len() != labels.len() {
        return Err(GeometryError::LengthMismatch {
            what: "predicted",
            expected: labels.len(),
            got: predicted.len(),
        });
    }
    let tp = predicted
        .iter()
        .zip(labels)
        .filter(|(&p, &l)| p && l)
        .count() as f64;
    let np = predicted.iter().filter(|&&p| p).count() as f64;
    let nl = labels.iter().filter(|&&l| l).count() as f64;
    let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { 0.0 };
    let precision = ratio(tp, np);
    let recall = ratio(tp, nl);
    let f1 = ratio(2.0 * precision * recall, precision + recall);
    Ok(Prf {
        precision,
        recall,
        f1,
    })
}
