//! The CPU kernels of the forward pass: one pair at a time, row-major matrices, matrix
//! products straight into the `gemm` crate (which candle's CPU matmul also uses) with
//! whatever strides the operands have, and fused normalisation and element-wise passes
//! parallel over rows on rayon's pool.
//!
//! Why not candle ops: each candle op allocates and makes one pass, and its element-wise
//! pool spin-waits at a barrier per op; on a busy 2-core machine that waiting cost more
//! than the arithmetic (bench/README.md, "Profile"). The kernels here keep the spec's
//! operation order (two-pass statistics, `(x - mean) / sqrt(var + eps)`) so float64
//! agrees with the reference to 1e-9.

use std::cmp::Ordering;

use candle_core::{DType, Device, Result, Tensor, WithDType};
use rayon::prelude::*;

/// The float types the network runs in.
pub trait Real: WithDType + std::ops::Neg<Output = Self> + std::iter::Sum {
    fn exp(self) -> Self;
    fn sqrt(self) -> Self;
    fn tanh(self) -> Self;
    fn maxv(self, other: Self) -> Self;
    fn total_order(&self, other: &Self) -> Ordering;
    fn slice(b: &Buf) -> &[Self];
}

macro_rules! real {
    ($t:ty, $variant:ident) => {
        impl Real for $t {
            #[inline(always)]
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            #[inline(always)]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline(always)]
            fn tanh(self) -> Self {
                <$t>::tanh(self)
            }
            #[inline(always)]
            fn maxv(self, other: Self) -> Self {
                <$t>::max(self, other)
            }
            #[inline(always)]
            fn total_order(&self, other: &Self) -> Ordering {
                <$t>::total_cmp(self, other)
            }
            fn slice(b: &Buf) -> &[Self] {
                match b {
                    Buf::$variant(v) => v,
                    // Every parameter is converted to the network's dtype at load, and the
                    // entry points convert inputs to it before dispatching.
                    _ => unreachable!("parameter dtype differs from the network's"),
                }
            }
        }
    };
}
real!(f32, F32);
real!(f64, F64);

/// A parameter in the network's dtype.
#[derive(Debug, Clone)]
pub enum Buf {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl Buf {
    /// `values` (computed in f64 at load) in `dtype`.
    pub fn new(values: &[f64], dtype: DType) -> Result<Self> {
        match dtype {
            DType::F32 => Ok(Buf::F32(values.iter().map(|&v| v as f32).collect())),
            DType::F64 => Ok(Buf::F64(values.to_vec())),
            other => Err(candle_core::Error::Msg(format!(
                "the network computes in f32 or f64, not {other:?}"
            ))),
        }
    }

    pub fn dtype(&self) -> DType {
        match self {
            Buf::F32(_) => DType::F32,
            Buf::F64(_) => DType::F64,
        }
    }
}

/// Reads a parameter tensor as f64 values (its shape is checked by the builder).
pub fn values(t: &Tensor) -> Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
}

/// A row-major matrix of one pair: features are `[C, N]`.
#[derive(Debug, Clone)]
pub struct Mat<T> {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<T>,
}

impl<T: Real> Mat<T> {
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Self {
            rows,
            cols,
            data: vec![T::zero(); rows * cols],
        }
    }

    pub fn from_vec(rows: usize, cols: usize, data: Vec<T>) -> Self {
        debug_assert_eq!(data.len(), rows * cols);
        Self { rows, cols, data }
    }

    pub fn view(&self) -> View<'_, T> {
        View {
            data: &self.data,
            rows: self.rows,
            cols: self.cols,
            rs: self.cols as isize,
            cs: 1,
        }
    }

    pub fn row(&self, r: usize) -> &[T] {
        &self.data[r * self.cols..(r + 1) * self.cols]
    }

    pub fn transpose(&self) -> Self {
        let (r, c) = (self.rows, self.cols);
        let mut out = vec![T::zero(); r * c];
        if r == 0 || c == 0 {
            return Self::from_vec(c, r, out);
        }
        // Blocked so that both sides stay in cache.
        const BLK: usize = 32;
        out.par_chunks_mut(r * BLK)
            .enumerate()
            .for_each(|(bi, chunk)| {
                let j0 = bi * BLK;
                let jn = chunk.len() / r;
                for i0 in (0..r).step_by(BLK) {
                    for j in j0..j0 + jn {
                        for i in i0..(i0 + BLK).min(r) {
                            chunk[(j - j0) * r + i] = self.data[i * c + j];
                        }
                    }
                }
            });
        Self::from_vec(c, r, out)
    }

    /// Columns `idx` of `self`: `[R, C]` -> `[R, idx.len()]`.
    pub fn gather_cols(&self, idx: &[u32]) -> Self {
        let mut out = vec![T::zero(); self.rows * idx.len()];
        out.par_chunks_mut(idx.len().max(1))
            .zip(self.data.par_chunks(self.cols.max(1)))
            .for_each(|(o, row)| {
                for (o, &j) in o.iter_mut().zip(idx) {
                    *o = row[j as usize];
                }
            });
        Self::from_vec(self.rows, idx.len(), out)
    }

    /// Pair `b` of a `[B, R, C]` tensor (converted to `T`).
    pub fn from_tensor(t: &Tensor, b: usize) -> Result<Self> {
        let (_, r, c) = t.dims3()?;
        let data = t
            .get(b)?
            .to_dtype(T::DTYPE)?
            .flatten_all()?
            .to_vec1::<T>()?;
        Ok(Self::from_vec(r, c, data))
    }

    /// `[1, R, C]`.
    pub fn to_tensor(&self) -> Result<Tensor> {
        Tensor::from_slice(&self.data, (1, self.rows, self.cols), &Device::Cpu)
    }
}

/// Every pair of a `[B, R, C]` tensor.
pub fn mats<T: Real>(t: &Tensor) -> Result<Vec<Mat<T>>> {
    (0..t.dim(0)?).map(|b| Mat::from_tensor(t, b)).collect()
}

/// Stacks pairs back into `[B, R, C]`.
pub fn stack<T: Real>(m: &[Mat<T>]) -> Result<Tensor> {
    let parts = m.iter().map(Mat::to_tensor).collect::<Result<Vec<_>>>()?;
    Tensor::cat(&parts, 0)
}

/// A strided matrix operand.
#[derive(Clone, Copy)]
pub struct View<'a, T> {
    pub data: &'a [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: isize,
    pub cs: isize,
}

impl<'a, T> View<'a, T> {
    pub fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    /// A dense row-major `[rows, cols]` view of a slice.
    pub fn dense(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols as isize,
            cs: 1,
        }
    }

    fn fits(&self) -> bool {
        if self.rows == 0 || self.cols == 0 {
            return true;
        }
        let last =
            (self.rows - 1) as isize * self.rs.abs() + (self.cols - 1) as isize * self.cs.abs();
        self.rs >= 0 && self.cs >= 0 && (last as usize) < self.data.len()
    }
}

/// `dst (+)= a b`, `dst` a dense row-major `[a.rows, b.cols]` slice.
pub fn matmul_into<T: Real>(dst: &mut [T], a: View<T>, b: View<T>, accumulate: bool) {
    matmul_into_with(dst, a, b, accumulate, true)
}

/// [`matmul_into`], on the calling thread alone unless `parallel`.
pub fn matmul_into_with<T: Real>(
    dst: &mut [T],
    a: View<T>,
    b: View<T>,
    accumulate: bool,
    parallel: bool,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(
        b.rows == k && dst.len() == m * n && a.fits() && b.fits(),
        "matmul operands do not fit"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst.fill(T::zero());
        }
        return;
    }
    let threads = rayon::current_num_threads();
    // Small products run on the calling thread: callers parallelise over them.
    let par = if !parallel || m * n * k < 1 << 15 || threads == 1 {
        gemm::Parallelism::None
    } else {
        gemm::Parallelism::Rayon(threads)
    };
    // SAFETY: `fits` checked that every strided element of both operands lies inside its
    // slice and `dst` holds exactly m * n elements with row stride n.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs,
            a.rs,
            b.data.as_ptr(),
            b.cs,
            b.rs,
            T::one(),
            T::one(),
            false,
            false,
            false,
            par,
        );
    }
}

/// `a b` as a new matrix.
pub fn matmul<T: Real>(a: View<T>, b: View<T>) -> Mat<T> {
    let mut out = Mat::zeros(a.rows, b.cols);
    matmul_into(&mut out.data, a, b, false);
    out
}

fn rows_mut<T: Send>(data: &mut [T], cols: usize) -> rayon::slice::ChunksMut<'_, T> {
    data.par_chunks_mut(cols.max(1))
}

/// `y = w x + b` for `w [O, I]`, `x [I, L]`: the bias is written first and the product
/// accumulated onto it.
pub fn affine<T: Real>(w: &[T], bias: &[T], x: View<T>) -> Mat<T> {
    let o = bias.len();
    let l = x.cols;
    let mut out = Mat::zeros(o, l);
    rows_mut(&mut out.data, l)
        .zip(bias.par_iter())
        .for_each(|(r, &b)| r.fill(b));
    matmul_into(&mut out.data, View::dense(w, o, x.rows), x, true);
    out
}

/// `y = (w x)^T + b` for `w [O, I]`, `x [I, L]`: `[L, O]`, the bias added to every row.
pub fn affine_t<T: Real>(w: &[T], bias: &[T], x: View<T>) -> Mat<T> {
    let o = bias.len();
    let l = x.cols;
    let mut out = Mat::zeros(l, o);
    rows_mut(&mut out.data, o).for_each(|r| r.copy_from_slice(bias));
    matmul_into(&mut out.data, x.t(), View::dense(w, o, x.rows).t(), true);
    out
}

/// `relu(a + b)` into `a`.
pub fn add_relu<T: Real>(a: &mut Mat<T>, b: &Mat<T>) {
    debug_assert_eq!(a.data.len(), b.data.len());
    a.data
        .par_iter_mut()
        .with_min_len(4096)
        .zip(b.data.par_iter())
        .for_each(|(x, &y)| *x = (*x + y).maxv(T::zero()));
}

/// Mean, then mean of squared deviations, of one row (PyTorch's biased variance). The
/// sums accumulate in f64: a running f32 sum over the N * k edges of `mlp1` loses about
/// `sqrt(N k)` ulps, which is enough to flip float32's downstream discrete choices.
#[inline]
pub fn moments<T: Real>(row: &[T]) -> (T, T) {
    let n = row.len() as f64;
    let mean = T::from_f64(sum_f64(row, |v| v.to_f64()) / n);
    let var = sum_f64(row, |v| {
        let d = (v - mean).to_f64();
        d * d
    }) / n;
    (mean, T::from_f64(var))
}

/// `sum f(v)` in f64 over eight interleaved partial sums, so the adds vectorise instead
/// of waiting on one another.
#[inline]
pub fn sum_f64<T: Copy>(row: &[T], f: impl Fn(T) -> f64) -> f64 {
    let mut acc = [0f64; 8];
    let chunks = row.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    let mut total = rest.iter().map(|&v| f(v)).sum::<f64>();
    for a in acc {
        total += a;
    }
    total
}

/// Instance norm of each row (`(x - mean) / sqrt(var + eps)`), then the per-row affine
/// `scale, shift` (an eval batch norm) and an optional ReLU, in one pass.
pub fn norm_rows<T: Real>(x: &mut Mat<T>, eps: f64, scale: &[T], shift: &[T], relu: bool) {
    let eps = T::from_f64(eps);
    let cols = x.cols;
    rows_mut(&mut x.data, cols)
        .zip(scale.par_iter().zip(shift.par_iter()))
        .for_each(|(r, (&s, &t))| {
            let (mean, var) = moments(r);
            let den = (var + eps).sqrt();
            for v in r.iter_mut() {
                let y = (*v - mean) / den * s + t;
                *v = if relu { y.maxv(T::zero()) } else { y };
            }
        });
}

/// Per-row `x * scale + shift`, optional ReLU.
pub fn scale_rows<T: Real>(x: &mut Mat<T>, scale: &[T], shift: &[T], relu: bool) {
    let cols = x.cols;
    rows_mut(&mut x.data, cols)
        .zip(scale.par_iter().zip(shift.par_iter()))
        .for_each(|(r, (&s, &t))| {
            for v in r.iter_mut() {
                let y = *v * s + t;
                *v = if relu { y.maxv(T::zero()) } else { y };
            }
        });
}

/// Layer norm of each row with per-column `weight`, `bias`.
pub fn layer_norm_rows<T: Real>(x: &mut Mat<T>, eps: f64, weight: &[T], bias: &[T]) {
    let eps = T::from_f64(eps);
    let cols = x.cols;
    rows_mut(&mut x.data, cols).for_each(|r| {
        let (mean, var) = moments(r);
        let den = (var + eps).sqrt();
        for ((v, &w), &b) in r.iter_mut().zip(weight).zip(bias) {
            *v = (*v - mean) / den * w + b;
        }
    });
}

/// Softmax of each row, `exp(x - max) / sum`.
pub fn softmax_rows<T: Real>(x: &mut Mat<T>) {
    let cols = x.cols;
    rows_mut(&mut x.data, cols).for_each(|r| {
        let max = r.iter().copied().fold(T::neg_infinity_(), T::maxv);
        for v in r.iter_mut() {
            *v = (*v - max).exp();
        }
        let sum = T::from_f64(sum_f64(r, |v| v.to_f64()));
        for v in r.iter_mut() {
            *v /= sum;
        }
    });
}

pub fn relu<T: Real>(x: &mut Mat<T>) {
    x.data
        .par_iter_mut()
        .with_min_len(4096)
        .for_each(|v| *v = v.maxv(T::zero()));
}

/// `a += b` element-wise.
pub fn add_assign<T: Real>(a: &mut Mat<T>, b: &Mat<T>) {
    debug_assert_eq!(a.data.len(), b.data.len());
    a.data
        .par_iter_mut()
        .with_min_len(4096)
        .zip(b.data.par_iter())
        .for_each(|(x, &y)| *x += y);
}

/// Row means `[R, C]` -> `[R, 1]`.
pub fn row_means<T: Real>(x: &Mat<T>) -> Mat<T> {
    let n = x.cols as f64;
    let data = x
        .data
        .par_chunks(x.cols.max(1))
        .map(|r| T::from_f64(sum_f64(r, |v| v.to_f64()) / n))
        .collect();
    Mat::from_vec(x.rows, 1, data)
}

/// The `k` largest entries of `row`, largest first, ties by lower index.
pub fn top_k_of<T: Real>(row: &[T], k: usize, idx: &mut Vec<u32>) {
    idx.clear();
    if k == 0 {
        return;
    }
    if k <= 32 && row.len() > 4 * k {
        return top_k_small(row, k, idx);
    }
    idx.extend(0..row.len() as u32);
    let cmp = |a: &u32, b: &u32| {
        row[*b as usize]
            .total_order(&row[*a as usize])
            .then_with(|| a.cmp(b))
    };
    if k < idx.len() {
        idx.select_nth_unstable_by(k, cmp);
        idx.truncate(k);
    }
    idx.sort_unstable_by(cmp);
}

/// Small k (the kNN's 9): one scan keeping the best k in order. Entries are visited by
/// increasing index, so a later entry displaces a kept one only when strictly larger,
/// which keeps the lower index first among equals.
fn top_k_small<T: Real>(row: &[T], k: usize, idx: &mut Vec<u32>) {
    let mut vals: Vec<T> = Vec::with_capacity(k + 1);
    for (i, &v) in row.iter().enumerate() {
        if vals.len() == k && v.total_order(&vals[k - 1]) != Ordering::Greater {
            continue;
        }
        // After every kept value that is >= v.
        let at = vals.partition_point(|u| u.total_order(&v) != Ordering::Less);
        vals.insert(at, v);
        idx.insert(at, i as u32);
        if vals.len() > k {
            vals.pop();
            idx.pop();
        }
    }
}

/// Negative infinity without a `Float` bound.
trait NegInf {
    fn neg_infinity_() -> Self;
}

impl<T: Real> NegInf for T {
    fn neg_infinity_() -> Self {
        T::from_f64(f64::NEG_INFINITY)
    }
}
