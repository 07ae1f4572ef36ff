//! Normalisations: two-pass statistics accumulated in f64, then
//! `(x - mean) * (scale / sqrt(var + eps))` (PyTorch's kernels also multiply by the inverse
//! deviation), so that float64 agrees with the reference to 1e-9.

use rayon::prelude::*;

use super::mat::{rows_mut, Mat};
use super::param::Real;
use super::simd::simd;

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
