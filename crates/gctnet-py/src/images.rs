//! `gctnet.match_images`: SIFT in both images, nearest-neighbour matches, then the
//! pruner on them (the library's `Pruner::prune_images`).

use std::path::PathBuf;
use std::sync::OnceLock;

use gctnet::geometry::Intrinsics;
use gctnet::matching::{self, GrayImage, Keypoint, MatchOptions};
use gctnet::{EpipolarModel, Pruner, WithSideChannels};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2};
use pyo3::prelude::*;

use crate::arrays;
use crate::errors::OrRaise;
use crate::pruner::{PyPruned, PyPruner};

/// The pruner `match_images` uses when given none: the bundled weights with every
/// default, built at the first call.
static DEFAULT_PRUNER: OnceLock<Pruner> = OnceLock::new();

fn default_pruner() -> PyResult<&'static Pruner> {
    if let Some(p) = DEFAULT_PRUNER.get() {
        return Ok(p);
    }
    let built = Pruner::builder().build().or_raise()?;
    Ok(DEFAULT_PRUNER.get_or_init(|| built))
}

/// Matches between two images and the pruner's decisions on them.
#[pyclass(name = "ImageMatches", module = "gctnet", frozen)]
pub struct PyImageMatches {
    matches: matching::ImageMatches,
    intrinsics: [Intrinsics; 2],
    guessed: bool,
    pruned: Py<PyPruned>,
}

fn keypoint_array<'py>(py: Python<'py>, kps: &[Keypoint]) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((kps.len(), 5), |(i, j)| {
        let k = &kps[i];
        [k.x, k.y, k.size, k.angle, k.response][j]
    })
    .into_pyarray(py)
}

#[pymethods]
impl PyImageMatches {
    /// The matches in pixels `[M, 4]`, rows `(u1, v1, u2, v2)`.
    #[getter]
    fn pixels<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arrays::from_rows(py, &self.matches.pixels())
    }

    /// The matches in camera-normalised coordinates `[M, 4]` (what was pruned).
    #[getter]
    fn xs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let corr = gctnet::geometry::normalize_correspondences(
            &self.matches.pixels(),
            &self.intrinsics[0],
            &self.intrinsics[1],
        );
        arrays::from_rows(py, &corr)
    }

    /// `[M, 2]`: keypoint `i` of image 1 matches keypoint `j` of image 2.
    #[getter]
    fn matches<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let m = &self.matches.matches;
        Array2::from_shape_fn((m.len(), 2), |(i, j)| m[i][j] as i64).into_pyarray(py)
    }

    /// Descriptor distance of each match `[M]`.
    #[getter]
    fn distances<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        PyArray1::from_slice(py, &self.matches.distances)
    }

    /// Each match's descriptor distance over the second-nearest's `[M]` (Lowe's ratio).
    #[getter]
    fn ratios<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        PyArray1::from_slice(py, &self.matches.ratios)
    }

    /// Whether each match is mutual `[M]`: also the nearest neighbour the other way.
    #[getter]
    fn mutual<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.matches.mutual)
    }

    /// Keypoints of image 1 `[K1, 5]`: `(x, y, size, angle, response)`, strongest first.
    #[getter]
    fn keypoints1<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        keypoint_array(py, &self.matches.keypoints1)
    }

    /// Keypoints of image 2 `[K2, 5]`.
    #[getter]
    fn keypoints2<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        keypoint_array(py, &self.matches.keypoints2)
    }

    /// The intrinsics used for image 1 `[3, 3]` (given or guessed).
    #[getter]
    #[allow(non_snake_case)]
    fn K1<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arrays::from_matrix3(py, &self.intrinsics[0].to_matrix())
    }

    /// The intrinsics used for image 2 `[3, 3]`.
    #[getter]
    #[allow(non_snake_case)]
    fn K2<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arrays::from_matrix3(py, &self.intrinsics[1].to_matrix())
    }

    /// True when no intrinsics were given and both were guessed (focal 1.2 x the larger
    /// side, principal point at the centre): the pose is then only as good as the guess.
    #[getter]
    fn intrinsics_guessed(&self) -> bool {
        self.guessed
    }

    /// The pruner's decisions, one per match (`Pruned`).
    #[getter]
    fn pruned(&self, py: Python<'_>) -> Py<PyPruned> {
        self.pruned.clone_ref(py)
    }

    fn __len__(&self) -> usize {
        self.matches.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "ImageMatches(matches={}, num_inliers={}, intrinsics_guessed={})",
            self.matches.len(),
            self.pruned.get().inner.num_inliers(),
            self.guessed
        )
    }
}

/// Detects SIFT keypoints in two images (PNG or JPEG), matches them by nearest
/// neighbour and prunes the matches, as `gct-infer match` does. `K1`, `K2`: 3x3
/// intrinsics or `(fx, fy, cx, cy)`; without them both are guessed (focal 1.2 x the
/// larger side) and `intrinsics_guessed` says so. `model`: "essential" (E and the pose,
/// the default with intrinsics) or "fundamental" (F of the pixels, the default without:
/// `pruned.fundamental`; E and the pose then come from the guess). `pruner`: a `Pruner`
/// (default: the bundled weights with every default). `ratio`: Lowe's ratio test (None:
/// none, as the network was trained).
#[pyfunction]
#[pyo3(signature = (path1, path2, K1=None, K2=None, *, model=None, pruner=None, max_keypoints=2000, ratio=None, contrast_threshold=1e-5, upsample=true))]
#[allow(non_snake_case, clippy::too_many_arguments)]
pub fn match_images(
    py: Python<'_>,
    path1: PathBuf,
    path2: PathBuf,
    K1: Option<&Bound<'_, PyAny>>,
    K2: Option<&Bound<'_, PyAny>>,
    model: Option<&str>,
    pruner: Option<&Bound<'_, PyPruner>>,
    max_keypoints: usize,
    ratio: Option<f32>,
    contrast_threshold: f64,
    upsample: bool,
) -> PyResult<PyImageMatches> {
    let given = match (K1, K2) {
        (Some(a), Some(b)) => Some([arrays::intrinsics(a, "K1")?, arrays::intrinsics(b, "K2")?]),
        (None, None) => None,
        _ => {
            return Err(crate::errors::raise(
                crate::errors::Kind::InvalidOption,
                "K1 and K2 go together: give both, or neither to guess both",
            ))
        }
    };
    let model = match model {
        Some(name) => name.parse::<EpipolarModel>().or_raise()?,
        None if given.is_some() => EpipolarModel::Essential,
        None => EpipolarModel::Fundamental,
    };
    let options = MatchOptions {
        max_keypoints,
        ratio,
        contrast_threshold,
        upsample,
    };
    let pruner: &Pruner = match pruner {
        Some(p) => &p.get().inner,
        None => default_pruner()?,
    };
    let (matches, intrinsics, pruned) = py
        .detach(|| -> gctnet::Result<_> {
            let img1 = GrayImage::open(&path1)?;
            let img2 = GrayImage::open(&path2)?;
            let k = given.unwrap_or_else(|| {
                [
                    matching::guess_intrinsics(img1.width(), img1.height()),
                    matching::guess_intrinsics(img2.width(), img2.height()),
                ]
            });
            let (matches, pruned) = match model {
                EpipolarModel::Fundamental => {
                    let matches = matching::detect_and_match(&img1, &img2, &options)?;
                    // A checkpoint with side channels reads each match's ratio and
                    // mutual check.
                    let sides =
                        matches.side_channels(pruner.network().architecture().side_channels())?;
                    let pixels = matches.pixels();
                    let with_sides = WithSideChannels::new(&pixels[..], &sides);
                    let pruned = pruner.prune_fundamental(&with_sides, &k[0], &k[1], None)?;
                    (matches, pruned)
                }
                _ => pruner.prune_images(&img1, &img2, &k[0], &k[1], &options)?,
            };
            Ok((matches, k, pruned))
        })
        .or_raise()?;
    Ok(PyImageMatches {
        matches,
        intrinsics,
        guessed: given.is_none(),
        pruned: Py::new(py, PyPruned { inner: pruned })?,
    })
}
