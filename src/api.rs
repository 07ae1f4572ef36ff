//! The library API for Rust matchers: load the network once, prune many sets of putative
//! matches. A [`Pruner`] is `Send + Sync`; share it across threads behind an `Arc`.
//!
//! ```no_run
//! use gctnet::{Pruner, Options};
//! # fn main() -> gctnet::Result<()> {
//! let pruner = Pruner::open("gctnet.safetensors")?;
//! // (x1, y1, x2, y2) in camera-normalised coordinates, image 1 then image 2.
//! let matches: Vec<[f64; 4]> = vec![[0.1, 0.2, 0.12, 0.19]; 64];
//! let pruned = pruner.prune(&matches)?;
//! println!("{} inliers, E = {}", pruned.num_inliers(), pruned.essential);
//! # Ok(()) }
//! ```

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use nalgebra::{Matrix3, Point2};

use crate::error::{Error, GeometryStage, InputError, Result};
use crate::geometry::{self, Correspondence, Intrinsics, RecoveredPose};
pub use crate::geometry::{robust_essential, RobustEstimate, RobustOptions};
use crate::model::{self, Config, ForwardOutput, GctNet, Trace};
use crate::weights::Weights;

/// The precision the network computes in. `F32` is what users run; `F64` makes outputs
/// comparable with a float64 PyTorch run to about 1e-9; `Bf16` trades accuracy for speed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// Single precision (the default).
    #[default]
    F32,
    /// Double precision.
    F64,
    /// The matrix products of the convolutions and linear layers with bf16 operands and
    /// f32 accumulation, everything else in f32 (fused engine only). It runs on AMX tiles
    /// where the CPU has them and as a portable emulation with the same values (up to
    /// f32 summation order) elsewhere; [`Pruner::bf16_kernel`] says which. Its measured
    /// agreement with f32 is in docs/performance.md ("bf16 matrix products").
    Bf16,
    /// [`Precision::Bf16`] with each operand split into two bf16 parts, `hi + lo`, and
    /// three bf16 products per f32 one (`hi hi + hi lo + lo hi`): 16 significant bits per
    /// operand instead of 8, at three times the product work.
    Bf16x3,
}

impl Precision {
    fn dtype(self) -> DType {
        match self {
            Precision::F32 | Precision::Bf16 | Precision::Bf16x3 => DType::F32,
            Precision::F64 => DType::F64,
        }
    }
}

/// Which implementation runs the network. Both compute the same function and pass the same
/// parity tests (docs/backends.md).
#[derive(Debug, Clone, Default)]
pub enum Backend {
    /// The fused CPU engine: hand-written kernels over per-pair matrices, the fastest on a
    /// CPU (the default).
    #[default]
    Fused,
    /// The graph in candle ops on a candle device: `Device::Cpu`, or a CUDA or Metal device
    /// in a build with the `cuda` or `metal` feature (see [`device`]).
    Candle(Device),
}

impl Backend {
    /// The backend the command line's `--backend fused|candle` and
    /// `--device cpu|cuda[:N]|metal` name; the fused engine runs on the CPU only.
    pub fn parse(backend: &str, device_spec: &str) -> Result<Self> {
        match backend {
            "fused" if device_spec == "cpu" => Ok(Backend::Fused),
            "fused" => Err(Error::Device {
                spec: device_spec.to_string(),
                reason: "the fused engine runs on the CPU only; use --backend candle".into(),
            }),
            "candle" => Ok(Backend::Candle(device(device_spec)?)),
            other => Err(InputError::Other(format!(
                "unknown backend `{other}`: expected fused or candle"
            ))
            .into()),
        }
    }
}

/// Opens a candle device by name: `cpu`, `cuda` (GPU 0), `cuda:N`, or `metal`. A device
/// this build was compiled without (features `cuda`, `metal`) or that is not present is an
/// [`Error::Device`].
pub fn device(spec: &str) -> Result<Device> {
    let unavailable = |reason: String| Error::Device {
        spec: spec.to_string(),
        reason,
    };
    let open = |d: candle_core::Result<Device>| d.map_err(|e| unavailable(e.to_string()));
    match spec {
        "cpu" => Ok(Device::Cpu),
        "metal" if cfg!(feature = "metal") => open(Device::new_metal(0)),
        "metal" => Err(unavailable(
            "this build has no Metal support (rebuild with `--features metal`)".into(),
        )),
        _ if spec == "cuda" || spec.starts_with("cuda:") => {
            let ordinal = match spec.strip_prefix("cuda:") {
                None => 0,
                Some(n) => n.parse::<usize>().map_err(|_| {
                    unavailable("expected cuda:N with N a GPU number, e.g. cuda:0".into())
                })?,
            };
            if cfg!(feature = "cuda") {
                open(Device::new_cuda(ordinal))
            } else {
                Err(unavailable(
                    "this build has no CUDA support (rebuild with `--features cuda`)".into(),
                ))
            }
        }
        _ => Err(unavailable(
            "unknown device: expected cpu, cuda, cuda:N or metal".into(),
        )),
    }
}

/// Which correspondences the relative pose is recovered from, and how.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum PoseFrom {
    /// The authors' evaluation protocol (docs/architecture.md, "Pose, as the authors' evaluation computes it"): the network's E decomposed on
    /// about the 10 % with the smallest epipolar distance, if at least 5.
    #[default]
    Evaluation,
    /// The network's E decomposed on every correspondence whose epipolar distance is
    /// below the inlier threshold.
    Inliers,
    /// Robust estimation ([`robust_essential`]) on all correspondences, minimal samples
    /// drawn in the order of the network's confidence ([`sampling_scores`]). E, the
    /// inlier mask and the pose are the robust ones; the network's stay in
    /// [`Pruned::network_essential`] and [`Pruned::network_inlier_mask`].
    Robust(RobustOptions),
    /// The authors' "with RANSAC" protocol: robust estimation with uniform sampling on
    /// the correspondences whose epipolar distance to the network's E is below the
    /// inlier threshold; no pose when fewer than five pass or they are degenerate.
    RobustPrefiltered(RobustOptions),
}

/// How network outputs become decisions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    /// A correspondence is an inlier when its symmetric epipolar distance to the estimated
    /// E is below this (the training labels' threshold, 1e-4, by default).
    pub threshold: f64,
    /// Which correspondences the pose is recovered from.
    pub pose_from: PoseFrom,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            threshold: 1e-4,
            pose_from: PoseFrom::Evaluation,
        }
    }
}

/// The outcome for one pair of images. `gct-infer` writes these fields under the same
/// names (`pose` as `pose.R`, `pose.t`, `pose.points_in_front`, `pose.mask`; `robust` as
/// `robust.*`): the table in docs/cli.md, "Output fields".
#[derive(Debug, Clone)]
pub struct Pruned {
    /// Per correspondence: inlier. The network's decision ([`Pruned::network_inlier_mask`])
    /// unless the pose is robust, then the robust one (Sampson error within its threshold).
    pub inlier_mask: Vec<bool>,
    /// Per correspondence: the network's decision, symmetric epipolar distance to
    /// [`Pruned::network_essential`] below the threshold (all `false` without one).
    pub network_inlier_mask: Vec<bool>,
    /// Per correspondence: symmetric epipolar distance to [`Pruned::network_essential`]
    /// (`None` where there is none).
    pub epipolar_distance: Option<Vec<f64>>,
    /// Per correspondence: the first stage's logit `w0` (input order).
    pub w0: Vec<f64>,
    /// Per correspondence: the first stage's logit `w1` (input order).
    pub w1: Vec<f64>,
    /// Per correspondence: `sigmoid(w1)`, the first stage's inlier probability.
    pub probability: Vec<f64>,
    /// The essential matrix (unit Frobenius norm, arbitrary sign), `x2^T E x1 = 0`: the
    /// network's unless the pose is robust, then the robust one.
    pub essential: Matrix3<f64>,
    /// The network's essential matrix (weighted eight-point on its last weights);
    /// `None` where the head gave every correspondence it saw zero weight. Under a robust
    /// pose the pair is still estimated, guided by the network's scores; under the
    /// network's own pose such a pair is an error.
    pub network_essential: Option<Matrix3<f64>>,
    /// The relative pose, or `None` when too few correspondences support one.
    pub pose: Option<RecoveredPose>,
    /// The robust estimate in full (iterations, score, ...) when the pose is robust and
    /// one was found; its E, mask and pose are the top-level ones.
    pub robust: Option<RobustEstimate>,
    /// All four stage logits: `ds_0.w0`, `ds_0.w1` (input order), `ds_1.w0`, `ds_1.w1` (in
    /// the order of `keep[0]`).
    pub stage_logits: [Vec<f64>; 4],
    /// Kept indices of each DS block (`keep[1]` indexes `keep[0]`).
    pub keep: [Vec<usize>; 2],
}

impl Pruned {
    /// Indices of the inliers, ascending.
    pub fn inliers(&self) -> Vec<usize> {
        self.inlier_mask
            .iter()
            .enumerate()
            .filter_map(|(i, &m)| m.then_some(i))
            .collect()
    }

    /// How many correspondences are inliers.
    pub fn num_inliers(&self) -> usize {
        self.inlier_mask.iter().filter(|&&m| m).count()
    }

    /// `keep[1]` mapped back to input indices: the correspondences that reached the
    /// eight-point step.
    pub fn final_kept(&self) -> Vec<usize> {
        self.keep[1].iter().map(|&i| self.keep[0][i]).collect()
    }
}

/// Anything a matcher holds that reads as correspondences in camera-normalised
/// coordinates.
pub trait Matches {
    /// The correspondences as `(x1, y1, x2, y2)` rows.
    fn correspondences(&self) -> Result<Vec<Correspondence>>;
}

impl Matches for [[f64; 4]] {
    fn correspondences(&self) -> Result<Vec<Correspondence>> {
        Ok(self.to_vec())
    }
}

impl Matches for [[f32; 4]] {
    fn correspondences(&self) -> Result<Vec<Correspondence>> {
        Ok(self.iter().map(|r| r.map(f64::from)).collect())
    }
}

impl<const N: usize, T: Copy> Matches for [[T; 4]; N]
where
    [[T; 4]]: Matches,
{
    fn correspondences(&self) -> Result<Vec<Correspondence>> {
        self.as_slice().correspondences()
    }
}

impl<T> Matches for Vec<T>
where
    [T]: Matches,
{
    fn correspondences(&self) -> Result<Vec<Correspondence>> {
        self.as_slice().correspondences()
    }
}

fn zip_points<P>(p1: &[P], p2: &[P], xy: impl Fn(&P) -> [f64; 2]) -> Result<Vec<Correspondence>> {
    if p1.len() != p2.len() {
        return Err(InputError::Other(format!(
            "{} points in image 1 but {} in image 2; matches must pair them one to one",
            p1.len(),
            p2.len()
        ))
        .into());
    }
    Ok(p1
        .iter()
        .zip(p2)
        .map(|(a, b)| {
            let (a, b) = (xy(a), xy(b));
            [a[0], a[1], b[0], b[1]]
        })
        .collect())
}

impl Matches for (&[Point2<f64>], &[Point2<f64>]) {
    fn correspondences(&self) -> Result<Vec<Correspondence>> {
        zip_points(self.0, self.1, |p| [p.x, p.y])
    }
}

impl Matches for (&[Point2<f32>], &[Point2<f32>]) {
    fn correspondences(&self) -> Result<Vec<Correspondence>> {
        zip_points(self.0, self.1, |p| [p.x as f64, p.y as f64])
    }
}

impl Matches for (&[[f64; 2]], &[[f64; 2]]) {
    fn correspondences(&self) -> Result<Vec<Correspondence>> {
        zip_points(self.0, self.1, |p| *p)
    }
}

impl Matches for (&[[f32; 2]], &[[f32; 2]]) {
    fn correspondences(&self) -> Result<Vec<Correspondence>> {
        zip_points(self.0, self.1, |p| [p[0] as f64, p[1] as f64])
    }
}

/// The network on one backend, as a [`Pruner`] holds it.
#[derive(Debug, Clone)]
pub enum Network {
    /// The fused CPU engine.
    Fused(Box<GctNet>),
    /// The candle graph, on its device.
    Candle(Box<model::candle::GctNet>),
}

impl Network {
    /// Builds the network from `weights`, computing in `dtype`, on `backend`.
    pub fn build(weights: &Weights, dtype: DType, backend: &Backend) -> Result<Self> {
        let cfg = weights.config().clone();
        Ok(match backend {
            Backend::Fused => {
                Network::Fused(Box::new(weights.build(dtype, |vb| GctNet::new(vb, &cfg))?))
            }
            Backend::Candle(device) => {
                Network::Candle(Box::new(
                    weights.build_on(dtype, device, |vb| model::candle::GctNet::new(vb, &cfg))?,
                ))
            }
        })
    }

    /// The architecture configuration.
    pub fn config(&self) -> &Config {
        match self {
            Network::Fused(n) => n.config(),
            Network::Candle(n) => n.config(),
        }
    }

    /// The forward pass on `x [B, N, 4]`, optionally recording intermediates under the
    /// golden names.
    pub fn forward(&self, x: &Tensor, trace: &Trace) -> Result<ForwardOutput> {
        match self {
            Network::Fused(n) => n.forward(x, trace),
            Network::Candle(n) => n.forward(x, trace),
        }
    }
}

/// GCT-Net, loaded once.
#[derive(Debug, Clone)]
pub struct Pruner {
    net: Network,
    weights: Weights,
    options: Options,
}

impl Pruner {
    /// Opens a converted weights file, computing in f32.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_weights(Weights::open(path)?, Precision::F32)
    }

    /// Builds from validated weights (a file, bytes, or embedded) in the given precision,
    /// on the fused CPU engine.
    pub fn from_weights(weights: Weights, precision: Precision) -> Result<Self> {
        Self::with_backend(weights, precision, Backend::Fused)
    }

    /// Builds from validated weights in the given precision on the given backend.
    /// [`Precision::Bf16`] and [`Precision::Bf16x3`] run on the fused engine only
    /// ([`Error::Unsupported`] on the candle backend).
    pub fn with_backend(weights: Weights, precision: Precision, backend: Backend) -> Result<Self> {
        let terms = match precision {
            Precision::Bf16 => Some(model::Terms::One),
            Precision::Bf16x3 => Some(model::Terms::Three),
            Precision::F32 | Precision::F64 => None,
        };
        let net = match (terms, &backend) {
            (Some(terms), Backend::Fused) => {
                let cfg = weights.config().clone();
                let kernel = model::Bf16Kernel::best();
                Network::Fused(Box::new(weights.build(DType::F32, |vb| {
                    GctNet::with_bf16_products(vb, &cfg, kernel, terms)
                })?))
            }
            (Some(_), Backend::Candle(_)) => {
                return Err(Error::Unsupported(
                    "bf16 precision runs on the fused engine only (--backend fused)".into(),
                ))
            }
            _ => Network::build(&weights, precision.dtype(), &backend)?,
        };
        Ok(Self {
            net,
            weights,
            options: Options::default(),
        })
    }

    /// The kernel of the bf16 matrix products ([`Precision::Bf16`] and
    /// [`Precision::Bf16x3`] only): AMX tiles, or the portable emulation where the CPU or
    /// the operating system lacks them.
    pub fn bf16_kernel(&self) -> Option<model::Bf16Kernel> {
        match &self.net {
            Network::Fused(n) => n.bf16_products().map(|(k, _)| k),
            Network::Candle(_) => None,
        }
    }

    /// The same network with other decision options.
    pub fn with_options(mut self, options: Options) -> Self {
        self.options = options;
        self
    }

    /// The decision options in use.
    pub fn options(&self) -> &Options {
        &self.options
    }

    /// The weights this pruner was built from (metadata, configuration).
    pub fn weights(&self) -> &Weights {
        &self.weights
    }

    /// The network itself, for inspection.
    pub fn network(&self) -> &Network {
        &self.net
    }

    /// The smallest number of correspondences the network accepts.
    pub fn min_points(&self) -> usize {
        self.net.config().min_points()
    }

    /// Prunes one set of matches (camera-normalised coordinates).
    pub fn prune<M: Matches + ?Sized>(&self, matches: &M) -> Result<Pruned> {
        let corr = matches.correspondences()?;
        let mut out = self.prune_batch(std::slice::from_ref(&corr))?;
        Ok(out.remove(0))
    }

    /// Prunes matches given in pixels, normalising them with each image's intrinsics.
    pub fn prune_pixels<M: Matches + ?Sized>(
        &self,
        matches: &M,
        k1: &Intrinsics,
        k2: &Intrinsics,
    ) -> Result<Pruned> {
        let px = matches.correspondences()?;
        self.prune(&geometry::normalize_correspondences(&px, k1, k2))
    }

    /// Detects and matches SIFT features in two images ([`crate::matching`]), then prunes
    /// the matches with each image's intrinsics. Returns the matches (pixels) and the
    /// decisions, one per match. A matcher with features of its own calls
    /// [`crate::matching::match_features`] and [`Pruner::prune_pixels`] instead.
    #[cfg(feature = "images")]
    pub fn prune_images(
        &self,
        img1: &crate::matching::GrayImage,
        img2: &crate::matching::GrayImage,
        k1: &Intrinsics,
        k2: &Intrinsics,
        options: &crate::matching::MatchOptions,
    ) -> Result<(crate::matching::ImageMatches, Pruned)> {
        let matches = crate::matching::detect_and_match(img1, img2, options)?;
        let pruned = self.prune_pixels(&matches.pixels(), k1, k2)?;
        Ok((matches, pruned))
    }

    /// Prunes several pairs with the same number of matches in one batched forward pass.
    /// An empty batch is an error ([`InputError::EmptyBatch`]), as for [`Pruner::forward`].
    pub fn prune_batch(&self, pairs: &[Vec<Correspondence>]) -> Result<Vec<Pruned>> {
        let Some(first) = pairs.first() else {
            return Err(InputError::EmptyBatch.into());
        };
        let n = first.len();
        if let Some((i, p)) = pairs.iter().enumerate().find(|(_, p)| p.len() != n) {
            return Err(InputError::Other(format!(
                "pair {i} has {} matches but pair 0 has {n}; a batch needs equal sizes",
                p.len()
            ))
            .into());
        }
        let flat: Vec<f64> = pairs
            .iter()
            .flat_map(|p| p.iter().flatten().copied())
            .collect();
        // Built on the host: the network moves it to its device, and the verification reads
        // the host copy.
        let x = Tensor::from_vec(flat, (pairs.len(), n, 4), &Device::Cpu)?;
        let out = self.forward(&x, &Trace::off())?;
        (0..pairs.len())
            .map(|b| self.decide(&out, b, &pairs[b]))
            .collect()
    }

    /// The raw forward pass on `x [B, N, 4]`, optionally recording intermediates.
    pub fn forward(&self, x: &Tensor, trace: &Trace) -> Result<ForwardOutput> {
        self.net.forward(x, trace)
    }

    /// Turns pair `b` of a forward pass into decisions and a pose.
    pub fn decide(&self, out: &ForwardOutput, b: usize, corr: &[Correspondence]) -> Result<Pruned> {
        let row = |t: &Tensor| -> Result<Vec<f64>> {
            Ok(t.get(b)?.to_dtype(DType::F64)?.to_vec1::<f64>()?)
        };
        let idx = |t: &Tensor| -> Result<Vec<usize>> {
            Ok(t.get(b)?
                .to_vec1::<u32>()?
                .into_iter()
                .map(|i| i as usize)
                .collect())
        };
        let stage_logits = [
            row(&out.logits[0])?,
            row(&out.logits[1])?,
            row(&out.logits[2])?,
            row(&out.logits[3])?,
        ];
        let network_essential = out.essential[b];
        let ed = out.epipolar_distance[b].clone();
        // Without a network E (the head gave every survivor zero weight) the network
        // decides no inliers; a robust pose is still estimated from its scores.
        let network_inlier_mask: Vec<bool> = match &ed {
            Some(ed) => ed.iter().map(|&d| d < self.options.threshold).collect(),
            None => vec![false; corr.len()],
        };
        let inlier_mask = network_inlier_mask.clone();
        let keep = [idx(&out.keep[0])?, idx(&out.keep[1])?];
        let geometry_err = |stage| {
            move |source| Error::Geometry {
                pair: b,
                stage,
                source,
            }
        };
        let robust = match self.options.pose_from {
            PoseFrom::Robust(opts) => {
                let scores = sampling_scores(&stage_logits, &keep);
                Some(
                    robust_essential(corr, Some(&scores), &opts)
                        .map_err(geometry_err(GeometryStage::Robust))?,
                )
            }
            PoseFrom::RobustPrefiltered(opts) => prefiltered(corr, &network_inlier_mask, &opts)
                .map_err(geometry_err(GeometryStage::Robust))?,
            _ => None,
        };
        let no_network_e = || Error::Geometry {
            pair: b,
            stage: GeometryStage::EightPoint,
            source: geometry::GeometryError::AllWeightsZero {
                count: keep[1].len(),
            },
        };
        let pose = match self.options.pose_from {
            PoseFrom::Evaluation => {
                let (e, ed) = network_essential
                    .zip(ed.as_ref())
                    .ok_or_else(no_network_e)?;
                geometry::evaluation_pose(&e, corr, ed)
                    .map_err(geometry_err(GeometryStage::Pose))?
            }
            PoseFrom::Inliers => {
                let e = network_essential.ok_or_else(no_network_e)?;
                if inlier_mask.iter().filter(|&&m| m).count() >= 5 {
                    Some(
                        geometry::recover_pose(&e, corr, Some(&inlier_mask))
                            .map_err(geometry_err(GeometryStage::Pose))?,
                    )
                } else {
                    None
                }
            }
            PoseFrom::Robust(_) | PoseFrom::RobustPrefiltered(_) => {
                robust.as_ref().map(|r| r.pose.clone())
            }
        };
        let (essential, inlier_mask) = match &robust {
            Some(r) => (r.essential, r.inlier_mask.clone()),
            None => (network_essential.ok_or_else(no_network_e)?, inlier_mask),
        };
        let probability = stage_logits[1]
            .iter()
            .map(|&w| 1.0 / (1.0 + (-w).exp()))
            .collect();
        Ok(Pruned {
            inlier_mask,
            network_inlier_mask,
            epipolar_distance: ed,
            w0: stage_logits[0].clone(),
            w1: stage_logits[1].clone(),
            probability,
            essential,
            network_essential,
            pose,
            robust,
            keep,
            stage_logits,
        })
    }
}

/// The order in which [`PoseFrom::Robust`] draws minimal samples, as scores (higher
/// first): the correspondences that reached the eight-point step, then the others the
/// first DS block kept, then the rest; within each group by the latest stage's inlier
/// probability, `sigmoid(w1)`. Only the order matters to the sampler.
pub fn sampling_scores(stage_logits: &[Vec<f64>; 4], keep: &[Vec<usize>; 2]) -> Vec<f64> {
    let sigmoid = |w: f64| 1.0 / (1.0 + (-w).exp());
    let mut scores: Vec<f64> = stage_logits[1].iter().map(|&w| sigmoid(w)).collect();
    for (j, &i) in keep[0].iter().enumerate() {
        scores[i] = 1.0 + sigmoid(stage_logits[3][j]);
    }
    for &j in &keep[1] {
        scores[keep[0][j]] += 1.0;
    }
    scores
}

/// [`PoseFrom::RobustPrefiltered`]: uniform robust estimation on the network's inliers,
/// the mask mapped back to every correspondence. `None` is the protocol's failed pair
/// (fewer than five inliers, or degenerate ones).
fn prefiltered(
    corr: &[Correspondence],
    network_inliers: &[bool],
    opts: &RobustOptions,
) -> std::result::Result<Option<RobustEstimate>, geometry::GeometryError> {
    let index: Vec<usize> = (0..corr.len()).filter(|&i| network_inliers[i]).collect();
    let subset: Vec<Correspondence> = index.iter().map(|&i| corr[i]).collect();
    let mut est = match robust_essential(&subset, None, opts) {
        Ok(est) => est,
        Err(
            geometry::GeometryError::TooFewPoints { .. }
            | geometry::GeometryError::Degenerate { .. },
        ) => return Ok(None),
        Err(e) => return Err(e),
    };
    let widen = |m: &[bool]| {
        let mut full = vec![false; corr.len()];
        for (&i, &v) in index.iter().zip(m) {
            full[i] = v;
        }
        full
    };
    est.inlier_mask = widen(&est.inlier_mask);
    est.pose.mask = widen(&est.pose.mask);
    Ok(Some(est))
}
