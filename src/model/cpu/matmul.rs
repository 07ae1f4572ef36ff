//! Matrix products through the `gemm` crate (the one candle's CPU matmul uses), with
//! whatever strides the operands have, and the 1x1 convolutions built on them.

use rayon::prelude::*;

use super::amx::Bf16Weight;
use super::mat::{f32_view, filled, rows_mut, Mat, View};
use super::param::Real;
use super::scratch::Scratch;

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

/// `dst += w x` for `w [O, I]` (dense), `x [I, L]`: with the weight's bf16 form when it has
/// one (and `T` is f32), in f32 otherwise.
fn weight_product<T: Real>(dst: &mut [T], w: &[T], bf16: Option<&Bf16Weight>, x: View<T>) {
    let o = dst.len() / x.cols.max(1);
    if let Some(p) = bf16 {
        if let (Some(d), Some(xv)) = (T::as_f32_mut(dst), f32_view(x)) {
            p.left_product(d, xv, true);
            return;
        }
    }
    matmul_into(dst, View::dense(w, o, x.rows), x, true);
}

/// `y = w x + b` for `w [O, I]`, `x [I, L]`: the bias is written first and the product
/// accumulated onto it (in bf16 when `bf16` is given, see [`weight_product`]).
pub fn affine<T: Real>(w: &[T], bf16: Option<&Bf16Weight>, bias: &[T], x: View<T>) -> Mat<T> {
    let (o, l) = (bias.len(), x.cols);
    if let (Some(p), Some(b), Some(xv)) = (bf16, T::as_f32(bias), f32_view(x)) {
        let data = p.affine(b, xv, true);
        let data = T::from_f32s(data).expect("T is f32 here");
        return Mat::from_vec(o, l, data);
    }
    let mut data = filled(o, l, |r, _| bias[r]);
    weight_product(&mut data, w, bf16, x);
    Mat::from_vec(o, l, data)
}

/// [`affine`] into `dst`, a dense `[O, L]` slice.
pub fn affine_into<T: Real>(
    dst: &mut [T],
    w: &[T],
    bf16: Option<&Bf16Weight>,
    bias: &[T],
    x: View<T>,
) {
    let l = x.cols;
    rows_mut(dst, l)
        .zip(bias.par_iter())
        .for_each(|(r, &b)| r.fill(b));
    weight_product(dst, w, bf16, x);
}

/// [`affine_into`] of the `x [I, L]` (`I = w.len() / O`) whose row `r` `row(r, buf)`
/// writes into `buf` (`L` long, every element; each row once, in parallel). With a bf16
/// weight (and `T` f32) the rows go straight into the product's bf16 operand and `x` is
/// never stored; otherwise `x` is stored and [`affine_into`] runs on it. Either way the
/// result has the same bits as [`affine_into`] of the stored `x`.
pub fn affine_rows_into<T: Real>(
    dst: &mut [T],
    w: &[T],
    bf16: Option<&Bf16Weight>,
    bias: &[T],
    cols: usize,
    row: impl Fn(usize, &mut [T]) + Sync,
) {
    let inputs = w.len() / bias.len().max(1);
    if let Some(p) = bf16 {
        if let (Some(d), Some(b)) = (T::as_f32_mut(dst), T::as_f32(bias)) {
            p.left_product_of_rows(d, Some(b), cols, row, true);
            return;
        }
    }
    let mut x = Scratch::<T>::new(inputs * cols);
    rows_mut(&mut x, cols)
        .enumerate()
        .for_each(|(r, buf)| row(r, buf));
    affine_into(dst, w, bf16, bias, View::dense(&x, inputs, cols));
}

/// `y = (w x)^T + b` for `w [O, I]`, `x [I, L]`: `[L, O]`, the bias added to every row.
pub fn affine_t<T: Real>(w: &[T], bf16: Option<&Bf16Weight>, bias: &[T], x: View<T>) -> Mat<T> {
    let o = bias.len();
    let l = x.cols;
    let mut data = filled(l, o, |_, c| bias[c]);
    if let Some(p) = bf16 {
        if let (Some(d), Some(xv)) = (T::as_f32_mut(&mut data), f32_view(x.t())) {
            p.right_product(d, xv, true);
            return Mat::from_vec(l, o, data);
        }
    }
    matmul_into(&mut data, x.t(), View::dense(w, o, x.rows).t(), true);
    Mat::from_vec(l, o, data)
}
