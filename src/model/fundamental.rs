//! What surrounds the network in fundamental-matrix mode (docs/architecture.md,
//! "Fundamental-matrix mode"; the training code's `use_fundamental`): the input side,
//! pixel correspondences moved into each image's normalising frame (the data loader's
//! `norm_input`), and the output side, the network's `F_n` in those frames taken back to
//! pixels, `F = T2^T F_n T1`. The network between them is the E-mode network, unchanged.

use nalgebra::Matrix3;

use crate::error::{Error, GeometryStage, InputError, Result};
use crate::geometry::{self, Correspondence, GeometryError};

/// The normalising transforms of one pair's two images
/// ([`geometry::normalising_transform`]): `x' = T x` for homogeneous pixel coordinates
/// `x = (u, v, 1)`, `t1` for image 1 and `t2` for image 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageTransforms {
    /// Image 1's transform.
    pub t1: Matrix3<f64>,
    /// Image 2's transform.
    pub t2: Matrix3<f64>,
}

/// One pair's pixel correspondences in the normalising frames of its images: the input of
/// a network trained in fundamental-matrix mode, and the transforms that take its `F_n`
/// back to pixels ([`unnormalise_fundamental`]).
#[derive(Debug, Clone, PartialEq)]
pub struct NormalisedPair {
    /// The correspondences `(x1', y1', x2', y2')`, in the order given.
    pub correspondences: Vec<Correspondence>,
    /// The transforms that produced them.
    pub transforms: ImageTransforms,
}

/// Pixel correspondences `(u1, v1, u2, v2)` of each pair to the input of a network trained
/// in fundamental-matrix mode: each image's points moved by its own normalising transform
/// (centroid to the origin, mean distance to it `sqrt(2)`), as the training code's data
/// loader does before the network sees them. Errors name the pair: a non-finite
/// coordinate ([`InputError::NonFinite`]), or an image whose points cannot be normalised
/// because there are none, all coincide, or they spread too little for the scale to stay
/// finite ([`InputError::Degenerate`]).
pub fn normalise_pixel_pairs<P: AsRef<[Correspondence]>>(
    pairs: &[P],
) -> Result<Vec<NormalisedPair>> {
    pairs
        .iter()
        .enumerate()
        .map(|(pair, pixels)| normalise_pair(pair, pixels.as_ref()))
        .collect()
}

fn normalise_pair(pair: usize, pixels: &[Correspondence]) -> Result<NormalisedPair> {
    // The network's input check names a non-finite coordinate the same way.
    let non_finite = pixels.iter().enumerate().find_map(|(index, c)| {
        c.iter()
            .find(|v| !v.is_finite())
            .map(|&value| (index, value))
    });
    if let Some((index, value)) = non_finite {
        return Err(InputError::NonFinite { pair, index, value }.into());
    }
    if pixels.is_empty() {
        return Err(InputError::Degenerate {
            pair,
            reason: "no correspondences to normalise".into(),
        }
        .into());
    }
    let degenerate = |image: usize, what: String| -> Error {
        InputError::Degenerate {
            pair,
            reason: format!("the points of image {image} cannot be normalised: {what}"),
        }
        .into()
    };
    let transform = |image: usize, offset: usize| -> Result<Matrix3<f64>> {
        let points: Vec<[f64; 2]> = pixels.iter().map(|c| [c[offset], c[offset + 1]]).collect();
        geometry::normalising_transform(&points).map_err(|e| degenerate(image, e.to_string()))
    };
    let t1 = transform(1, 0)?;
    let t2 = transform(2, 2)?;
    // `x * s - s c`, the loader's own order of operations (`x * [s, s] + [-s cx, -s cy]`).
    let apply =
        |t: &Matrix3<f64>, u: f64, v: f64| [u * t[(0, 0)] + t[(0, 2)], v * t[(1, 1)] + t[(1, 2)]];
    let correspondences: Vec<Correspondence> = pixels
        .iter()
        .map(|c| {
            let [x1, y1] = apply(&t1, c[0], c[1]);
            let [x2, y2] = apply(&t2, c[2], c[3]);
            [x1, y1, x2, y2]
        })
        .collect();
    // Distinct points with a subnormal spread give a scale `sqrt(2) / spread` that
    // overflows (the transform then holds an infinity or a NaN).
    for (image, t, offset) in [(1, &t1, 0), (2, &t2, 2)] {
        let finite = t.iter().all(|v| v.is_finite())
            && correspondences
                .iter()
                .all(|c| c[offset].is_finite() && c[offset + 1].is_finite());
        if !finite {
            return Err(degenerate(
                image,
                format!(
                    "they spread too little for their scale ({:e}) to keep the coordinates finite",
                    t[(0, 0)]
                ),
            ));
        }
    }
    Ok(NormalisedPair {
        correspondences,
        transforms: ImageTransforms { t1, t2 },
    })
}

/// The network's `F_n` of each pair (as [`crate::ForwardOutput::essential`] holds it: the
/// eight-point step's output, in the normalising frames) taken back to pixels,
/// `F = T2^T F_n T1`, scaled to unit Frobenius norm, as the training code's test step
/// does; the sign is `F_n`'s. A pair without `F_n` (every weight zero) stays `None`.
/// Errors, naming the pair: `transforms` of another length, a non-finite `F_n` or
/// transform, or an `F` with no direction (zero, or beyond f64's range).
pub fn unnormalise_fundamental(
    f_n: &[Option<Matrix3<f64>>],
    transforms: &[ImageTransforms],
) -> Result<Vec<Option<Matrix3<f64>>>> {
    let fail = |pair: usize, source: GeometryError| Error::Geometry {
        pair,
        stage: GeometryStage::Unnormalisation,
        source,
    };
    if f_n.len() != transforms.len() {
        return Err(fail(
            f_n.len().min(transforms.len()),
            GeometryError::LengthMismatch {
                what: "transforms",
                expected: f_n.len(),
                got: transforms.len(),
            },
        ));
    }
    f_n.iter()
        .zip(transforms)
        .enumerate()
        .map(|(pair, (f, t))| {
            f.as_ref()
                .map(|f| unnormalised(f, t).map_err(|source| fail(pair, source)))
                .transpose()
        })
        .collect()
}

fn unnormalised(f_n: &Matrix3<f64>, t: &ImageTransforms) -> Result<Matrix3<f64>, GeometryError> {
    for (array, m) in [("F_n", f_n), ("T1", &t.t1), ("T2", &t.t2)] {
        // Row-major indices, as the matrices are written everywhere else.
        if let Some(index) = (0..9).find(|&i| !m[(i / 3, i % 3)].is_finite()) {
            return Err(GeometryError::NonFinite { array, index });
        }
    }
    let f = t.t2.transpose() * f_n * t.t1;
    let norm = f.norm();
    if !(norm > 0.0 && norm.is_finite()) {
        return Err(GeometryError::Degenerate {
            what: format!("T2^T F_n T1 has Frobenius norm {norm}, so it has no direction"),
        });
    }
    Ok(f / norm)
}
