//! The minimal solver behind the search: Nistér's five-point algorithm
//! ([`five_point_essentials`]) on a sample of indices.

use nalgebra::Matrix3;

use super::super::Correspondence;
use super::five_point::five_point_essentials;
use super::SAMPLE_SIZE;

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
