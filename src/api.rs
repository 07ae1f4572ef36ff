//! The library API for Rust matchers: load the network once, prune many sets of putative
//! matches. A [`Pruner`] is `Send + Sync`; share it across threads behind an `Arc`.
//!
//! ```no_run
//! use gctnet::Pruner;
//! # fn main() -> gctnet::Result<()> {
//! let pruner = Pruner::builder().weights_file("gctnet.safetensors").threads(4).build()?;
//! // (x1, y1, x2, y2) in camera-normalised coordinates, image 1 then image 2.
//! let matches: Vec<[f64; 4]> = vec![[0.1, 0.2, 0.12, 0.19]; 64];
//! let pruned = pruner.prune(&matches)?;
//! println!("{} inliers", pruned.num_inliers());
//! if let Some(pose) = pruned.pose() {
//!     println!("R = {}, t = {}", pose.pose.r, pose.pose.t);
//! }
//! # Ok(()) }
//! ```

use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use nalgebra::{Matrix3, Point2};

use crate::error::{Error, GeometryStage, InputError, Result, Unsupported};
use crate::geometry::{self, Correspondence, Intrinsics, RecoveredPose};
pub use crate::geometry::{
    robust_essential, robust_fundamental, Guidance, RobustEstimate, RobustFundamental,
    RobustOptions,
};
use crate::model::{self, Architecture, Bf16Kernel, ForwardOutput, GctNet, OaNetConfig, Trace};
use crate::weights::Weights;

/// The precision the network computes in. `F32` is what users run; `F64` makes outputs
/// comparable with a float64 PyTorch run to about 1e-9; `Bf16` trades accuracy for speed.
/// Parsed from and displayed as `f32`, `f64`, `bf16`, `bf16x3`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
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
    /// Every precision, in the order of [`Precision::name`]'s documentation.
    pub const ALL: [Precision; 4] = [
        Precision::F32,
        Precision::F64,
        Precision::Bf16,
        Precision::Bf16x3,
    ];

    /// The name [`FromStr`] reads.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F64 => "f64",
            Precision::Bf16 => "bf16",
            Precision::Bf16x3 => "bf16x3",
        }
    }

    /// The dtype of the network's tensors.
    fn dtype(self) -> DType {
        match self {
            Precision::F32 | Precision::Bf16 | Precision::Bf16x3 => DType::F32,
            Precision::F64 => DType::F64,
        }
    }

    /// How many bf16 products stand for one f32 product (`None`: f32 or f64 products).
    fn bf16_terms(self) -> Option<model::Terms> {
        match self {
            Precision::Bf16 => Some(model::Terms::One),
            Precision::Bf16x3 => Some(model::Terms::Three),
            Precision::F32 | Precision::F64 => None,
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = Error;

    fn from_str(name: &str) -> Result<Self> {
        Precision::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .ok_or_else(|| Error::UnknownName {
                what: "precision",
                name: name.to_string(),
                expected: "f32, f64, bf16 or bf16x3",
            })
    }
}

/// Which implementation runs the network. Both compute the same function and pass the same
/// parity tests (docs/backends.md). Parsed from `fused`, `candle` (on the CPU) or
/// `candle:DEVICE` with a [`device`] name (`candle:cuda:1`).
#[derive(Debug, Clone, Default)]
#[non_exhaustive]
pub enum Backend {
    /// The fused CPU engine: hand-written kernels over per-pair matrices, the fastest on a
    /// CPU (the default).
    #[default]
    Fused,
    /// The graph in candle ops on a candle device: `Device::Cpu`, or a CUDA or Metal device
    /// in a build with the `cuda` or `metal` feature (see [`device`]).
    Candle(Device),
}

impl FromStr for Backend {
    type Err = Error;

    fn from_str(name: &str) -> Result<Self> {
        match name.split_once(':') {
            None if name == "fused" => Ok(Backend::Fused),
            None if name == "candle" => Ok(Backend::Candle(Device::Cpu)),
            Some(("candle", spec)) => Ok(Backend::Candle(device(spec)?)),
            Some(("fused", "cpu")) => Ok(Backend::Fused),
            Some(("fused", spec)) => Err(Error::Device {
                spec: spec.to_string(),
                reason: "the fused engine runs on the CPU only; use the candle backend".into(),
            }),
            _ => Err(Error::UnknownName {
                what: "backend",
                name: name.to_string(),
                expected: "fused, candle or candle:DEVICE (cpu, cuda, cuda:N, metal)",
            }),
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
    let open = |d: candle_core::Result<Device>| d.map_err(|e| unavailable(reason(e)));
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

/// candle's error as one line, without the backtrace it captures under `RUST_BACKTRACE`.
fn reason(e: candle_core::Error) -> String {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => reason(*inner),
        e => e.to_string(),
    }
}

/// Refuses a precision the device cannot compute in: Metal has no f64. CUDA and the CPU
/// take every precision the candle backend runs (f32, f64).
fn precision_on_device(precision: Precision, location: candle_core::DeviceLocation) -> Result<()> {
    match (precision.dtype(), location) {
        (DType::F64, candle_core::DeviceLocation::Metal { gpu_id }) => {
            Err(Error::Unsupported(Unsupported::F64OnMetal { gpu: gpu_id }))
        }
        _ => Ok(()),
    }
}

/// Which correspondences the relative pose is recovered from, and how.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum PoseFrom {
    /// Robust estimation ([`robust_essential`]) on all correspondences, minimal samples
    /// drawn in the order of the network's confidence ([`sampling_scores`]) and each
    /// correspondence's term in the score weighted by the network's inlier probability
    /// ([`inlier_probabilities`], floored at [`RobustOptions::prior_floor`]); the default
    /// (docs/geometry.md, "The robust stage").
    Robust(RobustOptions),
    /// The authors' evaluation protocol (docs/architecture.md, "Pose, as the authors'
    /// evaluation computes it"): the network's E decomposed on about the 10 % with the
    /// smallest epipolar distance, if at least 5. With the bundled demonstration weights
    /// this pose is far off on real pairs (docs/evaluation.md).
    Evaluation,
    /// The network's E decomposed on every correspondence whose epipolar distance is
    /// below the inlier threshold.
    Inliers,
    /// The authors' "with RANSAC" protocol: robust estimation with uniform sampling on
    /// the correspondences whose epipolar distance to the network's E is below the
    /// inlier threshold; no pose when fewer than five pass or they are degenerate.
    RobustPrefiltered(RobustOptions),
}

impl Default for PoseFrom {
    fn default() -> Self {
        PoseFrom::Robust(RobustOptions::default())
    }
}

impl PoseFrom {
    /// Whether the pose is a robust estimate (its E, inliers and pose are in
    /// [`Pruned::robust`]) rather than the network's own ([`NetworkOutput`]).
    pub fn is_robust(&self) -> bool {
        matches!(self, PoseFrom::Robust(_) | PoseFrom::RobustPrefiltered(_))
    }
}

/// How network outputs become decisions. Set through [`PrunerBuilder`] or
/// [`Pruner::with_options`].
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub struct Options {
    /// The network's inlier decision: a correspondence is an inlier when its symmetric
    /// epipolar distance to the network's E is below this (the training labels'
    /// threshold, 1e-4, by default). The robust stage has its own threshold, on the
    /// Sampson error ([`RobustOptions::sampson_threshold`]).
    pub epipolar_threshold: f64,
    /// Which correspondences the pose is recovered from (default: robust, guided by the
    /// network).
    pub pose_from: PoseFrom,
    /// The robust fundamental matrix of [`Pruner::prune_fundamental`], guided by the
    /// network like [`PoseFrom::Robust`]; its `sampson_threshold` is in pixels (default
    /// [`RobustOptions::fundamental`]: 1 px).
    pub fundamental: RobustOptions,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            epipolar_threshold: 1e-4,
            pose_from: PoseFrom::default(),
            fundamental: RobustOptions::fundamental(),
        }
    }
}

/// The epipolar geometry a pair is estimated as: the essential matrix of calibrated
/// cameras (camera-normalised coordinates, [`Pruner::prune`]), or the fundamental matrix
/// of uncalibrated images (pixels, [`Pruner::prune_fundamental`]). Parsed from and
/// displayed as `essential`, `fundamental`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum EpipolarModel {
    /// E from camera-normalised correspondences: the intrinsics are known.
    Essential,
    /// F from pixels: no intrinsics needed; E and a pose follow where they are given.
    Fundamental,
}

impl EpipolarModel {
    /// The name `FromStr` reads.
    pub fn name(self) -> &'static str {
        match self {
            EpipolarModel::Essential => "essential",
            EpipolarModel::Fundamental => "fundamental",
        }
    }
}

impl std::fmt::Display for EpipolarModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for EpipolarModel {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "essential" => Ok(EpipolarModel::Essential),
            "fundamental" => Ok(EpipolarModel::Fundamental),
            _ => Err(Error::InvalidOption {
                option: "model",
                value: s.to_string(),
                reason: "expected essential or fundamental",
            }),
        }
    }
}

impl Options {
    fn check(&self) -> Result<()> {
        let t = self.epipolar_threshold;
        if !(t.is_finite() && t > 0.0) {
            return Err(Error::InvalidOption {
                option: "epipolar_threshold",
                value: t.to_string(),
                reason: "must be a positive finite distance",
            });
        }
        let check = |r: &RobustOptions| {
            r.check().map_err(|e| match e {
                geometry::GeometryError::InvalidOption { what, value } => Error::InvalidOption {
                    option: what,
                    value: value.to_string(),
                    reason: "outside its range (RobustOptions documents each one)",
                },
                other => Error::Geometry {
                    pair: 0,
                    stage: GeometryStage::Robust,
                    source: other,
                },
            })
        };
        if let PoseFrom::Robust(r) | PoseFrom::RobustPrefiltered(r) = &self.pose_from {
            check(r)?;
        }
        check(&self.fundamental)
    }
}

/// What the network computes for one pair, in the input's order unless said otherwise.
/// `gct-infer` writes these fields (docs/cli.md, "Output fields").
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct NetworkOutput {
    /// Every stage's logits ([`ForwardOutput::logits`]). GCT-Net: `ds_0.w0`, `ds_0.w1`
    /// (input order), `ds_1.w0`, `ds_1.w1` (in the order of `keep[0]`). OANet: one per
    /// stage, input order, the last its inlier score.
    pub logits: Vec<Vec<f64>>,
    /// Kept indices of each pruning block (GCT-Net: `keep[1]` indexes `keep[0]`); empty
    /// for OANet, which keeps every correspondence.
    pub keep: Vec<Vec<usize>>,
    /// Per correspondence: the sigmoid of the latest logit that scores every input
    /// correspondence, its inlier probability: GCT-Net's `ds_0.w1`, OANet's last stage.
    pub probability: Vec<f64>,
    /// The network's essential matrix (weighted eight-point on its last weights, unit
    /// Frobenius norm, arbitrary sign, `x2^T E x1 = 0`); `None` where the head gave every
    /// correspondence it saw zero weight. For a checkpoint trained in fundamental-matrix
    /// mode this is its `F_n` in the images' normalising frames (in pixels:
    /// [`FundamentalOutcome::network`]), and the epipolar distances and decisions are
    /// measured in those frames.
    pub essential: Option<Matrix3<f64>>,
    /// Per correspondence: symmetric epipolar distance to [`NetworkOutput::essential`]
    /// (`None` where there is none).
    pub epipolar_distance: Option<Vec<f64>>,
    /// Per correspondence: the network's decision, epipolar distance below
    /// [`Options::epipolar_threshold`] (all `false` without an E).
    pub inlier_mask: Vec<bool>,
    /// The pose from the network's own E ([`PoseFrom::Evaluation`] or
    /// [`PoseFrom::Inliers`]); `None` under a robust pose, or where too few
    /// correspondences support one.
    pub pose: Option<RecoveredPose>,
}

impl NetworkOutput {
    /// GCT-Net's first DS block's logit `w0`, per correspondence; `None` for a network
    /// without DS blocks (OANet: [`NetworkOutput::logits`] holds its stages').
    pub fn w0(&self) -> Option<&[f64]> {
        self.first_ds_block().map(|[w0, _]| w0.as_slice())
    }

    /// GCT-Net's first DS block's logit `w1`, per correspondence; `None` for a network
    /// without DS blocks.
    pub fn w1(&self) -> Option<&[f64]> {
        self.first_ds_block().map(|[_, w1]| w1.as_slice())
    }

    /// `[w0, w1]` of the first DS block, where the network prunes (GCT-Net).
    fn first_ds_block(&self) -> Option<&[Vec<f64>; 2]> {
        match (&self.logits[..], &self.keep[..]) {
            ([w0_w1 @ .., _, _], [_, _]) => w0_w1.try_into().ok(),
            _ => None,
        }
    }

    /// The correspondences that reached the last eight-point step, as input indices:
    /// GCT-Net's `keep[1]` mapped back through `keep[0]`; every one for OANet.
    pub fn final_kept(&self) -> Vec<usize> {
        let mut kept: Vec<usize> = (0..self.probability.len()).collect();
        for level in &self.keep {
            kept = level.iter().map(|&i| kept[i]).collect();
        }
        kept
    }

    /// The order in which the guided robust stage draws samples ([`sampling_scores`]).
    pub fn sampling_scores(&self) -> Vec<f64> {
        sampling_scores(&self.logits, &self.keep)
    }

    /// The inlier prior of the guided robust stage ([`inlier_probabilities`]).
    pub fn inlier_probabilities(&self) -> Vec<f64> {
        inlier_probabilities(&self.logits, &self.keep)
    }
}

/// What [`Pruner::prune_fundamental`] estimates beyond the network: the robust F in
/// pixels, and E and the pose that follow from it with the intrinsics it was given.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct FundamentalOutcome {
    /// F (rank 2, unit norm, `x2^T F x1 = 0` on pixels), its inliers by the Sampson
    /// error in pixels, whether they are planar, iterations and score.
    pub estimate: RobustFundamental,
    /// `E = K2^T F K1` (unit norm) with the intrinsics given (or guessed by the caller).
    pub essential: Matrix3<f64>,
    /// The pose recovered from `essential` on the camera-normalised correspondences and
    /// F's inliers ([`geometry::recover_pose`]).
    pub pose: RecoveredPose,
    /// The network's own F in pixels (`T2^T F_n T1`, unit norm) where the checkpoint was
    /// trained in fundamental-matrix mode ([`crate::Config::fundamental`]); `None` otherwise, or
    /// where its eight-point step had no weight.
    pub network: Option<Matrix3<f64>>,
}

impl FundamentalOutcome {
    /// E and the pose of pixel correspondences `px` from their robust F with the
    /// intrinsics `k1`, `k2`: `E = K2^T F K1`, recovered on the camera-normalised
    /// correspondences and F's inliers. For a robust F estimated without the network
    /// ([`robust_fundamental`]); [`Pruner::prune_fundamental`] calls it too.
    pub fn new(
        estimate: RobustFundamental,
        px: &[Correspondence],
        k1: &Intrinsics,
        k2: &Intrinsics,
    ) -> std::result::Result<Self, geometry::GeometryError> {
        let corr = geometry::normalize_correspondences(px, k1, k2);
        let essential = estimate.essential(k1, k2);
        let pose = geometry::recover_pose(&essential, &corr, Some(&estimate.inlier_mask))?;
        Ok(Self {
            estimate,
            essential,
            pose,
            network: None,
        })
    }
}

/// The outcome for one pair: what the network computed, and the robust estimate when the
/// pose is robust. [`Pruned::pose`], [`Pruned::essential`] and [`Pruned::inlier_mask`]
/// give the answer of the method that ran: [`Pruned::fundamental`]'s where F was
/// estimated, [`Pruned::pose_from`]'s otherwise.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct Pruned {
    /// The network's outputs and its own decisions.
    pub network: NetworkOutput,
    /// The robust estimate (E, inliers by Sampson error, pose, iterations, score) when
    /// the pose is robust and one was found.
    pub robust: Option<RobustEstimate>,
    /// The fundamental matrix and what follows from it, from
    /// [`Pruner::prune_fundamental`] (then `robust` is `None`).
    pub fundamental: Option<FundamentalOutcome>,
    /// The pose method that produced this outcome.
    pub pose_from: PoseFrom,
}

impl Pruned {
    /// Which model was estimated: [`EpipolarModel::Fundamental`] where
    /// [`Pruned::fundamental`] holds one.
    pub fn model(&self) -> EpipolarModel {
        if self.fundamental.is_some() {
            EpipolarModel::Fundamental
        } else {
            EpipolarModel::Essential
        }
    }

    /// The relative pose: the robust estimate's under a robust pose method (or the one
    /// from F), the network's otherwise; `None` when none was found.
    pub fn pose(&self) -> Option<&RecoveredPose> {
        if let Some(f) = &self.fundamental {
            return Some(&f.pose);
        }
        if self.pose_from.is_robust() {
            self.robust.as_ref().map(|r| &r.pose)
        } else {
            self.network.pose.as_ref()
        }
    }

    /// The essential matrix of [`Pruned::pose`]'s method.
    pub fn essential(&self) -> Option<Matrix3<f64>> {
        if let Some(f) = &self.fundamental {
            return Some(f.essential);
        }
        if self.pose_from.is_robust() {
            self.robust.as_ref().map(|r| r.essential)
        } else {
            self.network.essential
        }
    }

    /// Per correspondence, inlier by [`Pruned::pose`]'s method: the robust estimate's
    /// (Sampson error within its threshold; F's in pixels) or the network's (epipolar
    /// distance); all `false` where a robust method found no estimate.
    pub fn inlier_mask(&self) -> Vec<bool> {
        if let Some(f) = &self.fundamental {
            return f.estimate.inlier_mask.clone();
        }
        if self.pose_from.is_robust() {
            match &self.robust {
                Some(r) => r.inlier_mask.clone(),
                None => vec![false; self.network.inlier_mask.len()],
            }
        } else {
            self.network.inlier_mask.clone()
        }
    }

    /// Indices of the inliers of [`Pruned::inlier_mask`], ascending.
    pub fn inliers(&self) -> Vec<usize> {
        self.inlier_mask()
            .iter()
            .enumerate()
            .filter_map(|(i, &m)| m.then_some(i))
            .collect()
    }

    /// How many correspondences are inliers by [`Pruned::inlier_mask`].
    pub fn num_inliers(&self) -> usize {
        self.inlier_mask().iter().filter(|&&m| m).count()
    }
}

/// Anything a matcher holds that reads as correspondences in camera-normalised
/// coordinates (or in pixels, for the calls that take pixels).
pub trait Matches {
    /// The correspondences as `(x1, y1, x2, y2)` rows.
    fn correspondences(&self) -> Result<Vec<Correspondence>>;

    /// The side channels of each correspondence, row-major `[N * S]`, for a checkpoint
    /// that reads them after the coordinates ([`Architecture::side_channels`]: OANet's
    /// ratio test, then mutual check). None by default; [`WithSideChannels`] adds them.
    fn side_channels(&self) -> Vec<f64> {
        Vec::new()
    }
}

/// Matches with their side channels: `sides` row-major `[N * S]`, `S` values per match
/// (OANet's ratio test, then mutual check; [`crate::matching::ImageMatches::side_channels`]
/// gives both for SIFT matches).
#[derive(Debug, Clone, Copy)]
pub struct WithSideChannels<'a, M: ?Sized> {
    /// The matches.
    pub matches: &'a M,
    /// Their side channels.
    pub sides: &'a [f64],
}

impl<'a, M: Matches + ?Sized> WithSideChannels<'a, M> {
    /// `matches` with `sides`.
    pub fn new(matches: &'a M, sides: &'a [f64]) -> Self {
        Self { matches, sides }
    }
}

impl<M: Matches + ?Sized> Matches for WithSideChannels<'_, M> {
    fn correspondences(&self) -> Result<Vec<Correspondence>> {
        self.matches.correspondences()
    }

    fn side_channels(&self) -> Vec<f64> {
        self.sides.to_vec()
    }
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
        return Err(InputError::UnpairedPoints {
            image1: p1.len(),
            image2: p2.len(),
        }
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

/// The network on one backend, as a [`Pruner`] holds it: the architecture the weights
/// file names ([`Weights::architecture`]) on the backend asked for.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum Network {
    /// GCT-Net on the fused CPU engine.
    Fused(Box<GctNet>),
    /// GCT-Net as the candle graph, on its device.
    Candle(Box<model::candle::GctNet>),
    /// OANet on the fused CPU engine.
    OaNetFused(Box<model::OaNet>),
    /// OANet as the candle graph, on its device.
    OaNetCandle(Box<model::candle::OaNet>),
}

impl Network {
    /// Builds the network from `weights` in `precision` on `backend`; the bf16
    /// precisions run on the fused engine only, with `bf16_kernel` (default: the best this
    /// CPU has, [`Bf16Kernel::best`]).
    pub fn build(
        weights: &Weights,
        precision: Precision,
        backend: &Backend,
        bf16_kernel: Option<Bf16Kernel>,
    ) -> Result<Self> {
        let cfg = match weights.architecture() {
            Architecture::OaNet(cfg) => {
                return Self::build_oanet(weights, cfg, precision, backend, bf16_kernel)
            }
            _ => weights.config()?.clone(),
        };
        match (precision.bf16_terms(), backend) {
            (Some(terms), Backend::Fused) => {
                let kernel = match bf16_kernel {
                    Some(kernel) if !kernel.is_available() => {
                        return Err(Error::Unsupported(Unsupported::Bf16KernelUnavailable {
                            kernel,
                        }))
                    }
                    Some(kernel) => kernel,
                    None => Bf16Kernel::best(),
                };
                Ok(Network::Fused(Box::new(
                    weights.build(DType::F32, |vb| {
                        GctNet::with_bf16_products(vb, &cfg, kernel, terms)
                    })?,
                )))
            }
            (Some(_), Backend::Candle(_)) => Err(Error::Unsupported(Unsupported::Bf16OnCandle)),
            (None, _) if bf16_kernel.is_some() => Err(Error::InvalidOption {
                option: "bf16_kernel",
                value: format!("{bf16_kernel:?}"),
                reason: "applies to the bf16 precisions only",
            }),
            (None, Backend::Fused) => Ok(Network::Fused(Box::new(
                weights.build(precision.dtype(), |vb| GctNet::new(vb, &cfg))?,
            ))),
            (None, Backend::Candle(device)) => {
                precision_on_device(precision, device.location())?;
                Ok(Network::Candle(Box::new(weights.build_on(
                    precision.dtype(),
                    device,
                    |vb| model::candle::GctNet::new(vb, &cfg),
                )?)))
            }
        }
    }

    /// [`Network::build`] for an OANet checkpoint: f32 or f64 on either backend.
    fn build_oanet(
        weights: &Weights,
        cfg: &OaNetConfig,
        precision: Precision,
        backend: &Backend,
        bf16_kernel: Option<Bf16Kernel>,
    ) -> Result<Self> {
        if precision.bf16_terms().is_some() {
            return Err(Error::Unsupported(Unsupported::Bf16OnOaNet));
        }
        if bf16_kernel.is_some() {
            return Err(Error::InvalidOption {
                option: "bf16_kernel",
                value: format!("{bf16_kernel:?}"),
                reason: "applies to the bf16 precisions only",
            });
        }
        match backend {
            Backend::Fused => Ok(Network::OaNetFused(Box::new(
                weights.build(precision.dtype(), |vb| model::OaNet::new(vb, cfg))?,
            ))),
            Backend::Candle(device) => {
                precision_on_device(precision, device.location())?;
                Ok(Network::OaNetCandle(Box::new(weights.build_on(
                    precision.dtype(),
                    device,
                    |vb| model::candle::OaNet::new(vb, cfg),
                )?)))
            }
        }
    }

    /// The architecture and its configuration.
    pub fn architecture(&self) -> Architecture {
        match self {
            Network::Fused(n) => Architecture::GctNet(n.config().clone()),
            Network::Candle(n) => Architecture::GctNet(n.config().clone()),
            Network::OaNetFused(n) => Architecture::OaNet(n.config().clone()),
            Network::OaNetCandle(n) => Architecture::OaNet(n.config().clone()),
        }
    }

    /// The forward pass on `x [B, N, 4]` (`[B, N, 4 + S]` for an OANet checkpoint with `S`
    /// side channels).
    pub fn forward(&self, x: &Tensor) -> Result<ForwardOutput> {
        self.forward_traced(x, &Trace::off())
    }

    /// The forward pass on `x [B, N, 4]`, recording intermediates under the golden names
    /// or per-block times ([`Trace`]).
    pub fn forward_traced(&self, x: &Tensor, trace: &Trace) -> Result<ForwardOutput> {
        match self {
            Network::Fused(n) => n.forward(x, trace),
            Network::Candle(n) => n.forward(x, trace),
            Network::OaNetFused(n) => n.forward(x, trace),
            Network::OaNetCandle(n) => n.forward(x, trace),
        }
    }
}

/// Where a [`PrunerBuilder`] takes its weights from.
#[derive(Debug, Clone)]
enum WeightsSource {
    Bundled,
    File(PathBuf),
    Loaded(Weights),
}

/// Builds a [`Pruner`]: [`Pruner::builder`], the options, then [`PrunerBuilder::build`].
/// Every option has a default: the bundled weights (feature `bundled-weights`), the fused
/// engine, f32, the robust pose guided by the network, every thread of rayon's global
/// pool.
#[derive(Debug, Clone)]
#[must_use]
pub struct PrunerBuilder {
    weights: WeightsSource,
    backend: Backend,
    precision: Precision,
    bf16_kernel: Option<Bf16Kernel>,
    options: Options,
    threads: Option<usize>,
}

impl PrunerBuilder {
    /// Validated weights (from [`Weights::open`], [`Weights::from_bytes`], ...).
    pub fn weights(mut self, weights: Weights) -> Self {
        self.weights = WeightsSource::Loaded(weights);
        self
    }

    /// A converted weights file, opened and validated by [`PrunerBuilder::build`].
    pub fn weights_file(mut self, path: impl Into<PathBuf>) -> Self {
        self.weights = WeightsSource::File(path.into());
        self
    }

    /// The implementation that runs the network (default: [`Backend::Fused`]).
    pub fn backend(mut self, backend: Backend) -> Self {
        self.backend = backend;
        self
    }

    /// The precision the network computes in (default: [`Precision::F32`]).
    pub fn precision(mut self, precision: Precision) -> Self {
        self.precision = precision;
        self
    }

    /// The kernel of the bf16 matrix products (default: [`Bf16Kernel::best`]); asking
    /// for [`Bf16Kernel::Amx`] where the CPU or the operating system lacks AMX is an
    /// error of [`PrunerBuilder::build`].
    pub fn bf16_kernel(mut self, kernel: Bf16Kernel) -> Self {
        self.bf16_kernel = Some(kernel);
        self
    }

    /// Which correspondences the pose is recovered from (default: [`PoseFrom::Robust`]
    /// with [`RobustOptions::default`]).
    pub fn pose(mut self, pose_from: PoseFrom) -> Self {
        self.options.pose_from = pose_from;
        self
    }

    /// The network's inlier threshold on the symmetric epipolar distance (default 1e-4).
    pub fn epipolar_threshold(mut self, threshold: f64) -> Self {
        self.options.epipolar_threshold = threshold;
        self
    }

    /// The robust fundamental matrix's settings ([`Options::fundamental`]; threshold in
    /// pixels).
    pub fn fundamental_options(mut self, options: RobustOptions) -> Self {
        self.options.fundamental = options;
        self
    }

    /// All decision options at once.
    pub fn options(mut self, options: Options) -> Self {
        self.options = options;
        self
    }

    /// Runs the network and the robust stage on a thread pool of its own with `threads`
    /// threads (default: rayon's global pool, as many threads as the machine runs).
    pub fn threads(mut self, threads: usize) -> Self {
        self.threads = Some(threads);
        self
    }

    /// Loads the weights and builds the network. Errors name what is wrong: the weights
    /// file ([`Error::Weights`]), an option ([`Error::InvalidOption`]), a combination this
    /// build or CPU does not offer ([`Error::Unsupported`]), a device ([`Error::Device`]).
    pub fn build(self) -> Result<Pruner> {
        self.options.check()?;
        let weights = match self.weights {
            WeightsSource::Loaded(w) => w,
            WeightsSource::File(path) => Weights::open(path)?,
            #[cfg(feature = "bundled-weights")]
            WeightsSource::Bundled => Weights::bundled()?,
            #[cfg(not(feature = "bundled-weights"))]
            WeightsSource::Bundled => {
                return Err(Error::Unsupported(Unsupported::NoBundledWeights))
            }
        };
        let pool = match self.threads {
            None => None,
            Some(0) => {
                return Err(Error::InvalidOption {
                    option: "threads",
                    value: "0".into(),
                    reason: "must be at least 1",
                })
            }
            Some(n) => Some(Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .map_err(|_| Error::InvalidOption {
                        option: "threads",
                        value: n.to_string(),
                        reason: "the system refused to start that many threads",
                    })?,
            )),
        };
        let net = Network::build(&weights, self.precision, &self.backend, self.bf16_kernel)?;
        Ok(Pruner {
            net,
            weights,
            precision: self.precision,
            options: self.options,
            pool,
        })
    }
}

/// The network (GCT-Net, or another architecture of the family: [`Network`]), loaded
/// once; built by [`Pruner::builder`].
#[derive(Debug, Clone)]
pub struct Pruner {
    net: Network,
    weights: Weights,
    precision: Precision,
    options: Options,
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl Pruner {
    /// A builder with every default ([`PrunerBuilder`]).
    pub fn builder() -> PrunerBuilder {
        PrunerBuilder {
            weights: WeightsSource::Bundled,
            backend: Backend::default(),
            precision: Precision::default(),
            bf16_kernel: None,
            options: Options::default(),
            threads: None,
        }
    }

    /// The same loaded network with other decision options (nothing is reloaded).
    pub fn with_options(self, options: Options) -> Result<Self> {
        options.check()?;
        Ok(Self { options, ..self })
    }

    /// The kernel of the bf16 matrix products ([`Precision::Bf16`] and
    /// [`Precision::Bf16x3`] only): AMX tiles, or the portable emulation where the CPU or
    /// the operating system lacks them.
    pub fn bf16_kernel(&self) -> Option<Bf16Kernel> {
        match &self.net {
            Network::Fused(n) => n.bf16_products().map(|(k, _)| k),
            _ => None,
        }
    }

    /// The precision the network computes in.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The decision options in use.
    pub fn options(&self) -> &Options {
        &self.options
    }

    /// The threads of this pruner's own pool (`None`: rayon's global pool).
    pub fn threads(&self) -> Option<usize> {
        self.pool.as_ref().map(|p| p.current_num_threads())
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
        self.net.architecture().min_points()
    }

    /// Runs `f` on a worker of this pruner's thread pool, or without one, of the pool it
    /// is called from (rayon's global pool from any other thread). On a worker the
    /// forward pass's many parallel loops start where they run; called from a thread
    /// outside the pool, each of them would hand its work over to a worker and wait on
    /// it, a wake-up per loop that cost a fifth of a small pair's time.
    fn on_pool<T: Send>(&self, f: impl FnOnce() -> T + Send) -> T {
        match &self.pool {
            Some(pool) => pool.install(f),
            None => rayon::scope(|_| f()),
        }
    }

    /// Prunes one set of matches (camera-normalised coordinates).
    pub fn prune<M: Matches + ?Sized>(&self, matches: &M) -> Result<Pruned> {
        let corr = matches.correspondences()?;
        let mut out = self.prune_batch_with_sides(&[corr], &[matches.side_channels()])?;
        Ok(out.remove(0))
    }

    /// [`Pruner::prune`] with a matcher's own confidence per match (`scores`, higher =
    /// more likely an inlier: LightGlue's match probabilities, ratio-test margins) as the
    /// order in which the robust stage draws samples, in place of the network's
    /// ([`sampling_scores`]); the network's inlier probabilities still weight the score
    /// ([`inlier_probabilities`]). The network's outputs are those of [`Pruner::prune`]. Only
    /// for the guided robust pose ([`PoseFrom::Robust`]), the one that draws samples in
    /// an order: any other is an [`Error::InvalidOption`].
    pub fn prune_with_scores<M: Matches + ?Sized>(
        &self,
        matches: &M,
        scores: &[f64],
    ) -> Result<Pruned> {
        let corr = matches.correspondences()?;
        if scores.len() != corr.len() {
            return Err(InputError::UnpairedScores {
                scores: scores.len(),
                matches: corr.len(),
            }
            .into());
        }
        if !matches!(self.options.pose_from, PoseFrom::Robust(_)) {
            return Err(Error::InvalidOption {
                option: "scores",
                value: format!("{} scores", scores.len()),
                reason: "order the samples of the guided robust pose (PoseFrom::Robust) only",
            });
        }
        self.check_essential_mode()?;
        let x = Self::input_tensor(std::slice::from_ref(&corr), &[matches.side_channels()])?;
        self.on_pool(|| {
            let out = self.net.forward(&x)?;
            self.decide_with(&out, 0, &corr, Some(scores))
        })
    }

    /// Prunes matches given in pixels, normalising them with each image's intrinsics.
    pub fn prune_pixels<M: Matches + ?Sized>(
        &self,
        matches: &M,
        k1: &Intrinsics,
        k2: &Intrinsics,
    ) -> Result<Pruned> {
        let px = matches.correspondences()?;
        let corr = geometry::normalize_correspondences(&px, k1, k2);
        let sides = matches.side_channels();
        self.prune(&WithSideChannels::new(&corr[..], &sides))
    }

    /// Prunes pixel matches of uncalibrated images and estimates their fundamental
    /// matrix. The network sees the matches normalised with `k1`, `k2`: the cameras'
    /// intrinsics where they are known, an estimate otherwise (such as
    /// [`Intrinsics::guess`]), which only conditions its input. The
    /// robust F ([`robust_fundamental`] with [`Options::fundamental`], threshold in
    /// pixels) runs on the pixels themselves, its samples drawn in the order of the
    /// network's scores, or of `scores` where given (a matcher's confidence, one per
    /// match), and its score weighted by the network's inlier probabilities
    /// ([`inlier_probabilities`]). `E = K2^T F K1` and its pose follow with `k1`, `k2`, and are as right as
    /// they are. [`Options::pose_from`] does not apply: the network's own outputs are in
    /// [`Pruned::network`], the estimate in [`Pruned::fundamental`].
    pub fn prune_fundamental<M: Matches + ?Sized>(
        &self,
        matches: &M,
        k1: &Intrinsics,
        k2: &Intrinsics,
        scores: Option<&[f64]>,
    ) -> Result<Pruned> {
        let px = matches.correspondences()?;
        if let Some(s) = scores.filter(|s| s.len() != px.len()) {
            return Err(InputError::UnpairedScores {
                scores: s.len(),
                matches: px.len(),
            }
            .into());
        }
        // A network trained in F mode sees each image's normalising frame (its training
        // input); one trained in E mode the matches normalised with the intrinsics.
        let (input, transforms) = if self.net.architecture().fundamental() {
            let pair = model::normalise_pixel_pairs(std::slice::from_ref(&px))?.remove(0);
            (pair.correspondences, Some(pair.transforms))
        } else {
            (geometry::normalize_correspondences(&px, k1, k2), None)
        };
        let x = Self::input_tensor(std::slice::from_ref(&input), &[matches.side_channels()])?;
        let geometry_err = |stage| {
            move |source| Error::Geometry {
                pair: 0,
                stage,
                source,
            }
        };
        self.on_pool(|| {
            let out = self.net.forward(&x)?;
            let network = self.network_output(&out, 0, &input)?;
            let network_fundamental = match transforms {
                Some(t) => model::unnormalise_fundamental(&[network.essential], &[t])?.remove(0),
                None => None,
            };
            let network_scores;
            let order = match scores {
                Some(s) => s,
                None => {
                    network_scores = network.sampling_scores();
                    &network_scores
                }
            };
            let prior = network.inlier_probabilities();
            let guidance = Guidance::order(order).with_inlier_probability(&prior);
            let estimate = robust_fundamental(&px, guidance, &self.options.fundamental)
                .map_err(geometry_err(GeometryStage::Robust))?;
            let mut fundamental = FundamentalOutcome::new(estimate, &px, k1, k2)
                .map_err(geometry_err(GeometryStage::Pose))?;
            fundamental.network = network_fundamental;
            Ok(Pruned {
                network,
                robust: None,
                fundamental: Some(fundamental),
                pose_from: self.options.pose_from,
            })
        })
    }

    /// Detects and matches SIFT features in two images ([`crate::matching`]), then prunes
    /// the matches with each image's intrinsics (and, for a checkpoint with side
    /// channels, their ratios and mutual checks: [`crate::matching::ImageMatches::side_channels`]). Returns the matches (pixels) and the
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
        let matches = self.on_pool(|| crate::matching::detect_and_match(img1, img2, options))?;
        // A checkpoint with side channels reads each match's ratio and mutual check.
        let sides = matches.side_channels(self.net.architecture().side_channels())?;
        let pruned = self.prune_pixels(
            &WithSideChannels::new(&matches.pixels()[..], &sides),
            k1,
            k2,
        )?;
        Ok((matches, pruned))
    }

    /// Prunes several pairs with the same number of matches in one batched forward pass.
    /// An empty batch is an error ([`InputError::EmptyBatch`]), as for [`Pruner::forward`].
    pub fn prune_batch(&self, pairs: &[Vec<Correspondence>]) -> Result<Vec<Pruned>> {
        self.prune_batch_with_sides(pairs, &[])
    }

    /// [`Pruner::prune_batch`] for a checkpoint that reads side channels after each
    /// match's coordinates ([`Architecture::side_channels`]: OANet's ratio test, then
    /// mutual check): `sides[b]` holds pair `b`'s, row-major `[N * S]`. Without them
    /// (`sides` empty) such a checkpoint refuses the matches
    /// ([`InputError::BadSideChannels`]); a checkpoint without side channels takes none.
    pub fn prune_batch_with_sides(
        &self,
        pairs: &[Vec<Correspondence>],
        sides: &[Vec<f64>],
    ) -> Result<Vec<Pruned>> {
        let Some(first) = pairs.first() else {
            return Err(InputError::EmptyBatch.into());
        };
        let n = first.len();
        if let Some((pair, p)) = pairs.iter().enumerate().find(|(_, p)| p.len() != n) {
            return Err(InputError::UnequalPairs {
                pair,
                matches: p.len(),
                first: n,
            }
            .into());
        }
        self.check_essential_mode()?;
        let x = Self::input_tensor(pairs, sides)?;
        self.on_pool(|| {
            let out = self.net.forward(&x)?;
            (0..pairs.len())
                .map(|b| self.decide(&out, b, &pairs[b]))
                .collect()
        })
    }

    /// An error unless the network takes camera-normalised input (E mode): a checkpoint
    /// trained in fundamental-matrix mode takes pixels ([`Pruner::prune_fundamental`]).
    fn check_essential_mode(&self) -> Result<()> {
        if self.net.architecture().fundamental() {
            return Err(Error::Unsupported(Unsupported::ModelMismatch {
                trained: "fundamental",
                asked: "it takes pixel matches: call prune_fundamental (gct-infer: --pixels \
                        --model fundamental)",
            }));
        }
        Ok(())
    }

    /// The network's input `[B, N, 4 + S]` of pairs of equal size, each row's
    /// coordinates followed by its `S` side channels (`sides[b]` row-major `[N * S]`, the
    /// same `S` for every pair; none where `sides` is empty). Built on the host: the
    /// network moves it to its device, and the verification reads the host copy.
    fn input_tensor(pairs: &[Vec<Correspondence>], sides: &[Vec<f64>]) -> Result<Tensor> {
        let (b, n) = (pairs.len(), pairs.first().map_or(0, Vec::len));
        let s = sides.first().map_or(0, |s| s.len() / n.max(1));
        if !sides.is_empty() && (sides.len() != b || sides.iter().any(|p| p.len() != n * s)) {
            let (pair, got) = sides
                .iter()
                .enumerate()
                .find(|(_, p)| p.len() != n * s)
                .map_or((sides.len(), 0), |(i, p)| (i, p.len()));
            return Err(InputError::UnpairedSideChannels {
                pair,
                values: got,
                matches: n,
            }
            .into());
        }
        let flat: Vec<f64> = (0..b)
            .flat_map(|p| {
                let side = sides.get(p);
                (0..n).flat_map(move |i| {
                    let own = side.map_or(&[][..], |v| &v[i * s..(i + 1) * s]);
                    pairs[p][i].iter().chain(own).copied()
                })
            })
            .collect();
        Ok(Tensor::from_vec(flat, (b, n, 4 + s), &Device::Cpu)?)
    }

    /// The raw forward pass on `x [B, N, 4]` (camera-normalised, f32 or f64).
    pub fn forward(&self, x: &Tensor) -> Result<ForwardOutput> {
        self.on_pool(|| self.net.forward(x))
    }

    /// [`Pruner::forward`], recording intermediates under the golden names or per-block
    /// times ([`Trace`]). The trace is not shared between threads, so a traced pass runs
    /// on the calling thread's rayon pool, not on [`PrunerBuilder::threads`]' own.
    pub fn forward_traced(&self, x: &Tensor, trace: &Trace) -> Result<ForwardOutput> {
        self.net.forward_traced(x, trace)
    }

    /// The network's outputs and decisions for one pair, without a pose (so without the
    /// failure of a pose method where the network has no E): what the evaluation's
    /// guided methods order their samples by.
    #[cfg(feature = "eval")]
    pub(crate) fn network_only<M: Matches + ?Sized>(&self, matches: &M) -> Result<NetworkOutput> {
        self.check_essential_mode()?;
        let corr = matches.correspondences()?;
        let x = Self::input_tensor(std::slice::from_ref(&corr), &[matches.side_channels()])?;
        self.on_pool(|| self.network_output(&self.net.forward(&x)?, 0, &corr))
    }

    /// Turns pair `b` of a forward pass into decisions and a pose.
    pub fn decide(&self, out: &ForwardOutput, b: usize, corr: &[Correspondence]) -> Result<Pruned> {
        self.decide_with(out, b, corr, None)
    }

    /// [`Pruner::decide`], the guided robust stage sampling in the order of `guide`
    /// where given, of the network's scores otherwise.
    fn decide_with(
        &self,
        out: &ForwardOutput,
        b: usize,
        corr: &[Correspondence],
        guide: Option<&[f64]>,
    ) -> Result<Pruned> {
        let mut network = self.network_output(out, b, corr)?;
        let geometry_err = |stage| {
            move |source| Error::Geometry {
                pair: b,
                stage,
                source,
            }
        };
        let no_network_e = || Error::Geometry {
            pair: b,
            stage: GeometryStage::EightPoint,
            source: geometry::GeometryError::AllWeightsZero {
                count: network.final_kept().len(),
            },
        };
        let pose_from = self.options.pose_from;
        let (pose, robust) = match pose_from {
            PoseFrom::Evaluation => {
                let (e, ed) = network
                    .essential
                    .zip(network.epipolar_distance.as_ref())
                    .ok_or_else(no_network_e)?;
                let pose = geometry::evaluation_pose(&e, corr, ed)
                    .map_err(geometry_err(GeometryStage::Pose))?;
                (pose, None)
            }
            PoseFrom::Inliers => {
                let e = network.essential.ok_or_else(no_network_e)?;
                let pose = if network.inlier_mask.iter().filter(|&&m| m).count() >= 5 {
                    Some(
                        geometry::recover_pose(&e, corr, Some(&network.inlier_mask))
                            .map_err(geometry_err(GeometryStage::Pose))?,
                    )
                } else {
                    None
                };
                (pose, None)
            }
            PoseFrom::Robust(opts) => {
                let network_scores;
                let order = match guide {
                    Some(s) => s,
                    None => {
                        network_scores = network.sampling_scores();
                        &network_scores
                    }
                };
                let prior = network.inlier_probabilities();
                let guidance = Guidance::order(order).with_inlier_probability(&prior);
                let est = robust_essential(corr, guidance, &opts)
                    .map_err(geometry_err(GeometryStage::Robust))?;
                (None, Some(est))
            }
            PoseFrom::RobustPrefiltered(opts) => {
                let est = prefiltered(corr, &network.inlier_mask, &opts)
                    .map_err(geometry_err(GeometryStage::Robust))?;
                (None, est)
            }
        };
        network.pose = pose;
        Ok(Pruned {
            network,
            robust,
            fundamental: None,
            pose_from,
        })
    }

    /// Pair `b` of a forward pass as [`NetworkOutput`], its decisions by
    /// [`Options::epipolar_threshold`], without a pose.
    fn network_output(
        &self,
        out: &ForwardOutput,
        b: usize,
        corr: &[Correspondence],
    ) -> Result<NetworkOutput> {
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
        let logits = out.logits.iter().map(row).collect::<Result<Vec<_>>>()?;
        let keep = out.keep.iter().map(idx).collect::<Result<Vec<_>>>()?;
        let essential = out.essential[b];
        let epipolar_distance = out.epipolar_distance[b].clone();
        // Without a network E (the head gave every survivor zero weight) the network
        // decides no inliers; a robust pose is still estimated from its scores.
        let inlier_mask: Vec<bool> = match &epipolar_distance {
            Some(ed) => ed
                .iter()
                .map(|&d| d < self.options.epipolar_threshold)
                .collect(),
            None => vec![false; corr.len()],
        };
        let probability = logits
            .iter()
            .rev()
            .find(|l| l.len() == corr.len())
            .map(|l| l.iter().map(|&w| sigmoid(w)).collect())
            .unwrap_or_default();
        Ok(NetworkOutput {
            logits,
            keep,
            probability,
            essential,
            epipolar_distance,
            inlier_mask,
            pose: None,
        })
    }
}

/// The order in which [`PoseFrom::Robust`] draws minimal samples, as scores (higher
/// first). For GCT-Net (two pruning blocks, four stage logits): the correspondences that
/// reached the eight-point step, then the others the first DS block kept, then the rest;
/// within each group by the latest stage's inlier probability, `sigmoid(w1)`. For a
/// network that prunes nothing (OANet, `keep` empty): by its last stage's probability.
/// Only the order matters to the sampler.
pub fn sampling_scores(stage_logits: &[Vec<f64>], keep: &[Vec<usize>]) -> Vec<f64> {
    let mut scores = inlier_probabilities(stage_logits, keep);
    if let ([_, _, _, _], [first, second]) = (stage_logits, keep) {
        for &i in first {
            scores[i] += 1.0;
        }
        for &j in second {
            scores[first[j]] += 1.0;
        }
    }
    scores
}

/// The inlier prior of [`PoseFrom::Robust`]: each correspondence's inlier probability at
/// the latest stage that saw it. For GCT-Net, `sigmoid(w1)` of the second DS block
/// (`stage_logits[3]`) for the correspondences the first one kept, `sigmoid(w1)` of the
/// first (`stage_logits[1]`) for the others; for a network that prunes nothing, its last
/// stage's probability.
pub fn inlier_probabilities(stage_logits: &[Vec<f64>], keep: &[Vec<usize>]) -> Vec<f64> {
    let ([_, w1, _, w1_kept], [first, _]) = (stage_logits, keep) else {
        return stage_logits
            .last()
            .map(|l| l.iter().map(|&w| sigmoid(w)).collect())
            .unwrap_or_default();
    };
    let mut p: Vec<f64> = w1.iter().map(|&w| sigmoid(w)).collect();
    for (j, &i) in first.iter().enumerate() {
        p[i] = sigmoid(w1_kept[j]);
    }
    p
}

/// The logistic function, a logit's inlier probability.
fn sigmoid(w: f64) -> f64 {
    1.0 / (1.0 + (-w).exp())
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
    let mut est = match robust_essential(&subset, Guidance::default(), opts) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DeviceLocation;

    /// f64 on Metal is refused with the device named; every other pairing passes.
    #[test]
    fn metal_refuses_f64_and_names_the_device() {
        let refused = precision_on_device(Precision::F64, DeviceLocation::Metal { gpu_id: 1 });
        let message = refused.expect_err("f64 on Metal").to_string();
        assert!(
            message.contains("metal:1") && message.contains("f64"),
            "{message}"
        );
        for location in [DeviceLocation::Cpu, DeviceLocation::Cuda { gpu_id: 0 }] {
            for precision in [Precision::F32, Precision::F64] {
                assert!(
                    precision_on_device(precision, location).is_ok(),
                    "{precision:?} on {location:?}"
                );
            }
        }
        assert!(precision_on_device(Precision::F32, DeviceLocation::Metal { gpu_id: 0 }).is_ok());
    }
}
