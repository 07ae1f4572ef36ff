//! Reading and writing numpy arrays (`.npy`, `.npz`): the command line's inputs and
//! outputs, and the golden fixtures of the tests. Knows nothing of the network.

use std::io::{Read, Seek, Write};
use std::path::Path;

use npyz::{TypeChar, WriterBuilder};

use crate::error::DataError;

/// The element values of an array, in the file's own type.
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayData {
    /// `float32`
    F32(Vec<f32>),
    /// `float64`
    F64(Vec<f64>),
    /// `int64`
    I64(Vec<i64>),
    /// `int32`
    I32(Vec<i32>),
    /// `uint8`
    U8(Vec<u8>),
    /// `bool`
    Bool(Vec<bool>),
}

/// An n-dimensional array in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    /// The dimensions, outermost first.
    pub shape: Vec<usize>,
    /// The values, row-major.
    pub data: ArrayData,
}

impl Array {
    /// The numpy name of the element type (`float32`, `int64`, ...).
    pub fn dtype_name(&self) -> &'static str {
        match self.data {
            ArrayData::F32(_) => "float32",
            ArrayData::F64(_) => "float64",
            ArrayData::I64(_) => "int64",
            ArrayData::I32(_) => "int32",
            ArrayData::U8(_) => "uint8",
            ArrayData::Bool(_) => "bool",
        }
    }

    /// The values as f64 (exact for every supported type).
    pub fn to_f64(&self) -> Vec<f64> {
        match &self.data {
            ArrayData::F32(v) => v.iter().map(|&x| x as f64).collect(),
            ArrayData::F64(v) => v.clone(),
            ArrayData::I64(v) => v.iter().map(|&x| x as f64).collect(),
            ArrayData::I32(v) => v.iter().map(|&x| x as f64).collect(),
            ArrayData::U8(v) => v.iter().map(|&x| x as f64).collect(),
            ArrayData::Bool(v) => v.iter().map(|&x| x as u8 as f64).collect(),
        }
    }

    /// Integer values, for index arrays; `None` for floats.
    pub fn to_i64(&self) -> Option<Vec<i64>> {
        match &self.data {
            ArrayData::I64(v) => Some(v.clone()),
            ArrayData::I32(v) => Some(v.iter().map(|&x| x as i64).collect()),
            ArrayData::U8(v) => Some(v.iter().map(|&x| x as i64).collect()),
            ArrayData::Bool(v) => Some(v.iter().map(|&x| x as i64).collect()),
            ArrayData::F32(_) | ArrayData::F64(_) => None,
        }
    }

    /// Whether the elements are floats.
    pub fn is_float(&self) -> bool {
        matches!(self.data, ArrayData::F32(_) | ArrayData::F64(_))
    }
}

fn fail(file: &Path, reason: impl Into<String>) -> DataError {
    DataError {
        file: file.to_path_buf(),
        reason: reason.into(),
    }
}

/// Reads a `.npy` file of a numeric or boolean type, C order.
pub fn read_npy(path: impl AsRef<Path>) -> Result<Array, DataError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| fail(path, format!("cannot read: {e}")))?;
    parse_npy(&bytes[..]).map_err(|reason| fail(path, reason))
}

/// Parses `.npy` bytes; the error is a sentence without the file name.
pub fn parse_npy(bytes: impl Read) -> Result<Array, String> {
    let npy = npyz::NpyFile::new(bytes).map_err(|e| format!("not a valid .npy file: {e}"))?;
    decode_npy(npy)
}

/// Reads every array of a `.npz` archive (stored or deflated, as `np.savez` and
/// `np.savez_compressed` write them), in the archive's order.
pub fn read_npz(path: impl AsRef<Path>) -> Result<Vec<(String, Array)>, DataError> {
    let path = path.as_ref();
    let mut zip = npyz::npz::NpzArchive::open(path)
        .map_err(|e| fail(path, format!("not a readable .npz archive: {e}")))?;
    let names: Vec<String> = zip.array_names().map(str::to_owned).collect();
    let mut out = Vec::with_capacity(names.len());
    for name in names {
        let npy = zip
            .by_name(&name)
            .map_err(|e| {
                fail(
                    path,
                    format!("array `{name}`: not a valid .npy member: {e}"),
                )
            })?
            .ok_or_else(|| fail(path, format!("array `{name}` is listed but absent")))?;
        let array =
            decode_npy(npy).map_err(|reason| fail(path, format!("array `{name}`: {reason}")))?;
        out.push((name, array));
    }
    Ok(out)
}

fn decode_npy<R: Read>(npy: npyz::NpyFile<R>) -> Result<Array, String> {
    if npy.order() == npyz::Order::Fortran {
        return Err("Fortran-ordered array: save it with np.ascontiguousarray first".into());
    }
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let npyz::DType::Plain(ts) = npy.dtype() else {
        return Err("structured dtypes are not supported; expected a plain numeric array".into());
    };
    let bad = |e: std::io::Error| format!("cannot decode the data: {e}");
    let data = match (ts.type_char(), ts.size_field()) {
        (TypeChar::Float, 4) => ArrayData::F32(npy.into_vec().map_err(bad)?),
        (TypeChar::Float, 8) => ArrayData::F64(npy.into_vec().map_err(bad)?),
        (TypeChar::Int, 8) => ArrayData::I64(npy.into_vec().map_err(bad)?),
        (TypeChar::Int, 4) => ArrayData::I32(npy.into_vec().map_err(bad)?),
        (TypeChar::Uint, 1) => ArrayData::U8(npy.into_vec().map_err(bad)?),
        (TypeChar::Bool, 1) => ArrayData::Bool(npy.into_vec().map_err(bad)?),
        _ => {
            return Err(format!(
                "unsupported dtype `{ts}`; expected float32, float64, int32, int64, uint8 or bool"
            ))
        }
    };
    Ok(Array { shape, data })
}

/// Runs `$body` with `$v` bound to the array's values as a typed slice.
macro_rules! with_values {
    ($array:expr, $v:ident => $body:expr) => {
        match &$array.data {
            ArrayData::F32($v) => $body,
            ArrayData::F64($v) => $body,
            ArrayData::I64($v) => $body,
            ArrayData::I32($v) => $body,
            ArrayData::U8($v) => $body,
            ArrayData::Bool($v) => $body,
        }
    };
}

/// Writes one array as `.npy` into any writer.
pub fn write_npy_to<W: Write + Seek>(w: W, array: &Array) -> std::io::Result<()> {
    let shape: Vec<u64> = array.shape.iter().map(|&d| d as u64).collect();
    with_values!(array, v => {
        let mut out = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&shape)
            .writer(w)
            .begin_nd()?;
        out.extend(v.iter().copied())?;
        out.finish()
    })
}

/// Writes one array as a `.npy` file.
pub fn write_npy(path: impl AsRef<Path>, array: &Array) -> Result<(), DataError> {
    let path = path.as_ref();
    let file =
        std::fs::File::create(path).map_err(|e| fail(path, format!("cannot create: {e}")))?;
    write_npy_to(std::io::BufWriter::new(file), array)
        .map_err(|e| fail(path, format!("cannot write: {e}")))
}

/// Writes named arrays as an uncompressed `.npz` archive (`np.load` reads it).
pub fn write_npz(path: impl AsRef<Path>, arrays: &[(String, Array)]) -> Result<(), DataError> {
    let path = path.as_ref();
    let io = |e: std::io::Error| fail(path, format!("cannot write: {e}"));
    let file =
        std::fs::File::create(path).map_err(|e| fail(path, format!("cannot create: {e}")))?;
    let mut zip = npyz::npz::NpzWriter::new(std::io::BufWriter::new(file));
    for (name, array) in arrays {
        let shape: Vec<u64> = array.shape.iter().map(|&d| d as u64).collect();
        with_values!(array, v => {
            let mut out = zip
                .array(name, Default::default())
                .map_err(|e| fail(path, format!("cannot add `{name}`: {e}")))?
                .default_dtype()
                .shape(&shape)
                .begin_nd()
                .map_err(io)?;
            out.extend(v.iter().copied()).map_err(io)?;
            out.finish().map_err(io)?;
        })
    }
    Ok(())
}
