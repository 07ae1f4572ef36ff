//! Row-major matrices of one pair, strided views of them for the matrix products, and
//! their conversion from and to `[B, R, C]` tensors.

use candle_core::{Device, Result, Tensor};
use rayon::prelude::*;

use super::param::Real;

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

    /// Whether every strided element lies inside `data` (and the strides are not
    /// negative), which the matrix products need. The offset of the last element is
    /// computed with checked arithmetic, so a shape whose offsets overflow does not fit.
    pub(crate) fn fits(&self) -> bool {
        if self.rows == 0 || self.cols == 0 {
            return true;
        }
        let (Ok(rs), Ok(cs)) = (usize::try_from(self.rs), usize::try_from(self.cs)) else {
            return false;
        };
        let last = (self.rows - 1)
            .checked_mul(rs)
            .zip((self.cols - 1).checked_mul(cs))
            .and_then(|(r, c)| r.checked_add(c));
        last.is_some_and(|last| last < self.data.len())
    }
}

/// `x` as an f32 view when `T` is f32.
pub fn f32_view<T: Real>(x: View<'_, T>) -> Option<View<'_, f32>> {
    Some(View {
        data: T::as_f32(x.data)?,
        rows: x.rows,
        cols: x.cols,
        rs: x.rs,
        cs: x.cs,
    })
}

/// Parallel mutable rows of a dense matrix with `cols` columns.
pub(crate) fn rows_mut<T: Send>(data: &mut [T], cols: usize) -> rayon::slice::ChunksMut<'_, T> {
    data.par_chunks_mut(cols.max(1))
}

/// A new `rows x cols` buffer whose element `(r, c)` is `value(r, c)`, written in parallel
/// rows into fresh capacity, without zeroing it first (calloc's memset on reused memory,
/// then a second write, was ~4 % of a forward pass). Every element is written here, not by
/// the caller, so the buffer is initialised whatever `value` computes.
pub(crate) fn filled<T: Real>(
    rows: usize,
    cols: usize,
    value: impl Fn(usize, usize) -> T + Sync,
) -> Vec<T> {
    let len = rows * cols;
    let mut data = Vec::with_capacity(len);
    data.spare_capacity_mut()[..len]
        .par_chunks_mut(cols.max(1))
        .enumerate()
        .for_each(|(r, row)| {
            for (c, v) in row.iter_mut().enumerate() {
                v.write(value(r, c));
            }
        });
    // SAFETY: the capacity is at least `len`, and the loop above wrote each of its `len`
    // elements (rows of `cols`; `len` is 0 when `cols` is). Had `value` panicked, the
    // panic would have left this function before the length was set.
    unsafe { data.set_len(len) };
    data
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fits_checks_every_offset_without_overflow() {
        let data = [0.0f32; 12];
        let view = |rows, cols, rs, cs| View {
            data: &data,
            rows,
            cols,
            rs,
            cs,
        };
        assert!(view(3, 4, 4, 1).fits());
        assert!(view(4, 3, 1, 4).fits());
        assert!(!view(3, 5, 4, 1).fits());
        assert!(!view(3, 4, -4, 1).fits());
        // Offsets beyond usize (and isize) do not wrap around into the slice.
        assert!(!view(usize::MAX, 2, isize::MAX, 1).fits());
        assert!(!view(2, usize::MAX / 2 + 2, 0, 2).fits());
        assert!(view(0, usize::MAX, isize::MAX, isize::MAX).fits());
    }
}
