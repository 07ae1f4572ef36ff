//! OANet-format HDF5 files, read in pure Rust with `hdf5-reader` (no libhdf5).
//!
//! Layout, as the OANet dump scripts write it with h5py: top-level groups `xs`, `ys`,
//! `Rs`, `ts` (also `ratios`, `mutuals`, which evaluation does not need, and `cx1s`,
//! `cy1s`, `cx2s`, `cy2s`, `f1s`, `f2s`, the intrinsics, read where all six are
//! present), each with one dataset per pair named `"0"` .. `"N-1"`: `xs[i]` `[1, n, 4]`
//! camera-normalised, `ys[i]` `[n, 1]` the ground-truth symmetric epipolar distance,
//! `Rs[i]` `[3, 3]`, `ts[i]` `[3, 1]`, the camera groups one value each (`f` one, or
//! `fx, fy`); float32 or float64.

use std::path::{Path, PathBuf};

use hdf5_reader::group::Group;
use hdf5_reader::{Datatype, Hdf5File};

use super::{correspondence_count, labels_from_distances, squeezed_eq, Pair, RawPair};
use crate::error::{DatasetError, DatasetErrorKind};

/// The groups evaluation reads, in the order of [`OanetFile::groups`].
const GROUPS: [&str; 4] = ["xs", "ys", "Rs", "ts"];

/// The groups of the cameras' intrinsics, read where the file holds all six: principal
/// points and focal lengths (one value, or `fx, fy`) of each image, as the dump scripts
/// of the fundamental-matrix mode write them.
const CAMERA_GROUPS: [&str; 6] = ["cx1s", "cy1s", "cx2s", "cy2s", "f1s", "f2s"];

/// The side-information groups, read where the file holds them: each correspondence's
/// ratio test value and mutual-nearest-neighbour flag (OANet's `ratios`, `mutuals`).
const SIDE_GROUPS: [&str; 2] = ["ratios", "mutuals"];

/// The reader caches the header of every dataset it opens and never evicts one, so the
/// file is opened afresh after this many pairs: memory then stays flat however long the
/// file is, at the cost of re-reading four group indexes now and then.
const REOPEN_EVERY: usize = 1024;

/// An open OANet-format HDF5 file.
pub struct OanetFile {
    path: PathBuf,
    groups: [Group; 4],
    /// The groups read where the file has them (boxed: a group is large).
    optional: Box<OptionalGroups>,
    len: usize,
    reads_since_open: usize,
}

impl std::fmt::Debug for OanetFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OanetFile")
            .field("path", &self.path)
            .field("len", &self.len)
            .finish()
    }
}

fn file_error(
    path: &Path,
    group: Option<&str>,
    kind: DatasetErrorKind,
    reason: String,
) -> DatasetError {
    DatasetError::new(path, group, None, kind, reason)
}

/// The groups an OANet-format file may lack.
struct OptionalGroups {
    /// [`CAMERA_GROUPS`], where the file has every one of them.
    cameras: Option<[Group; 6]>,
    /// [`SIDE_GROUPS`], each where the file has it.
    sides: [Option<Group>; 2],
}

fn open_groups(path: &Path) -> Result<([Group; 4], Box<OptionalGroups>), DatasetError> {
    let file = Hdf5File::open(path).map_err(|e| {
        file_error(
            path,
            None,
            DatasetErrorKind::Unreadable,
            format!("not a readable HDF5 file: {e}"),
        )
    })?;
    let open = |name: &str| {
        file.group(name).map_err(|e| {
            file_error(
                path,
                Some(name),
                DatasetErrorKind::Missing,
                format!("the OANet format needs this group, and it cannot be opened: {e}"),
            )
        })
    };
    let cameras: Option<Vec<Group>> = CAMERA_GROUPS
        .iter()
        .map(|name| file.group(name).ok())
        .collect();
    Ok((
        [
            open(GROUPS[0])?,
            open(GROUPS[1])?,
            open(GROUPS[2])?,
            open(GROUPS[3])?,
        ],
        Box::new(OptionalGroups {
            cameras: cameras.and_then(|g| <[Group; 6]>::try_from(g).ok()),
            sides: SIDE_GROUPS.map(|name| file.group(name).ok()),
        }),
    ))
}

impl OanetFile {
    /// Opens the file and checks that the four groups exist with equally many pairs.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let path = path.as_ref();
        let (groups, optional) = open_groups(path)?;
        let mut len = None;
        for (group, name) in groups.iter().zip(GROUPS) {
            let (_, datasets) = group.member_names().map_err(|e| {
                file_error(
                    path,
                    Some(name),
                    DatasetErrorKind::Unreadable,
                    format!("cannot list the group: {e}"),
                )
            })?;
            match len {
                None => len = Some(datasets.len()),
                Some(n) if n != datasets.len() => {
                    return Err(file_error(
                        path,
                        Some(name),
                        DatasetErrorKind::Missing,
                        format!(
                            "{} datasets, but group `xs` has {n} (one per pair in every group)",
                            datasets.len()
                        ),
                    ))
                }
                Some(_) => {}
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            groups,
            optional,
            len: len.unwrap_or(0),
            reads_since_open: 0,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// How many pairs the file holds.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the file holds no pair.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Reads pair `index`: the datasets named `index` of `xs`, `ys`, `Rs` and `ts`.
    pub fn read(&mut self, index: usize) -> Result<Pair, DatasetError> {
        if self.reads_since_open >= REOPEN_EVERY {
            (self.groups, self.optional) = open_groups(&self.path)?;
            self.reads_since_open = 0;
        }
        self.reads_since_open += 1;
        let name = index.to_string();
        let [xs, ys, rs, ts] =
            [0, 1, 2, 3].map(|g| self.dataset(&self.groups[g], GROUPS[g], &name));
        let (xs_shape, xs) = xs?;
        let (ys_shape, ys) = ys?;
        let (r_shape, r) = rs?;
        let (t_shape, t) = ts?;
        let err = |group: &str, kind, reason: String| {
            DatasetError::new(&self.path, Some(group), Some(&name), kind, reason)
        };
        let bad_shape = |group: &str, shape: &[usize], want: &str| {
            err(
                group,
                DatasetErrorKind::BadShape,
                format!("shape {shape:?}, expected {want}"),
            )
        };
        let n = correspondence_count(&xs_shape)
            .ok_or_else(|| bad_shape("xs", &xs_shape, "[1, N, 4]"))?;
        let labels = labels_from_distances(&ys_shape, &ys)
            .ok_or_else(|| bad_shape("ys", &ys_shape, "[N, 1]"))?;
        if !squeezed_eq(&r_shape, &[3, 3]) {
            return Err(bad_shape("Rs", &r_shape, "[3, 3]"));
        }
        if !squeezed_eq(&t_shape, &[3]) {
            return Err(bad_shape("ts", &t_shape, "[3, 1]"));
        }
        let k = match &self.optional.cameras {
            Some(groups) => {
                let mut values = Vec::with_capacity(6);
                for (group, group_name) in groups.iter().zip(CAMERA_GROUPS) {
                    let (_, v) = self.dataset(group, group_name, &name)?;
                    values.push((group_name, v));
                }
                let camera = |c: usize| -> Result<Vec<f64>, DatasetError> {
                    let one = |(group, v): &(&str, Vec<f64>)| match v[..] {
                        [x] => Ok(x),
                        _ => Err(err(
                            group,
                            DatasetErrorKind::BadShape,
                            format!("{} values, expected one", v.len()),
                        )),
                    };
                    let (cx, cy) = (one(&values[2 * c])?, one(&values[2 * c + 1])?);
                    let (group, f) = &values[4 + c];
                    let (fx, fy) = match f[..] {
                        [f] => (f, f),
                        [fx, fy] => (fx, fy),
                        _ => {
                            return Err(err(
                                group,
                                DatasetErrorKind::BadShape,
                                format!("{} values, expected f or fx, fy", f.len()),
                            ))
                        }
                    };
                    Ok(vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
                };
                Some(("f1s", camera(0)?, camera(1)?))
            }
            None => None,
        };
        let mut sides = [None, None];
        for ((slot, group), group_name) in
            sides.iter_mut().zip(&self.optional.sides).zip(SIDE_GROUPS)
        {
            if let Some(group) = group {
                *slot = Some((group_name, self.dataset(group, group_name, &name)?.1));
            }
        }
        RawPair {
            file: &self.path,
            name: name.clone(),
            xs: ("xs", n, xs),
            labels: ("ys", labels),
            r: ("Rs", r),
            t: ("ts", t),
            k,
            sides,
        }
        .finish()
    }

    /// Shape and values (as f64) of dataset `name` in `group` (called `group_name`).
    fn dataset(
        &self,
        group: &Group,
        group_name: &str,
        name: &str,
    ) -> Result<(Vec<usize>, Vec<f64>), DatasetError> {
        let err = |kind, reason: String| {
            DatasetError::new(&self.path, Some(group_name), Some(name), kind, reason)
        };
        let ds = group.dataset(name).map_err(|e| {
            if is_not_found(&e) {
                err(DatasetErrorKind::Missing, "no such dataset".to_owned())
            } else {
                err(
                    DatasetErrorKind::Unreadable,
                    format!("cannot open the dataset: {e}"),
                )
            }
        })?;
        let shape: Vec<usize> = ds.shape().iter().map(|&d| d as usize).collect();
        let count: usize = shape.iter().product();
        let unreadable = |e: hdf5_reader::error::Error| {
            err(
                DatasetErrorKind::Unreadable,
                format!("cannot read the data (truncated or corrupt file?): {e}"),
            )
        };
        let values = match ds.dtype() {
            Datatype::FloatingPoint { size: 4, .. } => {
                let mut v = vec![0f32; count];
                ds.read_into(&mut v).map_err(unreadable)?;
                v.into_iter().map(f64::from).collect()
            }
            Datatype::FloatingPoint { size: 8, .. } => {
                let mut v = vec![0f64; count];
                ds.read_into(&mut v).map_err(unreadable)?;
                v
            }
            other => {
                return Err(err(
                    DatasetErrorKind::BadDtype,
                    format!(
                        "element type {}, expected float32 or float64",
                        type_name(other)
                    ),
                ))
            }
        };
        Ok((shape, values))
    }
}

/// Whether the reader's error says the dataset does not exist (as opposed to a file it
/// cannot decode), looking through the context it wraps errors in.
fn is_not_found(e: &hdf5_reader::error::Error) -> bool {
    use hdf5_reader::error::Error;
    match e {
        Error::DatasetNotFound(_) => true,
        Error::Context { source, .. } => is_not_found(source),
        _ => false,
    }
}

/// A datatype in numpy's words where it has them (`int32`, `float16`), else as decoded.
fn type_name(t: &Datatype) -> String {
    match t {
        Datatype::FixedPoint { size, signed, .. } => {
            format!(
                "{}int{}",
                if *signed { "" } else { "u" },
                8 * u32::from(*size)
            )
        }
        Datatype::FloatingPoint { size, .. } => format!("float{}", 8 * u32::from(*size)),
        other => format!("{other:?}"),
    }
}
