//! The essential matrix as the search estimates it: Nistér's five-point solver,
//! cheirality on the sample and in the score, and local optimisation on the essential
//! manifold.

use nalgebra::Matrix3;

use super::super::Correspondence;
use super::cheirality::sample_in_front;
use super::estimator::Estimator;
use super::local_optimisation;
use super::scorer::{Model, Scorer};
use super::solver::five_point;
use super::sprt::FIVE_POINT_COST;
use super::SAMPLE_SIZE;

/// E from camera-normalised correspondences; `cheirality` as
/// [`RobustOptions::cheirality`](super::RobustOptions::cheirality).
#[derive(Debug, Clone, Copy)]
pub struct Essential {
    pub cheirality: bool,
}

impl Estimator for Essential {
    const SAMPLE_SIZE: usize = SAMPLE_SIZE;
    const MODEL_COST: f64 = FIVE_POINT_COST;
    const NAME: &'static str = "essential matrix";

    fn solve(&self, corr: &[Correspondence], sample: &[usize], out: &mut Vec<Matrix3<f64>>) {
        let sample: &[usize; SAMPLE_SIZE] = sample.try_into().expect("a five-point sample");
        five_point(corr, sample, out);
    }

    fn feasible(&self, model: &Matrix3<f64>, corr: &[Correspondence], sample: &[usize]) -> bool {
        !self.cheirality || sample_in_front(model, corr, sample)
    }

    fn search_score(&self, scorer: &Scorer<'_>, model: Model) -> Model {
        if !self.cheirality {
            return model;
        }
        Model {
            score: scorer.cheiral_score(&model.matrix, model.score),
            ..model
        }
    }

    fn recover(&self, _scorer: &Scorer<'_>, model: Model, _sample: &[usize]) -> Model {
        model
    }

    fn local_optimisation(&self, scorer: &Scorer<'_>, model: Model, rounds: usize) -> Model {
        local_optimisation::local_optimisation(scorer, model, rounds)
    }

    fn final_refinement(&self, scorer: &Scorer<'_>, model: Model) -> Model {
        local_optimisation::final_refinement(scorer, model)
    }
}
