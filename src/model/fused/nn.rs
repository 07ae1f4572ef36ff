//! Primitive layers (docs/architecture.md, "Primitive layers"), shared by every block: 1x1 convolution as a
//! matrix product, batch norm in eval mode, instance norm over the point axis, layer norm,
//! linear layers, and the discrete selections (top-k, point gathers).
//!
//! Each layer keeps its parameters in the network's dtype and runs on one pair at a time
//! through `super::kernels`; the tensor-level `forward`s loop over the batch. Eval-mode
//! batch norms that follow a convolution are folded into it at load (`W' = s W`,
//! `b' = s b + t`), computed in f64 and rounded once.
//!
//! Normalisation statistics are computed in two passes (mean, then the mean of squared
//! deviations), as PyTorch does; candle-nn's fused layer norm uses `E[x^2] - mean^2`, which
//! loses digits in f32.

use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;

use super::kernels::{self, mats, stack, top_k_of, Bf16Weight, Buf, Mat, Real, View};
use crate::model::batch_norm::{bn_affine, fold_rows};
use crate::model::host::values;
use crate::model::trace::Trace;

/// Runs `$body` with `$t` the Rust type of `$dtype` (f32 or f64).
macro_rules! dispatch {
    ($dtype:expr, $t:ident => $body:expr) => {
        match $dtype {
            candle_core::DType::F32 => {
                type $t = f32;
                $body
            }
            candle_core::DType::F64 => {
                type $t = f64;
                $body
            }
            other => Err(candle_core::Error::Msg(format!(
                "the network computes in f32 or f64, not {other:?}"
            ))),
        }
    };
}
pub(crate) use dispatch;

/// Applies `f` to every pair of `x [B, R, C]` (converted to `T`) and stacks the results.
pub(crate) fn per_pair<T: Real>(x: &Tensor, f: impl Fn(&Mat<T>) -> Mat<T>) -> Result<Tensor> {
    let out: Vec<Mat<T>> = mats::<T>(x)?.iter().map(f).collect();
    stack(&out)
}

/// The same for a function of two tensors of equal batch size.
pub(crate) fn per_pair2<T: Real>(
    a: &Tensor,
    b: &Tensor,
    f: impl Fn(&Mat<T>, &Mat<T>) -> Mat<T>,
) -> Result<Tensor> {
    let (a, b) = (mats::<T>(a)?, mats::<T>(b)?);
    if a.len() != b.len() {
        candle_core::bail!("batch sizes differ: {} and {}", a.len(), b.len());
    }
    let out: Vec<Mat<T>> = a.iter().zip(&b).map(|(a, b)| f(a, b)).collect();
    stack(&out)
}

/// Recording one pair's matrix into a [`Trace`], as `[1, R, C]`.
pub(crate) trait RecordMat {
    /// Records `m` under `scope.name`, building the tensor only when recording.
    fn record_mat<T: Real>(&self, name: &str, m: &Mat<T>) -> Result<()>;
}

impl RecordMat for Trace {
    fn record_mat<T: Real>(&self, name: &str, m: &Mat<T>) -> Result<()> {
        self.record_with(name, || m.to_tensor())
    }
}

/// Checks that axis `axis` of the rank-3 `x` has length `want`.
pub(crate) fn expect_dim(what: &str, x: &Tensor, axis: usize, want: usize) -> Result<()> {
    let dims = x.dims3()?;
    let got = [dims.0, dims.1, dims.2][axis];
    if got != want {
        candle_core::bail!(
            "{what}: axis {axis} is {got}, expected {want} ({:?})",
            x.dims()
        );
    }
    Ok(())
}

fn buf_len(b: &Buf) -> usize {
    match b {
        Buf::F32(v) => v.len(),
        Buf::F64(v) => v.len(),
    }
}

/// 1x1 convolution over `[B, C_in, L]`: `y[o, l] = b[o] + sum_i W[o, i] x[i, l]`.
/// Keys `weight [out, in, 1, 1]`, `bias [out]`.
#[derive(Debug, Clone)]
pub struct Conv1x1 {
    weight: Buf,
    /// The weight prepared for bf16 products, in a network loaded for them.
    bf16: Option<Bf16Weight>,
    bias: Buf,
    in_channels: usize,
}

impl Conv1x1 {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, in_channels: usize, out_channels: usize) -> Result<Self> {
        let (w, b) = Self::read(&vb, in_channels, out_channels)?;
        Self::from_f64(&w, &b, in_channels, vb.dtype())
    }

    /// The raw `weight [out * in]` and `bias [out]` as f64.
    pub(crate) fn read(
        vb: &VarBuilder,
        in_channels: usize,
        out_channels: usize,
    ) -> Result<(Vec<f64>, Vec<f64>)> {
        let w = values(&vb.get((out_channels, in_channels, 1, 1), "weight")?)?;
        let b = values(&vb.get(out_channels, "bias")?)?;
        Ok((w, b))
    }

    pub(crate) fn from_f64(w: &[f64], b: &[f64], in_channels: usize, dtype: DType) -> Result<Self> {
        let weight = Buf::new(w, dtype)?;
        let bf16 = match (&weight, kernels::bf16_weights_kernel()) {
            (Buf::F32(w32), Some((kernel, terms))) => {
                Some(Bf16Weight::new(w32, b.len(), in_channels, kernel, terms))
            }
            _ => None,
        };
        Ok(Self {
            weight,
            bf16,
            bias: Buf::new(b, dtype)?,
            in_channels,
        })
    }

    /// A convolution followed by an eval batch norm, folded into one.
    pub(crate) fn folded(
        conv: &VarBuilder,
        bn: &VarBuilder,
        in_channels: usize,
        out_channels: usize,
    ) -> Result<Self> {
        let (mut w, mut b) = Self::read(conv, in_channels, out_channels)?;
        let (s, t) = bn_affine(bn, out_channels)?;
        fold_rows(&mut w, &mut b, in_channels, &s, &t);
        Self::from_f64(&w, &b, in_channels, conv.dtype())
    }

    /// Applies the module.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        expect_dim("1x1 convolution", x, 1, self.in_channels)?;
        dispatch!(self.weight.dtype(), T => per_pair::<T>(x, |m| self.run(m.view())))
    }

    pub(crate) fn run<T: Real>(&self, x: View<T>) -> Mat<T> {
        kernels::affine(
            T::slice(&self.weight),
            self.bf16.as_ref(),
            T::slice(&self.bias),
            x,
        )
    }

    /// [`Conv1x1::run`] into `dst` (a dense `[out, L]` slice) of the `x [in, L]` whose row `r` `row(r, buf)` writes into
    /// `buf` (`L` long, every element): with bf16 products the rows go straight into the
    /// product's bf16 operand, `x` never stored (`kernels::affine_rows_into`).
    pub(crate) fn run_rows_into<T: Real>(
        &self,
        cols: usize,
        row: impl Fn(usize, &mut [T]) + Sync,
        dst: &mut [T],
    ) {
        kernels::affine_rows_into(
            dst,
            T::slice(&self.weight),
            self.bf16.as_ref(),
            T::slice(&self.bias),
            cols,
            row,
        )
    }

    pub(crate) fn in_channels(&self) -> usize {
        self.in_channels
    }

    pub(crate) fn dtype(&self) -> DType {
        self.weight.dtype()
    }

    pub(crate) fn out_channels(&self) -> usize {
        buf_len(&self.bias)
    }

    /// `(W x + b)^T`, `[L, out]`.
    pub(crate) fn run_t<T: Real>(&self, x: View<T>) -> Mat<T> {
        kernels::affine_t(
            T::slice(&self.weight),
            self.bf16.as_ref(),
            T::slice(&self.bias),
            x,
        )
    }
}

/// A 1x1 convolution over edge features `[f_i; f_i - f_j]` (input `2C`), as its two per-point
/// products: `centre = (Wa + Wb) f + b` and `neighbour = Wb f`, for `taps` column taps
/// (`taps` = 3 for the `(1,3)` kernel, whose neighbour products are stacked by tap).
#[derive(Debug, Clone)]
pub(crate) struct EdgeConv {
    centre: Conv1x1,
    neighbour: Conv1x1,
}

impl EdgeConv {
    /// `w [O, 2C, taps]` row-major (the checkpoint's `[O, 2C, 1, taps]`), `b [O]`, and an
    /// optional folded batch norm `(s, t)`.
    pub(crate) fn new(
        w: &[f64],
        b: &[f64],
        c: usize,
        taps: usize,
        bn: Option<(Vec<f64>, Vec<f64>)>,
        dtype: candle_core::DType,
    ) -> Result<Self> {
        let o = b.len();
        let mut centre = vec![0.0; o * c];
        let mut neighbour = vec![0.0; taps * o * c];
        for oc in 0..o {
            for t in 0..taps {
                for ic in 0..c {
                    let wa = w[(oc * 2 * c + ic) * taps + t];
                    let wb = w[(oc * 2 * c + c + ic) * taps + t];
                    centre[oc * c + ic] += wa + wb;
                    neighbour[(t * o + oc) * c + ic] = wb;
                }
            }
        }
        let mut bias = b.to_vec();
        let mut zero = vec![0.0; taps * o];
        if let Some((s, sh)) = bn {
            fold_rows(&mut centre, &mut bias, c, &s, &sh);
            let s_taps: Vec<f64> = (0..taps).flat_map(|_| s.iter().copied()).collect();
            let no_shift = vec![0.0; taps * o];
            fold_rows(&mut neighbour, &mut zero, c, &s_taps, &no_shift);
        }
        Ok(Self {
            centre: Conv1x1::from_f64(&centre, &bias, c, dtype)?,
            neighbour: Conv1x1::from_f64(&neighbour, &zero, c, dtype)?,
        })
    }

    /// Input channels `C` of the points (the edges have `2C`).
    pub(crate) fn in_channels(&self) -> usize {
        self.centre.in_channels()
    }

    /// The per-point products `([O, N], [taps * O, N])`.
    pub(crate) fn products<T: Real>(&self, f: &Mat<T>) -> (Mat<T>, Mat<T>) {
        (self.centre.run(f.view()), self.neighbour.run(f.view()))
    }
}

/// BatchNorm2d in eval mode over axis 1 of `[B, C, L]`:
/// `(x - running_mean) / sqrt(running_var + 1e-5) * weight + bias`, kept as one scale and
/// one shift per channel.
#[derive(Debug, Clone)]
pub struct BatchNorm {
    scale: Buf,
    shift: Buf,
}

impl BatchNorm {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        let (s, t) = bn_affine(&vb, channels)?;
        Ok(Self {
            scale: Buf::new(&s, vb.dtype())?,
            shift: Buf::new(&t, vb.dtype())?,
        })
    }

    /// In place on `[C, L]`, optionally followed by ReLU.
    pub(crate) fn apply<T: Real>(&self, x: &mut Mat<T>, relu: bool) {
        kernels::scale_rows(x, T::slice(&self.scale), T::slice(&self.shift), relu);
    }

    /// Instance norm (eps) of each row, then this batch norm, optionally ReLU.
    pub(crate) fn after_instance_norm<T: Real>(&self, x: &mut Mat<T>, eps: f64, relu: bool) {
        kernels::norm_rows(x, eps, T::slice(&self.scale), T::slice(&self.shift), relu);
    }

    pub(crate) fn scale<T: Real>(&self) -> &[T] {
        T::slice(&self.scale)
    }

    pub(crate) fn shift<T: Real>(&self) -> &[T] {
        T::slice(&self.shift)
    }
}

/// A 1x1 convolution followed by batch norm: the `(conv, BN)` pairs of the checkpoint's
/// sequences (`attq.0`/`attq.1`, `local_att.0`/`.1`, ...), folded into one convolution.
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
            conv: Conv1x1::folded(&conv, &bn, in_channels, out_channels)?,
        })
    }

    /// Applies the module.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(x)
    }

    pub(crate) fn run<T: Real>(&self, x: View<T>) -> Mat<T> {
        self.conv.run(x)
    }

    pub(crate) fn dtype(&self) -> DType {
        self.conv.dtype()
    }

    pub(crate) fn in_channels(&self) -> usize {
        self.conv.in_channels()
    }
}

/// LayerNorm over the last axis, eps 1e-5, with affine `weight` and `bias`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Buf,
    bias: Buf,
}

impl LayerNorm {
    const EPS: f64 = 1e-5;

    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        let dtype = vb.dtype();
        Ok(Self {
            weight: Buf::new(&values(&vb.get(dim, "weight")?)?, dtype)?,
            bias: Buf::new(&values(&vb.get(dim, "bias")?)?, dtype)?,
        })
    }

    /// In place on the rows of `[L, d]`.
    pub(crate) fn apply<T: Real>(&self, x: &mut Mat<T>) {
        kernels::layer_norm_rows(x, Self::EPS, T::slice(&self.weight), T::slice(&self.bias));
    }
}

/// Linear layer on the last axis: `y = x W^T + b`.
#[derive(Debug, Clone)]
pub struct Linear {
    conv: Conv1x1,
}

impl Linear {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        let w = values(&vb.get((out_dim, in_dim), "weight")?)?;
        let b = values(&vb.get(out_dim, "bias")?)?;
        Ok(Self {
            conv: Conv1x1::from_f64(&w, &b, in_dim, vb.dtype())?,
        })
    }

    pub(crate) fn dtype(&self) -> DType {
        self.conv.dtype()
    }

    /// Rows of `x [L, in]` -> `[L, out]`.
    pub(crate) fn run<T: Real>(&self, x: &Mat<T>) -> Mat<T> {
        self.conv.run_t(x.view().t())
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
pub(crate) fn top_k_row<T: Real>(row: &[T], k: usize) -> Vec<u32> {
    let mut idx = Vec::with_capacity(row.len());
    top_k_of(row, k, &mut idx);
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
