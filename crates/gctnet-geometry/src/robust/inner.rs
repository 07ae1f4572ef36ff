//! LO-RANSAC's inner sampling (Chum, Matas & Kittler, 2003), for either model: a model
//! found from a sample that held an outlier has inliers around it, but some of its near
//! points are outliers too, and a refit of all of them stays biased by them. So random
//! halves of the points near it (at most four minimal samples' worth) are fitted from
//! it, each fit refitted on the points near it in turn, and the best of these replaces
//! the model where it scores lower.

use nalgebra::Matrix3;
use rand::seq::IndexedRandom;

use super::super::Correspondence;
use super::scorer::{Model, Scorer};

/// Non-minimal samples per inner sampling (LO-RANSAC's count).
pub const INNER_SAMPLES: usize = 10;

/// `model`, or the best of [`INNER_SAMPLES`] fits of random halves of `near` (the
/// points near it, as local optimisation's reach takes them) by `fit(subset, start)`,
/// at most `4 * sample_size` points and at least `min_points`, each refitted by
/// `refit`, where one scores lower.
pub fn inner_samples(
    scorer: &Scorer<'_>,
    model: Model,
    near: &[Correspondence],
    sample_size: usize,
    min_points: usize,
    fit: impl Fn(&[Correspondence], &Matrix3<f64>) -> Option<Matrix3<f64>>,
    refit: impl Fn(&Matrix3<f64>) -> Option<Matrix3<f64>>,
) -> Model {
    let size = (near.len() / 2).min(4 * sample_size);
    if size < min_points {
        return model;
    }
    let mut rng = scorer.rng_for(&model);
    let mut best = model;
    let mut subset = Vec::with_capacity(size);
    for _ in 0..INNER_SAMPLES {
        subset.clear();
        subset.extend(near.choose_multiple(&mut rng, size).copied());
        let Some(m) = fit(&subset, &model.matrix) else {
            continue;
        };
        let m = refit(&m).unwrap_or(m);
        if let Some(better) = scorer.score_below(&m, Some(best.score)) {
            best = better;
        }
    }
    best
}
