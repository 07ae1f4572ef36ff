//! Parameters as the loaders of both backends read them: on the host, in f64, where batch
//! norms are folded and weights rearranged before they are stored in the network's dtype.

use candle_core::{DType, Result, Tensor};

/// Reads a parameter tensor as f64 values, flattened (its shape is checked by the builder).
pub fn values(t: &Tensor) -> Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
}
