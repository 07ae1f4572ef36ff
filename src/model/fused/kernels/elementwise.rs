//! Element-wise passes, parallel over chunks and vectorised by [`super::simd`].

use rayon::prelude::*;

use super::mat::Mat;
use super::param::Real;
use super::simd::simd;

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
