//! Pose and inlier evaluation over data sets with ground truth: the metrics that the
//! paper's table reports (docs/architecture.md, "Pose, as the authors' evaluation
//! computes it") plus the exact AUC that SuperGlue-style papers report.
//!
//! ```no_run
//! use gctnet::dataset::Dataset;
//! use gctnet::eval::{Evaluator, Method};
//! use gctnet::Pruner;
//! # fn main() -> gctnet::Result<()> {
//! let pruner = Pruner::builder().weights_file("gctnet.safetensors").build()?;
//! let evaluator = Evaluator::new(pruner, &Method::ALL, 10)?;
//! let mut data = Dataset::open("testdata/stereo_pairs")?;
//! let mut records = Vec::new();
//! for i in 0..data.len() {
//!     records.extend(evaluator.evaluate(&data.read(i)?)?);
//! }
//! let s = evaluator.summarise(&records)[0].mean;
//! println!("mAP@5 {:.3}, AUC@10 {:.3}", s.map5, s.auc10);
//! # Ok(()) }
//! ```

use std::time::Instant;

use crate::api::{FundamentalOutcome, Options, PoseFrom, Pruner, WithSideChannels};
use crate::dataset::Pair;
use crate::error::{DatasetErrorKind, Error, Result};
use crate::geometry::{
    map_at, median, pose_auc, pose_error, precision_recall_f1, robust_essential,
    robust_fundamental, Correspondence, Guidance, Pose, Prf, RobustOptions, FAILED_POSE_ERROR,
};

/// How a pose and an inlier decision are obtained from a pair's correspondences.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Method {
    /// The network's own estimate: the authors' evaluation pose ([`PoseFrom::Evaluation`])
    /// and its inliers `ed < 1e-4`.
    Network,
    /// Robust estimation guided by the network's scores.
    NetworkRobust,
    /// Robust estimation on the raw correspondences, without the network.
    Robust,
    /// The authors' evaluation of fundamental-matrix mode: the robust F of the pair in
    /// pixels (`K [x, y, 1]` with the pair's intrinsics) guided by the network's scores,
    /// then `E = K2^T F K1` and its pose.
    NetworkFundamental,
    /// As [`Method::NetworkFundamental`], without the network.
    Fundamental,
}

impl Method {
    /// The essential-matrix methods, in the order of reports: the default pose first.
    pub const ALL: [Method; 3] = [Method::NetworkRobust, Method::Network, Method::Robust];

    /// The fundamental-matrix methods (pairs with intrinsics only).
    pub const FUNDAMENTAL: [Method; 2] = [Method::NetworkFundamental, Method::Fundamental];

    /// The name used on the command line and as the JSON key.
    pub fn name(self) -> &'static str {
        match self {
            Method::Network => "network",
            Method::NetworkRobust => "network+robust",
            Method::Robust => "robust",
            Method::NetworkFundamental => "network+fundamental",
            Method::Fundamental => "fundamental",
        }
    }

    /// The method of a name, as [`Method::name`] spells it.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL
            .into_iter()
            .chain(Self::FUNDAMENTAL)
            .find(|m| m.name() == name)
    }

    /// Whether its result depends on a random seed (so it is run once per seed).
    pub fn is_randomised(self) -> bool {
        !matches!(self, Method::Network)
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What a method decides for one pair.
#[derive(Debug, Clone)]
pub struct Estimate {
    /// The relative pose, or `None` for a failed pair.
    pub pose: Option<Pose>,
    /// Per correspondence: predicted inlier.
    pub inlier_mask: Vec<bool>,
}

/// Runs one method on one pair: the single place where methods differ. `robust` sets
/// the essential-matrix search, `fundamental` the fundamental-matrix one (threshold in
/// pixels), each with `seed`.
pub fn estimate(
    pruner: &Pruner,
    method: Method,
    pair: &Pair,
    (robust, fundamental): (&RobustOptions, &RobustOptions),
    seed: u64,
) -> Result<Estimate> {
    let mut opts = *robust;
    opts.seed = seed;
    // A robust search that finds no model (too few distinct points, a degenerate sample
    // set) is a failed pair, as a missing evaluation pose is, not an error of the run.
    let robust =
        |guidance: Guidance<'_>| match robust_essential(&pair.correspondences, guidance, &opts) {
            Ok(r) => Estimate {
                pose: Some(r.pose.pose),
                inlier_mask: r.inlier_mask,
            },
            Err(_) => Estimate {
                pose: None,
                inlier_mask: vec![false; pair.correspondences.len()],
            },
        };
    // A checkpoint with side channels reads the pair's ratios and mutual flags.
    let sides = match method {
        Method::Robust | Method::Fundamental => Vec::new(),
        _ => pair.side_channels(pruner.network().architecture().side_channels())?,
    };
    let matches = WithSideChannels::new(&pair.correspondences[..], &sides);
    match method {
        // A network E that does not exist (every weight zero) or gives no pose is a failed
        // pair too.
        Method::Network => match pruner.prune(&matches) {
            Ok(pruned) => Ok(Estimate {
                pose: pruned.pose().map(|p| p.pose),
                inlier_mask: pruned.inlier_mask(),
            }),
            Err(Error::Geometry { .. }) => Ok(Estimate {
                pose: None,
                inlier_mask: vec![false; pair.correspondences.len()],
            }),
            Err(e) => Err(e),
        },
        // What `PoseFrom::Robust` computes: samples ordered by the network's scores, the
        // score weighted by its inlier probabilities, consensus on every correspondence.
        Method::NetworkRobust => {
            let network = pruner.network_only(&matches)?;
            let (order, prior) = (network.sampling_scores(), network.inlier_probabilities());
            Ok(robust(
                Guidance::order(&order).with_inlier_probability(&prior),
            ))
        }
        Method::Robust => Ok(robust(Guidance::default())),
        Method::NetworkFundamental | Method::Fundamental => {
            let (k1, k2) = pair.intrinsics.ok_or_else(|| {
                pair.error(
                    "K1",
                    DatasetErrorKind::Missing,
                    format!("method {method} needs the cameras' intrinsics, and the pair has none"),
                )
            })?;
            let px: Vec<Correspondence> = pair
                .correspondences
                .iter()
                .map(|c| {
                    let [u1, v1] = k1.denormalize([c[0], c[1]]);
                    let [u2, v2] = k2.denormalize([c[2], c[3]]);
                    [u1, v1, u2, v2]
                })
                .collect();
            // The network's scores as `prune_fundamental` computes them: an E-mode
            // network sees the camera-normalised matches, an F-mode one the pixels.
            let network = match method {
                Method::Fundamental => None,
                _ if pruner.network().architecture().fundamental() => Some(
                    pruner
                        .prune_fundamental(&WithSideChannels::new(&px[..], &sides), &k1, &k2, None)?
                        .network,
                ),
                _ => Some(pruner.network_only(&matches)?),
            };
            let guide = network
                .as_ref()
                .map(|n| (n.sampling_scores(), n.inlier_probabilities()));
            let guidance = guide
                .as_ref()
                .map_or_else(Guidance::default, |(order, prior)| {
                    Guidance::order(order).with_inlier_probability(prior)
                });
            let mut opts = *fundamental;
            opts.seed = seed;
            let outcome = robust_fundamental(&px, guidance, &opts)
                .ok()
                .and_then(|est| FundamentalOutcome::new(est, &px, &k1, &k2).ok());
            Ok(match outcome {
                Some(f) => Estimate {
                    pose: Some(f.pose.pose),
                    inlier_mask: f.estimate.inlier_mask,
                },
                None => Estimate {
                    pose: None,
                    inlier_mask: vec![false; pair.correspondences.len()],
                },
            })
        }
    }
}

/// The outcome of one method (one seed) on one pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairRecord {
    /// The method.
    pub method: Method,
    /// The seed (0 for deterministic methods).
    pub seed: u64,
    /// Rotation error in radians ([`FAILED_POSE_ERROR`] for a failed pair).
    pub err_q: f64,
    /// Translation direction error in radians ([`FAILED_POSE_ERROR`] for a failed pair).
    pub err_t: f64,
    /// No pose, or one whose error is not a number.
    pub failed: bool,
    /// Precision, recall and F1 of the predicted inliers against the labels.
    pub prf: Prf,
    /// How many correspondences the pair has.
    pub n: usize,
    /// How many are labelled inliers.
    pub labelled: usize,
    /// How many the method predicts as inliers.
    pub predicted: usize,
    /// Wall time of the method on this pair, milliseconds (reading excluded).
    pub ms: f64,
}

/// The metrics of one method over a set of pairs. Angles in degrees, shares in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Summary {
    /// The authors' mAP@5.
    pub map5: f64,
    /// mAP@10: the mean of the 5 and 10 degree accuracies.
    pub map10: f64,
    /// mAP@20: the mean of the 5, 10, 15 and 20 degree accuracies.
    pub map20: f64,
    /// Exact AUC of the pose-error curve up to 5 degrees.
    pub auc5: f64,
    /// Exact AUC up to 10 degrees.
    pub auc10: f64,
    /// Exact AUC up to 20 degrees.
    pub auc20: f64,
    /// Inlier precision, per pair then averaged.
    pub precision: f64,
    /// Inlier recall, per pair then averaged.
    pub recall: f64,
    /// Inlier F1, per pair then averaged.
    pub f1: f64,
    /// Median rotation error (failures count as 180 degrees).
    pub median_err_q: f64,
    /// Median translation direction error (failures count as 90 degrees).
    pub median_err_t: f64,
    /// Pairs without a pose.
    pub failures: f64,
    /// Mean wall time per pair, milliseconds.
    pub ms_per_pair: f64,
}

impl Summary {
    /// The fields with their JSON keys, in a fixed order.
    pub fn fields(&self) -> [(&'static str, f64); 13] {
        [
            ("map5", self.map5),
            ("map10", self.map10),
            ("map20", self.map20),
            ("auc5", self.auc5),
            ("auc10", self.auc10),
            ("auc20", self.auc20),
            ("precision", self.precision),
            ("recall", self.recall),
            ("f1", self.f1),
            ("median_err_q", self.median_err_q),
            ("median_err_t", self.median_err_t),
            ("failures", self.failures),
            ("ms_per_pair", self.ms_per_pair),
        ]
    }

    fn from_fields(v: [f64; 13]) -> Self {
        Self {
            map5: v[0],
            map10: v[1],
            map20: v[2],
            auc5: v[3],
            auc10: v[4],
            auc20: v[5],
            precision: v[6],
            recall: v[7],
            f1: v[8],
            median_err_q: v[9],
            median_err_t: v[10],
            failures: v[11],
            ms_per_pair: v[12],
        }
    }
}

/// Metrics of one run (one method, one seed) over its pair records.
pub fn summarise(records: &[PairRecord]) -> Summary {
    let errors: Vec<(f64, f64)> = records.iter().map(|r| (r.err_q, r.err_t)).collect();
    let n = records.len() as f64;
    let mean = |f: &dyn Fn(&PairRecord) -> f64| records.iter().map(f).sum::<f64>() / n;
    Summary {
        map5: map_at(&errors, 5),
        map10: map_at(&errors, 10),
        map20: map_at(&errors, 20),
        auc5: pose_auc(&errors, 5.0),
        auc10: pose_auc(&errors, 10.0),
        auc20: pose_auc(&errors, 20.0),
        precision: mean(&|r| r.prf.precision),
        recall: mean(&|r| r.prf.recall),
        f1: mean(&|r| r.prf.f1),
        median_err_q: median(
            &records
                .iter()
                .map(|r| r.err_q.to_degrees())
                .collect::<Vec<_>>(),
        ),
        median_err_t: median(
            &records
                .iter()
                .map(|r| r.err_t.to_degrees())
                .collect::<Vec<_>>(),
        ),
        failures: records.iter().filter(|r| r.failed).count() as f64,
        ms_per_pair: mean(&|r| r.ms),
    }
}

/// Per field, the mean and the sample standard deviation (`n - 1`; 0 for one run) over
/// the summaries of several seeds.
pub fn mean_and_std(runs: &[Summary]) -> (Summary, Summary) {
    let k = runs.len() as f64;
    let mut mean = [0.0; 13];
    let mut std = [0.0; 13];
    for i in 0..13 {
        let v: Vec<f64> = runs.iter().map(|s| s.fields()[i].1).collect();
        let m = v.iter().sum::<f64>() / k;
        mean[i] = m;
        std[i] = if runs.len() > 1 {
            (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (k - 1.0)).sqrt()
        } else {
            0.0
        };
    }
    (Summary::from_fields(mean), Summary::from_fields(std))
}

/// The summary of one method over all its seeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MethodSummary {
    /// The method.
    pub method: Method,
    /// How many seeds were run (1 for deterministic methods).
    pub seeds: usize,
    /// The mean over seeds of each metric (the metrics themselves for one seed).
    pub mean: Summary,
    /// The standard deviation over seeds of each metric (zeros for one seed).
    pub std: Summary,
}

/// Runs the chosen methods on pairs and aggregates their records.
#[derive(Debug, Clone)]
pub struct Evaluator {
    pruner: Pruner,
    methods: Vec<Method>,
    seeds: usize,
    robust: RobustOptions,
    fundamental: RobustOptions,
}

impl Evaluator {
    /// Evaluates `methods` (randomised ones with seeds `0 .. seeds`) with this network.
    /// The network's decisions follow the authors' evaluation: inliers `ed < 1e-4`, the
    /// pose from [`PoseFrom::Evaluation`].
    pub fn new(pruner: Pruner, methods: &[Method], seeds: usize) -> Result<Self> {
        let pruner = pruner.with_options(Options {
            pose_from: PoseFrom::Evaluation,
            ..Options::default()
        })?;
        Ok(Self {
            pruner,
            methods: methods.to_vec(),
            seeds: seeds.max(1),
            robust: RobustOptions::default(),
            fundamental: RobustOptions::fundamental(),
        })
    }

    /// The same evaluator with the robust methods run with `robust` (its seed is
    /// replaced by each run's).
    pub fn with_robust_options(self, robust: RobustOptions) -> Self {
        Self { robust, ..self }
    }

    /// The same evaluator with the fundamental-matrix methods run with `fundamental`
    /// (threshold in pixels; its seed is replaced by each run's).
    pub fn with_fundamental_options(self, fundamental: RobustOptions) -> Self {
        Self {
            fundamental,
            ..self
        }
    }

    /// The methods, in the order given.
    pub fn methods(&self) -> &[Method] {
        &self.methods
    }

    /// The network.
    pub fn pruner(&self) -> &Pruner {
        &self.pruner
    }

    /// How many runs `method` gets per pair.
    pub fn runs(&self, method: Method) -> usize {
        if method.is_randomised() {
            self.seeds
        } else {
            1
        }
    }

    /// Every method (and seed) on one pair. A pair with fewer correspondences than the
    /// network accepts is a [`DatasetErrorKind::TooFewPoints`] error naming it.
    pub fn evaluate(&self, pair: &Pair) -> Result<Vec<PairRecord>> {
        let n = pair.correspondences.len();
        let min = self.pruner.min_points();
        if n < min {
            return Err(pair
                .error(
                    "xs",
                    DatasetErrorKind::TooFewPoints,
                    format!("{n} correspondences, the network needs at least {min}"),
                )
                .into());
        }
        let labelled = pair.labels.iter().filter(|&&l| l).count();
        let mut out = Vec::new();
        for &method in &self.methods {
            for seed in 0..self.runs(method) as u64 {
                let start = Instant::now();
                let est = estimate(
                    &self.pruner,
                    method,
                    pair,
                    (&self.robust, &self.fundamental),
                    seed,
                )?;
                let ms = start.elapsed().as_secs_f64() * 1e3;
                let errors = est
                    .pose
                    .as_ref()
                    .map(|p| pose_error(p, &pair.gt))
                    .filter(|(q, t)| !q.is_nan() && !t.is_nan());
                let failed = errors.is_none();
                let (err_q, err_t) = errors.unwrap_or(FAILED_POSE_ERROR);
                out.push(PairRecord {
                    method,
                    seed,
                    err_q,
                    err_t,
                    failed,
                    prf: precision_recall_f1(&est.inlier_mask, &pair.labels),
                    n,
                    labelled,
                    predicted: est.inlier_mask.iter().filter(|&&m| m).count(),
                    ms,
                });
            }
        }
        Ok(out)
    }

    /// One summary per method (in the order given), from the records of all pairs.
    pub fn summarise(&self, records: &[PairRecord]) -> Vec<MethodSummary> {
        self.methods
            .iter()
            .map(|&method| {
                let runs: Vec<Summary> = (0..self.runs(method) as u64)
                    .map(|seed| {
                        let mine: Vec<PairRecord> = records
                            .iter()
                            .filter(|r| r.method == method && r.seed == seed)
                            .copied()
                            .collect();
                        summarise(&mine)
                    })
                    .collect();
                let (mean, std) = mean_and_std(&runs);
                MethodSummary {
                    method,
                    seeds: runs.len(),
                    mean,
                    std,
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_names_round_trip() {
        for m in Method::ALL {
            assert_eq!(Method::from_name(m.name()), Some(m));
        }
        assert_eq!(Method::from_name("ransac"), None);
    }

    #[test]
    fn mean_and_sample_std_over_seeds() {
        let a = Summary {
            map5: 0.5,
            failures: 1.0,
            ..Summary::default()
        };
        let b = Summary {
            map5: 0.7,
            failures: 3.0,
            ..Summary::default()
        };
        let (m, s) = mean_and_std(&[a, b]);
        assert!((m.map5 - 0.6).abs() < 1e-15 && (m.failures - 2.0).abs() < 1e-15);
        // Sample standard deviation of {0.5, 0.7}: 0.1 * sqrt(2).
        assert!((s.map5 - 0.1 * 2f64.sqrt()).abs() < 1e-15);
        assert!((s.failures - 2f64.sqrt()).abs() < 1e-15);
        let (m1, s1) = mean_and_std(&[a]);
        assert_eq!(m1, a);
        assert_eq!(s1, Summary::default());
    }
}
