//! The minimal solver: Nistér's five-point algorithm (TPAMI 2004) as kornia-3d implements
//! it, behind nalgebra types. kornia's algebra types wrap glam matrices; both store
//! 3x3 matrices column-major, which is what the conversions below rely on.

use kornia_algebra::{Mat3F64, Vec2F64};
use nalgebra::Matrix3;

use super::super::Correspondence;
use super::SAMPLE_SIZE;

pub(crate) fn to_kornia(m: &Matrix3<f64>) -> Mat3F64 {
    let cols: [f64; 9] = m.as_slice().try_into().expect("a 3x3 matrix has 9 entries");
    Mat3F64::from(cols)
}

pub(crate) fn from_kornia(m: Mat3F64) -> Matrix3<f64> {
    let cols: [f64; 9] = m.into();
    Matrix3::from_column_slice(&cols)
}

/// The essential matrices (up to ten) consistent with the five correspondences
/// `corr[sample[i]]`, appended to `out`. A degenerate sample (repeated or coplanar
/// rays, no real root) appends none.
pub fn five_point(
    corr: &[Correspondence],
    sample: &[usize; SAMPLE_SIZE],
    out: &mut Vec<Matrix3<f64>>,
) {
    let x1 = sample.map(|i| Vec2F64::new(corr[i][0], corr[i][1]));
    let x2 = sample.map(|i| Vec2F64::new(corr[i][2], corr[i][3]));
    out.extend(
        kornia_3d::pose::essential_5pt(&x1, &x2)
            .into_iter()
            .filter(|e| e.is_finite())
            .map(from_kornia),
    );
}
