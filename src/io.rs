//! Reading and writing numpy arrays (`.npy`, `.npz`): the command line's inputs and
//! outputs, and the golden fixtures of the tests. Knows nothing of the network.

use std::io::{Read, Seek, Write};
use std::path::Path;

use npyz::{TypeChar, TypeStr, WriterBuilder};

use crate::error::DataError;

/// The element values of an array, in the file's own type.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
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

/// The numpy name of a plain dtype (`float16`, `int8`, ...), or its type string.
fn numpy_name(ts: &TypeStr) -> String {
    let bits = ts.size_field() * 8;
    match ts.type_char() {
        TypeChar::Bool if bits == 8 => "bool".into(),
        TypeChar::Float => format!("float{bits}"),
        TypeChar::Int => format!("int{bits}"),
        TypeChar::Uint => format!("uint{bits}"),
        TypeChar::Complex => format!("complex{bits}"),
        _ => format!("`{ts}`"),
    }
}

/// A parsed header whose shape has been checked against the bytes that follow it.
struct Checked<'a> {
    header: npyz::NpyHeader,
    ts: TypeStr,
    shape: Vec<usize>,
    data: &'a [u8],
}

/// Reads and checks a `.npy` header: C order, a plain dtype, and a shape whose element
/// count (computed without overflow) fits in the bytes after the header. Nothing is
/// allocated for the data before this passes, so a crafted header cannot request more
/// memory than the file holds.
fn check_header(bytes: &[u8]) -> Result<Checked<'_>, String> {
    // The header's length field (2 bytes after the version in format 1, 4 in formats 2
    // and 3) must fit in the file: the parser allocates that many bytes before reading.
    let declared = match bytes {
        [0x93, b'N', b'U', b'M', b'P', b'Y', 1, _, a, b, ..] => {
            Some((10, 10 + u16::from_le_bytes([*a, *b]) as u64))
        }
        [0x93, b'N', b'U', b'M', b'P', b'Y', 2 | 3, _, a, b, c, d, ..] => {
            Some((12, 12 + u32::from_le_bytes([*a, *b, *c, *d]) as u64))
        }
        _ => None,
    };
    if let Some((start, end)) = declared {
        if end > bytes.len() as u64 {
            return Err(format!(
                "the header's length field says it ends at byte {end}, but the file has {} bytes (truncated?)",
                bytes.len()
            ));
        }
        check_shape_text(&bytes[start..end as usize])?;
    }
    let mut data = bytes;
    let header = npyz::NpyHeader::from_reader(&mut data)
        .map_err(|e| format!("not a valid .npy file: {e}"))?;
    if header.order() == npyz::Order::Fortran {
        return Err("Fortran-ordered array: save it with np.ascontiguousarray first".into());
    }
    let npyz::DType::Plain(ts) = header.dtype() else {
        return Err("structured dtypes are not supported; expected a plain numeric array".into());
    };
    let dims = header.shape();
    let shape: Option<Vec<usize>> = dims.iter().map(|&d| usize::try_from(d).ok()).collect();
    let bytes_needed = shape.as_ref().and_then(|s| {
        s.iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .and_then(|n| n.checked_mul(usize::try_from(ts.size_field()).ok()?))
    });
    let Some((shape, need)) = shape.zip(bytes_needed) else {
        return Err(format!(
            "the header's shape {dims:?} has more elements than any file can hold"
        ));
    };
    if need > data.len() {
        return Err(format!(
            "the header's shape {dims:?} of {} needs {need} bytes of data, but the file holds {} after the header (truncated?)",
            numpy_name(&ts),
            data.len()
        ));
    }
    Ok(Checked {
        header,
        ts,
        shape,
        data,
    })
}

/// Checks the header dictionary's `'shape'` tuple before the npy parser sees it: the
/// parser multiplies the dimensions without an overflow check (a panic in builds with
/// overflow checks on, a wrapped count otherwise). A shape this cannot read is left to
/// the parser's own error.
fn check_shape_text(header: &[u8]) -> Result<(), String> {
    let text = String::from_utf8_lossy(header);
    let Some(tuple) = text
        .split_once("'shape'")
        .and_then(|(_, rest)| rest.split_once('('))
        .and_then(|(_, rest)| rest.split_once(')'))
        .map(|(inside, _)| inside)
    else {
        return Ok(());
    };
    let dims: Result<Vec<u64>, _> = tuple
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(str::parse::<u64>)
        .collect();
    match dims {
        Ok(dims)
            if dims
                .iter()
                .try_fold(1u64, |n, &d| n.checked_mul(d))
                .is_none() =>
        {
            Err(format!(
                "the header's shape {dims:?} has more elements than any file can hold"
            ))
        }
        _ => Ok(()),
    }
}

/// Decodes checked data into the element type of the file.
fn decode(c: Checked<'_>) -> Result<Array, String> {
    let bad = |e: std::io::Error| format!("cannot decode the data: {e}");
    let npy = npyz::NpyFile::with_header(c.header, c.data);
    let data = match (c.ts.type_char(), c.ts.size_field()) {
        (TypeChar::Float, 4) => ArrayData::F32(npy.into_vec().map_err(bad)?),
        (TypeChar::Float, 8) => ArrayData::F64(npy.into_vec().map_err(bad)?),
        (TypeChar::Int, 8) => ArrayData::I64(npy.into_vec().map_err(bad)?),
        (TypeChar::Int, 4) => ArrayData::I32(npy.into_vec().map_err(bad)?),
        (TypeChar::Uint, 1) => ArrayData::U8(npy.into_vec().map_err(bad)?),
        (TypeChar::Bool, 1) => ArrayData::Bool(npy.into_vec().map_err(bad)?),
        _ => {
            return Err(format!(
                "unsupported dtype {}; expected float32, float64, int32, int64, uint8 or bool",
                numpy_name(&c.ts)
            ))
        }
    };
    Ok(Array {
        shape: c.shape,
        data,
    })
}

fn read_file(path: &Path) -> Result<Vec<u8>, DataError> {
    std::fs::read(path).map_err(|e| fail(path, format!("cannot read: {e}")))
}

/// Reads a `.npy` file of a numeric or boolean type, C order.
pub fn read_npy(path: impl AsRef<Path>) -> Result<Array, DataError> {
    let path = path.as_ref();
    parse_npy(&read_file(path)?).map_err(|reason| fail(path, reason))
}

/// Parses `.npy` bytes; the error is a sentence without the file name.
pub fn parse_npy(bytes: &[u8]) -> Result<Array, String> {
    decode(check_header(bytes)?)
}

/// Reads every array of a `.npz` archive (compressed or not), in archive order, by name
/// (the entry name without `.npy`). Entries that are not `.npy` files are skipped.
pub fn read_npz(path: impl AsRef<Path>) -> Result<Vec<(String, Array)>, DataError> {
    let path = path.as_ref();
    parse_npz(&read_file(path)?).map_err(|reason| fail(path, reason))
}

/// Parses `.npz` bytes as [`read_npz`] reads a file; the error is a sentence without the
/// file name.
pub fn parse_npz(bytes: &[u8]) -> Result<Vec<(String, Array)>, String> {
    let mut npz = npyz::npz::NpzArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| format!("not a valid .npz archive: {e}"))?;
    let zip = npz.zip_archive();
    let mut arrays = Vec::new();
    for i in 0..zip.len() {
        let mut entry = zip.by_index(i).map_err(|e| format!("entry {i}: {e}"))?;
        let Some(name) = npyz::npz::array_name_from_file_name(entry.name()).map(str::to_string)
        else {
            continue;
        };
        // Read no further than the size the archive declares; the bytes grow as they are
        // decompressed, so a false size cannot make this allocate ahead of the data.
        let declared = entry.size();
        let mut data = Vec::new();
        (&mut entry)
            .take(declared)
            .read_to_end(&mut data)
            .map_err(|e| format!("array `{name}`: cannot decompress: {e}"))?;
        if data.len() as u64 != declared {
            return Err(format!(
                "array `{name}`: {} of the {declared} bytes the archive declares (truncated?)",
                data.len()
            ));
        }
        let array = parse_npy(&data).map_err(|r| format!("array `{name}`: {r}"))?;
        arrays.push((name, array));
    }
    Ok(arrays)
}

/// Reads correspondences for the network: a `.npy` of shape `[N, 4]` (one pair) or
/// `[B, N, 4]` with `B, N >= 1`, float32 or float64, rows `x1, y1, x2, y2`, every value
/// finite. Returns one list of rows per pair, in f64.
pub fn read_correspondences(path: impl AsRef<Path>) -> Result<Vec<Vec<[f64; 4]>>, DataError> {
    Ok(read_correspondences_with_sides(path, 0)?
        .into_iter()
        .map(|(corr, _)| corr)
        .collect())
}

/// One pair as [`read_correspondences_with_sides`] reads it: its correspondences, and its
/// side channels row-major `[N * S]`.
pub type PairWithSides = (Vec<[f64; 4]>, Vec<f64>);

/// [`read_correspondences`] for a checkpoint that reads `side_channels` values after each
/// correspondence's coordinates (OANet's ratio test and mutual check): rows of
/// `4 + side_channels` values. Returns per pair its correspondences and its side
/// channels, row-major `[N * side_channels]`.
pub fn read_correspondences_with_sides(
    path: impl AsRef<Path>,
    side_channels: usize,
) -> Result<Vec<PairWithSides>, DataError> {
    let path = path.as_ref();
    let width = 4 + side_channels;
    let bytes = read_file(path)?;
    let checked = check_header(&bytes).map_err(|r| fail(path, r))?;
    if !matches!(
        (checked.ts.type_char(), checked.ts.size_field()),
        (TypeChar::Float, 4 | 8)
    ) {
        return Err(fail(
            path,
            format!(
                "expected float32 or float64 correspondences, got {}",
                numpy_name(&checked.ts)
            ),
        ));
    }
    let (b, n) = match checked.shape[..] {
        [n, w] if w == width => (1, n),
        [b, n, w] if w == width => (b, n),
        _ => {
            let rows = match side_channels {
                0 => "rows x1, y1, x2, y2".to_string(),
                s => format!(
                    "rows x1, y1, x2, y2, then the checkpoint's {s} side channel(s): ratio test, mutual check"
                ),
            };
            return Err(fail(
                path,
                format!(
                    "expected shape [N, {width}] or [B, N, {width}] ({rows}), got {:?}",
                    checked.shape
                ),
            ));
        }
    };
    if b == 0 {
        return Err(fail(
            path,
            format!("shape {:?} holds no pairs (B = 0)", checked.shape),
        ));
    }
    if n == 0 {
        return Err(fail(
            path,
            format!("shape {:?} holds no correspondences (N = 0)", checked.shape),
        ));
    }
    let v = decode(checked).map_err(|r| fail(path, r))?.to_f64();
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(fail(
            path,
            format!(
                "value {} at row {} of pair {} is not finite",
                v[i],
                (i / width) % n,
                i / (width * n)
            ),
        ));
    }
    Ok(v.chunks_exact(width * n)
        .map(|pair| {
            let rows = pair.chunks_exact(width);
            let corr = rows.clone().map(|r| [r[0], r[1], r[2], r[3]]).collect();
            let sides = rows.flat_map(|r| r[4..].iter().copied()).collect();
            (corr, sides)
        })
        .collect())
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

/// Writes `path` through `write`, atomically: into a temporary file beside it, then
/// renamed over it, so that an interrupted run leaves the old file or none, never half of
/// a new one. The temporary file is removed when `write` fails.
pub fn write_atomically<T>(
    path: impl AsRef<Path>,
    write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> Result<T, DataError>,
) -> Result<T, DataError> {
    let path = path.as_ref();
    let name = path
        .file_name()
        .ok_or_else(|| fail(path, "not a file name"))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".{}.tmp", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let file =
        std::fs::File::create(&tmp).map_err(|e| fail(path, format!("cannot create: {e}")))?;
    let mut w = std::io::BufWriter::new(file);
    let done = write(&mut w).and_then(|value| {
        let file = w
            .into_inner()
            .map_err(|e| fail(path, format!("cannot write: {}", e.error())))?;
        file.sync_all()
            .map_err(|e| fail(path, format!("cannot write: {e}")))?;
        std::fs::rename(&tmp, path).map_err(|e| fail(path, format!("cannot replace: {e}")))?;
        Ok(value)
    });
    if done.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    done
}

/// Writes `bytes` to `path` ([`write_atomically`]).
pub fn write_file(path: impl AsRef<Path>, bytes: &[u8]) -> Result<(), DataError> {
    let path = path.as_ref();
    write_atomically(path, |w| {
        w.write_all(bytes)
            .map_err(|e| fail(path, format!("cannot write: {e}")))
    })
}

/// Writes one array as a `.npy` file ([`write_atomically`]).
pub fn write_npy(path: impl AsRef<Path>, array: &Array) -> Result<(), DataError> {
    let path = path.as_ref();
    write_atomically(path, |w| {
        write_npy_to(w, array).map_err(|e| fail(path, format!("cannot write: {e}")))
    })
}

/// Writes named arrays as an uncompressed `.npz` archive (`np.load` reads it;
/// [`write_atomically`]).
pub fn write_npz(path: impl AsRef<Path>, arrays: &[(String, Array)]) -> Result<(), DataError> {
    let path = path.as_ref();
    write_atomically(path, |w| write_npz_to(path, w, arrays))
}

fn write_npz_to<W: Write + Seek>(
    path: &Path,
    w: W,
    arrays: &[(String, Array)],
) -> Result<(), DataError> {
    let io = |e: std::io::Error| fail(path, format!("cannot write: {e}"));
    let mut zip = npyz::npz::NpzWriter::new(w);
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
