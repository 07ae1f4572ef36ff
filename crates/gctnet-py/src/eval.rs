//! Evaluation sets and `gct-infer eval`'s metrics (`gctnet::dataset`, `gctnet::eval`),
//! for pipelines that prune outside one process (`gctnet.ray`).

use std::path::PathBuf;
use std::sync::Mutex;

use gctnet::dataset::{self, Dataset};
use gctnet::eval::{summarise as summarise_records, Method, PairRecord};
use gctnet::geometry::{pose_error as pose_error_of, precision_recall_f1 as prf_of, Pose, Prf};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays;
use crate::errors::{raise, Kind, OrRaise};

/// An evaluation set with ground truth, read one pair at a time: an OANet-format HDF5
/// file (`yfcc-sift-2000-test.hdf5`, ...) or a directory of `.npz` pairs (`xs`, `R`,
/// `t`, `labels` or `ys`), as `gct-infer eval` reads them. `len(d)` pairs;
/// `d[i]` or `d.read(i)` reads pair `i`. Safe to share between threads (reads take turns).
#[pyclass(name = "Dataset", module = "gctnet", frozen)]
pub struct PyDataset {
    inner: Mutex<Dataset>,
    path: PathBuf,
    len: usize,
}

#[pymethods]
impl PyDataset {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let inner = py.detach(|| Dataset::open(&path)).or_raise()?;
        let len = inner.len();
        Ok(Self {
            inner: Mutex::new(inner),
            path,
            len,
        })
    }

    fn __len__(&self) -> usize {
        self.len
    }

    /// Pair `index` (`0 <= index < len`), or a `DatasetError` naming the file, group
    /// and pair when it is malformed.
    fn read(&self, py: Python<'_>, index: usize) -> PyResult<PyPair> {
        if index >= self.len {
            return Err(pyo3::exceptions::PyIndexError::new_err(format!(
                "pair {index} of a set of {} pairs",
                self.len
            )));
        }
        let pair = py
            .detach(|| {
                let mut data = self.inner.lock().unwrap_or_else(|e| e.into_inner());
                data.read(index)
            })
            .or_raise()?;
        Ok(PyPair { inner: pair })
    }

    fn __getitem__(&self, py: Python<'_>, index: isize) -> PyResult<PyPair> {
        let i = if index < 0 {
            index + self.len as isize
        } else {
            index
        };
        self.read(py, usize::try_from(i).unwrap_or(usize::MAX))
    }

    /// The file or directory opened.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    fn __repr__(&self) -> String {
        format!("Dataset({:?}, pairs={})", self.path, self.len)
    }
}

/// One pair of an evaluation set.
/// `(K1, K2)` as NumPy arrays.
type CameraPair<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>);

#[pyclass(name = "Pair", module = "gctnet", frozen)]
pub struct PyPair {
    inner: dataset::Pair,
}

#[pymethods]
impl PyPair {
    /// Its name: the dataset name in the HDF5 groups, the file stem in a directory.
    #[getter]
    fn name(&self) -> &str {
        &self.inner.name
    }

    /// The file it came from.
    #[getter]
    fn file(&self) -> PathBuf {
        self.inner.file.clone()
    }

    /// Putative matches `[N, 4]`, camera-normalised.
    #[getter]
    fn xs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arrays::from_rows(py, &self.inner.correspondences)
    }

    /// Ground-truth inliers `[N]` (symmetric epipolar distance below 1e-4).
    #[getter]
    fn labels<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.inner.labels)
    }

    /// The true rotation `[3, 3]`, `X2 = R X1 + t`.
    #[getter]
    #[allow(non_snake_case)]
    fn R<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        arrays::from_matrix3(py, &self.inner.gt.r)
    }

    /// The true translation `[3]`, as stored.
    #[getter]
    fn t<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        arrays::from_vector3(py, &self.inner.gt.t)
    }

    /// The cameras' intrinsics `(K1, K2)` as 3x3 arrays where the pair holds them
    /// (`.npz` `K1`, `K2`; HDF5 camera groups), None otherwise.
    #[getter]
    #[allow(non_snake_case)]
    fn K<'py>(&self, py: Python<'py>) -> Option<CameraPair<'py>> {
        self.inner.intrinsics.map(|(k1, k2)| {
            (
                arrays::from_matrix3(py, &k1.to_matrix()),
                arrays::from_matrix3(py, &k2.to_matrix()),
            )
        })
    }

    fn __len__(&self) -> usize {
        self.inner.correspondences.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "Pair({:?}, n={})",
            self.inner.name,
            self.inner.correspondences.len()
        )
    }
}

/// `(err_q, err_t)` in radians, as the authors' evaluation computes them: the rotation
/// angle of `R_gt^T R` (through the quaternions) and the angle between the translation
/// directions (unsigned). NaN where a translation is zero.
#[pyfunction]
#[allow(non_snake_case)]
pub fn pose_error(
    R: &Bound<'_, PyAny>,
    t: &Bound<'_, PyAny>,
    R_gt: &Bound<'_, PyAny>,
    t_gt: &Bound<'_, PyAny>,
) -> PyResult<(f64, f64)> {
    let est = Pose {
        r: arrays::matrix3(R, "R")?,
        t: arrays::vector3(t, "t")?,
    };
    let gt = Pose {
        r: arrays::matrix3(R_gt, "R_gt")?,
        t: arrays::vector3(t_gt, "t_gt")?,
    };
    Ok(pose_error_of(&est, &gt))
}

/// `(precision, recall, f1)` of predicted inliers against labels (bool arrays `[N]`).
#[pyfunction]
pub fn precision_recall_f1(
    predicted: &Bound<'_, PyAny>,
    labels: &Bound<'_, PyAny>,
) -> PyResult<(f64, f64, f64)> {
    let p = arrays::mask(predicted, "predicted")?;
    let l = arrays::mask(labels, "labels")?;
    if p.len() != l.len() {
        return Err(raise(
            Kind::Input,
            format!("{} predictions for {} labels", p.len(), l.len()),
        ));
    }
    let prf = prf_of(&p, &l);
    Ok((prf.precision, prf.recall, prf.f1))
}

fn column(values: &Bound<'_, PyAny>, what: &str, n: usize) -> PyResult<Vec<f64>> {
    let v = arrays::floats(values, what)?;
    if v.len() != n {
        return Err(raise(
            Kind::Input,
            format!("{what}: {} values for {n} pairs (one per pair)", v.len()),
        ));
    }
    Ok(v)
}

/// `gct-infer eval`'s metrics over per-pair results: the paper's mAP@5/10/20, the
/// exact AUC@5/10/20, mean inlier precision, recall and F1, the median errors
/// (degrees), failures and the mean time. `err_q`, `err_t`: radians per pair, a failed
/// pair's as `pose_error` gives none (pi and pi/2, `FAILED_POSE_ERROR`). Returns a dict
/// with the keys of `gct-infer eval --json`.
#[pyfunction]
#[pyo3(signature = (err_q, err_t, *, failed=None, precision=None, recall=None, f1=None, ms=None))]
#[allow(clippy::too_many_arguments)]
pub fn summarise<'py>(
    py: Python<'py>,
    err_q: &Bound<'py, PyAny>,
    err_t: &Bound<'py, PyAny>,
    failed: Option<&Bound<'py, PyAny>>,
    precision: Option<&Bound<'py, PyAny>>,
    recall: Option<&Bound<'py, PyAny>>,
    f1: Option<&Bound<'py, PyAny>>,
    ms: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let q = arrays::floats(err_q, "err_q")?;
    let n = q.len();
    if n == 0 {
        return Err(raise(Kind::Input, "summarise: no pairs"));
    }
    let t = column(err_t, "err_t", n)?;
    let optional = |v: Option<&Bound<'py, PyAny>>, what: &str| -> PyResult<Vec<f64>> {
        match v {
            Some(v) => column(v, what, n),
            None => Ok(vec![0.0; n]),
        }
    };
    let failed = match failed {
        Some(f) => arrays::mask(f, "failed")?,
        None => vec![false; n],
    };
    if failed.len() != n {
        return Err(raise(
            Kind::Input,
            format!("failed: expected {n} values, one per pair"),
        ));
    }
    let (p, r, f, m) = (
        optional(precision, "precision")?,
        optional(recall, "recall")?,
        optional(f1, "f1")?,
        optional(ms, "ms")?,
    );
    let records: Vec<PairRecord> = (0..n)
        .map(|i| PairRecord {
            method: Method::NetworkRobust,
            seed: 0,
            err_q: q[i],
            err_t: t[i],
            failed: failed[i],
            prf: Prf {
                precision: p[i],
                recall: r[i],
                f1: f[i],
            },
            n: 0,
            labelled: 0,
            predicted: 0,
            ms: m[i],
        })
        .collect();
    let summary = summarise_records(&records);
    let out = PyDict::new(py);
    for (key, value) in summary.fields() {
        out.set_item(key, value)?;
    }
    out.set_item("pairs", n)?;
    Ok(out)
}
