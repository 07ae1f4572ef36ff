//! The 1x1 convolutions (`y = w x + b` and its transpose) over a weight kept in the
//! network's dtype, with its bf16 form when the network was loaded for bf16 products.

use rayon::prelude::*;

use super::bf16::Bf16Weight;
use super::mat::{f32_view, filled, rows_mut, Mat, View};
use super::matmul::matmul_into;
use super::param::Real;
use super::scratch::Scratch;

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
