//! The minimal solver behind the search ([`five_point_essentials`], Nistér's algorithm),
//! and the conversions to kornia-3d's glam-based algebra types that local optimisation
//! needs: both store 3x3 matrices column-major, which the conversions rely on.

use kornia_algebra::Mat3F64;
use nalgebra::Matrix3;

use super::super::Correspondence;
use super::five_point::five_point_essentials;
use super::SAMPLE_SIZE;

pub(crate) fn to_kornia(m: &Matrix3<f64>) -> Mat3F64 {
    let cols: [f64; 9] = m.as_slice().try_into().expect("a 3x3 matrix has 9 entries");
    Mat3F64::from(cols)
}

pub(crate) fn from_kornia(m: Mat3F64) -> Matrix3<f64> {
    let cols: [f64; 9] = m.into();
    Matrix3::from_column_slice(&cols)
}

/// The essential matrices (up to ten, unit Frobenius norm) consistent with the five
/// correspondences `corr[sample[i]]`, appended to `out`. A degenerate sample (repeated
/// or coplanar rays, no real root) appends none.
pub fn five_point(
    corr: &[Correspondence],
    sample: &[usize; SAMPLE_SIZE],
    out: &mut Vec<Matrix3<f64>>,
) {
    let points = sample.map(|i| corr[i]);
    out.extend_from_slice(five_point_essentials(&points).as_slice());
}

/// kornia-3d's five-point solver (`essential_5pt`) on the same five correspondences,
/// each solution of unit Frobenius norm: the reference [`five_point_essentials`] is
/// compared with (tests, `examples/five_point_timing.rs`).
pub fn kornia_five_point(sample: &[Correspondence; SAMPLE_SIZE]) -> Vec<Matrix3<f64>> {
    let x1 = sample.map(|p| kornia_algebra::Vec2F64::new(p[0], p[1]));
    let x2 = sample.map(|p| kornia_algebra::Vec2F64::new(p[2], p[3]));
    kornia_3d::pose::essential_5pt(&x1, &x2)
        .into_iter()
        .map(from_kornia)
        .map(|m| m / m.norm())
        .collect()
}
