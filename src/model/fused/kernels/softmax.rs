//! Softmax along rows, with the row maximum subtracted first.

use rayon::prelude::*;

use super::mat::{rows_mut, Mat};
use super::norm::sum_f64;
use super::param::Real;
use super::simd::simd;

/// The largest entry of `row` (exact in any order, so taken over 16 interleaved lanes).
#[inline(always)]
pub fn max_of<T: Real>(row: &[T]) -> T {
    let neg_inf = T::from_f64(f64::NEG_INFINITY);
    let mut acc = [neg_inf; 16];
    let chunks = row.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    rest.iter().chain(&acc).copied().fold(neg_inf, T::maxv)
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

#[cfg(test)]
mod tests {
    use super::*;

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
