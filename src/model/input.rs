//! The checks every input passes before either backend runs (docs/architecture.md,
//! "Camera normalisation" and "Weighted eight-point"): shape, dtype, size, finite values
//! within f32's range where the network computes in f32, camera-normalised magnitudes, and
//! enough distinct, non-collinear points for the eight-point step.

use candle_core::{DType, Tensor};

use super::config::Architecture;
use super::constants::{MIN_DISTINCT_POINTS, PIXEL_LIKE_MAGNITUDE};
use crate::error::{InputError, Result};

/// Why one pair's rows (`x1, y1, x2, y2`, flat) determine no essential matrix, if they do
/// not: fewer than [`MIN_DISTINCT_POINTS`] distinct points in an image, or all points of an
/// image on one line. For points `x1` on a line `l` (`l^T x1 = 0`), `E + a l^T` satisfies
/// `x2^T E x1 = 0` for every `a`, so E is not determined; a coordinate that never varies is
/// the axis-aligned case. Collinear means the centred second-moment matrix is singular to
/// within 1e-12 of its squared trace (a spread across the line below ~1e-6 of the spread
/// along it).
pub fn degeneracy(rows: &[f64]) -> Option<String> {
    for (image, offset) in [(1, 0), (2, 2)] {
        let points = rows.chunks_exact(4).map(|r| [r[offset], r[offset + 1]]);
        let mut distinct: Vec<[f64; 2]> = Vec::with_capacity(MIN_DISTINCT_POINTS);
        for p in points.clone() {
            if !distinct.contains(&p) {
                distinct.push(p);
                if distinct.len() == MIN_DISTINCT_POINTS {
                    break;
                }
            }
        }
        if distinct.len() == 1 {
            let [x, y] = distinct[0];
            return Some(format!(
                "every point of image {image} is the same point ({x}, {y})"
            ));
        }
        if distinct.len() < MIN_DISTINCT_POINTS {
            return Some(format!(
                "only {} distinct points in image {image}; the eight-point step needs {MIN_DISTINCT_POINTS}",
                distinct.len()
            ));
        }
        let n = (rows.len() / 4) as f64;
        let (mx, my) = points
            .clone()
            .fold((0.0, 0.0), |(a, b), [x, y]| (a + x / n, b + y / n));
        let (sxx, syy, sxy) = points.fold((0.0, 0.0, 0.0), |(a, b, c), [x, y]| {
            let (dx, dy) = (x - mx, y - my);
            (a + dx * dx, b + dy * dy, c + dx * dy)
        });
        let trace = sxx + syy;
        if sxx * syy - sxy * sxy <= 1e-12 * trace * trace {
            return Some(format!(
                "the points of image {image} lie on one line, which leaves E undetermined"
            ));
        }
    }
    None
}

/// Checks a network input `x [B, N, 4 + S]` (the coordinates, then the architecture's `S`
/// side channels) for a network of `architecture` computing in `dtype`: at least one
/// pair, float, enough points, all finite and (in f32) within f32's range, coordinates
/// camera-normalised in magnitude ([`PIXEL_LIKE_MAGNITUDE`]), and not degenerate
/// ([`degeneracy`]).
pub(crate) fn validate_input(architecture: &Architecture, dtype: DType, x: &Tensor) -> Result<()> {
    let dims = x.dims();
    let side_channels = architecture.side_channels();
    if dims.len() != 3 || dims[2] != 4 + side_channels {
        return Err(match side_channels {
            0 => InputError::BadShape(dims.to_vec()),
            s => InputError::BadSideChannels {
                shape: dims.to_vec(),
                side_channels: s,
            },
        }
        .into());
    }
    if dims[0] == 0 {
        return Err(InputError::EmptyBatch.into());
    }
    if !matches!(x.dtype(), DType::F32 | DType::F64) {
        return Err(InputError::BadDtype(format!("{:?}", x.dtype())).into());
    }
    let min = architecture.min_points();
    if dims[1] < min {
        return Err(InputError::TooFewPoints {
            got: dims[1],
            min,
            architecture: architecture.title(),
        }
        .into());
    }
    let values = x.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let width = dims[2];
    let per_pair = dims[1] * width;
    let at = |i: usize| (i / per_pair, (i % per_pair) / width, values[i]);
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        let (pair, index, value) = at(i);
        return Err(InputError::NonFinite { pair, index, value }.into());
    }
    if dtype == DType::F32 {
        if let Some(i) = values.iter().position(|v| v.abs() > f32::MAX as f64) {
            let (pair, index, value) = at(i);
            return Err(InputError::OutOfF32Range { pair, index, value }.into());
        }
    }
    for (pair, rows) in values.chunks_exact(per_pair).enumerate() {
        let coordinates: Vec<f64>;
        let rows = if side_channels == 0 {
            rows
        } else {
            coordinates = rows
                .chunks_exact(width)
                .flat_map(|r| r[..4].iter().copied())
                .collect();
            &coordinates
        };
        let (i, value) = rows
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .map(|(i, v)| (i, *v))
            .unwrap_or((0, 0.0));
        if value.abs() > PIXEL_LIKE_MAGNITUDE {
            return Err(InputError::NotNormalised {
                pair,
                index: i / 4,
                value,
            }
            .into());
        }
        if let Some(reason) = degeneracy(rows) {
            return Err(InputError::Degenerate { pair, reason }.into());
        }
    }
    Ok(())
}
