//! Directories of `.npz` pairs: `xs [N, 4]`, `R [3, 3]`, `t [3]`, and `labels [N]`
//! (bool) or `ys [N]` (ground-truth symmetric epipolar distance); optionally the
//! intrinsics `K1`, `K2` `[3, 3]`. Files are taken in name order; each is read only when
//! its pair is asked for.

use std::path::{Path, PathBuf};

use super::{correspondence_count, labels_from_distances, squeezed_eq, Pair, RawPair};
use crate::error::{DatasetError, DatasetErrorKind};
use crate::io::{read_npz, Array, ArrayData};

/// A directory of `.npz` pairs.
#[derive(Debug, Clone)]
pub struct NpzDir {
    path: PathBuf,
    files: Vec<PathBuf>,
}

impl NpzDir {
    /// Lists the `.npz` files of a directory (sorted by name); it must hold at least one.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let path = path.as_ref();
        let fail = |reason: String| {
            DatasetError::new(path, None, None, DatasetErrorKind::Unreadable, reason)
        };
        let mut files: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(|e| fail(format!("cannot list the directory: {e}")))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|f| f.is_file() && f.extension().is_some_and(|x| x == "npz"))
            .collect();
        if files.is_empty() {
            return Err(fail("no .npz files in this directory".to_owned()));
        }
        files.sort();
        Ok(Self {
            path: path.to_path_buf(),
            files,
        })
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// How many pairs (files) there are.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    /// Whether there are none (never, once opened).
    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }

    /// The pair files, in evaluation order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// Reads the pair in file `index`.
    pub fn read(&self, index: usize) -> Result<Pair, DatasetError> {
        let file = &self.files[index];
        let name = file
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| index.to_string());
        let err = |group: Option<&str>, kind, reason: String| {
            DatasetError::new(file, group, Some(&name), kind, reason)
        };
        let arrays =
            read_npz(file).map_err(|e| err(None, DatasetErrorKind::Unreadable, e.reason))?;
        let get = |key: &str| arrays.iter().find(|(k, _)| k == key).map(|(_, a)| a);
        let need = |key: &str| {
            get(key).ok_or_else(|| {
                err(
                    Some(key),
                    DatasetErrorKind::Missing,
                    "the pair format needs this array".to_owned(),
                )
            })
        };
        let floats = |key: &str, a: &Array| {
            if a.is_float() {
                Ok(a.to_f64())
            } else {
                Err(err(
                    Some(key),
                    DatasetErrorKind::BadDtype,
                    format!("dtype {}, expected float32 or float64", a.dtype_name()),
                ))
            }
        };
        let bad_shape = |key: &str, a: &Array, want: &str| {
            err(
                Some(key),
                DatasetErrorKind::BadShape,
                format!("shape {:?}, expected {want}", a.shape),
            )
        };
        let xs = need("xs")?;
        let n = correspondence_count(&xs.shape).ok_or_else(|| bad_shape("xs", xs, "[N, 4]"))?;
        let xs_values = floats("xs", xs)?;
        let r = need("R")?;
        if !squeezed_eq(&r.shape, &[3, 3]) {
            return Err(bad_shape("R", r, "[3, 3]"));
        }
        let t = need("t")?;
        if !squeezed_eq(&t.shape, &[3]) {
            return Err(bad_shape("t", t, "[3]"));
        }
        let (labels_key, labels) = match (get("labels"), get("ys")) {
            (Some(a), _) => {
                let ArrayData::Bool(v) = &a.data else {
                    return Err(err(
                        Some("labels"),
                        DatasetErrorKind::BadDtype,
                        format!("dtype {}, expected bool", a.dtype_name()),
                    ));
                };
                if a.shape.len() != 1 {
                    return Err(bad_shape("labels", a, "[N]"));
                }
                ("labels", v.clone())
            }
            (None, Some(a)) => {
                let v = floats("ys", a)?;
                (
                    "ys",
                    labels_from_distances(&a.shape, &v).ok_or_else(|| bad_shape("ys", a, "[N]"))?,
                )
            }
            (None, None) => {
                return Err(err(
                    Some("labels"),
                    DatasetErrorKind::Missing,
                    "neither `labels` nor `ys` is present".to_owned(),
                ))
            }
        };
        // K1 and K2 together or not at all: one camera's intrinsics give no pixels.
        let k = match (get("K1"), get("K2")) {
            (None, None) => None,
            (Some(k1), Some(k2)) => {
                for (key, a) in [("K1", k1), ("K2", k2)] {
                    if !squeezed_eq(&a.shape, &[3, 3]) {
                        return Err(bad_shape(key, a, "[3, 3]"));
                    }
                }
                Some(("K1", floats("K1", k1)?, floats("K2", k2)?))
            }
            (k1, _) => {
                let missing = if k1.is_none() { "K1" } else { "K2" };
                return Err(err(
                    Some(missing),
                    DatasetErrorKind::Missing,
                    "the intrinsics need both K1 and K2".to_owned(),
                ));
            }
        };
        let mut sides = [None, None];
        for (slot, key) in sides.iter_mut().zip(["ratios", "mutuals"]) {
            if let Some(a) = get(key) {
                *slot = Some((key, floats(key, a)?));
            }
        }
        RawPair {
            file,
            name: name.clone(),
            xs: ("xs", n, xs_values),
            labels: (labels_key, labels),
            r: ("R", floats("R", r)?),
            t: ("t", floats("t", t)?),
            k,
            sides,
        }
        .finish()
    }
}
