//! Primitive layers of the candle backend (docs/architecture.md, "Primitive layers"): 1x1 convolution as a
//! batched matrix product, batch norm in eval mode, instance and layer norm in two passes,
//! linear layers, and the discrete selections (top-k, gathers).
//!
//! Parameters are read once on the host in f64, batch norms that follow a convolution are
//! folded into it there (`W' = s W`, `b' = s b + t`, as candle-nn's `Conv2d::absorb_bn`),
//! and the results are uploaded to the builder's device in its dtype. Everything after
//! that is candle ops on that device.

use candle_core::{Module, Result, Shape, Tensor, D};
use candle_nn::VarBuilder;

use crate::model::batch_norm::{bn_affine, fold_rows};
use crate::model::host::values;

/// `values` (computed in f64 on the host) as a tensor of `shape` in the builder's dtype, on
/// its device.
pub(crate) fn upload(values: &[f64], shape: impl Into<Shape>, vb: &VarBuilder) -> Result<Tensor> {
    Tensor::from_slice(values, shape, &candle_core::Device::Cpu)?
        .to_dtype(vb.dtype())?
        .to_device(vb.device())
}

/// A convolution with kernel `(1, taps)` over `[B, C_in, L]` as one matrix product: keys
/// `weight [out, in, 1, taps]`, `bias [out]`, the weight kept as `[out, in * taps]` (its
/// row-major order), so the input's rows must be ordered `(channel, tap)`. `taps = 1` is
/// the 1x1 convolution `y[o, l] = b[o] + sum_i W[o, i] x[i, l]`.
#[derive(Debug, Clone)]
pub struct Conv1x1 {
    weight: Tensor,
    bias: Tensor,
}

impl Conv1x1 {
    /// Loads a 1x1 convolution from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, in_channels: usize, out_channels: usize) -> Result<Self> {
        Self::load(&vb, None, in_channels, out_channels, 1)
    }

    /// A `(1, taps)` convolution at `conv`, with the eval batch norm at `bn` (if any)
    /// folded into it.
    pub(crate) fn load(
        conv: &VarBuilder,
        bn: Option<&VarBuilder>,
        in_channels: usize,
        out_channels: usize,
        taps: usize,
    ) -> Result<Self> {
        let mut w = values(&conv.get((out_channels, in_channels, 1, taps), "weight")?)?;
        let mut b = values(&conv.get(out_channels, "bias")?)?;
        if let Some(bn) = bn {
            let (s, t) = bn_affine(bn, out_channels)?;
            fold_rows(&mut w, &mut b, in_channels * taps, &s, &t);
        }
        Ok(Self {
            weight: upload(&w, (out_channels, in_channels * taps), conv)?,
            bias: upload(&b, (out_channels, 1), conv)?,
        })
    }
}

impl Module for Conv1x1 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let b = x.dim(0)?;
        self.weight
            .broadcast_left(b)?
            .matmul(&x.contiguous()?)?
            .broadcast_add(&self.bias)
    }
}

/// A 1x1 convolution followed by an eval batch norm, folded into one convolution at load:
/// the `(conv, BN)` pairs of the checkpoint's sequences (`attq.0`/`attq.1`, ...).
#[derive(Debug, Clone)]
pub struct ConvBn {
    conv: Conv1x1,
}

impl ConvBn {
    /// `conv` and `bn` are the two sub-builders (e.g. `vb.pp(0)` and `vb.pp(1)`).
    pub fn new(
        conv: VarBuilder,
        bn: VarBuilder,
        in_channels: usize,
        out_channels: usize,
    ) -> Result<Self> {
        Ok(Self {
            conv: Conv1x1::load(&conv, Some(&bn), in_channels, out_channels, 1)?,
        })
    }
}

impl Module for ConvBn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(x)
    }
}

/// BatchNorm2d in eval mode over axis 1 of `[B, C, L]`, as one scale and one shift per
/// channel: `(x - running_mean) / sqrt(running_var + 1e-5) * weight + bias`.
#[derive(Debug, Clone)]
pub struct BatchNorm {
    scale: Tensor,
    shift: Tensor,
}

impl BatchNorm {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        let (s, t) = bn_affine(&vb, channels)?;
        Ok(Self {
            scale: upload(&s, (channels, 1), &vb)?,
            shift: upload(&t, (channels, 1), &vb)?,
        })
    }
}

impl Module for BatchNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.broadcast_mul(&self.scale)?.broadcast_add(&self.shift)
    }
}

/// Normalises over the last axis in two passes (mean, then the mean of squared
/// deviations, PyTorch's biased variance) and multiplies by the inverse deviation, as
/// PyTorch's kernels do. candle-nn's fused layer norm uses `E[x^2] - mean^2`, which loses
/// digits in f32.
fn normalize_last(x: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_mul(&(var + eps)?.sqrt()?.recip()?)
}

/// InstanceNorm2d without affine parameters over the last axis of `[B, C, L]`; instance
/// statistics are used at inference too (docs/architecture.md, "Primitive layers").
pub fn instance_norm(x: &Tensor, eps: f64) -> Result<Tensor> {
    normalize_last(x, eps)
}

/// LayerNorm over the last axis, eps 1e-5, with affine `weight` and `bias`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    const EPS: f64 = 1e-5;

    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?,
            bias: vb.get(dim, "bias")?,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        normalize_last(x, Self::EPS)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// Linear layer on the last axis, `y = x W^T + b`: candle-nn's, loaded by the checkpoint's
/// names `weight [out, in]` and `bias [out]`.
pub fn linear(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<candle_nn::Linear> {
    candle_nn::linear(in_dim, out_dim, vb)
}

/// For each row of `scores [B, L]` (or `[B, R, L]`), the indices of its `k` largest values
/// along the last axis, largest first, `u32`. On the CPU candle's arg-sort is stable, so
/// equal scores keep the lower index first, as the reference's (and the fused engine's)
/// selection does; a device's sort may order exact ties differently.
pub fn top_k(scores: &Tensor, k: usize) -> Result<Tensor> {
    scores
        .contiguous()?
        .arg_sort_last_dim(false)?
        .narrow(D::Minus1, 0, k)?
        .contiguous()
}

/// `x[b, :, idx[b, j]]` for `x [B, C, L]` and `idx u32 [B, K]` -> `[B, C, K]`.
pub fn gather_columns(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let (b, c, _) = x.dims3()?;
    let k = idx.dim(1)?;
    let idx = idx.unsqueeze(1)?.broadcast_as((b, c, k))?.contiguous()?;
    x.contiguous()?.gather(&idx, 2)
}

/// `x[b, idx[b, j], :]` for `x [B, L, C]` and `idx u32 [B, K]` -> `[B, K, C]`.
pub fn gather_rows(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let (b, _, c) = x.dims3()?;
    let k = idx.dim(1)?;
    let idx = idx.unsqueeze(2)?.broadcast_as((b, k, c))?.contiguous()?;
    x.contiguous()?.gather(&idx, 1)
}
