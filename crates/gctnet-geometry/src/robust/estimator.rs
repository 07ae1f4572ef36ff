//! What the search needs to know about the model it estimates: the part of the USAC
//! framework that differs between the essential matrix (`Essential`, five points,
//! camera-normalised coordinates) and the fundamental matrix (`Fundamental`, seven
//! points, pixels). Sampling, MSAC scoring, the SPRT and the stopping rule are shared
//! (`search`).

use nalgebra::Matrix3;

use super::super::Correspondence;
use super::scorer::{Model, Scorer};

/// One minimal problem and its model's refinements.
pub trait Estimator {
    /// Correspondences per minimal sample.
    const SAMPLE_SIZE: usize;

    /// The minimal solver's cost in units of one correspondence's Sampson error (the
    /// SPRT's `t_M`).
    const MODEL_COST: f64;

    /// What the model is called in messages.
    const NAME: &'static str;

    /// The models consistent with `corr[sample[i]]`, appended to `out` (none for a
    /// degenerate sample).
    fn solve(&self, corr: &[Correspondence], sample: &[usize], out: &mut Vec<Matrix3<f64>>);

    /// Whether a minimal solution can be the true model of its own sample (cheirality);
    /// one that cannot is dropped before it is scored.
    fn feasible(&self, model: &Matrix3<f64>, corr: &[Correspondence], sample: &[usize]) -> bool;

    /// `model` with the score the search compares models by (the MSAC score, or more).
    fn search_score(&self, scorer: &Scorer<'_>, model: Model) -> Model;

    /// A promising minimal model whose own sample may be degenerate, replaced by a
    /// better one where the degeneracy can be recovered from (DEGENSAC's plane and
    /// parallax for F); `model` itself otherwise.
    fn recover(&self, scorer: &Scorer<'_>, model: Model, sample: &[usize]) -> Model;

    /// Up to `rounds` rounds of local optimisation; never worse than `model`.
    fn local_optimisation(&self, scorer: &Scorer<'_>, model: Model, rounds: usize) -> Model;

    /// The winner refitted on all its inliers.
    fn final_refinement(&self, scorer: &Scorer<'_>, model: Model) -> Model;
}
