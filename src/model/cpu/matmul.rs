//! Matrix products through the `gemm` crate (the one candle's CPU matmul uses), with
//! whatever strides the operands have, and the 1x1 convolutions built on them.

use rayon::prelude::*;

use super::mat::{filled, rows_mut, Mat, View};
use super::param::Real;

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

/// `y = w x + b` for `w [O, I]`, `x [I, L]`: the bias is written first and the product
/// accumulated onto it.
pub fn affine<T: Real>(w: &[T], bias: &[T], x: View<T>) -> Mat<T> {
    let (o, l) = (bias.len(), x.cols);
    let mut data = filled(o, l, |r, _| bias[r]);
    matmul_into(&mut data, View::dense(w, o, x.rows), x, true);
    Mat::from_vec(o, l, data)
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
    let mut data = filled(l, o, |_, c| bias[c]);
    matmul_into(&mut data, x.t(), View::dense(w, o, x.rows).t(), true);
    Mat::from_vec(l, o, data)
}
