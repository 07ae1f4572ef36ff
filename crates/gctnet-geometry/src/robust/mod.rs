//! Robust essential matrix and relative pose from putative correspondences, and the
//! fundamental matrix of uncalibrated images ([`robust_fundamental`]), in the shape of
//! the USAC framework (Raguram et al., TPAMI 2013; OpenCV's `usac` module): one loop
//! (`search`) over small named parts, each in its own file. What differs between E and F
//! is the `Estimator` (`essential.rs`, `fundamental.rs`); the table is E's, and
//! `fundamental.rs` says what F puts in place of each part.
//!
//! | part | here |
//! |---|---|
//! | sampler | `UniformSampler`, or `OrderedSampler` (PROSAC, Chum & Matas 2005) when an order is given ([`Guidance::order`]) |
//! | minimal solver | Nistér's five-point solver ([`five_point_essentials`], on the stack; `five_point` on a sample of indices) |
//! | scorer | MSAC on the squared Sampson error, over all N correspondences, truncated at [`RobustOptions::selection_factor`] thresholds, each term weighted by the inlier prior where one is given (guided MSAC, [`Guidance::inlier_probability`]; `Scorer`) |
//! | verification | Wald's SPRT rejects most bad models after a few dozen correspondences (`Sprt`, Chum & Matas 2008), in the searches [`RobustOptions::sprt`] names (by default the guided ones) |
//! | cheirality | minimal solutions that admit no pose with all five points in front of both cameras are dropped; the best model is chosen with its inliers behind a camera counted as outliers (`sample_in_front`, [`in_front`], [`RobustOptions::cheirality`]) |
//! | degeneracy | input guards (`check_input`); degenerate samples yield no model |
//! | local optimisation | LO-RANSAC's inner sampling (`inner`: random halves of the correspondences near each new best minimal model, each fitted and refitted), then Levenberg-Marquardt on the truncated Sampson cost of the correspondences near it, and on the Cauchy cost of the winner's inliers at the end (`local_optimisation`, `final_refinement`, on [`refine_pose`](super::refine_pose)) |
//! | termination | RANSAC's confidence bound, allowing for the SPRT's rejections of good models (`iterations_needed_sprt`) |
//!
//! The semantics are OpenCV's `findEssentialMat` + `recoverPose` with identity
//! intrinsics: camera-normalised coordinates, a correspondence is an inlier when its
//! squared Sampson error is at most `sampson_threshold^2` (threshold 1e-3 by default), and the
//! pose is the decomposition of the final E that puts most inliers in front of both
//! cameras ([`recover_pose`]). The search's budget is PoseLib's (confidence 0.9999,
//! 1 000 to 100 000 samples).
//!
//! ```
//! use gctnet_geometry::{robust_essential, Guidance, RobustOptions};
//! # fn demo(corr: &[[f64; 4]], probability: &[f64]) -> Result<(), gctnet_geometry::GeometryError> {
//! let guidance = Guidance::probabilities(probability);
//! let est = robust_essential(corr, guidance, &RobustOptions::default())?;
//! println!("{} inliers after {} iterations, t = {}", est.num_inliers, est.iterations, est.pose.pose.t);
//! # Ok(()) }
//! ```

mod cheirality;
mod degeneracy;
mod essential;
mod estimator;
mod five_point;
mod fundamental;
mod guidance;
mod inner;
mod local_optimisation;
mod planar;
mod sampler;
mod scorer;
mod solver;
mod sprt;
mod termination;

#[cfg(test)]
mod tests;

pub use cheirality::{in_front, oriented_epipolar};
pub use five_point::{five_point_essentials, FivePointSolutions, MAX_SOLUTIONS};
pub use sampler::SAMPLE_SIZE;

pub use fundamental::{essential_from_fundamental, robust_fundamental, RobustFundamental};
pub use guidance::Guidance;

// The search's parts: tested here, not offered as API.
pub(crate) use degeneracy::check_input;
use essential::Essential;
use estimator::Estimator;
#[cfg(test)]
pub(crate) use local_optimisation::local_optimisation;
pub(crate) use sampler::{OrderedSampler, Sampler, UniformSampler};
pub(crate) use scorer::{Model, Scorer};
#[cfg(test)]
pub(crate) use solver::five_point;
pub(crate) use sprt::Sprt;
#[cfg(test)]
pub(crate) use termination::iterations_needed;
pub(crate) use termination::iterations_needed_sprt;

use nalgebra::Matrix3;

use super::{recover_pose, Correspondence, GeometryError, RecoveredPose};

/// Settings of [`robust_essential`]. The defaults are LO-RANSAC's as the field runs it
/// for relative pose (PoseLib's: success probability 0.9999, at least 1 000 and at most
/// 100 000 samples), with the inlier threshold of OpenCV's `findEssentialMat` on
/// camera-normalised coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub struct RobustOptions {
    /// Inlier threshold on the Sampson error (not squared), in normalised image units.
    pub sampson_threshold: f64,
    /// Probability that the search has drawn at least one all-inlier sample when it stops.
    pub confidence: f64,
    /// The fewest minimal samples drawn, whatever the confidence bound says: the bound
    /// trusts the best model's inlier count, which early in a search at high outlier
    /// rates is that of a wrong model.
    pub min_iterations: usize,
    /// Upper bound on the number of minimal samples drawn.
    pub max_iterations: usize,
    /// Which searches verify candidates with Wald's SPRT ([`SprtPolicy`]; by default
    /// those an inlier order guides, every one for the fundamental matrix).
    pub sprt: SprtPolicy,
    /// Seed of the sampler; the same seed and input give the same result.
    pub seed: u64,
    /// Refine each promising minimal model on the correspondences near it
    /// (Levenberg-Marquardt on the Sampson error, `local_optimisation`), and the
    /// winner on all its inliers at the end (`final_refinement`).
    pub local_optimisation: bool,
    /// The search keeps the model of lowest MSAC score truncated at this many
    /// thresholds (at least 1): a looser truncation than the inlier test's, so that
    /// true inliers a little beyond the threshold still favour the model they fit
    /// (the idea of MAGSAC's marginalisation over the noise scale). The inlier mask,
    /// the stopping rule and [`RobustEstimate::score`] use `sampson_threshold` itself.
    /// E's default, [`SELECTION_FACTOR`], and F's 1 ([`RobustOptions::fundamental`])
    /// are measured (docs/evaluation.md).
    pub selection_factor: f64,
    /// Use cheirality in the search ([`oriented_epipolar`], [`in_front`]; on by default): drop minimal-sample solutions that
    /// violate the oriented epipolar constraint on their five points, and choose the
    /// best model with its inliers behind either camera counted as outliers
    /// (`Scorer::cheiral_score`).
    pub cheirality: bool,
    /// The least weight, in `[0, 1]`, of a correspondence's term in the score under an
    /// inlier prior ([`Guidance::inlier_probability`]): the weight is
    /// `prior_floor + (1 - prior_floor) p`. At 0 a correspondence the prior rules out
    /// takes no part in choosing the model; at 1 the prior is ignored.
    pub prior_floor: f64,
}

impl Default for RobustOptions {
    fn default() -> Self {
        Self {
            sampson_threshold: 1e-3,
            confidence: 0.9999,
            min_iterations: 1_000,
            max_iterations: 100_000,
            sprt: SprtPolicy::Guided,
            seed: 0,
            local_optimisation: true,
            selection_factor: SELECTION_FACTOR,
            cheirality: true,
            prior_floor: 0.1,
        }
    }
}

/// Which searches verify their candidates with Wald's SPRT ([`RobustOptions::sprt`]).
///
/// With the test, most wrong models are rejected after a few dozen correspondences
/// instead of being scored on all of them, and the stopping rule allows for the good
/// ones it rejects; without it, every candidate is scored in full and the search stops
/// by RANSAC's plain bound. The test assumes that a good model agrees with as many
/// correspondences as the best one so far; a noisy all-inlier minimal sample, before
/// local optimisation, agrees with fewer, so the test rejects some good models more often
/// than its bound says. That costs little where all-inlier samples are common, as when
/// an inlier order guides the sampling (PROSAC draws them first), and can cost the pose
/// where they are rare, as in an unguided search at high outlier rates, where one of
/// them may be the only one drawn. Measured on the bundled evaluation sets
/// (docs/evaluation.md): unguided, the SPRT halves the time and costs 0.012 mAP@5 on
/// the synthetic set; guided, it leaves mAP@5 unchanged on the real set and 0.003
/// lower on the synthetic one, and saves 41-48 % of the time. The fundamental matrix's defaults
/// ([`RobustOptions::fundamental`]) run it in every search.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum SprtPolicy {
    /// In a search that an inlier order guides ([`Guidance::order`]), not in an
    /// unguided one (the default of [`RobustOptions::default`]).
    #[default]
    Guided,
    /// In every search: the fastest (the default of [`RobustOptions::fundamental`]).
    Always,
    /// In none: every candidate scored on all correspondences.
    Never,
}

impl SprtPolicy {
    /// Every policy, in the order of [`SprtPolicy::name`]'s list.
    pub const ALL: [SprtPolicy; 3] = [SprtPolicy::Guided, SprtPolicy::Always, SprtPolicy::Never];

    /// The policy's name: `guided`, `always` or `never`.
    pub fn name(self) -> &'static str {
        match self {
            SprtPolicy::Guided => "guided",
            SprtPolicy::Always => "always",
            SprtPolicy::Never => "never",
        }
    }

    /// The policy named `name` ([`SprtPolicy::name`]), if any.
    pub fn from_name(name: &str) -> Option<SprtPolicy> {
        SprtPolicy::ALL.into_iter().find(|p| p.name() == name)
    }

    /// Whether a search verifies with the SPRT, given whether an order guides it.
    pub fn applies(self, guided: bool) -> bool {
        match self {
            SprtPolicy::Guided => guided,
            SprtPolicy::Always => true,
            SprtPolicy::Never => false,
        }
    }
}

/// The default [`RobustOptions::selection_factor`] of the essential matrix's search.
///
/// At a threshold near the noise level (1e-3 normalised is about a pixel at a focal of
/// 1000) a good share of the true inliers lie beyond it (a third in the robust test
/// cases, at a pixel of noise), and where two nearby models are about as good, a
/// truncation at the threshold itself chooses between them by the few correspondences
/// on its edge; a slightly looser one lets those just beyond it take part. Measured on
/// the bundled sets (docs/evaluation.md), mAP@5 of robust estimation alone: 0.631 at
/// 1 and 1.1, 0.650 at 1.15, 0.653 at 1.25 on the synthetic set, 0.750 at 1 and 1.15 on
/// the real one; much looser truncations let the outliers near a wrong model favour it.
pub const SELECTION_FACTOR: f64 = 1.15;

/// The outcome of [`robust_essential`].
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct RobustEstimate {
    /// The essential matrix, unit Frobenius norm, `x2^T E x1 = 0`.
    pub essential: Matrix3<f64>,
    /// Per correspondence: squared Sampson error to `essential` at most `sampson_threshold^2`.
    pub inlier_mask: Vec<bool>,
    /// How many correspondences are inliers.
    pub num_inliers: usize,
    /// The pose recovered from `essential` and the inliers ([`recover_pose`]); its mask
    /// marks the inliers in front of both cameras.
    pub pose: RecoveredPose,
    /// How many minimal samples were drawn.
    pub iterations: usize,
    /// The MSAC score of `essential`: `sum_i min(d_i, sampson_threshold^2)` over all
    /// correspondences, `d_i` the squared Sampson error (lower is better).
    pub score: f64,
}

/// The default inlier threshold of [`robust_fundamental`], in pixels: the Sampson error
/// of a correspondence whose points are off by about a pixel (PoseLib's default; OpenCV's
/// `findFundamentalMat` defaults to 3 for `FM_RANSAC`).
pub const FUNDAMENTAL_THRESHOLD_PX: f64 = 1.0;

impl RobustOptions {
    /// The defaults for [`robust_fundamental`] on pixel coordinates: those of
    /// [`RobustOptions::default`] with `sampson_threshold` =
    /// [`FUNDAMENTAL_THRESHOLD_PX`], the SPRT in every search
    /// ([`SprtPolicy::Always`]): unguided, F's search without it was better on one bundled
    /// set and worse on the other (docs/evaluation.md), at 1.5-2x the time; and the
    /// score truncated at the threshold itself (`selection_factor` 1): at E's 1.15,
    /// F's mAP@5 fell on the synthetic set and stayed level on the real one.
    pub fn fundamental() -> Self {
        Self {
            sampson_threshold: FUNDAMENTAL_THRESHOLD_PX,
            sprt: SprtPolicy::Always,
            selection_factor: 1.0,
            ..Self::default()
        }
    }

    /// Whether every setting lies in its range: [`GeometryError::InvalidOption`] names
    /// the first that does not ([`robust_essential`] checks this first).
    pub fn check(&self) -> Result<(), GeometryError> {
        check_options(self)
    }
}

fn check_options(opts: &RobustOptions) -> Result<(), GeometryError> {
    let bad = |what: &'static str, value: f64| Err(GeometryError::InvalidOption { what, value });
    if !(opts.sampson_threshold > 0.0 && opts.sampson_threshold.is_finite()) {
        return bad("sampson_threshold", opts.sampson_threshold);
    }
    if !(opts.confidence > 0.0 && opts.confidence < 1.0) {
        return bad("confidence", opts.confidence);
    }
    if !(opts.selection_factor >= 1.0 && opts.selection_factor.is_finite()) {
        return bad("selection_factor", opts.selection_factor);
    }
    if !(0.0..=1.0).contains(&opts.prior_floor) {
        return bad("prior_floor", opts.prior_floor);
    }
    if opts.max_iterations == 0 {
        return bad("max_iterations", 0.0);
    }
    Ok(())
}

/// Robust essential matrix and pose of camera-normalised correspondences: LO-RANSAC
/// (Chum, Matas & Kittler, 2003) on Nistér's five-point solver.
///
/// Each minimal sample's solutions are verified (SPRT, in the searches that
/// [`RobustOptions::sprt`] names) and scored (MSAC) on all
/// correspondences; every solution with more inliers or a lower score than all earlier
/// minimal solutions is refined at once by local optimisation, and the better of it and
/// its refinement replaces the best model where it beats it. The search stops when the
/// confidence bound on the best model's inlier share is met (after at least
/// [`RobustOptions::min_iterations`] samples); the winner is refined once more on all its
/// inliers (`final_refinement`).
///
/// `guidance` ([`Guidance`]) may give an order (one score per correspondence, higher =
/// more likely an inlier, e.g. a matcher's confidence or the network's): minimal
/// samples are then drawn most confident first (`OrderedSampler`); without one,
/// uniformly. Every candidate is scored on all correspondences and the search stops by
/// the same confidence bound, so a poor order can slow the search down but does not
/// change what counts as best. An inlier prior does: each correspondence's term in the
/// score is weighted by it (floored at [`RobustOptions::prior_floor`]), so the
/// correspondences the prior trusts choose the model; the inlier mask and
/// [`RobustEstimate::score`] stay unweighted.
///
/// Errors on fewer than five correspondences, non-finite values, guidance of the wrong
/// length or a probability outside `[0, 1]`, fewer than five distinct
/// correspondences, all points on one line in either image, invalid options, or when
/// no sample yields an essential matrix.
pub fn robust_essential(
    corr: &[Correspondence],
    guidance: Guidance<'_>,
    opts: &RobustOptions,
) -> Result<RobustEstimate, GeometryError> {
    let estimator = Essential {
        cheirality: opts.cheirality,
    };
    let (best, iterations) = search(&estimator, corr, guidance, opts)?;
    let inlier_mask = Scorer::new(corr, opts.sampson_threshold).inlier_mask(&best.matrix);
    let pose = recover_pose(&best.matrix, corr, Some(&inlier_mask))?;
    Ok(RobustEstimate {
        essential: best.matrix,
        num_inliers: best.inliers,
        inlier_mask,
        pose,
        iterations,
        score: Scorer::new(corr, opts.sampson_threshold).msac(&best.matrix),
    })
}

/// The search of [`robust_essential`] and [`robust_fundamental`] for `estimator`'s
/// model: the input and options checked, then LO-RANSAC to the confidence bound, the
/// winner polished and refined. Returns the winner, scored by MSAC at the inlier
/// threshold, and the number of minimal samples drawn.
fn search<P: Estimator>(
    estimator: &P,
    corr: &[Correspondence],
    guidance: Guidance<'_>,
    opts: &RobustOptions,
) -> Result<(Model, usize), GeometryError> {
    check_options(opts)?;
    check_input(corr, &guidance, P::SAMPLE_SIZE)?;
    let mut sampler: Box<dyn Sampler> = match guidance.order {
        Some(s) => Box::new(OrderedSampler::new(
            s,
            P::SAMPLE_SIZE,
            opts.max_iterations,
            opts.seed,
        )),
        None => Box::new(UniformSampler::new(corr.len(), opts.seed)),
    };
    let scorer = Scorer::shuffled(
        corr,
        opts.sampson_threshold,
        opts.selection_factor,
        opts.seed,
        guidance.weights(opts.prior_floor),
    );
    let verify = opts.sprt.applies(guidance.order.is_some());
    let mut sprt = Sprt::new(P::MODEL_COST);
    let mut best: Option<Model> = None;
    // Local optimisation runs on a minimal model with more inliers than every earlier
    // minimal model (PoseLib's trigger) or a lower score than all of them (LO-RANSAC's),
    // whether or not it beats the best refined model: a minimal model is a noisy fit,
    // and its refinement is what competes.
    let mut best_minimal: Option<(f64, usize)> = None;
    let (mut needed, mut iterations) = (opts.max_iterations, 0);
    let mut sample = vec![0usize; P::SAMPLE_SIZE];
    let mut candidates = Vec::new();
    while iterations < opts.max_iterations
        && (iterations < opts.min_iterations || iterations < needed)
    {
        iterations += 1;
        sampler.draw(&mut sample);
        estimator.solve(corr, &sample, &mut candidates);
        sprt.record_sample(candidates.len());
        candidates.retain(|m| estimator.feasible(m, corr, &sample));
        for m in candidates.drain(..) {
            // The SPRT alone decides which models are scored in full: one with fewer
            // inliers than the best minimal model may still score lower.
            let Some(model) = scorer.verify(&m, None, &mut sprt) else {
                continue;
            };
            let promising = best_minimal
                .is_none_or(|(score, inliers)| model.score < score || model.inliers > inliers);
            if !promising {
                continue;
            }
            let model = estimator.recover(&scorer, model, &sample);
            best_minimal = Some(best_minimal.map_or((model.score, model.inliers), |(s, n)| {
                (s.min(model.score), n.max(model.inliers))
            }));
            let mut improved = false;
            let mut consider = |m: Model| {
                let m = estimator.search_score(&scorer, m);
                if best.as_ref().is_none_or(|b| m.score < b.score) {
                    best = Some(m);
                    improved = true;
                }
            };
            consider(model);
            if opts.local_optimisation {
                consider(estimator.local_optimisation(&scorer, model, 1));
            }
            if !improved {
                continue;
            }
            let best = best.as_ref().expect("just set");
            // Without a best model's inlier share the test never rejects: every candidate
            // is scored in full, and the bound below is RANSAC's own.
            if verify {
                sprt.set_epsilon(best.inliers as f64 / corr.len() as f64);
            }
            needed = iterations_needed_sprt(
                opts.confidence,
                best.inliers,
                corr.len(),
                P::SAMPLE_SIZE,
                opts.max_iterations,
                sprt.threshold(),
            );
        }
    }
    let best = best.ok_or_else(|| GeometryError::Degenerate {
        what: format!(
            "no minimal sample of {iterations} gave {} {}",
            article(P::NAME),
            P::NAME
        ),
    })?;
    // The winner scored exactly (the search's scores may carry cheirality's penalty),
    // polished by local optimisation, then refined on all its inliers.
    let best = scorer.score_below(&best.matrix, None).unwrap_or(best);
    let best = if opts.local_optimisation {
        let best = estimator.local_optimisation(&scorer, best, 5);
        estimator.final_refinement(&scorer, best)
    } else {
        best
    };
    Ok((best, iterations))
}

/// "an" before a vowel, "a" otherwise.
fn article(noun: &str) -> &'static str {
    if noun.starts_with(['a', 'e', 'i', 'o', 'u']) {
        "an"
    } else {
        "a"
    }
}
