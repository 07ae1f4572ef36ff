//! The CPU kernels of the forward pass: one pair at a time, row-major matrices, matrix
//! products straight into the `gemm` crate (which candle's CPU matmul also uses) with
//! whatever strides the operands have, and fused normalisation and element-wise passes
//! parallel over rows on rayon's pool.
//!
//! Why not candle ops: each candle op allocates and makes one pass, and its element-wise
//! pool spin-waits at a barrier per op; on a busy 2-core machine that waiting cost more
//! than the arithmetic (bench/README.md, "Profile"). Normalisations use two-pass
//! statistics accumulated in f64, then `(x - mean) * (scale / sqrt(var + eps))` (PyTorch's
//! kernels also multiply by the inverse deviation), so float64 agrees with the reference
//! to 1e-9.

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
    /// This thread's pool of [`Scratch`] buffers (`None` while the thread shuts down).
    fn with_pool<R>(f: impl FnOnce(&mut Vec<Vec<Self>>) -> R) -> Option<R>;
}

macro_rules! real {
    ($t:ty, $variant:ident, $exp:path) => {
        impl Real for $t {
            #[inline(always)]
            fn exp(self) -> Self {
                $exp(self)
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
            fn with_pool<R>(f: impl FnOnce(&mut Vec<Vec<Self>>) -> R) -> Option<R> {
                thread_local! {
                    static POOL: std::cell::RefCell<Vec<Vec<$t>>> =
                        const { std::cell::RefCell::new(Vec::new()) };
                }
                POOL.try_with(|p| f(&mut p.borrow_mut())).ok()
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
real!(f32, F32, exp_f32);
real!(f64, F64, f64::exp);

/// `e^x` in f32 without a library call, so that loops over it vectorise (softmax and
/// sigmoid evaluate ~9 million of them per N = 2000 forward pass). Cody and Waite's
/// reduction `x = n ln 2 + r`, `|r| <= ln 2 / 2`, and Cephes' degree-6 polynomial for
/// `e^r`; within 2 ulp of the exact value (tested). Below `ln(2^-126)` it returns 0 and
/// above 88.37 infinity, where the exact result is a subnormal or within 1.4x of
/// `f32::MAX`: in a softmax (arguments <= 0) and a sigmoid those are the same answer.
/// f64 keeps the library's `exp`, which its 1e-9 parity with PyTorch is measured against.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LO: f32 = -87.336_55;
    const HI: f32 = 88.37;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(LO, HI);
    let t = xc * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.500_000_06;
    let y = p * (r * r) + r + 1.0;
    // 2^n from the integer in t's low mantissa bits (a float-to-int cast would not
    // vectorise: Rust's saturating `as` is per lane).
    let two_n = f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23);
    let e = y * two_n;
    if x < LO {
        0.0
    } else if x > HI {
        f32::INFINITY
    } else {
        e
    }
}

/// Runs `f` compiled for the CPU's widest vector unit (AVX-512 or AVX2), chosen at run
/// time: the crate is built for baseline x86-64, where the element-wise loops get 128-bit
/// vectors. The closure is inlined into a `#[target_feature]` function, so the loops in it
/// are vectorised for that unit. Numerics do not change: Rust never contracts `a * b + c`
/// into an FMA, and every reduction here fixes its own order.
#[inline(always)]
pub fn simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F (and so AVX2 and FMA).
            return unsafe { with_avx512(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { with_avx2(f) };
        }
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
unsafe fn with_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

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

/// A large scratch buffer (the `[2C, N k]` edge matrices of GCET, the kNN's distance
/// blocks), taken from and given back to a small per-thread pool. Fresh allocations of
/// that size are new pages to the kernel, and faulting them in cost ~4 % of a forward pass
/// at N = 2000; reused buffers are already mapped. Buffers above 64 MiB are not kept, and
/// the pool holds at most four, so a thread keeps at most 256 MiB after a forward pass.
pub struct Scratch<T: Real> {
    buf: Vec<T>,
}

impl<T: Real> Scratch<T> {
    const POOLED: usize = 4;
    const MAX_BYTES: usize = 64 << 20;

    /// `len` elements, whatever values an earlier user left (callers overwrite them).
    pub fn new(len: usize) -> Self {
        let mut buf = T::with_pool(|pool| {
            let fits = (0..pool.len())
                .filter(|&i| pool[i].capacity() >= len)
                .min_by_key(|&i| pool[i].capacity());
            let largest = (0..pool.len()).max_by_key(|&i| pool[i].capacity());
            fits.or(largest).map(|i| pool.swap_remove(i))
        })
        .flatten()
        .unwrap_or_default();
        buf.resize(len, T::zero());
        Self { buf }
    }
}

impl<T: Real> std::ops::Deref for Scratch<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.buf
    }
}

impl<T: Real> std::ops::DerefMut for Scratch<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.buf
    }
}

impl<T: Real> Drop for Scratch<T> {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        if buf.capacity() * std::mem::size_of::<T>() > Self::MAX_BYTES {
            return;
        }
        T::with_pool(|pool| {
            pool.push(buf);
            if pool.len() > Self::POOLED {
                let smallest = (0..pool.len()).min_by_key(|&i| pool[i].capacity());
                smallest.map(|i| pool.swap_remove(i));
            }
        });
    }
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
    let (o, l) = (bias.len(), x.cols);
    let mut data = filled(o, l, |r, row| {
        row.iter_mut().for_each(|v| _ = v.write(bias[r]))
    });
    matmul_into(&mut data, View::dense(w, o, x.rows), x, true);
    Mat::from_vec(o, l, data)
}

/// A new `rows x cols` buffer whose rows `fill(r, row)` writes, in parallel, without
/// zeroing it first (calloc's memset on reused memory, then a second write, was ~4 % of a
/// forward pass). `fill` must write every element of its row.
fn filled<T: Real>(
    rows: usize,
    cols: usize,
    fill: impl Fn(usize, &mut [std::mem::MaybeUninit<T>]) + Sync,
) -> Vec<T> {
    let len = rows * cols;
    let mut data = Vec::with_capacity(len);
    data.spare_capacity_mut()[..len]
        .par_chunks_mut(cols.max(1))
        .enumerate()
        .for_each(|(r, row)| fill(r, row));
    // SAFETY: the capacity is `len`, and every row of it was written by `fill` (all callers
    // write each element of their row).
    unsafe { data.set_len(len) };
    data
}

/// [`affine`] into `dst`, a dense `[O, L]` slice.
pub fn affine_into<T: Real>(dst: &mut [T], w: &[T], bias: &[T], x: View<T>) {
    let l = x.cols;
    rows_mut(dst, l)
        .zip(bias.par_iter())
        .for_each(|(r, &b)| r.fill(b));
    matmul_into(dst, View::dense(w, bias.len(), x.rows), x, true);
}

/// `y = (w x)^T + b` for `w [O, I]`, `x [I, L]`: `[L, O]`, the bias added to every row.
pub fn affine_t<T: Real>(w: &[T], bias: &[T], x: View<T>) -> Mat<T> {
    let o = bias.len();
    let l = x.cols;
    let mut data = filled(l, o, |_, row| {
        row.iter_mut().zip(bias).for_each(|(v, &b)| _ = v.write(b))
    });
    matmul_into(&mut data, x.t(), View::dense(w, o, x.rows).t(), true);
    Mat::from_vec(l, o, data)
}

/// Element-wise `f(a, b)` into `a`, in parallel chunks.
#[inline(always)]
pub fn zip_apply<T: Real>(a: &mut [T], b: &[T], f: impl Fn(T, T) -> T + Sync) {
    debug_assert_eq!(a.len(), b.len());
    const CHUNK: usize = 1 << 14;
    a.par_chunks_mut(CHUNK)
        .zip(b.par_chunks(CHUNK))
        .for_each(|(a, b)| {
            simd(
                #[inline(always)]
                || {
                    for (x, &y) in a.iter_mut().zip(b) {
                        *x = f(*x, y);
                    }
                },
            )
        });
}

/// `relu(a + b)` into `a`.
pub fn add_relu<T: Real>(a: &mut Mat<T>, b: &Mat<T>) {
    zip_apply(&mut a.data, &b.data, |x, y| (x + y).maxv(T::zero()));
}

/// Mean, then mean of squared deviations, of one row (PyTorch's biased variance). The
/// sums accumulate in f64: a running f32 sum over the N * k edges of `mlp1` loses about
/// `sqrt(N k)` ulps, which is enough to flip float32's downstream discrete choices.
#[inline(always)]
pub fn moments<T: Real>(row: &[T]) -> (T, T) {
    let n = row.len() as f64;
    let mean = T::from_f64(sum_f64(row, |v| v.to_f64()) / n);
    let var = sum_f64(row, |v| {
        let d = (v - mean).to_f64();
        d * d
    }) / n;
    (mean, T::from_f64(var))
}

/// `sum f(v)` in f64 over 32 interleaved partial sums, so the adds vectorise instead
/// of waiting on one another.
#[inline(always)]
pub fn sum_f64<T: Copy>(row: &[T], f: impl Fn(T) -> f64) -> f64 {
    let mut acc = [0f64; 32];
    let chunks = row.chunks_exact(32);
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

/// Instance norm of each row (`(x - mean) / sqrt(var + eps)`, computed as a product with
/// the folded scale), then the per-row affine `scale, shift` (an eval batch norm) and an
/// optional ReLU, in one pass.
pub fn norm_rows<T: Real>(x: &mut Mat<T>, eps: f64, scale: &[T], shift: &[T], relu: bool) {
    let eps = T::from_f64(eps);
    centred_affine_rows(
        x,
        scale,
        shift,
        relu,
        #[inline(always)]
        |r, s| {
            let (mean, var) = moments(r);
            (mean, s / (var + eps).sqrt())
        },
    );
}

/// Per-row `x * scale + shift`, optional ReLU.
pub fn scale_rows<T: Real>(x: &mut Mat<T>, scale: &[T], shift: &[T], relu: bool) {
    // `(v - 0) * s + t` is `v * s + t` exactly.
    centred_affine_rows(
        x,
        scale,
        shift,
        relu,
        #[inline(always)]
        |_, s| (T::zero(), s),
    );
}

/// Each row becomes `(x - m) * a + shift[r]` (then ReLU if asked), `(m, a)` being
/// `centre(row, scale[r])` (an `#[inline(always)]` closure, so that it is vectorised too).
#[inline(always)]
fn centred_affine_rows<T: Real>(
    x: &mut Mat<T>,
    scale: &[T],
    shift: &[T],
    relu: bool,
    centre: impl Fn(&[T], T) -> (T, T) + Sync,
) {
    let cols = x.cols;
    rows_mut(&mut x.data, cols)
        .zip(scale.par_iter().zip(shift.par_iter()))
        .for_each(|(r, (&s, &t))| {
            simd(
                #[inline(always)]
                || {
                    let (m, a) = centre(r, s);
                    for v in r.iter_mut() {
                        let y = (*v - m) * a + t;
                        *v = if relu { y.maxv(T::zero()) } else { y };
                    }
                },
            )
        });
}

/// Layer norm of each row with per-column `weight`, `bias`.
pub fn layer_norm_rows<T: Real>(x: &mut Mat<T>, eps: f64, weight: &[T], bias: &[T]) {
    let eps = T::from_f64(eps);
    let cols = x.cols;
    rows_mut(&mut x.data, cols).for_each(|r| {
        simd(
            #[inline(always)]
            || {
                let (mean, var) = moments(r);
                let inv = T::one() / (var + eps).sqrt();
                for ((v, &w), &b) in r.iter_mut().zip(weight).zip(bias) {
                    *v = (*v - mean) * inv * w + b;
                }
            },
        )
    });
}

/// The largest entry of `row` (exact in any order, so taken over 16 interleaved lanes).
#[inline(always)]
pub fn max_of<T: Real>(row: &[T]) -> T {
    let mut acc = [T::neg_infinity_(); 16];
    let chunks = row.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    rest.iter()
        .chain(&acc)
        .copied()
        .fold(T::neg_infinity_(), T::maxv)
}

/// Softmax of one row, `exp(x - max) / sum`.
#[inline(always)]
pub fn softmax_row<T: Real>(r: &mut [T]) {
    let max = max_of(r);
    for v in r.iter_mut() {
        *v = (*v - max).exp();
    }
    let sum = T::from_f64(sum_f64(r, |v| v.to_f64()));
    for v in r.iter_mut() {
        *v /= sum;
    }
}

/// Softmax of each row.
pub fn softmax_rows<T: Real>(x: &mut Mat<T>) {
    let cols = x.cols;
    rows_mut(&mut x.data, cols).for_each(|r| {
        simd(
            #[inline(always)]
            || softmax_row(r),
        )
    });
}

pub fn relu<T: Real>(x: &mut Mat<T>) {
    x.data.par_chunks_mut(1 << 14).for_each(|c| {
        simd(
            #[inline(always)]
            || c.iter_mut().for_each(|v| *v = v.maxv(T::zero())),
        )
    });
}

/// `a += b` element-wise.
pub fn add_assign<T: Real>(a: &mut Mat<T>, b: &Mat<T>) {
    zip_apply(&mut a.data, &b.data, |x, y| x + y);
}

/// Row means `[R, C]` -> `[R, 1]`.
pub fn row_means<T: Real>(x: &Mat<T>) -> Mat<T> {
    let n = x.cols as f64;
    let data = x
        .data
        .par_chunks(x.cols.max(1))
        .map(|r| {
            simd(
                #[inline(always)]
                || T::from_f64(sum_f64(r, |v| v.to_f64()) / n),
            )
        })
        .collect();
    Mat::from_vec(x.rows, 1, data)
}

/// The `k` largest entries of `row`, largest first, ties by lower index.
#[inline(always)]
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
#[inline(always)]
fn top_k_small<T: Real>(row: &[T], k: usize, idx: &mut Vec<u32>) {
    let mut vals: Vec<T> = Vec::with_capacity(k + 1);
    const LANES: usize = 16;
    for (c, chunk) in row.chunks(LANES).enumerate() {
        // Once k values are kept, only entries that are not strictly below the k-th can
        // enter: a vectorised test marks them, and the exact scan visits just those
        // (usually none, or one, of the 16).
        let mut mask: u32 = if vals.len() == k {
            let kth = vals[k - 1];
            let mut m = 0;
            for (o, &v) in chunk.iter().enumerate() {
                // Negated on purpose: a NaN is not "below" and takes the exact path.
                #[allow(clippy::neg_cmp_op_on_partial_ord)]
                {
                    m |= u32::from(!(v < kth)) << o;
                }
            }
            m
        } else {
            (1u32 << chunk.len()) - 1
        };
        while mask != 0 {
            let o = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            let v = chunk[o];
            if vals.len() == k && v.total_order(&vals[k - 1]) != Ordering::Greater {
                continue;
            }
            // After every kept value that is >= v.
            let at = vals.partition_point(|u| u.total_order(&v) != Ordering::Less);
            vals.insert(at, v);
            idx.insert(at, (c * LANES + o) as u32);
            if vals.len() > k {
                vals.pop();
                idx.pop();
            }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in units in the last place between two finite positive f32.
    fn ulps(a: f32, b: f32) -> u32 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn exp_f32_is_within_two_ulp_of_the_exact_value() {
        let (lo, hi) = (-87.336_55f32, 88.37f32);
        let steps = 1 << 21;
        let mut worst = (0, 0.0f32);
        for i in 0..=steps {
            let x = lo + (hi - lo) * (i as f32 / steps as f32);
            let exact = (x as f64).exp() as f32;
            let d = ulps(exp_f32(x), exact);
            if d > worst.0 {
                worst = (d, x);
            }
        }
        assert!(worst.0 <= 2, "{} ulp at x = {}", worst.0, worst.1);
        assert_eq!(exp_f32(0.0), 1.0);
        assert_eq!(exp_f32(-1000.0), 0.0);
        assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_f32(100.0), f32::INFINITY);
    }

    /// The claim behind `simd`: compiling a kernel for AVX-512 or AVX2 changes its speed,
    /// not its values. Each kernel runs once per instruction set this CPU has and once in
    /// baseline code, and every output bit must agree.
    #[test]
    fn vector_units_do_not_change_values() {
        let row: Vec<f32> = (0..3001)
            .map(|i| ((i * 7919 % 4093) as f32 / 97.0 - 21.0).sin() * 30.0)
            .collect();
        // Inlined into each `#[target_feature]` wrapper, as in the forward pass.
        #[inline(always)]
        fn kernel(r: &[f32]) -> Vec<f32> {
            let mut s = r.to_vec();
            softmax_row(&mut s);
            let (mean, var) = moments(r);
            let mut top = Vec::new();
            top_k_of(r, 9, &mut top);
            s.extend([mean, var, max_of(r), exp_f32(r[7])]);
            s.extend(top.iter().map(|&i| i as f32));
            s.extend(r.iter().map(|&v| exp_f32(v)));
            s
        }
        let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
        let plain = bits(kernel(&row));
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F.
                assert_eq!(
                    bits(unsafe {
                        with_avx512(
                            #[inline(always)]
                            || kernel(&row),
                        )
                    }),
                    plain
                );
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU has AVX2 and FMA.
                assert_eq!(
                    bits(unsafe {
                        with_avx2(
                            #[inline(always)]
                            || kernel(&row),
                        )
                    }),
                    plain
                );
            }
        }
        assert_eq!(
            bits(simd(
                #[inline(always)]
                || kernel(&row)
            )),
            plain
        );
    }

    #[test]
    fn softmax_and_max_match_the_plain_formula() {
        let row: Vec<f32> = (0..1000)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.3)
            .collect();
        assert_eq!(max_of(&row), row.iter().copied().fold(f32::MIN, f32::max));
        let mut s = row.clone();
        simd(|| softmax_row(&mut s));
        let m = row.iter().copied().fold(f32::MIN, f32::max) as f64;
        let z: f64 = row.iter().map(|&v| (v as f64 - m).exp()).sum();
        for (&p, &v) in s.iter().zip(&row) {
            let want = (v as f64 - m).exp() / z;
            // f32 rounds `v - max` (up to half an ulp of 30, 1e-6 in the exponent) before
            // the exp's own 2 ulp and the division's half ulp.
            assert!(
                (p as f64 - want).abs() <= 4e-6 * want + 1e-30,
                "{p} vs {want}"
            );
        }
    }
}
