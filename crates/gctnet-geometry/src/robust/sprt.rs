//! Randomised model verification by Wald's sequential probability ratio test (Chum &
//! Matas, "Optimal randomized RANSAC", TPAMI 2008), as OpenCV's USAC runs it.
//!
//! The correspondences are tested in a random order. A model is "good" when a
//! correspondence is consistent with it with probability `epsilon` (the inlier share of
//! the best model so far) and "bad" when with `delta` (estimated from the models the
//! test rejects). The likelihood ratio of "bad" over "good" is updated point by point and
//! the model is rejected as soon as it exceeds `A`; a good model is rejected with
//! probability at most `1 / A`. `A` minimises the expected time per sample, whose cost is
//! the model computation `t_M` (in units of one point's verification) over `m_S` models
//! per sample: `A = t_M C / m_S + 1 + ln A` with `C` the expected log ratio per point of
//! a bad model (the paper's eq. 11, solved by fixed-point iteration).

/// The five-point solver's cost in units of one correspondence's Sampson error (about
/// 40 us against 10 ns on the development machine, both single-threaded).
pub const FIVE_POINT_COST: f64 = 4000.0;

/// `delta` before any model has been rejected: a bad model agrees with about 1 % of
/// the correspondences (OpenCV's default).
const INITIAL_DELTA: f64 = 0.01;

/// Re-derive `A` once the running estimate of `delta` moves by this share.
const DELTA_CHANGE: f64 = 0.05;

/// The test's state over one search.
#[derive(Debug, Clone)]
pub struct Sprt {
    /// `t_M`: the minimal solver's cost in units of one point's verification.
    model_cost: f64,
    epsilon: f64,
    delta: f64,
    /// `A`; infinite (no rejection) until a best model sets `epsilon`.
    threshold: f64,
    /// `delta / epsilon` and `(1 - delta) / (1 - epsilon)`.
    ratio_inlier: f64,
    ratio_outlier: f64,
    /// Sums over the rejected models: points tested and points consistent.
    rejected_tested: f64,
    rejected_consistent: f64,
    /// Samples and the models they gave, for `m_S`.
    samples: f64,
    models: f64,
}

impl Default for Sprt {
    fn default() -> Self {
        Self::new(FIVE_POINT_COST)
    }
}

impl Sprt {
    /// The test for a minimal solver that costs `model_cost` verifications of one point.
    pub fn new(model_cost: f64) -> Self {
        Self {
            model_cost,
            epsilon: 0.0,
            delta: INITIAL_DELTA,
            threshold: f64::INFINITY,
            ratio_inlier: 1.0,
            ratio_outlier: 1.0,
            rejected_tested: 0.0,
            rejected_consistent: 0.0,
            samples: 0.0,
            models: 0.0,
        }
    }
}

/// The outcome of testing one point: go on, or reject the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// The ratio is still at most `A`.
    Continue,
    /// The ratio exceeded `A`: the model is most likely bad.
    Reject,
}

impl Sprt {
    /// Counts one minimal sample and the `models` it gave (for `m_S`).
    pub fn record_sample(&mut self, models: usize) {
        self.samples += 1.0;
        self.models += models as f64;
    }

    /// Sets `epsilon` to the inlier share of a new best model and re-derives `A`.
    pub fn set_epsilon(&mut self, inlier_share: f64) {
        self.epsilon = inlier_share;
        self.derive();
    }

    /// The current `A` (infinite while the test is off).
    pub fn threshold(&self) -> f64 {
        self.threshold
    }

    /// How many correspondences the rejected models were tested on, in all.
    #[cfg(test)]
    pub fn rejected_points(&self) -> usize {
        self.rejected_tested as usize
    }

    /// The likelihood ratio after one more point, or a rejection.
    #[inline]
    pub fn step(&self, ratio: &mut f64, consistent: bool) -> Step {
        *ratio *= if consistent {
            self.ratio_inlier
        } else {
            self.ratio_outlier
        };
        if *ratio > self.threshold {
            Step::Reject
        } else {
            Step::Continue
        }
    }

    /// Records a rejected model that was consistent with `consistent` of the `tested`
    /// points, and re-derives `A` when the estimate of `delta` has moved.
    pub fn record_rejection(&mut self, tested: usize, consistent: usize) {
        self.rejected_tested += tested as f64;
        self.rejected_consistent += consistent as f64;
        let estimate = (self.rejected_consistent / self.rejected_tested).max(1e-6);
        if (estimate - self.delta).abs() > DELTA_CHANGE * self.delta {
            self.delta = estimate;
            self.derive();
        }
    }

    fn derive(&mut self) {
        let (e, d) = (self.epsilon, self.delta);
        // Without a margin between the two hypotheses the test cannot tell them apart.
        if !(e > 1.5 * d && e < 1.0) {
            self.threshold = f64::INFINITY;
            self.ratio_inlier = 1.0;
            self.ratio_outlier = 1.0;
            return;
        }
        self.ratio_inlier = d / e;
        self.ratio_outlier = (1.0 - d) / (1.0 - e);
        let c = (1.0 - d) * self.ratio_outlier.ln() + d * self.ratio_inlier.ln();
        let per_sample = if self.samples > 0.0 {
            (self.models / self.samples).max(1.0)
        } else {
            1.0
        };
        let k = self.model_cost * c / per_sample;
        let mut a = k + 1.0;
        for _ in 0..10 {
            a = k + 1.0 + a.ln();
        }
        self.threshold = a.max(1.0 + f64::EPSILON);
    }
}
