//! Evaluation data sets with ground-truth poses, read one pair at a time.
//!
//! Two formats:
//! - an OANet-format HDF5 file ([`OanetFile`]), the dumps the field evaluates on
//!   (`yfcc-sift-2000-test.hdf5`, `sun3d-sift-2000-test.hdf5`, the `-val` and `-train`
//!   files): groups `xs`, `ys`, `Rs`, `ts` (and others this crate does not need) with one
//!   dataset per pair named `"0"` .. `"N-1"`;
//! - a directory of `.npz` files ([`NpzDir`]), one pair each: `xs [N, 4]`, `R [3, 3]`,
//!   `t [3]` and `labels [N]` (bool) or `ys [N]` (ground-truth symmetric epipolar
//!   distance).
//!
//! Pairs are read on demand, so memory does not grow with the file (the OANet training
//! files are 5-33 GB). Conventions are the project's (docs/architecture.md, "Geometry"):
//! camera-normalised rows `(x1, y1, x2, y2)`, `X2 = R X1 + t`.

mod hdf5;
mod npz;

use std::path::{Path, PathBuf};

pub use hdf5::OanetFile;
pub use npz::NpzDir;

use crate::error::{DatasetError, DatasetErrorKind};
use crate::geometry::{Correspondence, Intrinsics, Pose};

/// A correspondence is a ground-truth inlier when its symmetric epipolar distance to the
/// true E is below this (the authors' label rule, the threshold their training uses).
pub const LABEL_THRESHOLD: f64 = 1e-4;

/// One image pair with its ground truth.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct Pair {
    /// The file the pair came from (the HDF5 file, or the pair's own `.npz`).
    pub file: PathBuf,
    /// The pair's name: its dataset name in an HDF5 file, the file stem in a directory.
    pub name: String,
    /// Putative correspondences, camera-normalised `(x1, y1, x2, y2)`.
    pub correspondences: Vec<Correspondence>,
    /// Per correspondence: ground-truth inlier.
    pub labels: Vec<bool>,
    /// The true relative pose, `X2 = R X1 + t` (`t` as stored, any length).
    pub gt: Pose,
    /// The cameras' intrinsics `(K1, K2)` where the pair holds them (`.npz`: `K1`, `K2`;
    /// HDF5: `cx1s`, `cy1s`, `cx2s`, `cy2s`, `f1s`, `f2s`), which the fundamental-matrix
    /// methods of evaluation need: pixels are `K [x, y, 1]`.
    pub intrinsics: Option<(Intrinsics, Intrinsics)>,
    /// Per correspondence, where the pair holds them (HDF5 groups `ratios`, `mutuals`, as
    /// OANet's dump scripts write them; `.npz` keys of the same names): the ratio of the
    /// nearest to the second-nearest descriptor distance, and the mutual-nearest-neighbour
    /// flag (0 or 1). A checkpoint with side channels reads them
    /// ([`Pair::side_channels`]).
    pub ratios: Option<Vec<f64>>,
    /// See [`Pair::ratios`].
    pub mutuals: Option<Vec<f64>>,
}

impl Pair {
    /// A [`DatasetError`] about this pair.
    pub fn error(&self, group: &str, kind: DatasetErrorKind, reason: String) -> DatasetError {
        DatasetError::new(&self.file, Some(group), Some(&self.name), kind, reason)
    }

    /// The side channels of a checkpoint that reads `count` of them per correspondence,
    /// row-major `[N * count]`: with two, the ratio then the mutual flag (OANet's order).
    /// An error naming the group where the pair lacks one, or holds other than one
    /// finite value per correspondence; a checkpoint with one does not record which of
    /// the two it reads, so one is an error too.
    pub fn side_channels(&self, count: usize) -> Result<Vec<f64>, DatasetError> {
        if count == 0 {
            return Ok(Vec::new());
        }
        let n = self.correspondences.len();
        let need = |group: &str, values: &Option<Vec<f64>>| {
            let v = values.clone().ok_or_else(|| {
                self.error(
                    group,
                    DatasetErrorKind::Missing,
                    format!("the checkpoint reads {count} side channel(s) per correspondence, and the pair has no `{group}`"),
                )
            })?;
            if v.len() != n {
                return Err(self.error(
                    group,
                    DatasetErrorKind::BadShape,
                    format!(
                        "{} values for {n} correspondences (one each expected)",
                        v.len()
                    ),
                ));
            }
            match v.iter().position(|x| !x.is_finite()) {
                Some(i) => Err(self.error(
                    group,
                    DatasetErrorKind::NonFinite,
                    format!("entry {i} is not finite ({})", v[i]),
                )),
                None => Ok(v),
            }
        };
        if count != 2 {
            return Err(self.error(
                "ratios",
                DatasetErrorKind::BadValue,
                format!("the checkpoint reads {count} side channel(s); a pair gives two (ratios, mutuals), and a checkpoint with one does not record which"),
            ));
        }
        let (ratios, mutuals) = (
            need("ratios", &self.ratios)?,
            need("mutuals", &self.mutuals)?,
        );
        Ok(ratios
            .iter()
            .zip(&mutuals)
            .flat_map(|(&r, &m)| [r, m])
            .collect())
    }
}

/// An evaluation data set of either format.
#[derive(Debug)]
pub enum Dataset {
    /// An OANet-format HDF5 file.
    Oanet(OanetFile),
    /// A directory of `.npz` pairs.
    Npz(NpzDir),
}

impl Dataset {
    /// Opens a directory as `.npz` pairs and anything else as an OANet-format HDF5 file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let path = path.as_ref();
        if path.is_dir() {
            Ok(Dataset::Npz(NpzDir::open(path)?))
        } else {
            Ok(Dataset::Oanet(OanetFile::open(path)?))
        }
    }

    /// The file or directory opened.
    pub fn path(&self) -> &Path {
        match self {
            Dataset::Oanet(f) => f.path(),
            Dataset::Npz(d) => d.path(),
        }
    }

    /// How many pairs there are.
    pub fn len(&self) -> usize {
        match self {
            Dataset::Oanet(f) => f.len(),
            Dataset::Npz(d) => d.len(),
        }
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Reads pair `index` (`0 .. len()`).
    pub fn read(&mut self, index: usize) -> Result<Pair, DatasetError> {
        match self {
            Dataset::Oanet(f) => f.read(index),
            Dataset::Npz(d) => d.read(index),
        }
    }
}

/// The checks both formats share once the arrays are in memory, as f64.
struct RawPair<'a> {
    file: &'a Path,
    name: String,
    /// `(group, n, values)` of the correspondences, `n * 4` values.
    xs: (&'a str, usize, Vec<f64>),
    /// `(group, labels)`, one per correspondence.
    labels: (&'a str, Vec<bool>),
    r: (&'a str, Vec<f64>),
    t: (&'a str, Vec<f64>),
    /// `(group, K1, K2)`, each `K` row-major, where the pair has intrinsics.
    k: Option<(&'a str, Vec<f64>, Vec<f64>)>,
    /// `(group, values)` of the ratios and of the mutual flags, where the pair has them.
    sides: [Option<(&'a str, Vec<f64>)>; 2],
}

impl RawPair<'_> {
    fn error(&self, group: &str, kind: DatasetErrorKind, reason: String) -> DatasetError {
        DatasetError::new(self.file, Some(group), Some(&self.name), kind, reason)
    }

    fn finish(self) -> Result<Pair, DatasetError> {
        let (xs_group, n, xs) = &self.xs;
        if let Some(i) = xs.iter().position(|v| !v.is_finite()) {
            return Err(self.error(
                xs_group,
                DatasetErrorKind::NonFinite,
                format!(
                    "correspondence {} holds a non-finite value ({})",
                    i / 4,
                    xs[i]
                ),
            ));
        }
        if self.labels.1.len() != *n {
            return Err(self.error(
                self.labels.0,
                DatasetErrorKind::BadShape,
                format!(
                    "{} labels for {n} correspondences (one per correspondence expected)",
                    self.labels.1.len()
                ),
            ));
        }
        for (group, v) in [&self.r, &self.t] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(self.error(
                    group,
                    DatasetErrorKind::NonFinite,
                    format!("entry {i} is not finite ({})", v[i]),
                ));
            }
        }
        let intrinsics = match &self.k {
            None => None,
            Some((group, k1, k2)) => {
                let camera = |k: &[f64]| {
                    Intrinsics::from_matrix(&nalgebra::Matrix3::from_row_slice(k)).map_err(|e| {
                        self.error(
                            group,
                            DatasetErrorKind::BadValue,
                            format!("not a camera matrix: {e}"),
                        )
                    })
                };
                Some((camera(k1)?, camera(k2)?))
            }
        };
        // Checked where a checkpoint reads them (`Pair::side_channels`): a network without
        // side channels evaluates pairs whatever they hold.
        let [ratios, mutuals] = self.sides.clone().map(|s| s.map(|(_, v)| v));
        let r = nalgebra::Matrix3::from_row_slice(&self.r.1);
        let t = nalgebra::Vector3::from_column_slice(&self.t.1);
        Ok(Pair {
            file: self.file.to_path_buf(),
            name: self.name,
            correspondences: xs
                .chunks_exact(4)
                .map(|c| [c[0], c[1], c[2], c[3]])
                .collect(),
            labels: self.labels.1,
            gt: crate::geometry::Pose { r, t },
            intrinsics,
            ratios,
            mutuals,
        })
    }
}

/// Whether a shape equals `want` once axes of length 1 are dropped (`[3, 1]` is `[3]`,
/// `[1, N, 4]` is `[N, 4]`), as the formats store the same arrays either way.
fn squeezed_eq(shape: &[usize], want: &[usize]) -> bool {
    let a: Vec<usize> = shape.iter().copied().filter(|&d| d != 1).collect();
    let b: Vec<usize> = want.iter().copied().filter(|&d| d != 1).collect();
    a == b
}

/// `xs` of shape `[N, 4]` or `[1, N, 4]`: its `N`, or `None` for another shape.
fn correspondence_count(shape: &[usize]) -> Option<usize> {
    match shape {
        [n, 4] | [1, n, 4] => Some(*n),
        _ => None,
    }
}

/// Labels from ground-truth distances `[N]`, `[N, 1]` or `[N, k]` (column 0, as the
/// authors' loader reads `ys`).
fn labels_from_distances(shape: &[usize], values: &[f64]) -> Option<Vec<bool>> {
    let cols = match shape {
        [_] => 1,
        [_, k] if *k >= 1 => *k,
        _ => return None,
    };
    Some(
        values
            .chunks_exact(cols)
            .map(|row| row[0] < LABEL_THRESHOLD)
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_match_up_to_unit_axes() {
        assert!(squeezed_eq(&[3, 1], &[3]));
        assert!(squeezed_eq(&[1, 3, 3], &[3, 3]));
        assert!(!squeezed_eq(&[3, 2], &[3]));
        assert_eq!(correspondence_count(&[1, 7, 4]), Some(7));
        assert_eq!(correspondence_count(&[7, 3]), None);
        assert_eq!(
            labels_from_distances(&[2, 2], &[1e-5, 9.0, 2e-4, 0.0]),
            Some(vec![true, false])
        );
    }
}
