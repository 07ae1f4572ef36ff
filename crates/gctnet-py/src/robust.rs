//! `gctnet.robust_essential`, `gctnet.robust_fundamental` and their results: the robust
//! stage on its own (gctnet_geometry's `robust_essential`, `robust_fundamental`).

use gctnet::geometry::GeometryError;
use gctnet::{Guidance, RobustEstimate, RobustFundamental, RobustOptions, SprtPolicy};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays;
use crate::errors::{raise, Kind};

/// The keyword options of the robust stage, by `RobustOptions`' field names.
pub const OPTION_NAMES: [&str; 10] = [
    "sampson_threshold",
    "confidence",
    "min_iterations",
    "max_iterations",
    "seed",
    "local_optimisation",
    "sprt",
    "selection_factor",
    "cheirality",
    "prior_floor",
];

/// `RobustOptions::default()` (E's) with the entries of `options` set; an unknown name
/// or a value of the wrong type is an `InvalidOptionError`, one out of range too (checked
/// by the library).
pub fn options(options: Option<&Bound<'_, PyDict>>) -> PyResult<RobustOptions> {
    options_on(RobustOptions::default(), options)
}

/// As [`options`] on `RobustOptions::fundamental()` (threshold in pixels).
pub fn fundamental_options(options: Option<&Bound<'_, PyDict>>) -> PyResult<RobustOptions> {
    options_on(RobustOptions::fundamental(), options)
}

fn options_on(
    mut opts: RobustOptions,
    options: Option<&Bound<'_, PyDict>>,
) -> PyResult<RobustOptions> {
    let Some(options) = options else {
        return Ok(opts);
    };
    for (key, value) in options.iter() {
        let name: String = key.extract()?;
        let bad_type = |expected: &str| {
            raise(
                Kind::InvalidOption,
                format!("`{name}` = {value}: expected {expected}"),
            )
        };
        let float = || value.extract::<f64>().map_err(|_| bad_type("a number"));
        let count = || {
            value
                .extract::<usize>()
                .map_err(|_| bad_type("a non-negative integer"))
        };
        let flag = || {
            value
                .extract::<bool>()
                .map_err(|_| bad_type("True or False"))
        };
        match name.as_str() {
            "sampson_threshold" => opts.sampson_threshold = float()?,
            "confidence" => opts.confidence = float()?,
            "min_iterations" => opts.min_iterations = count()?,
            "max_iterations" => opts.max_iterations = count()?,
            "seed" => {
                opts.seed = value
                    .extract::<u64>()
                    .map_err(|_| bad_type("a non-negative integer"))?
            }
            "local_optimisation" => opts.local_optimisation = flag()?,
            "sprt" => {
                opts.sprt = value
                    .extract::<String>()
                    .ok()
                    .and_then(|name| SprtPolicy::from_name(&name))
                    .ok_or_else(|| bad_type("\"guided\", \"always\" or \"never\""))?
            }
            "selection_factor" => opts.selection_factor = float()?,
            "cheirality" => opts.cheirality = flag()?,
            "prior_floor" => opts.prior_floor = float()?,
            _ => {
                return Err(raise(
                    Kind::InvalidOption,
                    format!(
                        "unknown robust option `{name}`: expected one of {}",
                        OPTION_NAMES.join(", ")
                    ),
                ))
            }
        }
    }
    opts.check()
        .map_err(|e| raise(Kind::InvalidOption, e.to_string()))?;
    Ok(opts)
}

/// The robust estimate of E and the pose (camera-normalised coordinates).
#[pyclass(name = "RobustEstimate", module = "gctnet", frozen)]
pub struct PyRobustEstimate {
    pub inner: RobustEstimate,
}

#[pymethods]
impl PyRobustEstimate {
    /// The essential matrix `[3, 3]`, unit Frobenius norm, `x2^T E x1 = 0`.
    #[getter]
    fn essential<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arrays::from_matrix3(py, &self.inner.essential)
    }

    /// Per correspondence: squared Sampson error to `essential` within the threshold.
    #[getter]
    fn inlier_mask<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.inner.inlier_mask)
    }

    /// The count of `inlier_mask`.
    #[getter]
    fn num_inliers(&self) -> usize {
        self.inner.num_inliers
    }

    /// Rotation from camera 1 to camera 2 `[3, 3]` (`X2 = R X1 + t`).
    #[getter]
    #[allow(non_snake_case)]
    fn R<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arrays::from_matrix3(py, &self.inner.pose.pose.r)
    }

    /// Unit translation `[3]`.
    #[getter]
    fn t<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        arrays::from_vector3(py, &self.inner.pose.pose.t)
    }

    /// Per correspondence: an inlier in front of both cameras under the pose.
    #[getter]
    fn pose_mask<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.inner.pose.mask)
    }

    /// How many minimal samples were drawn.
    #[getter]
    fn iterations(&self) -> usize {
        self.inner.iterations
    }

    /// MSAC's `sum min(d, threshold^2)` over all correspondences (lower is better).
    #[getter]
    fn score(&self) -> f64 {
        self.inner.score
    }

    fn __repr__(&self) -> String {
        format!(
            "RobustEstimate(num_inliers={}, iterations={}, score={:e})",
            self.inner.num_inliers, self.inner.iterations, self.inner.score
        )
    }
}

/// Robust essential matrix and pose of camera-normalised correspondences `xs` `[N, 4]`
/// (float32 or float64): LO-RANSAC on the five-point solver, without the network.
/// `scores` (one per correspondence, higher first) orders the minimal samples (PROSAC);
/// without, they are drawn uniformly. `inlier_probability` (one per correspondence, in
/// [0, 1]) weights each correspondence's term in the score (guided MSAC, floored at
/// `prior_floor`). Options, with the library's defaults: `sampson_threshold=1e-3`,
/// `confidence=0.9999`, `min_iterations=1000`, `max_iterations=100000`, `seed=0`,
/// `local_optimisation=True`, `sprt="guided"`, `selection_factor=1.15`, `cheirality=True`,
/// `prior_floor=0.1`. Raises `InputError` for unusable input and `GeometryError` when
/// no model is found.
#[pyfunction]
#[pyo3(signature = (xs, scores=None, inlier_probability=None, **options))]
pub fn robust_essential(
    py: Python<'_>,
    xs: &Bound<'_, PyAny>,
    scores: Option<&Bound<'_, PyAny>>,
    inlier_probability: Option<&Bound<'_, PyAny>>,
    options: Option<&Bound<'_, PyDict>>,
) -> PyResult<PyRobustEstimate> {
    let corr = arrays::correspondences(xs, "xs")?;
    let guide = GuidanceArrays::read(scores, inlier_probability, corr.len())?;
    let opts = self::options(options)?;
    let est = py
        .detach(|| gctnet::robust_essential(&corr, guide.guidance(), &opts))
        .map_err(search_error)?;
    Ok(PyRobustEstimate { inner: est })
}

/// The sampling order and the inlier prior of a robust search, read from Python.
struct GuidanceArrays {
    scores: Option<Vec<f64>>,
    prior: Option<Vec<f64>>,
}

impl GuidanceArrays {
    fn read(
        scores: Option<&Bound<'_, PyAny>>,
        inlier_probability: Option<&Bound<'_, PyAny>>,
        n: usize,
    ) -> PyResult<Self> {
        Ok(Self {
            scores: scores.map(|s| arrays::scores(s, n)).transpose()?,
            prior: inlier_probability
                .map(|p| arrays::per_correspondence(p, "inlier_probability", n))
                .transpose()?,
        })
    }

    fn guidance(&self) -> Guidance<'_> {
        let guidance = self
            .scores
            .as_deref()
            .map_or_else(Guidance::default, Guidance::order);
        match &self.prior {
            Some(p) => guidance.with_inlier_probability(p),
            None => guidance,
        }
    }
}

/// A robust search's error as the Python exception it is: unusable input is the
/// caller's error, a search without a model the geometry's.
fn search_error(e: GeometryError) -> PyErr {
    let kind = match e {
        GeometryError::TooFewPoints { .. }
        | GeometryError::LengthMismatch { .. }
        | GeometryError::NonFinite { .. }
        | GeometryError::NotAProbability { .. }
        | GeometryError::NegativeWeight { .. } => Kind::Input,
        GeometryError::InvalidOption { .. } => Kind::InvalidOption,
        _ => Kind::Geometry,
    };
    raise(kind, format!("robust estimation: {e}"))
}

/// The robust fundamental matrix of pixel correspondences.
#[pyclass(name = "RobustFundamental", module = "gctnet", frozen)]
pub struct PyRobustFundamental {
    pub inner: RobustFundamental,
}

#[pymethods]
impl PyRobustFundamental {
    /// The fundamental matrix `[3, 3]` on pixels, rank 2, unit Frobenius norm,
    /// `x2^T F x1 = 0` with `x = (u, v, 1)`.
    #[getter]
    fn fundamental<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arrays::from_matrix3(py, &self.inner.fundamental)
    }

    /// Per correspondence: squared Sampson error to `fundamental` (pixels) within the
    /// threshold.
    #[getter]
    fn inlier_mask<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.inner.inlier_mask)
    }

    /// The count of `inlier_mask`.
    #[getter]
    fn num_inliers(&self) -> usize {
        self.inner.num_inliers
    }

    /// True where the inliers lie on one plane (fewer than 5 % and fewer than 7 off
    /// it): F, and any pose from it, is then not determined by them.
    #[getter]
    fn planar(&self) -> bool {
        self.inner.planar
    }

    /// How many inliers one homography explains.
    #[getter]
    fn plane_inliers(&self) -> usize {
        self.inner.plane_inliers
    }

    /// How many minimal samples were drawn.
    #[getter]
    fn iterations(&self) -> usize {
        self.inner.iterations
    }

    /// MSAC's `sum min(d, threshold^2)` over all correspondences, pixels squared.
    #[getter]
    fn score(&self) -> f64 {
        self.inner.score
    }

    /// `E = K2^T F K1` (unit norm) for the intrinsics `K1`, `K2` (3x3 or
    /// `(fx, fy, cx, cy)`).
    #[allow(non_snake_case)]
    fn essential<'py>(
        &self,
        py: Python<'py>,
        K1: &Bound<'_, PyAny>,
        K2: &Bound<'_, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let (k1, k2) = (arrays::intrinsics(K1, "K1")?, arrays::intrinsics(K2, "K2")?);
        Ok(arrays::from_matrix3(py, &self.inner.essential(&k1, &k2)))
    }

    fn __repr__(&self) -> String {
        format!(
            "RobustFundamental(num_inliers={}, planar={}, iterations={}, score={:e})",
            self.inner.num_inliers,
            if self.inner.planar { "True" } else { "False" },
            self.inner.iterations,
            self.inner.score
        )
    }
}

/// Robust fundamental matrix of pixel correspondences `px` `[N, 4]` (rows
/// `(u1, v1, u2, v2)`): LO-RANSAC on the seven-point solver with DEGENSAC's plane test,
/// without the network. `scores` and `inlier_probability` guide the search as for
/// `robust_essential`. Options as for `robust_essential`, with `sampson_threshold=1.0`
/// in pixels, `sprt="always"` and `selection_factor=1.0` by default. Raises `InputError` for unusable input and `GeometryError`
/// when no model is found (exactly planar input among them).
#[pyfunction]
#[pyo3(signature = (px, scores=None, inlier_probability=None, **options))]
pub fn robust_fundamental(
    py: Python<'_>,
    px: &Bound<'_, PyAny>,
    scores: Option<&Bound<'_, PyAny>>,
    inlier_probability: Option<&Bound<'_, PyAny>>,
    options: Option<&Bound<'_, PyDict>>,
) -> PyResult<PyRobustFundamental> {
    let corr = arrays::correspondences(px, "px")?;
    let guide = GuidanceArrays::read(scores, inlier_probability, corr.len())?;
    let opts = fundamental_options(options)?;
    let est = py
        .detach(|| gctnet::robust_fundamental(&corr, guide.guidance(), &opts))
        .map_err(search_error)?;
    Ok(PyRobustFundamental { inner: est })
}
