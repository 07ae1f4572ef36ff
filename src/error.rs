//! The library's error types: callers match on these; the CLI prints them.

use std::path::PathBuf;

use crate::geometry::GeometryError;

/// Everything that can go wrong while opening a weights file. Each variant names the file
/// (`file`) and, where there is one, the tensor at fault (`key`).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WeightsError {
    /// The file cannot be opened or read.
    #[error("{file}: cannot read the file: {source}")]
    Io {
        /// The weights file.
        file: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// The path names a directory, not a file.
    #[error("{file}: is a directory, not a safetensors weights file")]
    IsDirectory {
        /// The path given.
        file: PathBuf,
    },
    /// The safetensors header or layout is broken (truncated file, bad JSON, ...).
    #[error("{file}: not a valid safetensors file: {reason}")]
    Corrupt {
        /// The weights file.
        file: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A valid safetensors file without the converter's metadata, or with a configuration
    /// this engine cannot run.
    #[error(
        "{file}: not a gctnet weights file: {reason} (convert checkpoints with convert/convert.py)"
    )]
    NotGctnet {
        /// The weights file.
        file: PathBuf,
        /// Which metadata entry is missing or wrong.
        reason: String,
    },
    /// A converted checkpoint of an architecture this engine does not run (metadata
    /// `architecture`, e.g. `clnet`).
    #[error("{file}: a `{architecture}` checkpoint (metadata `architecture`); this engine runs GCT-Net and OANet checkpoints (docs/oanet.md, \"Next checkpoints of the family\")")]
    UnsupportedArchitecture {
        /// The weights file.
        file: PathBuf,
        /// The metadata's `architecture` entry.
        architecture: String,
    },
    /// A checkpoint of one architecture asked for as another (e.g. an OANet file's
    /// GCT-Net configuration).
    #[error("{file}: holds an {found} checkpoint, not {expected}")]
    WrongArchitecture {
        /// The weights file.
        file: PathBuf,
        /// The architecture asked for.
        expected: &'static str,
        /// The architecture the file holds.
        found: &'static str,
    },
    /// The converter's `config` entry holds a value outside its range.
    #[error("{file}: metadata `config`: {source}")]
    BadConfig {
        /// The weights file.
        file: PathBuf,
        /// Which key, and why.
        #[source]
        source: ConfigError,
    },
    /// A tensor the network needs is absent.
    #[error("{file}: missing tensor `{key}`")]
    MissingKey {
        /// The weights file.
        file: PathBuf,
        /// The checkpoint key, e.g. `ds_0.gc.inter1.gamma`.
        key: String,
    },
    /// A tensor has another shape than the configuration implies.
    #[error("{file}: tensor `{key}` has shape {got:?}, expected {expected:?}")]
    ShapeMismatch {
        /// The weights file.
        file: PathBuf,
        /// The checkpoint key.
        key: String,
        /// The shape the network needs.
        expected: Vec<usize>,
        /// The shape in the file.
        got: Vec<usize>,
    },
    /// A tensor is not stored as a float type.
    #[error(
        "{file}: tensor `{key}` has dtype {dtype}, expected a float type (f32, f16, bf16, f64)"
    )]
    BadDtype {
        /// The weights file.
        file: PathBuf,
        /// The checkpoint key.
        key: String,
        /// The stored dtype.
        dtype: String,
    },
    /// The file holds a tensor the network does not use (another architecture?).
    #[error("{file}: unexpected tensor `{key}` (is this a checkpoint of another architecture?)")]
    UnexpectedKey {
        /// The weights file.
        file: PathBuf,
        /// The unused key.
        key: String,
    },
    /// A tensor holds a NaN or an infinity.
    #[error("{file}: tensor `{key}` holds a non-finite value")]
    NonFinite {
        /// The weights file.
        file: PathBuf,
        /// The checkpoint key.
        key: String,
    },
}

/// A [`crate::Config`] value outside the range the network can run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{key}` = {value}: {reason}")]
#[non_exhaustive]
pub struct ConfigError {
    /// The configuration key, e.g. `keep_rate`.
    pub key: &'static str,
    /// Its value, as written.
    pub value: String,
    /// The range it must lie in, or what it breaks.
    pub reason: String,
}

/// Why an architecture needs the correspondences it does.
fn min_points_reason(architecture: &str) -> &'static str {
    match architecture {
        "GCT-Net" => "two halvings must leave 8 for the eight-point step, and kNN uses k = 9",
        _ => "its eight-point step sees every correspondence and needs 8",
    }
}

/// Problems with the correspondences handed to the network.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum InputError {
    /// Not `[B, N, 4]` (the shape that was given).
    #[error("expected correspondences of shape [B, N, 4] (x1, y1, x2, y2), got {0:?}")]
    BadShape(Vec<usize>),
    /// Not f32 or f64 (the dtype that was given).
    #[error("expected f32 or f64 correspondences, got {0}")]
    BadDtype(String),
    /// Fewer correspondences than the network's minimum.
    #[error("{got} correspondences given, {architecture} needs at least {min} ({why})", why = min_points_reason(architecture))]
    TooFewPoints {
        /// How many were given.
        got: usize,
        /// [`crate::Architecture::min_points`].
        min: usize,
        /// [`crate::Architecture::title`].
        architecture: &'static str,
    },
    /// Side channels that do not pair with the matches: pair `pair`'s hold `values`
    /// values for `matches` matches (a multiple of it, the same for every pair, is
    /// needed), or the batch has another number of pairs (`pair` is then that number).
    #[error("the side channels of pair {pair} hold {values} values for {matches} matches: give the same number of side channels per match for every pair")]
    UnpairedSideChannels {
        /// The pair at fault.
        pair: usize,
        /// How many side values it has.
        values: usize,
        /// How many matches it has.
        matches: usize,
    },
    /// Not `[B, N, 4 + S]` for a checkpoint that reads `S` side channels after each
    /// correspondence's coordinates (the shape that was given).
    #[error("expected correspondences of shape [B, N, {width}] (x1, y1, x2, y2, then the checkpoint's {side_channels} side channel(s): ratio test, mutual check), got {shape:?}", width = 4 + side_channels)]
    BadSideChannels {
        /// The shape given.
        shape: Vec<usize>,
        /// The side channels the checkpoint reads.
        side_channels: usize,
    },
    /// A NaN or infinite coordinate.
    #[error("correspondence {index} of pair {pair} holds a non-finite value ({value})")]
    NonFinite {
        /// The pair within the batch.
        pair: usize,
        /// The correspondence within the pair.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// A batch of no pairs.
    #[error("the batch holds no pairs (B = 0)")]
    EmptyBatch,
    /// A finite value that the network's f32 arithmetic cannot hold (|x| > f32::MAX).
    #[error("correspondence {index} of pair {pair} holds {value:e}, beyond the f32 range (|x| <= 3.4e38) the network computes in")]
    OutOfF32Range {
        /// The pair within the batch.
        pair: usize,
        /// The correspondence within the pair.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// A coordinate far outside the camera-normalised range
    /// ([`crate::model::PIXEL_LIKE_MAGNITUDE`]): pixel coordinates, most likely.
    #[error("correspondence {index} of pair {pair} has coordinate {shown}, far outside the camera-normalised range (|x| <= {limit}, a 179 degree field of view): {hint}", limit = crate::model::constants::PIXEL_LIKE_MAGNITUDE, shown = short(*.value), hint = not_normalised_hint(*.value))]
    NotNormalised {
        /// The pair within the batch.
        pair: usize,
        /// The correspondence holding the largest magnitude of the pair.
        index: usize,
        /// That coordinate.
        value: f64,
    },
    /// Input from which no essential matrix can be determined (too few distinct points,
    /// or a coordinate that never varies).
    #[error("pair {pair} is degenerate: {reason}")]
    Degenerate {
        /// The pair within the batch.
        pair: usize,
        /// What is degenerate about it.
        reason: String,
    },
    /// Two point lists of different lengths given as matches.
    #[error(
        "{image1} points in image 1 but {image2} in image 2; matches must pair them one to one"
    )]
    UnpairedPoints {
        /// Points of image 1.
        image1: usize,
        /// Points of image 2.
        image2: usize,
    },
    /// Per-match scores of another length than the matches.
    #[error("{scores} scores for {matches} matches; give one score per match")]
    UnpairedScores {
        /// How many scores.
        scores: usize,
        /// How many matches.
        matches: usize,
    },
    /// A batch whose pairs hold different numbers of matches.
    #[error("pair {pair} has {matches} matches but pair 0 has {first}; a batch needs equal sizes")]
    UnequalPairs {
        /// The first pair of another size.
        pair: usize,
        /// Its number of matches.
        matches: usize,
        /// The number of matches of pair 0.
        first: usize,
    },
}

/// A value as written, or in exponent form beyond a million.
fn short(value: f64) -> String {
    if value.abs() < 1e6 {
        value.to_string()
    } else {
        format!("{value:e}")
    }
}

/// Pixel coordinates of real images stay below a million; beyond that the values are
/// neither pixels nor normalised.
fn not_normalised_hint(value: f64) -> &'static str {
    if value.abs() <= 1e6 {
        "these look like pixel coordinates; normalise them with the intrinsics first (x = K^-1 [u, v, 1])"
    } else {
        "larger than even pixel coordinates of any image"
    }
}

/// A data file (`.npy` / `.npz`) that cannot be read or written as asked.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {reason}")]
#[non_exhaustive]
pub struct DataError {
    /// The file.
    pub file: PathBuf,
    /// What is wrong.
    pub reason: String,
}

/// What kind of defect a [`DatasetError`] reports, so that a caller can skip bad pairs
/// and still stop on a file it cannot read at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum DatasetErrorKind {
    /// The file cannot be opened, listed or decoded (truncated, not HDF5 or `.npz`).
    Unreadable,
    /// A group (HDF5) or array (`.npz`) the format requires is absent.
    Missing,
    /// A dataset or array has another shape than the format defines.
    BadShape,
    /// A dataset or array has an element type the format does not allow.
    BadDtype,
    /// A pair has fewer correspondences than the network accepts.
    TooFewPoints,
    /// A coordinate, rotation or translation holds a NaN or an infinity.
    NonFinite,
    /// A value outside what it may be: a camera matrix with a zero focal length or skew.
    BadValue,
}

/// A defect in an evaluation data set (an OANet-format HDF5 file or a directory of
/// `.npz` pairs), naming the file, the group or array, and the pair.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{}{}{}: {reason}", file.display(), group.as_ref().map(|g| format!(", group `{g}`")).unwrap_or_default(), pair.as_ref().map(|p| format!(", pair {p}")).unwrap_or_default())]
#[non_exhaustive]
pub struct DatasetError {
    /// The file at fault (the HDF5 file, or the pair's `.npz`).
    pub file: PathBuf,
    /// The HDF5 group or `.npz` array at fault, where there is one.
    pub group: Option<String>,
    /// The pair at fault (its dataset name in the HDF5 groups), where there is one.
    pub pair: Option<String>,
    /// What kind of defect it is.
    pub kind: DatasetErrorKind,
    /// What is wrong, in words.
    pub reason: String,
}

impl DatasetError {
    /// An error about `file`, optionally about one group (or array) and one pair.
    pub fn new(
        file: &std::path::Path,
        group: Option<&str>,
        pair: Option<&str>,
        kind: DatasetErrorKind,
        reason: impl Into<String>,
    ) -> Self {
        Self {
            file: file.to_path_buf(),
            group: group.map(str::to_owned),
            pair: pair.map(str::to_owned),
            kind,
            reason: reason.into(),
        }
    }

    /// Whether only this pair is bad and the rest of the file may still be read.
    pub fn is_pair_error(&self) -> bool {
        self.pair.is_some()
    }
}

/// The library's top-level error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The weights file is unusable.
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// The correspondences are unusable.
    #[error(transparent)]
    Input(#[from] InputError),
    /// A data file is unusable.
    #[error(transparent)]
    Data(#[from] DataError),
    /// An evaluation data set is unusable.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// The geometry failed for one pair (e.g. a degenerate system); `stage` says which
    /// step, and the message says what went wrong in terms of the input and the network.
    #[error("pair {pair}: {stage} failed: {}", in_user_terms(*stage, source))]
    Geometry {
        /// The pair within the batch.
        pair: usize,
        /// The step that failed.
        stage: GeometryStage,
        /// What the geometry reported (its indices count within that step's input).
        #[source]
        source: GeometryError,
    },
    /// A compute device that does not exist or that this build cannot use (`spec` is what
    /// was asked for, e.g. `cuda:1`).
    #[error("device `{spec}`: {reason}")]
    Device {
        /// The device as asked for.
        spec: String,
        /// Why it cannot be used.
        reason: String,
    },
    /// A combination of options this build, backend or CPU does not offer.
    #[error("unsupported: {0}")]
    Unsupported(Unsupported),
    /// An option outside its range (`option` as the builder names it).
    #[error("`{option}` = {value}: {reason}")]
    InvalidOption {
        /// The option.
        option: &'static str,
        /// Its value, as given.
        value: String,
        /// The range it must lie in.
        reason: &'static str,
    },
    /// A name that denotes no choice of an option ([`crate::Backend`] and
    /// [`crate::Precision`] from strings).
    #[error("unknown {what} `{name}`: expected {expected}")]
    UnknownName {
        /// What was being named (`backend`, `precision`).
        what: &'static str,
        /// The name given.
        name: String,
        /// The names there are.
        expected: &'static str,
    },
    /// An image cannot be read or matched (feature `images`).
    #[cfg(feature = "images")]
    #[error(transparent)]
    Image(#[from] crate::matching::ImageError),
    /// A tensor operation failed (an internal error).
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// What [`Error::Unsupported`] reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Unsupported {
    /// bf16 precision asked for on the candle backend.
    #[error("bf16 precision runs on the fused engine only (backend fused)")]
    Bf16OnCandle,
    /// bf16 precision asked for with an OANet checkpoint.
    #[error("bf16 precision runs GCT-Net checkpoints only; OANet runs in f32 or f64")]
    Bf16OnOaNet,
    /// A bf16 kernel asked for where the CPU or the operating system lacks its
    /// instructions (AMX: AMX-BF16, AMX-TILE and the OS's tile permission; AVX512-BF16:
    /// AVX-512F, BW and BF16).
    #[error("the {} bf16 kernel does not run on this machine: its CPU or operating system lacks the instructions (leave the kernel unset for the best one here, {})", kernel.name(), crate::model::Bf16Kernel::best().name())]
    Bf16KernelUnavailable {
        /// The kernel asked for.
        kernel: crate::model::Bf16Kernel,
    },
    /// f64 asked for on a Metal device, which has no double precision.
    #[error("f64 does not run on device metal:{gpu} (Apple GPUs, and so candle's Metal backend, have no double precision); use f32")]
    F64OnMetal {
        /// The Metal device's number.
        gpu: usize,
    },
    /// No weights given, in a build without the bundled ones.
    #[error("no weights given, and this build has no bundled weights (feature `bundled-weights`)")]
    NoBundledWeights,
    /// Camera-normalised matches given to a network trained in fundamental-matrix mode
    /// (or pixels to one trained on camera-normalised coordinates).
    #[error("these weights were trained in {trained} mode; {asked}")]
    ModelMismatch {
        /// The checkpoint's mode, `essential` or `fundamental` (`Config::fundamental`).
        trained: &'static str,
        /// What was asked of it, and what to call instead.
        asked: &'static str,
    },
}

/// `Result` with the library's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The geometric step at which a pair failed ([`Error::Geometry`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum GeometryStage {
    /// The weighted eight-point step inside the forward pass, on the correspondences the
    /// second DS block kept (docs/architecture.md, "Weighted eight-point").
    EightPoint,
    /// Robust estimation on all of the pair's correspondences.
    Robust,
    /// The pose recovered from the network's essential matrix.
    Pose,
    /// The network's `F_n` taken back to pixels in fundamental-matrix mode
    /// (docs/architecture.md, "Fundamental-matrix mode").
    Unnormalisation,
}

impl std::fmt::Display for GeometryStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            GeometryStage::EightPoint => "the network's weighted eight-point step",
            GeometryStage::Robust => "robust estimation",
            GeometryStage::Pose => "the pose recovery from the network's essential matrix",
            GeometryStage::Unnormalisation => {
                "taking the network's fundamental matrix back to pixels (T2^T F_n T1)"
            }
        })
    }
}

/// The geometry's own message, restated where its wording would mislead: inside the
/// eight-point step "weights" are the network's outputs on the kept subset, not the
/// weights file, and their indices are not the input's.
fn in_user_terms(stage: GeometryStage, source: &GeometryError) -> String {
    match (stage, source) {
        (GeometryStage::EightPoint, GeometryError::NonFinite { .. }) => {
            "the network's output for this pair is not finite (NaN or infinity), so no \
             essential matrix can be solved; the weights file may not suit this input"
                .to_string()
        }
        (GeometryStage::EightPoint, GeometryError::AllWeightsZero { count }) => format!(
            "the network gave zero weight to all {count} correspondences that reached this \
             step: it sees no consistent motion in this pair"
        ),
        (GeometryStage::EightPoint, GeometryError::TooFewPoints { needed, got }) => format!(
            "the network gave a non-zero weight to only {got} of the correspondences that \
             reached this step; the eight-point step needs {needed}"
        ),
        _ => source.to_string(),
    }
}
