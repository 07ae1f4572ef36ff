//! What is known of each correspondence before the search, from a matcher or a learned
//! pruner: the order in which to draw minimal samples (PROSAC, Chum & Matas 2005), and
//! a prior probability of being an inlier, which weights each correspondence's term in
//! the score (the guided MSAC of Tordoff & Murray's Guided-MLESAC, TPAMI 2005).
//!
//! The order only changes how soon the search finds the best model; the prior changes
//! which model is best. At a threshold near the noise level (1e-3 normalised is about a
//! pixel), a wrong model that runs through outliers lying close to the true epipolar
//! lines, or through repeated structure, can have a lower MSAC score than the true one
//! (docs/geometry.md counts such pairs). Weighting each term by the prior lets the
//! correspondences a matcher or the network trusts decide.

use super::super::eight_point::check_per_correspondence;
use super::super::GeometryError;

/// Per-correspondence guidance for [`robust_essential`](super::robust_essential) and
/// [`robust_fundamental`](super::robust_fundamental); the default guides nothing
/// (uniform sampling, every correspondence weighted alike).
///
/// ```
/// use gctnet_geometry::robust::Guidance;
/// let scores = [0.9, 0.2, 0.7, 0.95, 0.1, 0.8];
/// // Samples drawn most confident first, and the same values as the inlier prior.
/// let guided = Guidance::probabilities(&scores);
/// // A matcher's scores of another scale order the samples only.
/// let ordered = Guidance::order(&[12.0, 3.0, 9.0, 15.0, 1.0, 11.0]);
/// assert!(guided.inlier_probability.is_some() && ordered.inlier_probability.is_none());
/// ```
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[non_exhaustive]
pub struct Guidance<'a> {
    /// One score per correspondence, higher = more likely an inlier: minimal samples are
    /// drawn in this order (PROSAC). Only the order matters. `None`: uniform sampling.
    pub order: Option<&'a [f64]>,
    /// One probability in `[0, 1]` per correspondence that it is an inlier: each
    /// correspondence's term in the search's score counts with weight
    /// `floor + (1 - floor) p` ([`RobustOptions::prior_floor`]), so that no
    /// correspondence is ignored however low its prior. The inlier mask, the stopping
    /// rule and the reported score stay unweighted.
    ///
    /// [`RobustOptions::prior_floor`]: super::RobustOptions::prior_floor
    pub inlier_probability: Option<&'a [f64]>,
}

impl<'a> Guidance<'a> {
    /// Samples drawn in the order of `scores` (any scale, higher first); no prior.
    pub fn order(scores: &'a [f64]) -> Self {
        Self {
            order: Some(scores),
            inlier_probability: None,
        }
    }

    /// `probability` (each in `[0, 1]`) as both the sampling order and the inlier prior.
    pub fn probabilities(probability: &'a [f64]) -> Self {
        Self {
            order: Some(probability),
            inlier_probability: Some(probability),
        }
    }

    /// `self` with `probability` as the inlier prior.
    pub fn with_inlier_probability(self, probability: &'a [f64]) -> Self {
        Self {
            inlier_probability: Some(probability),
            ..self
        }
    }

    /// One entry per correspondence in each part given, every order score finite and
    /// every probability in `[0, 1]`.
    pub(crate) fn check(&self, n: usize) -> Result<(), GeometryError> {
        if let Some(s) = self.order {
            check_per_correspondence("scores", s, n)?;
        }
        if let Some(p) = self.inlier_probability {
            check_per_correspondence("inlier_probability", p, n)?;
            if let Some((index, &value)) = p
                .iter()
                .enumerate()
                .find(|(_, v)| !(0.0..=1.0).contains(*v))
            {
                return Err(GeometryError::NotAProbability { index, value });
            }
        }
        Ok(())
    }

    /// The weight of each correspondence's term in the score: `floor + (1 - floor) p`,
    /// or `None` without a prior.
    pub(crate) fn weights(&self, floor: f64) -> Option<Vec<f64>> {
        self.inlier_probability
            .map(|p| p.iter().map(|&p| floor + (1.0 - floor) * p).collect())
    }
}
