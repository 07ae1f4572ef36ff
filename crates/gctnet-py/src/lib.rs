//! Python bindings of gctnet: the extension module `gctnet._gctnet`, which the package
//! `gctnet` (python/gctnet) re-exports. A thin shell over the library's API: every
//! computation, default and message is the library's; this crate converts NumPy arrays
//! and errors, and releases the GIL while the library computes.

#![deny(unsafe_code)]

mod arrays;
mod errors;
mod eval;
mod images;
mod pruner;
mod robust;

use pyo3::prelude::*;

/// gctnet's native module (use the package `gctnet`, which re-exports it).
#[pymodule]
fn _gctnet(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("ROBUST_OPTIONS", robust::OPTION_NAMES.to_vec())?;
    m.add("FAILED_POSE_ERROR", gctnet::geometry::FAILED_POSE_ERROR)?;
    m.add_class::<pruner::PyPruner>()?;
    m.add_class::<pruner::PyPruned>()?;
    m.add_class::<robust::PyRobustEstimate>()?;
    m.add_class::<robust::PyRobustFundamental>()?;
    m.add_class::<images::PyImageMatches>()?;
    m.add_class::<eval::PyDataset>()?;
    m.add_class::<eval::PyPair>()?;
    m.add_function(wrap_pyfunction!(robust::robust_essential, m)?)?;
    m.add_function(wrap_pyfunction!(robust::robust_fundamental, m)?)?;
    m.add_function(wrap_pyfunction!(images::match_images, m)?)?;
    m.add_function(wrap_pyfunction!(eval::pose_error, m)?)?;
    m.add_function(wrap_pyfunction!(eval::precision_recall_f1, m)?)?;
    m.add_function(wrap_pyfunction!(eval::summarise, m)?)?;
    Ok(())
}
