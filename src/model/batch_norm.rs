//! Eval-mode batch norm as one scale and one shift per channel, and its folding into the
//! convolution before it (`W' = s W`, `b' = s b + t`, as candle-nn's `Conv2d::absorb_bn`),
//! computed in f64 at load and rounded once (docs/architecture.md, "Primitive layers").

use candle_core::Result;
use candle_nn::VarBuilder;

use super::host::values;

/// BatchNorm's eps in the checkpoints (PyTorch's default).
const EPS: f64 = 1e-5;

/// Eval batch norm as one scale and one shift per channel, in f64:
/// `(x - running_mean) / sqrt(running_var + 1e-5) * weight + bias`.
pub fn bn_affine(vb: &VarBuilder, channels: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    let get = |name: &str| values(&vb.get(channels, name)?);
    let (w, b) = (get("weight")?, get("bias")?);
    let (mean, var) = (get("running_mean")?, get("running_var")?);
    let scale: Vec<f64> = w
        .iter()
        .zip(&var)
        .map(|(w, v)| w / (v + EPS).sqrt())
        .collect();
    let shift = b
        .iter()
        .zip(&mean)
        .zip(&scale)
        .map(|((b, m), s)| b - m * s)
        .collect();
    Ok((scale, shift))
}

/// `W <- diag(s) W`, `b <- s b + t` for `W [O, I]` row-major.
pub fn fold_rows(w: &mut [f64], b: &mut [f64], inp: usize, s: &[f64], t: &[f64]) {
    for (o, row) in w.chunks_mut(inp).enumerate() {
        row.iter_mut().for_each(|v| *v *= s[o]);
        b[o] = b[o] * s[o] + t[o];
    }
}
