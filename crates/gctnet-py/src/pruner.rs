//! `gctnet.Pruner` and `gctnet.Pruned`: the library's `Pruner` built once, called from any
//! Python thread with the GIL released.

use std::path::PathBuf;

use gctnet::model::Bf16Kernel;
use gctnet::{Backend, Intrinsics, PoseFrom, Precision, Pruned, Pruner, Weights, WithSideChannels};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyTuple};

use crate::arrays;
use crate::errors::{raise, Kind, OrRaise};
use crate::robust::{self, PyRobustEstimate, PyRobustFundamental};

/// The pose methods by their command-line names (`gct-infer --pose`).
const POSE_NAMES: &str = "robust, prefiltered, evaluation or inliers";

fn pose_from(name: &str, robust: gctnet::RobustOptions) -> PyResult<PoseFrom> {
    match name {
        "robust" => Ok(PoseFrom::Robust(robust)),
        "prefiltered" => Ok(PoseFrom::RobustPrefiltered(robust)),
        "evaluation" => Ok(PoseFrom::Evaluation),
        "inliers" => Ok(PoseFrom::Inliers),
        _ => Err(raise(
            Kind::InvalidOption,
            format!("unknown pose `{name}`: expected {POSE_NAMES}"),
        )),
    }
}

fn pose_name(pose_from: &PoseFrom) -> &'static str {
    match pose_from {
        PoseFrom::Robust(_) => "robust",
        PoseFrom::RobustPrefiltered(_) => "prefiltered",
        PoseFrom::Evaluation => "evaluation",
        PoseFrom::Inliers => "inliers",
        _ => "other",
    }
}

fn bf16_kernel(name: &str) -> PyResult<Bf16Kernel> {
    Bf16Kernel::from_name(name).ok_or_else(|| {
        raise(
            Kind::InvalidOption,
            format!("unknown bf16 kernel `{name}`: expected amx, avx512-bf16 or emulated"),
        )
    })
}

/// GCT-Net, loaded once: prunes putative matches and estimates E and the relative pose.
///
/// weights: a converted safetensors file (str or path) or its contents (bytes); None
///     for the bundled demonstration weights.
/// backend: "fused" (the fused CPU engine, fastest on a CPU), "candle" (the candle graph
///     on the CPU) or "candle:DEVICE" (cuda, cuda:N, metal, in builds that have them).
/// precision: "f32", "f64" (comparable with a float64 PyTorch run to about 1e-9),
///     "bf16" or "bf16x3" (fused engine; AMX where the CPU has it, else AVX512-BF16,
///     else emulated).
/// threads: the size of this pruner's own thread pool; None shares one pool of as many
///     threads as the machine runs.
/// pose: "robust" (robust five-point estimation on all matches, samples drawn in the
///     network's order; the default), "prefiltered" (the authors' "with RANSAC":
///     uniform robust estimation on the network's inliers), "evaluation" (the network's
///     E decomposed as the authors' evaluation does) or "inliers" (the network's E on
///     all of its inliers).
/// epipolar_threshold: the network's inlier decision on the symmetric epipolar distance.
/// robust: a dict of robust options (the keywords of `robust_essential`).
/// bf16_kernel: "amx", "avx512-bf16" or "emulated" for the bf16 precisions (default: the
///     best one this CPU runs).
///
/// One Pruner may be shared by several Python threads: calls release the GIL and run
/// concurrently. Errors are `gctnet.errors` exceptions with the library's messages.
#[pyclass(name = "Pruner", module = "gctnet", frozen)]
pub struct PyPruner {
    pub inner: Pruner,
    backend: String,
}

#[pymethods]
impl PyPruner {
    #[new]
    #[pyo3(signature = (weights=None, backend="fused", precision="f32", threads=None, *, pose="robust", epipolar_threshold=1e-4, robust=None, fundamental=None, bf16_kernel=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        weights: Option<&Bound<'_, PyAny>>,
        backend: &str,
        precision: &str,
        threads: Option<usize>,
        pose: &str,
        epipolar_threshold: f64,
        robust: Option<&Bound<'_, PyDict>>,
        fundamental: Option<&Bound<'_, PyDict>>,
        bf16_kernel: Option<&str>,
    ) -> PyResult<Self> {
        let robust = robust::options(robust)?;
        let mut builder = Pruner::builder()
            .backend(backend.parse::<Backend>().or_raise()?)
            .precision(precision.parse::<Precision>().or_raise()?)
            .pose(pose_from(pose, robust)?)
            .fundamental_options(robust::fundamental_options(fundamental)?)
            .epipolar_threshold(epipolar_threshold);
        if let Some(w) = weights {
            builder = match w.cast::<PyBytes>() {
                Ok(bytes) => builder.weights(
                    Weights::from_bytes(bytes.as_bytes().to_vec(), "<weights given as bytes>")
                        .or_raise()?,
                ),
                Err(_) => builder.weights_file(w.extract::<PathBuf>().map_err(|_| {
                    raise(
                        Kind::InvalidOption,
                        format!("weights: expected a path, bytes or None, got {w}"),
                    )
                })?),
            };
        }
        if let Some(n) = threads {
            builder = builder.threads(n);
        }
        if let Some(kernel) = bf16_kernel {
            builder = builder.bf16_kernel(self::bf16_kernel(kernel)?);
        }
        let inner = py.detach(|| builder.build()).or_raise()?;
        Ok(Self {
            inner,
            backend: backend.to_string(),
        })
    }

    /// Prunes one pair's matches `xs` `[N, 4]` (float32 or float64, rows
    /// `(x1, y1, x2, y2)` in camera-normalised coordinates). `scores` (one per match,
    /// higher = more likely an inlier, e.g. a matcher's confidence) orders the robust
    /// stage's samples in place of the network's; pose "robust" only. `sides` `[N, S]`:
    /// each match's side channels, for a checkpoint that reads them (OANet's ratio test,
    /// then mutual check).
    #[pyo3(signature = (xs, scores=None, sides=None))]
    fn prune(
        &self,
        py: Python<'_>,
        xs: &Bound<'_, PyAny>,
        scores: Option<&Bound<'_, PyAny>>,
        sides: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyPruned> {
        let corr = arrays::correspondences(xs, "xs")?;
        let sides = sides
            .map(|s| arrays::side_channels(s, corr.len()))
            .transpose()?
            .unwrap_or_default();
        self.prune_rows(py, corr, scores, &sides)
    }

    /// `prune` on matches in pixels `px` `[N, 4]`, normalised with each image's
    /// intrinsics: `K1`, `K2` as 3x3 matrices (no skew) or `(fx, fy, cx, cy)`.
    #[pyo3(signature = (px, K1, K2, scores=None))]
    #[allow(non_snake_case)]
    fn prune_pixels(
        &self,
        py: Python<'_>,
        px: &Bound<'_, PyAny>,
        K1: &Bound<'_, PyAny>,
        K2: &Bound<'_, PyAny>,
        scores: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyPruned> {
        let px = arrays::correspondences(px, "px")?;
        let k1 = arrays::intrinsics(K1, "K1")?;
        let k2 = arrays::intrinsics(K2, "K2")?;
        let corr = gctnet::geometry::normalize_correspondences(&px, &k1, &k2);
        self.prune_rows(py, corr, scores, &[])
    }

    /// Prunes pixel matches `px` `[N, 4]` of uncalibrated images and estimates their
    /// fundamental matrix (robust, in pixels, guided by the network). `K1`, `K2` (3x3 or
    /// `(fx, fy, cx, cy)`), where known, normalise the network's input and give
    /// `E = K2^T F K1` and the pose; without them both are guessed from the points'
    /// extent (focal 1.2 x the larger side), which only the network's input and the
    /// guessed E and pose depend on, not F. `scores` orders the samples in place of the
    /// network's. The result's `fundamental` holds F, its inliers and the planar flag.
    #[pyo3(signature = (px, K1=None, K2=None, scores=None))]
    #[allow(non_snake_case)]
    fn prune_fundamental(
        &self,
        py: Python<'_>,
        px: &Bound<'_, PyAny>,
        K1: Option<&Bound<'_, PyAny>>,
        K2: Option<&Bound<'_, PyAny>>,
        scores: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyPruned> {
        let px = arrays::correspondences(px, "px")?;
        let camera = |k: Option<&Bound<'_, PyAny>>, what: &str, offset: usize| match k {
            Some(k) => arrays::intrinsics(k, what),
            None => Ok(Intrinsics::guess_for_points(
                px.iter().map(|p| [p[offset], p[offset + 1]]),
            )),
        };
        if K1.is_some() != K2.is_some() {
            return Err(raise(
                Kind::InvalidOption,
                "K1 and K2: give both or neither".to_string(),
            ));
        }
        let (k1, k2) = (camera(K1, "K1", 0)?, camera(K2, "K2", 2)?);
        let scores = scores.map(|s| arrays::scores(s, px.len())).transpose()?;
        let inner = py
            .detach(|| {
                self.inner
                    .prune_fundamental(&px, &k1, &k2, scores.as_deref())
            })
            .or_raise()?;
        Ok(PyPruned { inner })
    }

    /// Prunes several pairs: a `[B, N, 4]` array (one batched forward pass), or a list
    /// of `[N_i, 4]` arrays (one pass when all N_i are equal, pair by pair otherwise).
    /// Returns one `Pruned` per pair, in order; the results equal `prune`'s.
    fn prune_batch(&self, py: Python<'_>, pairs: &Bound<'_, PyAny>) -> PyResult<Vec<PyPruned>> {
        let pairs = arrays::batch(pairs)?;
        let same_size = pairs.windows(2).all(|w| w[0].len() == w[1].len());
        let pruned = py
            .detach(|| {
                if same_size {
                    self.inner.prune_batch(&pairs)
                } else {
                    pairs.iter().map(|p| self.inner.prune(p)).collect()
                }
            })
            .or_raise()?;
        Ok(pruned.into_iter().map(|inner| PyPruned { inner }).collect())
    }

    /// The precision the network computes in: "f32", "f64", "bf16" or "bf16x3".
    #[getter]
    fn precision(&self) -> &'static str {
        self.inner.precision().name()
    }

    /// The backend, as given.
    #[getter]
    fn backend(&self) -> &str {
        &self.backend
    }

    /// The threads of this pruner's own pool (None: the shared pool).
    #[getter]
    fn threads(&self) -> Option<usize> {
        self.inner.threads()
    }

    /// The pose method: "robust", "prefiltered", "evaluation" or "inliers".
    #[getter]
    fn pose(&self) -> &'static str {
        pose_name(&self.inner.options().pose_from)
    }

    /// The network's inlier threshold on the symmetric epipolar distance.
    #[getter]
    fn epipolar_threshold(&self) -> f64 {
        self.inner.options().epipolar_threshold
    }

    /// The kernel of the bf16 matrix products ("amx", "avx512-bf16" or "emulated"); None
    /// in f32 and f64.
    #[getter]
    fn bf16_kernel(&self) -> Option<&'static str> {
        self.inner.bf16_kernel().map(Bf16Kernel::name)
    }

    /// The fewest matches the network accepts.
    #[getter]
    fn min_points(&self) -> usize {
        self.inner.min_points()
    }

    fn __repr__(&self) -> String {
        format!(
            "Pruner(backend={:?}, precision={:?}, threads={}, pose={:?})",
            self.backend,
            self.precision(),
            self.threads()
                .map_or_else(|| "None".to_string(), |n| n.to_string()),
            self.pose()
        )
    }
}

impl PyPruner {
    fn prune_rows(
        &self,
        py: Python<'_>,
        corr: Vec<gctnet::geometry::Correspondence>,
        scores: Option<&Bound<'_, PyAny>>,
        sides: &[f64],
    ) -> PyResult<PyPruned> {
        let scores = scores.map(|s| arrays::scores(s, corr.len())).transpose()?;
        let matches = WithSideChannels::new(&corr[..], sides);
        let pruned = py
            .detach(|| match &scores {
                Some(s) => self.inner.prune_with_scores(&matches, s),
                None => self.inner.prune(&matches),
            })
            .or_raise()?;
        Ok(PyPruned { inner: pruned })
    }
}

/// The outcome for one pair: the network's outputs, its decisions, and the pose of the
/// pruner's pose method. Arrays are new NumPy arrays (float64, int64, bool), in the
/// input's order unless said otherwise.
#[pyclass(name = "Pruned", module = "gctnet", frozen)]
pub struct PyPruned {
    pub inner: Pruned,
}

#[pymethods]
impl PyPruned {
    /// Every stage's logits. GCT-Net: `(ds_0.w0, ds_0.w1, ds_1.w0, ds_1.w1)`, the first
    /// two in input order `[N]`, the last two in the order of `keep[0]` `[N/2]`. OANet:
    /// one `[N]` per stage, the last its inlier score.
    #[getter]
    fn logits<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        let l = &self.inner.network.logits;
        PyTuple::new(py, l.iter().map(|v| PyArray1::from_slice(py, v)))
    }

    /// GCT-Net's `ds_0.w0`, per match; `None` for OANet (see `logits`).
    #[getter]
    fn w0<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.inner.network.w0().map(|w| PyArray1::from_slice(py, w))
    }

    /// GCT-Net's `ds_0.w1`, per match; `None` for OANet.
    #[getter]
    fn w1<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.inner.network.w1().map(|w| PyArray1::from_slice(py, w))
    }

    /// The kept indices of each DS block `(keep_0 [N/2], keep_1 [N/4])` (`keep_1`
    /// indexes `keep_0`); empty for OANet, which keeps every match.
    #[getter]
    fn keep<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        let k = &self.inner.network.keep;
        PyTuple::new(py, k.iter().map(|v| arrays::from_indices(py, v)))
    }

    /// The matches that reached the eight-point step, as input indices.
    #[getter]
    fn final_kept<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        arrays::from_indices(py, &self.inner.network.final_kept())
    }

    /// The inlier probability per match: the sigmoid of the latest logit that scores
    /// every match (GCT-Net: `ds_0.w1`; OANet: its last stage).
    #[getter]
    fn probability<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.network.probability)
    }

    /// The order in which the guided robust stage draws samples (higher first).
    #[getter]
    fn sampling_scores<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.network.sampling_scores())
    }

    /// The inlier prior of the guided robust stage: each match's inlier probability at
    /// the latest stage that saw it.
    #[getter]
    fn inlier_probabilities<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.network.inlier_probabilities())
    }

    /// The network's E `[3, 3]` (weighted eight-point); None where the head gave every
    /// match it saw zero weight.
    #[getter]
    fn network_essential<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.inner
            .network
            .essential
            .as_ref()
            .map(|e| arrays::from_matrix3(py, e))
    }

    /// Symmetric epipolar distance of each match to the network's E (None without one).
    #[getter]
    fn epipolar_distance<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.inner
            .network
            .epipolar_distance
            .as_ref()
            .map(|d| PyArray1::from_slice(py, d))
    }

    /// The network's decision: epipolar distance below `epipolar_threshold`.
    #[getter]
    fn network_inlier_mask<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.inner.network.inlier_mask)
    }

    /// E of the pose method `[3, 3]` (the robust one under "robust" and "prefiltered",
    /// the network's otherwise); None when there is none.
    #[getter]
    fn essential<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.inner.essential().map(|e| arrays::from_matrix3(py, &e))
    }

    /// Inliers by the pose method, per match.
    #[getter]
    fn inlier_mask<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_vec(py, self.inner.inlier_mask())
    }

    /// The indices of `inlier_mask`, ascending.
    #[getter]
    fn inliers<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        arrays::from_indices(py, &self.inner.inliers())
    }

    /// The count of `inlier_mask`.
    #[getter]
    fn num_inliers(&self) -> usize {
        self.inner.num_inliers()
    }

    /// Rotation from camera 1 to camera 2 `[3, 3]` (`X2 = R X1 + t`); None without a
    /// pose.
    #[getter]
    #[allow(non_snake_case)]
    fn R<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.inner
            .pose()
            .map(|p| arrays::from_matrix3(py, &p.pose.r))
    }

    /// Unit translation `[3]`; None without a pose.
    #[getter]
    fn t<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.inner
            .pose()
            .map(|p| arrays::from_vector3(py, &p.pose.t))
    }

    /// Over the matches the pose used: in front of both cameras; None without a pose.
    #[getter]
    fn pose_mask<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<bool>>> {
        self.inner.pose().map(|p| PyArray1::from_slice(py, &p.mask))
    }

    /// The robust estimate (E, inliers, pose, iterations, score) under a robust pose
    /// method; None otherwise, or where "prefiltered" found none.
    #[getter]
    fn robust(&self) -> Option<PyRobustEstimate> {
        self.inner
            .robust
            .clone()
            .map(|inner| PyRobustEstimate { inner })
    }

    /// The pose method: "robust", "prefiltered", "evaluation" or "inliers"; "fundamental"
    /// for `prune_fundamental`.
    #[getter]
    fn pose_from(&self) -> &'static str {
        match self.inner.fundamental {
            Some(_) => "fundamental",
            None => pose_name(&self.inner.pose_from),
        }
    }

    /// "essential", or "fundamental" for `prune_fundamental`.
    #[getter]
    fn model(&self) -> &'static str {
        self.inner.model().name()
    }

    /// The robust fundamental matrix (F in pixels, inliers, planar flag, iterations,
    /// score) from `prune_fundamental`; None otherwise.
    #[getter]
    fn fundamental(&self) -> Option<PyRobustFundamental> {
        self.inner
            .fundamental
            .as_ref()
            .map(|f| PyRobustFundamental {
                inner: f.estimate.clone(),
            })
    }

    /// The network's own F in pixels `[3, 3]`, for a checkpoint trained in
    /// fundamental-matrix mode under `prune_fundamental`; None otherwise.
    #[getter]
    fn network_fundamental<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.inner
            .fundamental
            .as_ref()
            .and_then(|f| f.network)
            .map(|m| arrays::from_matrix3(py, &m))
    }

    fn __len__(&self) -> usize {
        self.inner.network.inlier_mask.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "Pruned(n={}, num_inliers={}, pose_from={:?}, pose={})",
            self.__len__(),
            self.inner.num_inliers(),
            self.pose_from(),
            if self.inner.pose().is_some() {
                "found"
            } else {
                "None"
            }
        )
    }
}
