//! Guards against inputs that cannot determine an essential or fundamental matrix, checked before the
//! search so that they give an error instead of a meaningless model. Degenerate minimal
//! samples are left to the solver, which returns no model for them.

use super::super::eight_point::check_finite_corr;
use super::super::{Correspondence, GeometryError};
use super::Guidance;
/// Smallest over largest eigenvalue of a point set's scatter at or below which it counts
/// as a line: a spread across the line of 1e-6 of the spread along it, well above the
/// rounding error of points computed on a line and well below any image noise.
const COLLINEAR_RATIO: f64 = 1e-12;

/// Eigenvalues (ascending) of the 2x2 scatter matrix of one image's points.
fn scatter_eigenvalues(corr: &[Correspondence], image: usize) -> [f64; 2] {
    let n = corr.len() as f64;
    let (o, mut mx, mut my) = (2 * image, 0.0, 0.0);
    for p in corr {
        mx += p[o];
        my += p[o + 1];
    }
    let (mx, my) = (mx / n, my / n);
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in corr {
        let (dx, dy) = (p[o] - mx, p[o + 1] - my);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let large = 0.5 * (sxx + syy) + (0.25 * (sxx - syy) * (sxx - syy) + sxy * sxy).sqrt();
    // The product of the eigenvalues is the determinant; dividing it avoids the
    // cancellation of `trace / 2 - root` for nearly collinear points.
    let small = if large > 0.0 {
        (sxx * syy - sxy * sxy) / large
    } else {
        0.0
    };
    [small, large]
}

/// Checks correspondences (and scores, when given) for a robust search on minimal
/// samples of `sample_size`: at least that many, all finite, at least that many
/// distinct, and neither image's points all on one line (points on a plane through a
/// camera centre: every model of that pencil fits them).
pub fn check_input(
    corr: &[Correspondence],
    guidance: &Guidance<'_>,
    sample_size: usize,
) -> Result<(), GeometryError> {
    if corr.len() < sample_size {
        return Err(GeometryError::TooFewPoints {
            needed: sample_size,
            got: corr.len(),
        });
    }
    check_finite_corr(corr)?;
    guidance.check(corr.len())?;
    let mut distinct: Vec<[u64; 4]> = corr
        .iter()
        .map(|p| p.map(|v| (v + 0.0).to_bits()))
        .collect();
    distinct.sort_unstable();
    distinct.dedup();
    if distinct.len() < sample_size {
        return Err(GeometryError::Degenerate {
            what: format!(
                "only {} distinct correspondences of {}; {sample_size} are needed",
                distinct.len(),
                corr.len()
            ),
        });
    }
    for image in 0..2 {
        let [small, large] = scatter_eigenvalues(corr, image);
        if small <= large * COLLINEAR_RATIO {
            return Err(GeometryError::Degenerate {
                what: format!("all points of image {} lie on one line", image + 1),
            });
        }
    }
    Ok(())
}
