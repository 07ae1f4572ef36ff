//! MSAC scoring (Torr & Zisserman, 2000) on the squared Sampson error, over every
//! correspondence: one formula for E on camera-normalised coordinates and for F on
//! pixels. With an inlier prior ([`Guidance`](super::Guidance)) each term is weighted
//! by it (guided MSAC).

use nalgebra::Matrix3;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;

use super::super::decompose_essential;
use super::super::epipolar::sampson_error;
use super::super::Correspondence;
use super::cheirality::in_front;
use super::sprt::{Sprt, Step};

/// A candidate model (an essential or a fundamental matrix) with its score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Model {
    /// Unit Frobenius norm.
    pub matrix: Matrix3<f64>,
    /// `sum_i w_i min(d_i, t^2)`, lower is better, `t` the scorer's truncation, `w_i` the
    /// correspondence's weight (one without a prior).
    pub score: f64,
    /// How many correspondences have `d_i <= threshold^2`.
    pub inliers: usize,
}

/// Scores candidates on all correspondences with one threshold.
#[derive(Debug, Clone)]
pub struct Scorer<'a> {
    corr: &'a [Correspondence],
    /// The correspondences in the order they are scored in: shuffled for [`Sprt`],
    /// whose test assumes the points come in random order.
    order: Vec<Correspondence>,
    threshold_sq: f64,
    /// The square of the score's truncation ([`RobustOptions::selection_factor`]
    /// thresholds).
    ///
    /// [`RobustOptions::selection_factor`]: super::RobustOptions::selection_factor
    score_sq: f64,
    /// The search's seed, for the random draws of its refinements ([`Scorer::rng_for`]).
    seed: u64,
    /// Each correspondence's weight in the score (`Guidance::weights`), in input order
    /// and in `order`'s; `None`: all one.
    weights: Option<Weights>,
}

#[derive(Debug, Clone)]
struct Weights {
    by_input: Vec<f64>,
    by_order: Vec<f64>,
}

impl<'a> Scorer<'a> {
    /// `threshold` on the Sampson error; compared squared, as OpenCV does. Scores in
    /// input order.
    pub fn new(corr: &'a [Correspondence], threshold: f64) -> Self {
        Self {
            corr,
            order: corr.to_vec(),
            threshold_sq: threshold * threshold,
            score_sq: threshold * threshold,
            seed: 0,
            weights: None,
        }
    }

    /// As [`Scorer::new`], with the score truncated at `selection_factor` thresholds
    /// instead of one, each term weighted by `weights` (one per correspondence, where
    /// given), scoring in an order shuffled by `seed` (for [`Scorer::verify`]).
    pub fn shuffled(
        corr: &'a [Correspondence],
        threshold: f64,
        selection_factor: f64,
        seed: u64,
        weights: Option<Vec<f64>>,
    ) -> Self {
        let mut shuffle: Vec<usize> = (0..corr.len()).collect();
        // A stream apart from the sampler's, which is seeded by `seed` itself.
        shuffle.shuffle(&mut StdRng::seed_from_u64(seed ^ 0x5eed_0f5c_07e5));
        let truncation = threshold * selection_factor;
        Self {
            corr,
            order: shuffle.iter().map(|&i| corr[i]).collect(),
            threshold_sq: threshold * threshold,
            score_sq: truncation * truncation,
            seed,
            weights: weights.map(|by_input| Weights {
                by_order: shuffle.iter().map(|&i| by_input[i]).collect(),
                by_input,
            }),
        }
    }

    /// The weight of the `k`-th correspondence in scoring order.
    fn weight_in_order(&self, k: usize) -> f64 {
        self.weights.as_ref().map_or(1.0, |w| w.by_order[k])
    }

    /// Each correspondence's weight in the score, in input order (`None`: all one).
    pub fn weights(&self) -> Option<&[f64]> {
        self.weights.as_ref().map(|w| &w.by_input[..])
    }

    /// A generator for a random step on `model` (local optimisation's inner sampling),
    /// seeded by the search's seed and the model's inlier count: the same search gives
    /// the same draws, and inputs that differ by rounding, which give the same counts,
    /// do too (a seed from the score's bits would not).
    pub fn rng_for(&self, model: &Model) -> StdRng {
        StdRng::seed_from_u64(
            self.seed ^ (model.inliers as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0x1a7e_5a11,
        )
    }

    /// The MSAC score of `e` at the inlier threshold, `sum_i min(d_i, threshold^2)`.
    pub fn msac(&self, e: &Matrix3<f64>) -> f64 {
        let matrix = e / e.norm();
        self.corr
            .iter()
            .map(|p| sampson_error(p, &matrix).min(self.threshold_sq))
            .sum()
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
        let matrix = e / norm;
        let bound = bound.unwrap_or(f64::INFINITY);
        let (mut score, mut inliers) = (0.0, 0);
        for (k, p) in self.order.iter().enumerate() {
            let d = sampson_error(p, &matrix);
            inliers += (d <= self.threshold_sq) as usize;
            score += self.weight_in_order(k) * d.min(self.score_sq);
            if score >= bound {
                return None;
            }
        }
        Some(Model {
            matrix,
            score,
            inliers,
        })
    }

    /// As [`Scorer::score_below`], and rejected early where `sprt` finds `e` most likely
    /// bad (a rejection is recorded in `sprt`). A model that passes is scored exactly.
    pub fn verify(&self, e: &Matrix3<f64>, bound: Option<f64>, sprt: &mut Sprt) -> Option<Model> {
        if sprt.threshold().is_infinite() {
            return self.score_below(e, bound);
        }
        let norm = e.norm();
        if !(norm > 0.0 && norm.is_finite()) {
            return None;
        }
        let matrix = e / norm;
        let bound = bound.unwrap_or(f64::INFINITY);
        let (mut score, mut inliers, mut ratio) = (0.0, 0, 1.0);
        for (k, p) in self.order.iter().enumerate() {
            let d = sampson_error(p, &matrix);
            let consistent = d <= self.threshold_sq;
            inliers += consistent as usize;
            score += self.weight_in_order(k) * d.min(self.score_sq);
            if score >= bound {
                return None;
            }
            if sprt.step(&mut ratio, consistent) == Step::Reject {
                sprt.record_rejection(k + 1, inliers);
                return None;
            }
        }
        Some(Model {
            matrix,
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

    /// `score` (`e`'s score by this scorer) with every inlier that the pose of `e`
    /// puts behind a camera counted as an outlier, for the decomposition of `e` that
    /// puts the most inliers in front ([`in_front`]; [`recover_pose`]'s choice, without
    /// its distance limit). `e` of unit norm; infinite where it cannot be decomposed.
    ///
    /// [`recover_pose`]: super::super::recover_pose
    pub fn cheiral_score(&self, e: &Matrix3<f64>, score: f64) -> f64 {
        let Ok(poses) = decompose_essential(e) else {
            return f64::INFINITY;
        };
        let weight = |i: usize| self.weights().map_or(1.0, |w| w[i]);
        let inliers: Vec<(&Correspondence, f64, f64)> = self
            .corr
            .iter()
            .enumerate()
            .map(|(i, p)| (p, sampson_error(p, e), weight(i)))
            .filter(|&(_, d, _)| d <= self.threshold_sq)
            .collect();
        // An inlier's term in the score is w d; as an outlier it is w times the
        // truncation.
        let outlier = self.score_sq.max(self.threshold_sq);
        let mut best = f64::INFINITY;
        for pose in &poses {
            let mut penalty = 0.0;
            for (p, d, w) in &inliers {
                if !in_front(pose, p) {
                    penalty += w * (outlier - d);
                    if penalty >= best {
                        break;
                    }
                }
            }
            best = best.min(penalty);
        }
        score + best
    }
}
