//! Local optimisation (Chum, Matas & Kittler, 2003), specific to E: LO-RANSAC's inner
//! sampling first (`inner`: random halves of the points near the model, each fitted
//! and refitted), then the correspondences near the model are refitted by
//! Levenberg-Marquardt on their Sampson error over the essential manifold
//! ([`refine_pose`]); every result is rescored on all correspondences and kept only
//! where its score is lower. A linear eight-point refit of
//! the inliers is the generic choice, but a poor one on scenes of near-planar structure
//! such as chessboards.
//!
//! The refit reaches beyond the inlier threshold: at a threshold near the noise level a
//! good share of the true inliers lie just outside it, and a fit to the rest alone is
//! biased towards the current model. So the correspondences within [`REACH`] thresholds
//! take part, with the loss truncated at the threshold itself: the LM's reweighting lets
//! a correspondence in or out of the fit as the model moves (PoseLib's choice for its
//! LO-RANSAC, at the same reach).
//!
//! [`final_refinement`] is the last step of the search: the winner refitted on all of
//! its inliers with a Cauchy loss, which keeps every inlier in the fit but discounts the
//! ones near the threshold, where most outliers that pass the test lie.

use nalgebra::Matrix3;

use super::super::{
    decompose_essential, refine_pose, Correspondence, Loss, Pose, RefineOptions, MIN_REFINE_POINTS,
};
use super::inner::inner_samples;
use super::scorer::{Model, Scorer};
use super::SAMPLE_SIZE;

/// How many thresholds out the refit reaches: `sqrt(5)`, the squared error within five
/// squared thresholds.
pub const REACH: f64 = 2.236_067_977_499_79;

/// Levenberg-Marquardt iterations per local optimisation.
pub const LM_ITERATIONS: usize = 25;

/// Levenberg-Marquardt iterations of the final refinement.
pub const FINAL_LM_ITERATIONS: usize = 100;

/// A pose with `E = [t]x R` equal to `e` up to sign. Every decomposition gives the same
/// E back, so the Sampson cost does not care which one seeds the refinement.
fn seed_pose(e: &Matrix3<f64>) -> Option<Pose> {
    decompose_essential(e).ok().map(|[first, ..]| first)
}

/// The correspondences within `factor` thresholds of `e`.
fn near(scorer: &Scorer<'_>, e: &Matrix3<f64>, factor: f64) -> Vec<Correspondence> {
    let mask = scorer.within(e, factor);
    let corr = scorer.correspondences();
    corr.iter()
        .zip(&mask)
        .filter(|(_, &m)| m)
        .map(|(p, _)| *p)
        .collect()
}

/// `e` refitted by LM on the correspondences within `reach` thresholds with `loss`, or
/// `None` where there are too few of them or the refit fails.
fn refit(
    scorer: &Scorer<'_>,
    e: &Matrix3<f64>,
    reach: f64,
    opts: &RefineOptions,
) -> Option<Matrix3<f64>> {
    let pts = near(scorer, e, reach);
    if pts.len() <= MIN_REFINE_POINTS {
        return None;
    }
    let seed = seed_pose(e)?;
    let refined = refine_pose(&pts, None, &seed, opts).ok()?;
    Some(refined.pose.essential())
}

/// The inner sampling, then up to `rounds` rounds of "refit the correspondences near
/// the model, rescore everything", each kept only when it lowers the MSAC score; returns
/// the best model seen (never worse than `model`).
pub fn local_optimisation(scorer: &Scorer<'_>, mut model: Model, rounds: usize) -> Model {
    let threshold = scorer.threshold_sq().sqrt();
    let opts =
        RefineOptions::new(Loss::Truncated { scale: threshold }).with_max_iterations(LM_ITERATIONS);
    model = inner_samples(
        scorer,
        model,
        &near(scorer, &model.matrix, REACH),
        SAMPLE_SIZE,
        MIN_REFINE_POINTS + 1,
        |subset, start| {
            let seed = seed_pose(start)?;
            let refined = refine_pose(subset, None, &seed, &opts).ok()?;
            Some(refined.pose.essential())
        },
        |e| refit(scorer, e, REACH, &opts),
    );
    for _ in 0..rounds {
        let Some(e) = refit(scorer, &model.matrix, REACH, &opts) else {
            break;
        };
        match scorer.score_below(&e, Some(model.score)) {
            Some(better) => model = better,
            None => break,
        }
    }
    model
}

/// The final refinement of the search's winner: LM with a Cauchy loss at the threshold
/// on every inlier of `model`. Returned as scored by `scorer`, whether or not the MSAC
/// score went down (the Cauchy fit trades a little of the truncated score for the
/// inliers it no longer lets one outlier near the threshold pull); `model` itself where
/// the refit cannot run.
pub fn final_refinement(scorer: &Scorer<'_>, model: Model) -> Model {
    let threshold = scorer.threshold_sq().sqrt();
    let opts = RefineOptions::new(Loss::Cauchy { scale: threshold })
        .with_max_iterations(FINAL_LM_ITERATIONS);
    refit(scorer, &model.matrix, 1.0, &opts)
        .and_then(|e| scorer.score_below(&e, None))
        .unwrap_or(model)
}
