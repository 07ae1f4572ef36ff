//! Local optimisation (Chum, Matas & Kittler, 2003), specific to E: the correspondences
//! near the model are refitted by Levenberg-Marquardt on their Sampson error over
//! `SO(3) x S^2` (kornia-3d's `refine_pose_lm`, identity intrinsics), then the result is
//! rescored on all correspondences and kept only if its score is lower. A linear
//! eight-point refit of the inliers is the generic choice, but a poor one on scenes of
//! near-planar structure such as chessboards.
//!
//! The refit looks beyond the inlier threshold: at a threshold near the noise level a
//! good share of the true inliers lie just outside it, and a fit to the rest is biased
//! towards the current model. So every correspondence within [`WIDEN`] thresholds takes
//! part, weighted by Tukey's biweight of its error at that scale (a MAGSAC-like
//! marginalisation over the noise scale, in one kernel); the inlier mask stays that of
//! the user's threshold, and a refit is kept by the scorer's own score.

use kornia_3d::pose::{refine_pose_lm, LmPoseConfig};
use kornia_3d::ransac::RobustKernelKind;
use kornia_algebra::{Vec2F64, Vec3F64};
use nalgebra::Vector3;

use super::super::decompose_essential;
use super::scorer::{Model, Scorer};
use super::solver::{from_kornia, to_kornia};

/// The fewest correspondences worth refitting (kornia's refinement needs six).
const MIN_INLIERS: usize = 6;

/// How many thresholds out the refit reaches (Tukey's weight is zero beyond).
pub const WIDEN: f64 = 3.0;

/// Up to `rounds` rounds of "refit the inliers, rescore everything", each kept only when
/// it lowers the MSAC score; returns the best model seen (never worse than `model`).
pub fn local_optimisation(scorer: &Scorer<'_>, mut model: Model, rounds: usize) -> Model {
    let corr = scorer.correspondences();
    for _ in 0..rounds {
        let mask = scorer.within(&model.essential, WIDEN);
        let (x1, x2): (Vec<Vec2F64>, Vec<Vec2F64>) = corr
            .iter()
            .zip(&mask)
            .filter(|(_, &m)| m)
            .map(|(p, _)| (Vec2F64::new(p[0], p[1]), Vec2F64::new(p[2], p[3])))
            .unzip();
        if x1.len() < MIN_INLIERS {
            break;
        }
        // Every decomposition of E gives the same E back ([t]x R up to sign), so the
        // Sampson cost does not care which one seeds the refinement.
        let Ok([seed, ..]) = decompose_essential(&model.essential) else {
            break;
        };
        let t = Vec3F64::new(seed.t[0], seed.t[1], seed.t[2]);
        let k = to_kornia(&nalgebra::Matrix3::identity());
        let (r, t) = refine_pose_lm(
            to_kornia(&seed.r),
            t,
            &x1,
            &x2,
            &k,
            &k,
            &LmPoseConfig {
                robust: RobustKernelKind::Tukey,
                robust_scale_sq: scorer.threshold_sq() * WIDEN * WIDEN,
                ..LmPoseConfig::default()
            },
        );
        let e = Vector3::new(t.x, t.y, t.z).cross_matrix() * from_kornia(r);
        match scorer.score_below(&e, Some(model.score)) {
            Some(better) => model = better,
            None => break,
        }
    }
    model
}
