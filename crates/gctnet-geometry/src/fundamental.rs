//! The fundamental matrix of uncalibrated images: Hartley's normalising transform, the
//! seven-point solver and the normalised eight-point solver (Hartley & Zisserman,
//! *Multiple View Geometry*, 2nd ed., sections 4.4.4, 11.1.2 and 11.2).
//!
//! Correspondences are rows `(u1, v1, u2, v2)` in pixels (or any affine image frame);
//! the convention is `x2^T F x1 = 0` with `x = (u, v, 1)`, as for E. Both solvers work
//! in the normalised frames of [`normalising_transform`] (the conditioning that makes the
//! linear systems of pixel coordinates solvable in f64) and return `T2^T F' T1`, scaled
//! to unit Frobenius norm; the sign is arbitrary.

use nalgebra::{Matrix3, SMatrix, SymmetricEigen, Vector3};

use super::eight_point::{check_finite_corr, row};
use super::solutions::MinimalSolutions;
use super::svd::svd3;
use super::{Correspondence, GeometryError};

/// A seven-point problem has at most three fundamental matrices (the real roots of a
/// cubic).
pub const MAX_SEVEN_POINT_SOLUTIONS: usize = 3;

/// Iteration cap of the 9x9 eigensolver, as for the eight-point step of E.
const EIGEN_MAX_ITER: usize = 10_000;

/// Below this ratio to the largest eigenvalue of `A^T A`, an eigenvalue counts as zero:
/// the constraints are dependent (repeated points, points on a line, or on one plane),
/// so the null space is larger than the solver's and no solution is isolated. The
/// eigenvalues are squared singular values computed to about `1e-16` of the largest, so
/// this ratio (`1e-6` on the singular values) sits well above that floor and well below
/// the smallest eigenvalue of a well-spread sample in normalised coordinates.
const DEPENDENT_RATIO: f64 = 1e-12;

/// The similarity that moves the centroid of `points` to the origin and scales their
/// mean distance from it to `sqrt(2)`: `[[s, 0, -s cx], [0, s, -s cy], [0, 0, 1]]`.
/// This is the normalisation of Hartley's eight-point algorithm, of OpenCV's
/// `findFundamentalMat` and of the OANet family's data loaders (`norm_input`), which
/// GCT-Net's fundamental-matrix mode feeds the network. Errors when there are no
/// points, a coordinate is not finite, or all points coincide.
pub fn normalising_transform(points: &[[f64; 2]]) -> Result<Matrix3<f64>, GeometryError> {
    if points.is_empty() {
        return Err(GeometryError::TooFewPoints { needed: 1, got: 0 });
    }
    if let Some(index) = points
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        return Err(GeometryError::NonFinite {
            array: "points",
            index,
        });
    }
    let n = points.len() as f64;
    let cx = points.iter().map(|p| p[0]).sum::<f64>() / n;
    let cy = points.iter().map(|p| p[1]).sum::<f64>() / n;
    let mean_distance = points
        .iter()
        .map(|p| (p[0] - cx).hypot(p[1] - cy))
        .sum::<f64>()
        / n;
    if !(mean_distance > 0.0 && mean_distance.is_finite()) {
        return Err(GeometryError::Degenerate {
            what: format!(
                "all {} points are the same point ({cx}, {cy})",
                points.len()
            ),
        });
    }
    let s = std::f64::consts::SQRT_2 / mean_distance;
    Ok(Matrix3::new(
        s,
        0.0,
        -s * cx,
        0.0,
        s,
        -s * cy,
        0.0,
        0.0,
        1.0,
    ))
}

/// Correspondences in the frames of the normalising transforms of their two images.
pub(crate) struct Normalised {
    pub corr: Vec<Correspondence>,
    pub t1: Matrix3<f64>,
    pub t2: Matrix3<f64>,
}

/// `corr` in the frames of [`normalising_transform`] of each image.
pub(crate) fn normalised(corr: &[Correspondence]) -> Result<Normalised, GeometryError> {
    check_finite_corr(corr)?;
    let image =
        |first: usize| -> Vec<[f64; 2]> { corr.iter().map(|p| [p[first], p[first + 1]]).collect() };
    let t1 = normalising_transform(&image(0))?;
    let t2 = normalising_transform(&image(2))?;
    let apply =
        |t: &Matrix3<f64>, u: f64, v: f64| [t[(0, 0)] * u + t[(0, 2)], t[(1, 1)] * v + t[(1, 2)]];
    let moved = corr
        .iter()
        .map(|p| {
            let [a, b] = apply(&t1, p[0], p[1]);
            let [c, d] = apply(&t2, p[2], p[3]);
            [a, b, c, d]
        })
        .collect();
    Ok(Normalised {
        corr: moved,
        t1,
        t2,
    })
}

/// Whether an eigenvalue of `A^T A` counts as zero beside the largest (NaN counts).
pub(crate) fn dependent(value: f64, largest: f64) -> bool {
    !matches!(
        value.partial_cmp(&(DEPENDENT_RATIO * largest)),
        Some(std::cmp::Ordering::Greater)
    )
}

/// `T2^T f T1` with unit Frobenius norm: a solution of the normalised frames back in the
/// images' own.
pub(crate) fn denormalised(f: &Matrix3<f64>, t1: &Matrix3<f64>, t2: &Matrix3<f64>) -> Matrix3<f64> {
    let g = t2.transpose() * f * t1;
    g / g.norm()
}

/// The eigen-decomposition of `A^T A` for the rows of `corr`, eigenvalues ascending.
fn null_space_basis(
    corr: &[Correspondence],
) -> Result<(Vec<f64>, Vec<SMatrix<f64, 9, 1>>), GeometryError> {
    let mut a = SMatrix::<f64, 9, 9>::zeros();
    for p in corr {
        let r = row(p);
        a += r * r.transpose();
    }
    ascending_eigen(a)
}

/// The eigenvalues (ascending) and eigenvectors of a symmetric 9x9 matrix.
pub(crate) fn ascending_eigen(
    a: SMatrix<f64, 9, 9>,
) -> Result<(Vec<f64>, Vec<SMatrix<f64, 9, 1>>), GeometryError> {
    let eig = SymmetricEigen::try_new(a, f64::EPSILON, EIGEN_MAX_ITER).ok_or_else(|| {
        GeometryError::Degenerate {
            what: "9x9 eigensolver did not converge".into(),
        }
    })?;
    let mut order: Vec<usize> = (0..9).collect();
    order.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    Ok((
        order.iter().map(|&i| eig.eigenvalues[i]).collect(),
        order
            .iter()
            .map(|&i| eig.eigenvectors.column(i).into_owned())
            .collect(),
    ))
}

pub(crate) fn as_matrix(v: &SMatrix<f64, 9, 1>) -> Matrix3<f64> {
    Matrix3::from_row_slice(v.as_slice())
}

/// `f` with its smallest singular value set to zero: the nearest rank-2 matrix.
fn rank_two(f: &Matrix3<f64>) -> Matrix3<f64> {
    let (u, s, v) = svd3(f);
    u * Matrix3::from_diagonal(&Vector3::new(s[0], s[1], 0.0)) * v.transpose()
}

/// The weighted normalised eight-point solve: the F minimising
/// `sum_i w_i (x2_i^T F x1_i)^2` over unit-norm F in the normalised frames of `corr`,
/// made rank 2 and denormalised (unit Frobenius norm). `None` where fewer than eight
/// weights are positive or the solution is not unique. The refits of the robust search
/// call it with Sampson weights (`robust`).
pub(crate) fn weighted_eight_point_normalised(
    corr: &Normalised,
    weights: &[f64],
) -> Option<Matrix3<f64>> {
    if weights.iter().filter(|&&w| w > 0.0).count() < 8 {
        return None;
    }
    let mut a = SMatrix::<f64, 9, 9>::zeros();
    for (p, &w) in corr.corr.iter().zip(weights) {
        if w > 0.0 {
            let r = row(p);
            a += w * r * r.transpose();
        }
    }
    let (values, vectors) = ascending_eigen(a).ok()?;
    if dependent(values[1], values[8]) {
        return None;
    }
    Some(denormalised(
        &rank_two(&as_matrix(&vectors[0])),
        &corr.t1,
        &corr.t2,
    ))
}

/// The fundamental matrices of one seven-point sample, unit Frobenius norm, on the
/// stack.
pub type SevenPointSolutions = MinimalSolutions<MAX_SEVEN_POINT_SOLUTIONS>;

/// The seven-point solver: the two-dimensional null space `F1, F2` of the seven
/// epipolar constraints, and every real `a` with `det(a F1 + (1 - a) F2) = 0` (a cubic;
/// `F1 - F2` itself where the cubic's leading coefficient vanishes). Each solution has
/// rank 2 and satisfies all seven constraints exactly, up to rounding. A degenerate
/// sample (repeated points, points on a line in an image, a coordinate that never
/// varies) gives no solution; non-finite input is an error.
pub fn seven_point_fundamentals(
    sample: &[Correspondence; 7],
) -> Result<SevenPointSolutions, GeometryError> {
    let mut out = SevenPointSolutions::new();
    let Normalised { corr, t1, t2 } = match normalised(sample) {
        Ok(n) => n,
        Err(GeometryError::Degenerate { .. }) => return Ok(out),
        Err(e) => return Err(e),
    };
    let (values, vectors) = null_space_basis(&corr)?;
    if dependent(values[2], values[8]) {
        return Ok(out);
    }
    let (f1, f2) = (as_matrix(&vectors[0]), as_matrix(&vectors[1]));
    // det(a F1 + (1 - a) F2) = c3 a^3 + c2 a^2 + c1 a + c0, from its values at four
    // points (exact for a cubic).
    let det = |a: f64| (f1 * a + f2 * (1.0 - a)).determinant();
    let (d0, d1, dm1, d2) = (det(0.0), det(1.0), det(-1.0), det(2.0));
    let c0 = d0;
    let c2 = 0.5 * (d1 + dm1) - c0;
    let odd = 0.5 * (d1 - dm1);
    let c3 = (d2 - 4.0 * c2 - c0 - 2.0 * odd) / 6.0;
    let c1 = odd - c3;
    let scale = c0.abs().max(c1.abs()).max(c2.abs()).max(c3.abs());
    if scale == 0.0 {
        return Ok(out);
    }
    let (c0, c1, c2, c3) = (c0 / scale, c1 / scale, c2 / scale, c3 / scale);
    if c3.abs() < 1e-12 {
        // The root at infinity: F1 - F2 is singular.
        out.push(denormalised(&(f1 - f2), &t1, &t2));
    }
    for a in real_cubic_roots(c3, c2, c1, c0) {
        out.push(denormalised(&(f1 * a + f2 * (1.0 - a)), &t1, &t2));
    }
    Ok(out)
}

/// The real roots of `c3 x^3 + c2 x^2 + c1 x + c0` (a lower degree where the leading
/// coefficients vanish), each polished by Newton's method on the cubic itself.
fn real_cubic_roots(c3: f64, c2: f64, c1: f64, c0: f64) -> Vec<f64> {
    let eval = |x: f64| ((c3 * x + c2) * x + c1) * x + c0;
    let slope = |x: f64| (3.0 * c3 * x + 2.0 * c2) * x + c1;
    let mut roots = Vec::with_capacity(3);
    if c3.abs() < 1e-12 {
        if c2.abs() < 1e-12 {
            if c1.abs() > 0.0 {
                roots.push(-c0 / c1);
            }
        } else {
            let disc = c1 * c1 - 4.0 * c2 * c0;
            if disc >= 0.0 {
                // The stable form of the two roots (no cancellation).
                let q = -0.5 * (c1 + c1.signum() * disc.sqrt());
                roots.push(q / c2);
                if q != 0.0 {
                    roots.push(c0 / q);
                }
            }
        }
    } else {
        let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
        // x = t - a/3: t^3 + p t + q = 0.
        let p = b - a * a / 3.0;
        let q = 2.0 * a * a * a / 27.0 - a * b / 3.0 + c;
        let shift = -a / 3.0;
        let disc = (q / 2.0).powi(2) + (p / 3.0).powi(3);
        if disc > 0.0 {
            let s = disc.sqrt();
            roots.push((-q / 2.0 + s).cbrt() + (-q / 2.0 - s).cbrt() + shift);
        } else if p == 0.0 {
            roots.push(shift);
        } else {
            let r = 2.0 * (-p / 3.0).sqrt();
            let phi = ((3.0 * q) / (p * r)).clamp(-1.0, 1.0).acos() / 3.0;
            for k in 0..3 {
                let t = r * (phi - 2.0 * std::f64::consts::PI * k as f64 / 3.0).cos();
                roots.push(t + shift);
            }
        }
    }
    for x in &mut roots {
        for _ in 0..3 {
            let d = slope(*x);
            if d != 0.0 {
                let step = eval(*x) / d;
                if step.is_finite() {
                    *x -= step;
                }
            }
        }
    }
    roots
}

/// The normalised eight-point fundamental matrix of eight or more correspondences:
/// the least-squares solution of the epipolar constraints in the normalised frames,
/// made rank 2 by zeroing its smallest singular value, then denormalised (OpenCV's
/// `FM_8POINT`). Errors on fewer than eight correspondences, non-finite values, all
/// points of an image coinciding, or a system whose solution is not unique.
pub fn eight_point_fundamental(corr: &[Correspondence]) -> Result<Matrix3<f64>, GeometryError> {
    if corr.len() < 8 {
        return Err(GeometryError::TooFewPoints {
            needed: 8,
            got: corr.len(),
        });
    }
    let Normalised { corr, t1, t2 } = normalised(corr)?;
    let (values, vectors) = null_space_basis(&corr)?;
    if dependent(values[1], values[8]) {
        return Err(GeometryError::Degenerate {
            what: "the epipolar constraints leave more than one fundamental matrix \
                   (repeated points, or all points on a line)"
                .into(),
        });
    }
    Ok(denormalised(&rank_two(&as_matrix(&vectors[0])), &t1, &t2))
}
