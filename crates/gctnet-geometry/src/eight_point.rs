//! Weighted eight-point solve, docs/architecture.md, "Weighted eight-point".
//!
//! `A = sum_p w_p row(p)^T row(p)` with
//! `row(p) = [x2*x1, x2*y1, x2, y2*x1, y2*y1, y2, x1, y1, 1]`; `E` is the
//! eigenvector of the smallest eigenvalue of the symmetric 9x9 `A`, reshaped
//! row-major, with unit Frobenius norm. The authors solve in float32; this solves in
//! float64, the better answer (parity about 1e-4 in float32).

use nalgebra::{Matrix3, SMatrix, SVector, SymmetricEigen, Vector3};

use super::svd::svd3;
use super::{Correspondence, GeometryError};

/// The eight-point system needs eight equations with non-zero weight.
const MIN_POINTS: usize = 8;

/// Iteration cap for the 9x9 eigensolver; it converges in a few dozen sweeps, so
/// hitting the cap means the input is not a usable symmetric matrix.
const EIGEN_MAX_ITER: usize = 10_000;

/// One row of the linear system, in the order of docs/architecture.md, so that `row . vec(E) = x2^T E x1`
/// for `E` stored row-major.
pub(crate) fn row(p: &Correspondence) -> SVector<f64, 9> {
    let [x1, y1, x2, y2] = *p;
    SVector::<f64, 9>::from([x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, 1.0])
}

/// Rejects a correspondence with a NaN or infinite coordinate, naming its index.
/// `values` has one finite entry per correspondence (`n` of them).
pub(crate) fn check_per_correspondence(
    what: &'static str,
    values: &[f64],
    n: usize,
) -> Result<(), GeometryError> {
    if values.len() != n {
        return Err(GeometryError::LengthMismatch {
            what,
            expected: n,
            got: values.len(),
        });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(GeometryError::NonFinite { array: what, index }),
        None => Ok(()),
    }
}

pub(crate) fn check_finite_corr(corr: &[Correspondence]) -> Result<(), GeometryError> {
    match corr.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        Some(index) => Err(GeometryError::NonFinite {
            array: "correspondences",
            index,
        }),
        None => Ok(()),
    }
}

/// Weighted eight-point essential matrix from correspondences and per-point weights.
///
/// `weights` must be finite and `>= 0`, one per correspondence; at least eight must be
/// non-zero. Their overall scale does not matter (it scales `A`, not its eigenvectors).
/// The result has unit Frobenius norm; its sign is arbitrary (compare up to sign). It
/// is the algebraic least-squares solution and is generally not an exact essential
/// matrix; see [`project_to_essential`] for that separate step.
pub fn weighted_eight_point(
    corr: &[Correspondence],
    weights: &[f64],
) -> Result<Matrix3<f64>, GeometryError> {
    if weights.len() != corr.len() {
        return Err(GeometryError::LengthMismatch {
            what: "weights",
            expected: corr.len(),
            got: weights.len(),
        });
    }
    if corr.len() < MIN_POINTS {
        return Err(GeometryError::TooFewPoints {
            needed: MIN_POINTS,
            got: corr.len(),
        });
    }
    check_finite_corr(corr)?;
    for (index, &w) in weights.iter().enumerate() {
        if !w.is_finite() {
            return Err(GeometryError::NonFinite {
                array: "weights",
                index,
            });
        }
        if w < 0.0 {
            return Err(GeometryError::NegativeWeight { index, value: w });
        }
    }
    let nonzero = weights.iter().filter(|&&w| w > 0.0).count();
    if nonzero == 0 {
        return Err(GeometryError::AllWeightsZero {
            count: weights.len(),
        });
    }
    if nonzero < MIN_POINTS {
        return Err(GeometryError::TooFewPoints {
            needed: MIN_POINTS,
            got: nonzero,
        });
    }

    solve_eight_point_system(&eight_point_system(corr, weights))
}

/// E from an eight-point system `A`: the eigenvector of its smallest eigenvalue (the
/// first of equal ones), reshaped row-major, unit Frobenius norm, sign as the solver
/// gives it. Reads `A`'s lower triangle; [`eight_point_system`] builds it exactly
/// symmetric. A rank-deficient `A` (fewer than eight non-zero weights) still gives one
/// vector of the null space, as LAPACK's solver does; a non-finite one is an error.
pub fn solve_eight_point_system(a: &SMatrix<f64, 9, 9>) -> Result<Matrix3<f64>, GeometryError> {
    if a.iter().any(|v| !v.is_finite()) {
        return Err(GeometryError::Degenerate {
            what: "eight-point system overflowed (coordinates or weights too large)".into(),
        });
    }

    let eig = SymmetricEigen::try_new(*a, f64::EPSILON, EIGEN_MAX_ITER).ok_or_else(|| {
        GeometryError::Degenerate {
            what: "9x9 eigensolver did not converge".into(),
        }
    })?;
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .ok_or_else(|| GeometryError::Degenerate {
            what: "eigensolver returned no eigenvalues".into(),
        })?;
    let v = eig.eigenvectors.column(imin);
    let norm = v.norm();
    if !(norm.is_finite() && norm > 0.0) {
        return Err(GeometryError::Degenerate {
            what: format!("eigenvector of the smallest eigenvalue has norm {norm}"),
        });
    }
    Ok(Matrix3::from_row_slice(v.as_slice()) / norm)
}

/// The symmetric 9x9 system `A = sum_p w_p row(p)^T row(p)` of the weighted eight-point
/// step, without checks (the inspection path records it; [`weighted_eight_point`] solves
/// it).
pub fn eight_point_system(corr: &[Correspondence], weights: &[f64]) -> SMatrix<f64, 9, 9> {
    let mut a = SMatrix::<f64, 9, 9>::zeros();
    for (p, &w) in corr.iter().zip(weights) {
        if w > 0.0 {
            let r = row(p);
            a += (r * r.transpose()) * w;
        }
    }
    a
}

/// The network's weights from the last DS block's two logit channels (docs/architecture.md, "Weighted eight-point"):
/// `m = sigmoid(l0); w = exp(l1) * m; w / (sum(w) + 1e-5)`.
///
/// Large `l1` overflows `exp` exactly as the formula does; the eight-point solve then
/// rejects the non-finite weight with an error rather than solving a broken system.
pub fn network_weights(logits: &[[f64; 2]]) -> Vec<f64> {
    let w: Vec<f64> = logits
        .iter()
        .map(|&[l0, l1]| l1.exp() * (1.0 / (1.0 + (-l0).exp())))
        .collect();
    let denom = w.iter().sum::<f64>() + 1e-5;
    w.into_iter().map(|wi| wi / denom).collect()
}

/// The network's essential matrix: [`network_weights`] then [`weighted_eight_point`].
pub fn eight_point_from_logits(
    corr: &[Correspondence],
    logits: &[[f64; 2]],
) -> Result<Matrix3<f64>, GeometryError> {
    if logits.len() != corr.len() {
        return Err(GeometryError::LengthMismatch {
            what: "logits",
            expected: corr.len(),
            got: logits.len(),
        });
    }
    if let Some(index) = logits.iter().position(|l| l.iter().any(|v| !v.is_finite())) {
        return Err(GeometryError::NonFinite {
            array: "logits",
            index,
        });
    }
    weighted_eight_point(corr, &network_weights(logits))
}

/// The essential matrix closest to `e` in Frobenius norm: with `e = U diag(s0, s1, s2) V^T`
/// (descending), returns `U diag(s, s, 0) V^T` with `s = (s0 + s1) / 2`.
///
/// This is a separate step: the network's E (docs/architecture.md) is the raw eight-point solution,
/// and `recover_pose` works from either, as OpenCV's does. The norm of the result is
/// `sqrt(2) * s`, not 1. A non-finite input is returned unchanged (its SVD is undefined).
pub fn project_to_essential(e: &Matrix3<f64>) -> Matrix3<f64> {
    if e.iter().any(|v| !v.is_finite()) {
        return *e;
    }
    let (u, s, v) = svd3(e);
    let m = 0.5 * (s[0] + s[1]);
    u * Matrix3::from_diagonal(&Vector3::new(m, m, 0.0)) * v.transpose()
}
