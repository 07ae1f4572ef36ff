//! The emulated bf16 kernel, for any CPU: both operands rounded to their bf16 parts (kept
//! in f32, exactly) and multiplied through the ordinary f32 matrix product. A product of
//! two bf16 values is exact in f32, so this computes the AMX kernel's terms and differs
//! from it only in the order of the f32 additions.

use rayon::prelude::*;

use super::rounding::Part;
use crate::model::fused::kernels::mat::View;
use crate::model::fused::kernels::matmul::matmul_into_with;
use crate::model::fused::kernels::scratch::Scratch;
use crate::model::fused::kernels::simd::simd;

/// `[part_0(x); part_1(x); ..]`: the parts of `x [R, C]` stacked along the rows,
/// `[S R, C]`, dense.
fn sections_along_rows(x: View<f32>, parts: &[Part]) -> Scratch<f32> {
    let (r, c) = (x.rows, x.cols);
    let mut out = Scratch::<f32>::new(parts.len() * r * c);
    out.par_chunks_mut(c.max(1))
        .enumerate()
        .for_each(|(i, row)| part_row(row, x, i % r.max(1), 0, parts[i / r.max(1)]));
    out
}

/// `[part_0(x), part_1(x), ..]`: the parts of `x [R, C]` side by side, `[R, S C]`, dense.
fn sections_along_cols(x: View<f32>, parts: &[Part]) -> Scratch<f32> {
    let (r, c) = (x.rows, x.cols);
    let s = parts.len();
    let mut out = Scratch::<f32>::new(r * s * c);
    out.par_chunks_mut((s * c).max(1))
        .enumerate()
        .for_each(|(i, row)| {
            for (si, sec) in row.chunks_mut(c.max(1)).enumerate() {
                part_row(sec, x, i, 0, parts[si]);
            }
        });
    out
}

/// `dst[j] = part(x[r, c0 + j])`.
fn part_row(dst: &mut [f32], x: View<f32>, r: usize, c0: usize, part: Part) {
    let base = r * x.rs as usize;
    simd(
        #[inline(always)]
        || {
            if x.cs == 1 {
                let src = &x.data[base + c0..base + c0 + dst.len()];
                for (o, &v) in dst.iter_mut().zip(src) {
                    *o = part.of(v);
                }
            } else {
                for (j, o) in dst.iter_mut().enumerate() {
                    *o = part.of(x.data[base + (c0 + j) * x.cs as usize]);
                }
            }
        },
    )
}

/// `w`'s parts side by side (`[R, S C]`), as the weight is kept for either product.
pub(super) fn prepare(w: View<f32>, parts: &[Part]) -> Vec<f32> {
    sections_along_cols(w, parts).to_vec()
}

/// `dst += W x` for `x [I, L]`, `dst` dense `[rows, L]`: `left` is `W`'s parts side by
/// side ([`prepare`]), paired with `x`'s parts `x_parts` stacked along the rows.
pub(super) fn left_product(
    dst: &mut [f32],
    left: &[f32],
    rows: usize,
    x_parts: &[Part],
    x: View<f32>,
    parallel: bool,
) {
    let s = x_parts.len();
    let xr = sections_along_rows(x, x_parts);
    let xv = View::dense(&xr, s * x.rows, x.cols);
    let wv = View::dense(left, rows, s * x.rows);
    matmul_into_with(dst, wv, xv, true, parallel);
}

/// `dst += x W^T` for `x [L, I]`, `dst` dense `[L, rows]`: `right_t` is `W`'s parts side
/// by side ([`prepare`]), paired with `x`'s parts `x_parts` side by side.
pub(super) fn right_product(
    dst: &mut [f32],
    right_t: &[f32],
    rows: usize,
    x_parts: &[Part],
    x: View<f32>,
    parallel: bool,
) {
    let s = x_parts.len();
    let xr = sections_along_cols(x, x_parts);
    let xv = View::dense(&xr, x.rows, s * x.cols);
    let wt = View::dense(right_t, rows, s * x.cols).t();
    matmul_into_with(dst, xv, wt, true, parallel);
}
