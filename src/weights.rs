//! Opening converted GCT-Net weights: the safetensors files that `convert/convert.py`
//! writes. The file is read into memory (or borrowed, for embedded weights), its header and
//! metadata are checked once, and the network's constructors read tensors by the
//! checkpoint's own key names through a [`VarBuilder`] whose backend checks every request:
//! a missing key, a wrong shape or a non-float dtype becomes a [`WeightsError`] naming the
//! file and the key, and a tensor that the network never asked for is reported as
//! unexpected.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use safetensors::tensor::{Dtype as StDtype, Metadata, SafeTensors, TensorInfo};

use crate::error::{Error, WeightsError};
use crate::model::{Architecture, Config, OaNetConfig};

/// The value of the `format` metadata entry that the converter writes.
pub const FORMAT_TAG: &str = "gctnet";
/// The metadata layout version this crate reads.
pub const FORMAT_VERSION: &str = "1";

/// The file's bytes. A file is read, not memory-mapped: every tensor is copied out of it
/// once when the network is built (9 MB in f16, 18 MB in f32), so a map would save no copy,
/// and reading needs no `unsafe` contract about other processes changing the file.
enum Buffer {
    Static(&'static [u8]),
    Owned(Vec<u8>),
}

impl Buffer {
    fn bytes(&self) -> &[u8] {
        match self {
            Buffer::Static(s) => s,
            Buffer::Owned(v) => v,
        }
    }
}

struct Inner {
    file: PathBuf,
    buffer: Buffer,
    header_len: usize,
    tensors: HashMap<String, TensorInfo>,
    metadata: HashMap<String, String>,
    architecture: Architecture,
}

/// A validated weights file. Cheap to clone (the bytes are shared).
#[derive(Clone)]
pub struct Weights {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weights")
            .field("file", &self.inner.file)
            .field("tensors", &self.inner.tensors.len())
            .field("architecture", &self.inner.architecture)
            .finish()
    }
}

impl Weights {
    /// Reads and validates a safetensors file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, WeightsError> {
        let path = path.as_ref();
        if path.is_dir() {
            return Err(WeightsError::IsDirectory {
                file: path.to_path_buf(),
            });
        }
        let bytes = std::fs::read(path).map_err(|source| WeightsError::Io {
            file: path.to_path_buf(),
            source,
        })?;
        Self::from_buffer(path.to_path_buf(), Buffer::Owned(bytes))
    }

    /// The default weights compiled into this crate (docs/data.md, "The bundled weights").
    #[cfg(feature = "bundled-weights")]
    pub fn bundled() -> Result<Self, WeightsError> {
        Self::from_static(gctnet_weights::GCTNET_DEFAULT, "<bundled weights>")
    }

    /// Validates weights held in memory; `name` is used in error messages.
    pub fn from_bytes(bytes: Vec<u8>, name: impl Into<PathBuf>) -> Result<Self, WeightsError> {
        Self::from_buffer(name.into(), Buffer::Owned(bytes))
    }

    /// Validates weights compiled into the binary (`include_bytes!`), without copying them.
    pub fn from_static(
        bytes: &'static [u8],
        name: impl Into<PathBuf>,
    ) -> Result<Self, WeightsError> {
        Self::from_buffer(name.into(), Buffer::Static(bytes))
    }

    fn from_buffer(file: PathBuf, buffer: Buffer) -> Result<Self, WeightsError> {
        let (header_len, meta) = read_header(&file, buffer.bytes())?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let not_ours = |reason: String| WeightsError::NotGctnet {
            file: file.clone(),
            reason,
        };
        match metadata.get("format").map(String::as_str) {
            Some(FORMAT_TAG) => {}
            Some(other) => return Err(not_ours(format!("metadata `format` is `{other}`"))),
            None => return Err(not_ours("no `format` metadata entry".into())),
        }
        match metadata.get("format_version").map(String::as_str) {
            Some(FORMAT_VERSION) => {}
            other => {
                return Err(not_ours(format!(
                    "metadata `format_version` is {other:?}, this build reads {FORMAT_VERSION:?}"
                )))
            }
        }
        // GCT-Net files carry no `architecture` entry (docs/converting.md).
        let name = metadata.get("architecture").map(String::as_str);
        if let Some(other) = name.filter(|n| !matches!(*n, "gctnet" | "oanet")) {
            return Err(WeightsError::UnsupportedArchitecture {
                file: file.clone(),
                architecture: other.to_string(),
            });
        }
        let config_json = metadata
            .get("config")
            .ok_or_else(|| not_ours("no `config` metadata entry".into()))?;
        let bad_config = |e: serde_json::Error| {
            not_ours(format!(
                "metadata `config` is not a valid configuration: {e}"
            ))
        };
        let bad_range = |source| WeightsError::BadConfig {
            file: file.clone(),
            source,
        };
        let architecture = if name == Some("oanet") {
            let config: OaNetConfig = serde_json::from_str(config_json).map_err(bad_config)?;
            config.validate().map_err(bad_range)?;
            Architecture::OaNet(config)
        } else {
            let config: Config = serde_json::from_str(config_json).map_err(bad_config)?;
            config.validate().map_err(bad_range)?;
            Architecture::GctNet(config)
        };
        let tensors = meta
            .tensors()
            .into_iter()
            .map(|(k, v)| (k, v.clone()))
            .collect();
        Ok(Self {
            inner: Arc::new(Inner {
                file,
                buffer,
                header_len,
                tensors,
                metadata,
                architecture,
            }),
        })
    }

    /// The network the file holds and its configuration, as the converter stored them.
    pub fn architecture(&self) -> &Architecture {
        &self.inner.architecture
    }

    /// The GCT-Net configuration stored by the converter; an error naming the file for a
    /// checkpoint of another architecture ([`Weights::architecture`] gives every one).
    pub fn config(&self) -> Result<&Config, WeightsError> {
        match &self.inner.architecture {
            Architecture::GctNet(config) => Ok(config),
            other => Err(self.wrong_architecture("GCT-Net", other)),
        }
    }

    /// The OANet configuration stored by the converter; an error naming the file for a
    /// checkpoint of another architecture.
    pub fn oanet_config(&self) -> Result<&OaNetConfig, WeightsError> {
        match &self.inner.architecture {
            Architecture::OaNet(config) => Ok(config),
            other => Err(self.wrong_architecture("OANet", other)),
        }
    }

    fn wrong_architecture(&self, expected: &'static str, found: &Architecture) -> WeightsError {
        WeightsError::WrongArchitecture {
            file: self.inner.file.clone(),
            expected,
            found: found.title(),
        }
    }

    /// All metadata entries (format, config, source checksum, epoch, ...).
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.inner.metadata
    }

    /// The file name (or the name given to in-memory weights).
    pub fn file(&self) -> &Path {
        &self.inner.file
    }

    /// The names of all tensors in the file, sorted.
    pub fn tensor_names(&self) -> Vec<String> {
        let mut names: Vec<_> = self.inner.tensors.keys().cloned().collect();
        names.sort();
        names
    }

    /// Reads one tensor as stored (in its file dtype), or `None` if absent.
    pub fn raw_tensor(&self, key: &str) -> Result<Option<Tensor>, WeightsError> {
        let Some(info) = self.inner.tensors.get(key) else {
            return Ok(None);
        };
        self.inner.load(key, info).map(Some)
    }

    /// Builds a module tree from these weights, computing in `dtype` (F32 or F64), and
    /// checks that every tensor in the file was used. `build` receives a [`VarBuilder`]
    /// rooted at the checkpoint's top level, on the CPU.
    pub fn build<M>(
        &self,
        dtype: DType,
        build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
    ) -> Result<M, Error> {
        self.build_on(dtype, &Device::Cpu, build)
    }

    /// [`Weights::build`] with the [`VarBuilder`] on `device`: the tensors it hands out
    /// are on that device.
    pub fn build_on<M>(
        &self,
        dtype: DType,
        device: &Device,
        build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
    ) -> Result<M, Error> {
        let backend = Arc::new(CheckedBackend {
            weights: self.inner.clone(),
            used: Mutex::new(BTreeSet::new()),
            failure: Mutex::new(None),
        });
        let vb = VarBuilder::from_backend(Box::new(Shared(backend.clone())), dtype, device.clone());
        let module = match build(vb) {
            Ok(m) => m,
            Err(e) => {
                return Err(match backend.failure.lock().expect("poisoned").take() {
                    Some(w) => Error::Weights(w),
                    None => Error::Candle(e),
                })
            }
        };
        let used = backend.used.lock().expect("poisoned");
        let mut names: Vec<_> = self.inner.tensors.keys().collect();
        names.sort();
        for key in names {
            if !used.contains(key.as_str()) && !key.ends_with(".num_batches_tracked") {
                return Err(WeightsError::UnexpectedKey {
                    file: self.inner.file.clone(),
                    key: key.clone(),
                }
                .into());
            }
        }
        Ok(module)
    }
}

fn read_header(file: &Path, bytes: &[u8]) -> Result<(usize, Metadata), WeightsError> {
    SafeTensors::read_metadata(bytes).map_err(|e| WeightsError::Corrupt {
        file: file.to_path_buf(),
        reason: describe_safetensors_error(&e, bytes.len()),
    })
}

fn describe_safetensors_error(e: &safetensors::SafeTensorError, len: usize) -> String {
    use safetensors::SafeTensorError as E;
    match e {
        E::HeaderTooLarge => {
            "the header length field is implausibly large (is this a safetensors file?)".into()
        }
        E::HeaderTooSmall => format!("file is {len} bytes, too short for a safetensors header"),
        E::InvalidHeaderLength => {
            "header length points past the end of the file (truncated?)".into()
        }
        E::MetadataIncompleteBuffer => {
            "tensor data does not match the file length (truncated?)".into()
        }
        E::InvalidHeader(_) => "header is not UTF-8".into(),
        E::InvalidHeaderDeserialization(err) => format!("header is not valid JSON: {err}"),
        other => format!("{other:?}"),
    }
}

fn float_dtype(dtype: StDtype) -> Option<DType> {
    match dtype {
        StDtype::F16 => Some(DType::F16),
        StDtype::BF16 => Some(DType::BF16),
        StDtype::F32 => Some(DType::F32),
        StDtype::F64 => Some(DType::F64),
        _ => None,
    }
}

impl Inner {
    fn load(&self, key: &str, info: &TensorInfo) -> Result<Tensor, WeightsError> {
        let dtype = float_dtype(info.dtype).ok_or_else(|| WeightsError::BadDtype {
            file: self.file.clone(),
            key: key.to_string(),
            dtype: format!("{:?}", info.dtype),
        })?;
        let start = 8 + self.header_len + info.data_offsets.0;
        let end = 8 + self.header_len + info.data_offsets.1;
        let data = &self.buffer.bytes()[start..end];
        let corrupt = |e: candle_core::Error| WeightsError::Corrupt {
            file: self.file.clone(),
            reason: format!("tensor `{key}`: {e}"),
        };
        let t = Tensor::from_raw_buffer(data, dtype, &info.shape, &Device::Cpu).map_err(corrupt)?;
        let values = t
            .to_dtype(DType::F64)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f64>())
            .map_err(corrupt)?;
        if values.iter().any(|v| !v.is_finite()) {
            return Err(WeightsError::NonFinite {
                file: self.file.clone(),
                key: key.to_string(),
            });
        }
        Ok(t)
    }
}

/// The [`VarBuilder`] backend: every request is checked and recorded; the first failure is
/// kept as a typed error because candle's own error type would lose the structure.
struct CheckedBackend {
    weights: Arc<Inner>,
    used: Mutex<BTreeSet<String>>,
    failure: Mutex<Option<WeightsError>>,
}

impl CheckedBackend {
    fn fail(&self, e: WeightsError) -> candle_core::Error {
        let msg = e.to_string();
        let mut slot = self.failure.lock().expect("poisoned");
        if slot.is_none() {
            *slot = Some(e);
        }
        candle_core::Error::Msg(msg)
    }

    fn fetch(
        &self,
        name: &str,
        expected: Option<&Shape>,
        dtype: DType,
        device: &Device,
    ) -> candle_core::Result<Tensor> {
        let w = &self.weights;
        let info = w.tensors.get(name).ok_or_else(|| {
            self.fail(WeightsError::MissingKey {
                file: w.file.clone(),
                key: name.to_string(),
            })
        })?;
        if let Some(shape) = expected {
            if shape.dims() != info.shape.as_slice() {
                return Err(self.fail(WeightsError::ShapeMismatch {
                    file: w.file.clone(),
                    key: name.to_string(),
                    expected: shape.dims().to_vec(),
                    got: info.shape.clone(),
                }));
            }
        }
        let t = w.load(name, info).map_err(|e| self.fail(e))?;
        self.used.lock().expect("poisoned").insert(name.to_string());
        t.to_dtype(dtype)?.to_device(device)
    }
}

/// The handle the [`VarBuilder`] owns; the loader keeps another to read the results.
struct Shared(Arc<CheckedBackend>);

impl SimpleBackend for Shared {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.0.fetch(name, Some(&s), dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.fetch(name, None, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.weights.tensors.contains_key(name)
    }
}
