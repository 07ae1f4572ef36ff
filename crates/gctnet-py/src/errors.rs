//! The library's errors as Python exceptions: one class per kind, defined in
//! `gctnet/errors.py` (so that the input and option errors are also `ValueError`s), with
//! the library's own message.

use gctnet::Error;
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyType;

/// The exception classes of `gctnet.errors`, one per kind of [`Error`].
#[derive(Debug, Clone, Copy)]
pub enum Kind {
    Weights,
    Input,
    InvalidOption,
    Unsupported,
    Device,
    Geometry,
    Data,
    Dataset,
    Image,
    Internal,
}

impl Kind {
    fn class_name(self) -> &'static str {
        match self {
            Kind::Weights => "WeightsError",
            Kind::Input => "InputError",
            Kind::InvalidOption => "InvalidOptionError",
            Kind::Unsupported => "UnsupportedError",
            Kind::Device => "DeviceError",
            Kind::Geometry => "GeometryError",
            Kind::Data => "DataError",
            Kind::Dataset => "DatasetError",
            Kind::Image => "ImageError",
            Kind::Internal => "InternalError",
        }
    }

    fn of(err: &Error) -> Self {
        match err {
            Error::Weights(_) => Kind::Weights,
            Error::Input(_) => Kind::Input,
            Error::Data(_) => Kind::Data,
            Error::Dataset(_) => Kind::Dataset,
            Error::Geometry { .. } => Kind::Geometry,
            Error::Device { .. } => Kind::Device,
            Error::Unsupported(_) => Kind::Unsupported,
            Error::InvalidOption { .. } | Error::UnknownName { .. } => Kind::InvalidOption,
            Error::Image(_) => Kind::Image,
            _ => Kind::Internal,
        }
    }
}

/// An exception of class `kind` with `message`.
pub fn raise(kind: Kind, message: impl Into<String>) -> PyErr {
    let message = message.into();
    Python::attach(|py| {
        let class = py
            .import("gctnet.errors")
            .and_then(|m| m.getattr(kind.class_name()))
            .ok()
            .and_then(|c| c.cast_into::<PyType>().ok());
        match class {
            Some(class) => PyErr::from_type(class, message),
            // A broken installation (errors.py missing): still raise, with the message.
            None => PyRuntimeError::new_err(message),
        }
    })
}

/// The library error as the exception of its kind, with the library's message.
pub fn to_py(err: Error) -> PyErr {
    raise(Kind::of(&err), err.to_string())
}

/// `Result` with the exception already made.
pub trait OrRaise<T> {
    /// Maps the library error to its exception.
    fn or_raise(self) -> PyResult<T>;
}

impl<T, E: Into<Error>> OrRaise<T> for Result<T, E> {
    fn or_raise(self) -> PyResult<T> {
        self.map_err(|e| to_py(e.into()))
    }
}
