//! The library's error types: callers match on these; the CLI prints them.

use std::path::PathBuf;

use crate::geometry::GeometryError;

/// Everything that can go wrong while opening a weights file. Each variant names the file
/// and, where there is one, the tensor at fault.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{file}: cannot read the file: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: not a valid safetensors file: {reason}")]
    Corrupt { file: PathBuf, reason: String },
    #[error(
        "{file}: not a gctnet weights file: {reason} (convert checkpoints with convert/convert.py)"
    )]
    NotGctnet { file: PathBuf, reason: String },
    #[error("{file}: missing tensor `{key}`")]
    MissingKey { file: PathBuf, key: String },
    #[error("{file}: tensor `{key}` has shape {got:?}, expected {expected:?}")]
    ShapeMismatch {
        file: PathBuf,
        key: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    #[error(
        "{file}: tensor `{key}` has dtype {dtype}, expected a float type (f32, f16, bf16, f64)"
    )]
    BadDtype {
        file: PathBuf,
        key: String,
        dtype: String,
    },
    #[error("{file}: unexpected tensor `{key}` (is this a checkpoint of another architecture?)")]
    UnexpectedKey { file: PathBuf, key: String },
    #[error("{file}: tensor `{key}` holds a non-finite value")]
    NonFinite { file: PathBuf, key: String },
}

/// Problems with the correspondences handed to the network.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error("expected correspondences of shape [B, N, 4] (x1, y1, x2, y2), got {0:?}")]
    BadShape(Vec<usize>),
    #[error("expected f32 or f64 correspondences, got {0}")]
    BadDtype(String),
    #[error("{got} correspondences given, GCT-Net needs at least {min} (two halvings must leave 8 for the eight-point step, and kNN uses k = 9)")]
    TooFewPoints { got: usize, min: usize },
    #[error("correspondence {index} of pair {pair} holds a non-finite value ({value})")]
    NonFinite {
        pair: usize,
        index: usize,
        value: f64,
    },
    #[error("{0}")]
    Other(String),
}

/// A data file (`.npy` / `.npz`) that cannot be read or written as asked.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {reason}")]
pub struct DataError {
    pub file: PathBuf,
    pub reason: String,
}

/// The library's top-level error.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error(transparent)]
    Input(#[from] InputError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("pair {pair}: {source}")]
    Geometry {
        pair: usize,
        #[source]
        source: GeometryError,
    },
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
