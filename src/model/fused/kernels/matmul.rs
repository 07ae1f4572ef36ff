//! Matrix products through the `gemm` crate (the one candle's CPU matmul uses), with
//! whatever strides the operands have.

use super::mat::{Mat, View};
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
