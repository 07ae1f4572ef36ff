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
