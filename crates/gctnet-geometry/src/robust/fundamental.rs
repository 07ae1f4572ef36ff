//! The fundamental matrix of uncalibrated images by the same search as E: the
//! seven-point solver on minimal samples, the oriented epipolar constraint on the
//! sample, MSAC on the Sampson error in pixels, DEGENSAC's recovery from samples on a
//! dominant plane (`planar`), and local optimisation (LO-RANSAC's inner sampling,
//! `inner`, then refits) by the Sampson-weighted normalised eight-point solve.
//!
//! The refits are iteratively reweighted least squares (Sampson's own scheme): each
//! correspondence's algebraic residual `x2^T F x1` is weighted by the loss's derivative
//! at its Sampson error over the squared norm of its epipolar gradient at the current F,
//! so that the linear solve minimises the Sampson error to first order; a few rounds
//! converge on inliers. It stays in the normalised frames of Hartley's eight-point
//! algorithm, where the linear system is well conditioned.

use nalgebra::{Matrix3, Vector3};

use super::super::epipolar::sampson_error;
use super::super::fundamental::{
    normalised, seven_point_fundamentals, weighted_eight_point_normalised, Normalised,
};
use super::super::{Correspondence, GeometryError, Intrinsics};
use super::cheirality::oriented_epipolar;
use super::estimator::Estimator;
use super::inner::inner_samples;
use super::local_optimisation::REACH;
use super::planar::{plane_support, recover_from_plane};
use super::scorer::{Model, Scorer};
use super::{search, Guidance, RobustOptions};

/// Correspondences per minimal sample of F.
const SEVEN_POINT_SAMPLE: usize = 7;

/// The seven-point solver's cost in units of one correspondence's Sampson error: about
/// 4 us (the normalisation and a 9x9 eigen-decomposition) against 10 ns.
const SEVEN_POINT_COST: f64 = 400.0;

/// Reweighting rounds per refit: the weights of a near-converged fit hardly move, and
/// each round is a 9x9 eigen-decomposition plus one pass over the points.
const REWEIGHTING_ROUNDS: usize = 10;

/// F from pixel correspondences; `oriented` as [`RobustOptions::cheirality`].
#[derive(Debug, Clone, Copy)]
struct Fundamental {
    oriented: bool,
}

impl Estimator for Fundamental {
    const SAMPLE_SIZE: usize = SEVEN_POINT_SAMPLE;
    const MODEL_COST: f64 = SEVEN_POINT_COST;
    const NAME: &'static str = "fundamental matrix";

    fn solve(&self, corr: &[Correspondence], sample: &[usize], out: &mut Vec<Matrix3<f64>>) {
        let points: [Correspondence; SEVEN_POINT_SAMPLE] = std::array::from_fn(|i| corr[sample[i]]);
        // Finite input was checked before the search, so the solver cannot fail.
        if let Ok(solutions) = seven_point_fundamentals(&points) {
            out.extend_from_slice(solutions.as_slice());
        }
    }

    fn feasible(&self, model: &Matrix3<f64>, corr: &[Correspondence], sample: &[usize]) -> bool {
        // Points in front of both cameras obey the oriented epipolar constraint of F
        // as of E (Chum, Werner & Matas, 2004): a projective property of the cameras.
        !self.oriented || oriented_epipolar(model, sample.iter().map(|&i| &corr[i]))
    }

    fn search_score(&self, _scorer: &Scorer<'_>, model: Model) -> Model {
        model
    }

    fn recover(&self, scorer: &Scorer<'_>, model: Model, sample: &[usize]) -> Model {
        recover_from_plane(scorer, model, sample)
    }

    fn local_optimisation(&self, scorer: &Scorer<'_>, model: Model, rounds: usize) -> Model {
        let mut model = inner_samples(
            scorer,
            model,
            &near(scorer, &model.matrix, REACH),
            SEVEN_POINT_SAMPLE,
            8,
            |subset, start| sampson_fit(subset, start, Weighting::Truncated, f64::INFINITY),
            |f| refit(scorer, f, REACH, Weighting::Truncated),
        );
        for _ in 0..rounds {
            let Some(f) = refit(scorer, &model.matrix, REACH, Weighting::Truncated) else {
                break;
            };
            match scorer.score_below(&f, Some(model.score)) {
                Some(better) => model = better,
                None => break,
            }
        }
        model
    }

    fn final_refinement(&self, scorer: &Scorer<'_>, model: Model) -> Model {
        // The Cauchy fit reaches as far as local optimisation: at the end the model is
        // good, and the true inliers just beyond the threshold still inform it (with
        // little weight). It is kept where it lowers its own cost on those points.
        let t_sq = scorer.threshold_sq();
        let points = near(scorer, &model.matrix, REACH);
        let cauchy_cost = |f: &Matrix3<f64>| {
            points
                .iter()
                .map(|p| (sampson_error(p, &(f / f.norm())) / t_sq).ln_1p())
                .sum::<f64>()
        };
        sampson_fit(&points, &model.matrix, Weighting::Cauchy, t_sq)
            .filter(|f| cauchy_cost(f) < cauchy_cost(&model.matrix))
            .and_then(|f| scorer.score_below(&f, None))
            .unwrap_or(model)
    }
}

/// The robust loss of a refit, as the essential stage's (`local_optimisation`).
#[derive(Debug, Clone, Copy)]
enum Weighting {
    /// Truncated at the threshold: a correspondence beyond it has no weight.
    Truncated,
    /// Cauchy at the threshold: `1 / (1 + d / t^2)`.
    Cauchy,
}

/// `f` refitted to the correspondences within `reach` thresholds of it by reweighted
/// normalised eight-point solves (at most [`REWEIGHTING_ROUNDS`], stopping where F no
/// longer moves), or `None` where too few are near or a solve is degenerate.
fn refit(
    scorer: &Scorer<'_>,
    f: &Matrix3<f64>,
    reach: f64,
    weighting: Weighting,
) -> Option<Matrix3<f64>> {
    sampson_fit(&near(scorer, f, reach), f, weighting, scorer.threshold_sq())
}

/// The correspondences within `reach` thresholds of `f`.
fn near(scorer: &Scorer<'_>, f: &Matrix3<f64>, reach: f64) -> Vec<Correspondence> {
    scorer
        .correspondences()
        .iter()
        .zip(scorer.within(f, reach))
        .filter(|(_, m)| *m)
        .map(|(p, _)| *p)
        .collect()
}

/// The reweighted normalised eight-point fit of `points`, starting from `f`, with the
/// loss `weighting` at the squared threshold `t_sq` (an infinite one weighs every point
/// alike: the Sampson-weighted least squares).
fn sampson_fit(
    points: &[Correspondence],
    f: &Matrix3<f64>,
    weighting: Weighting,
    t_sq: f64,
) -> Option<Matrix3<f64>> {
    if points.len() < 8 {
        return None;
    }
    let frames: Normalised = normalised(points).ok()?;
    let mut current = f / f.norm();
    let mut weights = vec![0.0; points.len()];
    for _ in 0..REWEIGHTING_ROUNDS {
        for (w, p) in weights.iter_mut().zip(points) {
            let d = sampson_error(p, &current);
            let loss = match weighting {
                Weighting::Truncated if d <= t_sq => 1.0,
                Weighting::Truncated => 0.0,
                Weighting::Cauchy => 1.0 / (1.0 + d / t_sq),
            };
            *w = loss / gradient_sq(p, &current).max(f64::MIN_POSITIVE);
        }
        let next = weighted_eight_point_normalised(&frames, &weights)?;
        // The sign of a solve is arbitrary.
        let next = if next.dot(&current) < 0.0 {
            -next
        } else {
            next
        };
        let moved = (next - current).norm();
        current = next;
        if moved < 1e-12 {
            break;
        }
    }
    Some(current)
}

/// The squared norm of the gradient of `x2^T F x1` in the four coordinates: the Sampson
/// error's denominator.
fn gradient_sq(p: &Correspondence, f: &Matrix3<f64>) -> f64 {
    let x1 = Vector3::new(p[0], p[1], 1.0);
    let x2 = Vector3::new(p[2], p[3], 1.0);
    let l2 = f * x1;
    let l1 = f.tr_mul(&x2);
    l2[0] * l2[0] + l2[1] * l2[1] + l1[0] * l1[0] + l1[1] * l1[1]
}

/// The outcome of [`robust_fundamental`].
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct RobustFundamental {
    /// The fundamental matrix, rank 2, unit Frobenius norm, `x2^T F x1 = 0` on pixels.
    pub fundamental: Matrix3<f64>,
    /// Per correspondence: squared Sampson error to `fundamental` at most
    /// `sampson_threshold^2` (pixels squared).
    pub inlier_mask: Vec<bool>,
    /// How many correspondences are inliers.
    pub num_inliers: usize,
    /// How many of the inliers one homography maps within the plane test's reach
    /// (`planar`).
    pub plane_inliers: usize,
    /// The inliers lie (all but a few) on one plane, or the whole view is a rotation:
    /// a homography explains them, and F is then not determined by them (a
    /// two-parameter family fits); treat F and any pose from it as unreliable.
    pub planar: bool,
    /// How many minimal samples were drawn.
    pub iterations: usize,
    /// The MSAC score of `fundamental`: `sum_i min(d_i, sampson_threshold^2)`.
    pub score: f64,
}

impl RobustFundamental {
    /// The essential matrix of the cameras `k1`, `k2`: `K2^T F K1`, unit Frobenius norm
    /// (the authors' evaluation of F mode). It is an essential matrix only as far as F
    /// and the intrinsics are right; project it ([`project_to_essential`]) or recover a
    /// pose from it ([`recover_pose`]) on the camera-normalised correspondences.
    ///
    /// [`project_to_essential`]: super::super::project_to_essential
    /// [`recover_pose`]: super::super::recover_pose
    pub fn essential(&self, k1: &Intrinsics, k2: &Intrinsics) -> Matrix3<f64> {
        essential_from_fundamental(&self.fundamental, k1, k2)
    }
}

/// `K2^T F K1` with unit Frobenius norm.
pub fn essential_from_fundamental(
    f: &Matrix3<f64>,
    k1: &Intrinsics,
    k2: &Intrinsics,
) -> Matrix3<f64> {
    let e = k2.to_matrix().transpose() * f * k1.to_matrix();
    e / e.norm()
}

/// Robust fundamental matrix of pixel correspondences `(u1, v1, u2, v2)`: the search of
/// [`robust_essential`](super::robust_essential) on the seven-point solver, with
/// `opts.sampson_threshold` in pixels ([`RobustOptions::fundamental`] gives the
/// defaults for F) and `opts.cheirality` meaning the oriented epipolar constraint on
/// each sample. A minimal model whose sample lies mostly on one plane is replaced by
/// the best of plane and parallax (DEGENSAC, Chum, Werner & Matas, CVPR 2005), and the
/// result says whether its inliers are planar ([`RobustFundamental::planar`]).
///
/// `guidance` orders the samples and weights the score as for E. Errors on fewer than
/// seven correspondences, non-finite values, guidance of the wrong length or a
/// probability outside `[0, 1]`, fewer than seven distinct correspondences, all points
/// on one line in either image, invalid options, or when no sample yields a
/// fundamental matrix.
pub fn robust_fundamental(
    corr: &[Correspondence],
    guidance: Guidance<'_>,
    opts: &RobustOptions,
) -> Result<RobustFundamental, GeometryError> {
    let estimator = Fundamental {
        oriented: opts.cheirality,
    };
    let (best, iterations) = search(&estimator, corr, guidance, opts).map_err(|e| match e {
        // Seven points related by a homography leave a three-dimensional null space,
        // so exactly planar input gives the seven-point solver nothing.
        GeometryError::Degenerate { what } if what.starts_with("no minimal sample") => {
            GeometryError::Degenerate {
                what: format!(
                    "{what} (are all points on one plane, or is the motion a pure \
                     rotation? A homography then relates the images, and F is not \
                     determined)"
                ),
            }
        }
        e => e,
    })?;
    let scorer = Scorer::new(corr, opts.sampson_threshold);
    let inlier_mask = scorer.inlier_mask(&best.matrix);
    let support = plane_support(&scorer, &inlier_mask, opts.seed);
    Ok(RobustFundamental {
        fundamental: best.matrix,
        num_inliers: best.inliers,
        inlier_mask,
        plane_inliers: support.plane_inliers,
        planar: support.planar,
        iterations,
        score: scorer.msac(&best.matrix),
    })
}
