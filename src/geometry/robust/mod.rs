//! Robust essential matrix and relative pose from putative correspondences, in the
//! shape of the USAC framework (Raguram et al., TPAMI 2013; OpenCV's `usac` module):
//! a loop over small named parts, each in its own file.
//!
//! | part | here |
//! |---|---|
//! | sampler | [`UniformSampler`], or [`OrderedSampler`] (PROSAC, Chum & Matas 2005) when per-match scores are given |
//! | minimal solver | Nistér's five-point solver ([`five_point_essentials`], on the stack; [`five_point`] on a sample of indices) |
//! | scorer | MSAC on the squared Sampson error, over all N correspondences, truncated at [`RobustOptions::selection_factor`] thresholds ([`Scorer`]) |
//! | verification | Wald's SPRT rejects most bad models after a few dozen correspondences ([`Sprt`], Chum & Matas 2008) |
//! | cheirality | minimal solutions violating the oriented epipolar constraint are dropped; the best model is chosen with its inliers behind a camera counted as outliers ([`oriented_epipolar`], [`in_front`], [`RobustOptions::cheirality`]) |
//! | degeneracy | input guards ([`check_input`]); degenerate samples yield no model |
//! | local optimisation | Levenberg-Marquardt on the Sampson cost of the inliers ([`local_optimisation`]) |
//! | termination | RANSAC's confidence bound, allowing for the SPRT's rejections of good models ([`iterations_needed_sprt`]) |
//!
//! The semantics follow OpenCV's `findEssentialMat` + `recoverPose` with identity
//! intrinsics: camera-normalised coordinates, a correspondence is an inlier when its
//! squared Sampson error is at most `threshold^2` (threshold 1e-3 by default), confidence
//! 0.999, and the pose is the decomposition of the final E that puts most inliers in
//! front of both cameras ([`recover_pose`]).
//!
//! ```
//! use gctnet::geometry::{robust_essential, RobustOptions};
//! # fn demo(corr: &[[f64; 4]], scores: &[f64]) -> Result<(), gctnet::geometry::GeometryError> {
//! let est = robust_essential(corr, Some(scores), &RobustOptions::default())?;
//! println!("{} inliers after {} iterations, t = {}", est.num_inliers, est.iterations, est.pose.pose.t);
//! # Ok(()) }
//! ```

mod cheirality;
mod degeneracy;
mod five_point;
mod local_optimisation;
mod sampler;
mod scorer;
mod solver;
mod sprt;
mod termination;

pub use cheirality::{in_front, oriented_epipolar};
pub use degeneracy::check_input;
pub use five_point::{five_point_essentials, FivePointSolutions, MAX_SOLUTIONS};
pub use local_optimisation::local_optimisation;
pub use sampler::{OrderedSampler, Sampler, UniformSampler, SAMPLE_SIZE};
pub use scorer::{Model, Scorer};
pub use solver::{five_point, kornia_five_point};
pub use sprt::{Sprt, Step};
pub use termination::{iterations_needed, iterations_needed_sprt};

use nalgebra::Matrix3;

use super::{recover_pose, Correspondence, GeometryError, RecoveredPose};

/// Settings of [`robust_essential`]; the defaults are OpenCV `findEssentialMat`'s for
/// camera-normalised coordinates, with more iterations allowed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustOptions {
    /// Inlier threshold on the Sampson error (not squared), in normalised image units.
    pub threshold: f64,
    /// Probability that the search has drawn at least one all-inlier sample when it stops.
    pub confidence: f64,
    /// Upper bound on the number of minimal samples drawn.
    pub max_iterations: usize,
    /// Seed of the sampler; the same seed and input give the same result.
    pub seed: u64,
    /// Refine each new best model on its inliers (Levenberg-Marquardt on the Sampson cost).
    pub local_optimisation: bool,
    /// The search keeps the model of lowest MSAC score truncated at this many
    /// thresholds (at least 1): a looser truncation than the inlier test's, so that
    /// true inliers a little beyond the threshold still favour the model they fit
    /// (the idea of MAGSAC's marginalisation over the noise scale). The inlier mask,
    /// the stopping rule and [`RobustEstimate::score`] use `threshold` itself.
    pub selection_factor: f64,
    /// Use cheirality in the search ([`oriented_epipolar`], [`in_front`]; on by default): drop minimal-sample solutions that
    /// violate the oriented epipolar constraint on their five points, and choose the
    /// best model with its inliers behind either camera counted as outliers
    /// ([`Scorer::cheiral_score`]).
    pub cheirality: bool,
}

impl Default for RobustOptions {
    fn default() -> Self {
        Self {
            threshold: 1e-3,
            confidence: 0.999,
            max_iterations: 10_000,
            seed: 0,
            local_optimisation: true,
            selection_factor: 1.0,
            cheirality: true,
        }
    }
}

/// The outcome of [`robust_essential`].
#[derive(Debug, Clone, PartialEq)]
pub struct RobustEstimate {
    /// The essential matrix, unit Frobenius norm, `x2^T E x1 = 0`.
    pub essential: Matrix3<f64>,
    /// Per correspondence: squared Sampson error to `essential` at most `threshold^2`.
    pub inlier_mask: Vec<bool>,
    /// How many correspondences are inliers.
    pub num_inliers: usize,
    /// The pose recovered from `essential` and the inliers ([`recover_pose`]); its mask
    /// marks the inliers in front of both cameras.
    pub pose: RecoveredPose,
    /// How many minimal samples were drawn.
    pub iterations: usize,
    /// The MSAC score of `essential`: `sum_i min(d_i, threshold^2)` over all
    /// correspondences, `d_i` the squared Sampson error (lower is better).
    pub score: f64,
}

fn check_options(opts: &RobustOptions) -> Result<(), GeometryError> {
    let bad = |what: &'static str, value: f64| Err(GeometryError::InvalidOption { what, value });
    if !(opts.threshold > 0.0 && opts.threshold.is_finite()) {
        return bad("threshold", opts.threshold);
    }
    if !(opts.confidence > 0.0 && opts.confidence < 1.0) {
        return bad("confidence", opts.confidence);
    }
    if !(opts.selection_factor >= 1.0 && opts.selection_factor.is_finite()) {
        return bad("selection_factor", opts.selection_factor);
    }
    if opts.max_iterations == 0 {
        return bad("max_iterations", 0.0);
    }
    Ok(())
}

/// The model the search keeps for a verified candidate `model` (its MSAC score), or
/// `None` where it does not beat `bound`: with [`RobustOptions::cheirality`] scored by
/// [`Scorer::cheiral_score`] (the better of the candidate and its local optimisation),
/// otherwise the candidate after local optimisation.
fn select(
    scorer: &Scorer<'_>,
    model: Model,
    bound: Option<f64>,
    opts: &RobustOptions,
    rounds: usize,
) -> Option<Model> {
    let refine = |m: Model| {
        if opts.local_optimisation {
            local_optimisation(scorer, m, rounds)
        } else {
            m
        }
    };
    if !opts.cheirality {
        return Some(refine(model));
    }
    let cheiral = |m: Model| Model {
        score: scorer.cheiral_score(&m.essential, m.score),
        ..m
    };
    let candidate = cheiral(model);
    if bound.is_some_and(|b| candidate.score >= b) {
        return None;
    }
    Some(cheiral(refine(model)))
}

/// Robust essential matrix and pose of camera-normalised correspondences.
///
/// With `scores` (one per correspondence, higher = more likely an inlier, e.g. a
/// matcher's confidence or the network's weights) minimal samples are drawn most
/// confident first ([`OrderedSampler`]); without, uniformly. Either way every candidate
/// is scored on all correspondences and the search stops by the same confidence bound,
/// so poor scores can slow the search down but do not change what counts as best.
///
/// Errors on fewer than five correspondences, non-finite values, fewer than five
/// distinct correspondences, all points on one line in either image, invalid options,
/// or when no sample yields an essential matrix.
pub fn robust_essential(
    corr: &[Correspondence],
    scores: Option<&[f64]>,
    opts: &RobustOptions,
) -> Result<RobustEstimate, GeometryError> {
    check_options(opts)?;
    check_input(corr, scores)?;
    let mut sampler: Box<dyn Sampler> = match scores {
        Some(s) => Box::new(OrderedSampler::new(s, opts.max_iterations, opts.seed)),
        None => Box::new(UniformSampler::new(corr.len(), opts.seed)),
    };
    let scorer = Scorer::shuffled(corr, opts.threshold, opts.selection_factor, opts.seed);
    let mut sprt = Sprt::default();
    let mut best: Option<Model> = None;
    let (mut needed, mut iterations) = (opts.max_iterations, 0);
    let mut sample = [0usize; SAMPLE_SIZE];
    let mut candidates = Vec::new();
    while iterations < needed {
        iterations += 1;
        sampler.draw(&mut sample);
        five_point(corr, &sample, &mut candidates);
        sprt.record_sample(candidates.len());
        if opts.cheirality {
            candidates.retain(|e| oriented_epipolar(e, sample.iter().map(|&i| &corr[i])));
        }
        for e in candidates.drain(..) {
            let bound = best.as_ref().map(|b| b.score);
            let Some(model) = scorer.verify(&e, bound, &mut sprt) else {
                continue;
            };
            let Some(model) = select(&scorer, model, bound, opts, 2) else {
                continue;
            };
            sprt.set_epsilon(model.inliers as f64 / corr.len() as f64);
            needed = needed.min(iterations_needed_sprt(
                opts.confidence,
                model.inliers,
                corr.len(),
                opts.max_iterations,
                sprt.threshold(),
            ));
            best = Some(model);
        }
    }
    let best = best.ok_or_else(|| GeometryError::Degenerate {
        what: format!("no minimal sample of {iterations} gave an essential matrix"),
    })?;
    // Final polish on all inliers, kept only where it does not lower the score.
    let best = local_optimisation(
        &scorer,
        scorer.score_below(&best.essential, None).unwrap_or(best),
        5,
    );
    let inlier_mask = scorer.inlier_mask(&best.essential);
    let pose = recover_pose(&best.essential, corr, Some(&inlier_mask))?;
    Ok(RobustEstimate {
        essential: best.essential,
        num_inliers: best.inliers,
        inlier_mask,
        pose,
        iterations,
        score: Scorer::new(corr, opts.threshold).msac(&best.essential),
    })
}
