//! MSAC scoring (Torr & Zisserman, 2000) on the squared Sampson error, over every
//! correspondence.

use nalgebra::Matrix3;

use super::super::epipolar::sampson_error;
use super::super::Correspondence;

/// A candidate essential matrix with its score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model {
    /// Unit Frobenius norm.
    pub essential: Matrix3<f64>,
    /// `sum_i min(d_i, threshold^2)`, lower is better.
    pub score: f64,
    /// How many correspondences have `d_i <= threshold^2`.
    pub inliers: usize,
}

/// Scores candidates on all correspondences with one threshold.
#[derive(Debug, Clone, Copy)]
pub struct Scorer<'a> {
    corr: &'a [Correspondence],
    threshold_sq: f64,
}

impl<'a> Scorer<'a> {
    /// `threshold` on the Sampson error; compared squared, as OpenCV does.
    pub fn new(corr: &'a [Correspondence], threshold: f64) -> Self {
        Self {
            corr,
            threshold_sq: threshold * threshold,
        }
    }

    /// The correspondences scored.
    pub fn correspondences(&self) -> &'a [Correspondence] {
        self.corr
    }

    /// `e` scored, or `None` when its score is not below `bound` (the best so far).
    /// Stops summing as soon as the bound is reached: the terms are non-negative.
    pub fn score_below(&self, e: &Matrix3<f64>, bound: Option<f64>) -> Option<Model> {
        let norm = e.norm();
        if !(norm > 0.0 && norm.is_finite()) {
            return None;
        }
        let essential = e / norm;
        let bound = bound.unwrap_or(f64::INFINITY);
        let (mut score, mut inliers) = (0.0, 0);
        for p in self.corr {
            let d = sampson_error(p, &essential);
            if d <= self.threshold_sq {
                score += d;
                inliers += 1;
            } else {
                score += self.threshold_sq;
            }
            if score >= bound {
                return None;
            }
        }
        Some(Model {
            essential,
            score,
            inliers,
        })
    }

    /// The squared threshold the squared Sampson errors are compared with.
    pub fn threshold_sq(&self) -> f64 {
        self.threshold_sq
    }

    /// Per correspondence: squared Sampson error to `e` at most `threshold^2`.
    pub fn inlier_mask(&self, e: &Matrix3<f64>) -> Vec<bool> {
        self.within(e, 1.0)
    }

    /// Per correspondence: Sampson error to `e` at most `factor` thresholds.
    pub fn within(&self, e: &Matrix3<f64>, factor: f64) -> Vec<bool> {
        let bound = self.threshold_sq * factor * factor;
        self.corr
            .iter()
            .map(|p| sampson_error(p, e) <= bound)
            .collect()
    }
}
