//! Primitive layers (spec, "Primitive layers"), shared by every block: 1x1 convolution as a
//! matrix product, batch norm in eval mode, instance norm over the point axis, layer norm,
//! linear layers, and the discrete selections (top-k, point gathers).
//!
//! Normalisation statistics are computed in two passes (mean, then the mean of squared
//! deviations), as PyTorch does; candle-nn's fused layer norm uses `E[x^2] - mean^2`, which
//! loses digits in f32.

use candle_core::{DType, Result, Tensor, D};
use candle_nn::VarBuilder;

/// 1x1 convolution over `[B, C_in, L]`: `y[o, l] = b[o] + sum_i W[o, i] x[i, l]`.
/// Keys `weight [out, in, 1, 1]`, `bias [out]`.
#[derive(Debug, Clone)]
pub struct Conv1x1 {
    weight: Tensor,
    bias: Tensor,
}

impl Conv1x1 {
    pub fn new(vb: VarBuilder, in_channels: usize, out_channels: usize) -> Result<Self> {
        let weight = vb
            .get((out_channels, in_channels, 1, 1), "weight")?
            .reshape((out_channels, in_channels))?;
        let bias = vb
            .get(out_channels, "bias")?
            .reshape((1, out_channels, 1))?;
        Ok(Self { weight, bias })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let b = x.dim(0)?;
        let w = self.weight.broadcast_left(b)?;
        w.matmul(&x.contiguous()?)?.broadcast_add(&self.bias)
    }
}

/// BatchNorm2d in eval mode over axis 1 of `[B, C, L]`:
/// `(x - running_mean) / sqrt(running_var + 1e-5) * weight + bias`, kept as one scale and
/// one shift per channel.
#[derive(Debug, Clone)]
pub struct BatchNorm {
    scale: Tensor,
    shift: Tensor,
}

impl BatchNorm {
    const EPS: f64 = 1e-5;

    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        let weight = vb.get(channels, "weight")?;
        let bias = vb.get(channels, "bias")?;
        let mean = vb.get(channels, "running_mean")?;
        let var = vb.get(channels, "running_var")?;
        let scale = weight.broadcast_div(&(var + Self::EPS)?.sqrt()?)?;
        let shift = (bias - (mean * &scale)?)?;
        Ok(Self {
            scale: scale.reshape((1, channels, 1))?,
            shift: shift.reshape((1, channels, 1))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.broadcast_mul(&self.scale)?.broadcast_add(&self.shift)
    }
}

/// A 1x1 convolution followed by batch norm: the `(conv, BN)` pairs of the checkpoint's
/// sequences (`attq.0`/`attq.1`, `local_att.0`/`.1`, ...).
#[derive(Debug, Clone)]
pub struct ConvBn {
    conv: Conv1x1,
    bn: BatchNorm,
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
            conv: Conv1x1::new(conv, in_channels, out_channels)?,
            bn: BatchNorm::new(bn, out_channels)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.bn.forward(&self.conv.forward(x)?)
    }
}

/// InstanceNorm2d without affine parameters over the last axis of `[B, C, L]`: each
/// `(b, c)` row is centred and divided by `sqrt(biased variance + eps)`. Instance
/// statistics are used at inference too (spec, "Primitive layers").
pub fn instance_norm(x: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_div(&(var + eps)?.sqrt()?)
}

/// LayerNorm over the last axis, eps 1e-5, with affine `weight` and `bias`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    const EPS: f64 = 1e-5;

    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?,
            bias: vb.get(dim, "bias")?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        instance_norm(x, Self::EPS)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// Linear layer on the last axis: `y = x W^T + b`.
#[derive(Debug, Clone)]
pub struct Linear {
    weight_t: Tensor,
    bias: Tensor,
}

impl Linear {
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        Ok(Self {
            weight_t: vb.get((out_dim, in_dim), "weight")?.t()?.contiguous()?,
            bias: vb.get(out_dim, "bias")?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.broadcast_matmul(&self.weight_t)?
            .broadcast_add(&self.bias)
    }
}

/// For each row of `scores [B, L]`, the indices of its `k` largest values, largest first,
/// as `u32 [B, k]`. Equal scores keep the lower index first.
pub fn top_k(scores: &Tensor, k: usize) -> Result<Tensor> {
    let b = scores.dim(0)?;
    let rows = scores.to_dtype(DType::F64)?.to_vec2::<f64>()?;
    let mut out = Vec::with_capacity(b * k);
    for row in &rows {
        out.extend(top_k_row(row, k));
    }
    Tensor::from_vec(out, (b, k), scores.device())
}

/// Indices of the `k` largest entries of `row`, largest first (ties: lower index first).
pub(crate) fn top_k_row(row: &[f64], k: usize) -> Vec<u32> {
    let mut idx: Vec<u32> = (0..row.len() as u32).collect();
    let cmp = |a: &u32, b: &u32| {
        row[*b as usize]
            .total_cmp(&row[*a as usize])
            .then_with(|| a.cmp(b))
    };
    if k < idx.len() {
        idx.select_nth_unstable_by(k, cmp);
        idx.truncate(k);
    }
    idx.sort_unstable_by(cmp);
    idx
}

/// `x[b, :, idx[b, j]]` for `x [B, C, L]` and `idx u32 [B, K]` -> `[B, C, K]`.
pub fn gather_columns(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let b = x.dim(0)?;
    let parts = (0..b)
        .map(|i| x.get(i)?.index_select(&idx.get(i)?, 1))
        .collect::<Result<Vec<_>>>()?;
    Tensor::stack(&parts, 0)
}

/// `x[b, idx[b, j], :]` for `x [B, L, C]` and `idx u32 [B, K]` -> `[B, K, C]`.
pub fn gather_rows(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let b = x.dim(0)?;
    let parts = (0..b)
        .map(|i| x.get(i)?.index_select(&idx.get(i)?, 0))
        .collect::<Result<Vec<_>>>()?;
    Tensor::stack(&parts, 0)
}
