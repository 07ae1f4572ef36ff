//! Per-edge kernels over the neighbour lists of a kNN graph (GCET's `mlp1`, spec "GCET"):
//! each point's `k` edges are columns `i k .. i k + k` of an edge matrix, and the per-point
//! products of the edge convolutions are read at the neighbour's index.
//!
//! The reduction over a point's edges is the step the compiler leaves scalar (the `k` = 9
//! edges of a point are too few for a vector, and the neighbour reads are gathers), so on
//! AVX-512 it runs 16 points at a time, one lane per point, each lane doing exactly the
//! scalar code's operations in its order: the same bits.

use super::param::Real;

/// Neighbour lists `[N * k]` (point `i`'s neighbours at `i k ..`), every index checked to
/// be below `N` once, so that the kernels can gather without checking each read; with
/// the same lists rank-major (`[k, N]`, row `j` the `j`-th neighbour of every point), so
/// that 16 consecutive points' `j`-th neighbours are one load, not a gather.
pub struct Neighbours<'a> {
    idx: &'a [u32],
    by_rank: Vec<u32>,
    n: usize,
    k: usize,
}

impl<'a> Neighbours<'a> {
    /// `idx` for `n` points with `k` neighbours each; panics unless `idx.len() == n k`,
    /// every index is below `n`, and `n k` fits the 32-bit offsets of the vector gathers.
    pub fn new(idx: &'a [u32], n: usize, k: usize) -> Self {
        assert!(
            idx.len() == n * k && n * k <= i32::MAX as usize && k > 0,
            "neighbour lists of {} entries for {n} points x {k}",
            idx.len()
        );
        let max = idx.iter().copied().max().unwrap_or(0) as usize;
        assert!(
            n == 0 || max < n,
            "neighbour index {max} out of range for {n} points"
        );
        let mut by_rank = vec![0; n * k];
        for (i, list) in idx.chunks_exact(k).enumerate() {
            for (j, &v) in list.iter().enumerate() {
                by_rank[j * n + i] = v;
            }
        }
        Self { idx, by_rank, n, k }
    }

    /// The `j`-th neighbour of every point, `N` long.
    fn of_rank(&self, j: usize) -> &[u32] {
        &self.by_rank[j * self.n..(j + 1) * self.n]
    }
}

/// `out[i] = max(0, max_j(((z[i k + j] - mean) * a + shift) + (r[i] - s[idx[i k + j]])))`,
/// the maximum taken over `j` in order: one channel of `mlp1`'s second instance norm and
/// batch norm, its shortcut per edge, the ReLU and the max over the neighbours. `z` is
/// the channel's row of the `[2C, N k]` edge matrix, `r`, `s` its rows of the shortcut's
/// per-point products.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn max_over_neighbours<T: Real>(
    out: &mut [T],
    z: &[T],
    nb: &Neighbours,
    r: &[T],
    s: &[T],
    mean: T,
    a: T,
    shift: T,
) {
    let (n, k) = (nb.n, nb.k);
    assert!(
        out.len() == n && z.len() == n * k && r.len() == n && s.len() == n,
        "max over neighbours: operands do not fit"
    );
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if super::simd::unit() == super::simd::Unit::Avx512 {
        if let (Some(o), Some(z), Some(r), Some(s)) =
            (T::as_f32_mut(out), T::as_f32(z), T::as_f32(r), T::as_f32(s))
        {
            let f = |v: T| v.to_f64() as f32;
            // SAFETY: the unit is AVX-512 (F among its features); the lengths were checked
            // above and every index of `nb` is below `n` (`Neighbours::new`).
            done = unsafe { vector::max_over_neighbours(o, z, nb, r, s, f(mean), f(a), f(shift)) };
        }
    }
    let idx = nb.idx;
    for i in done..n {
        let mut best = T::zero();
        for j in i * k..(i + 1) * k {
            let y = (z[j] - mean) * a + shift;
            best = best.maxv(y + (r[i] - s[idx[j] as usize]));
        }
        out[i] = best;
    }
}

/// `row[i k + j] = p[i] - q[idx[i k + j]]`: one channel of an edge convolution over all
/// `N k` edges from its per-point products (`p` the centre's, `q` the neighbour's).
#[inline(always)]
pub fn edge_differences<T: Real>(row: &mut [T], nb: &Neighbours, p: &[T], q: &[T]) {
    let (n, k) = (nb.n, nb.k);
    assert!(
        row.len() == n * k && p.len() == n && q.len() == n,
        "edge differences: operands do not fit"
    );
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if super::simd::unit() == super::simd::Unit::Avx512 && k <= 16 {
        if let (Some(o), Some(p), Some(q)) = (T::as_f32_mut(row), T::as_f32(p), T::as_f32(q)) {
            // SAFETY: the unit is AVX-512; the lengths were checked above, `k <= 16`, and
            // every index of `nb` is below `n` (`Neighbours::new`).
            done = unsafe { vector::edge_differences(o, nb, p, q) };
        }
    }
    let edges = row.chunks_mut(k).zip(nb.idx.chunks(k)).zip(p);
    for ((out, list), &pi) in edges.skip(done) {
        for (v, &j) in out.iter_mut().zip(list) {
            *v = pi - q[j as usize];
        }
    }
}

/// `out[i] = max(p[i] - ((q[0][idx[i k + t0]] + q[1][idx[i k + t0 + 1]]) + q[2][idx[i k + t0
/// + 2]]), 0)`: one output channel of GCET's first (1,3) convolution at column group
/// `t0 / 3` (the taps `t0 ..`), with its ReLU.
#[inline(always)]
pub fn relu_centre_minus_taps<T: Real>(
    out: &mut [T],
    nb: &Neighbours,
    p: &[T],
    q: [&[T]; 3],
    t0: usize,
) {
    let (n, k) = (nb.n, nb.k);
    assert!(
        out.len() == n && p.len() == n && q.iter().all(|q| q.len() == n) && t0 + 3 <= k,
        "(1,3) taps: operands do not fit"
    );
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if super::simd::unit() == super::simd::Unit::Avx512 {
        if let (Some(o), Some(p), Some(q0), Some(q1), Some(q2)) = (
            T::as_f32_mut(out),
            T::as_f32(p),
            T::as_f32(q[0]),
            T::as_f32(q[1]),
            T::as_f32(q[2]),
        ) {
            // SAFETY: the unit is AVX-512; the lengths were checked above and every index
            // of `nb` is below `n` (`Neighbours::new`).
            done = unsafe { vector::relu_centre_minus_taps(o, nb, p, [q0, q1, q2], t0) };
        }
    }
    let idx = nb.idx;
    for i in done..n {
        let e = &idx[i * k + t0..i * k + t0 + 3];
        let sum = q[0][e[0] as usize] + q[1][e[1] as usize] + q[2][e[2] as usize];
        out[i] = (p[i] - sum).maxv(T::zero());
    }
}

#[cfg(target_arch = "x86_64")]
mod vector {
    use super::Neighbours;
    use std::arch::x86_64::*;

    /// [`super::max_over_neighbours`] for the first `16 * (n / 16)` points, 16 at a time;
    /// returns how many points it did.
    ///
    /// `_mm512_max_ps(v, best)` is `best.max(v)` of the scalar code: it returns `best`
    /// when `v` is NaN, and `best`, starting at 0, never becomes NaN.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `out`, `r` and `s` hold `nb.n` values and `z` holds
    /// `nb.n * nb.k` (every index of `nb` is below `nb.n` by construction).
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn max_over_neighbours(
        out: &mut [f32],
        z: &[f32],
        nb: &Neighbours,
        r: &[f32],
        s: &[f32],
        mean: f32,
        a: f32,
        shift: f32,
    ) -> usize {
        let (n, k) = (nb.n, nb.k);
        let lanes: [i32; 16] = std::array::from_fn(|p| (p * k) as i32);
        let (mean, a, shift) = (
            _mm512_set1_ps(mean),
            _mm512_set1_ps(a),
            _mm512_set1_ps(shift),
        );
        // SAFETY: the lane offsets are loaded from a 16-lane array.
        let lanes = unsafe { _mm512_loadu_si512(lanes.as_ptr().cast()) };
        let full = n / 16 * 16;
        for i0 in (0..full).step_by(16) {
            // SAFETY: lane `p` reads edge `(i0 + p) k + j` (< n k, the length of `z`) and
            // its neighbour index, `of_rank(j)[i0 + p]` (< n, the length of `s`);
            // `r` and `out` are read and written at `i0 .. i0 + 16` <= n. Offsets fit i32
            // (`Neighbours::new`).
            unsafe {
                let ri = _mm512_loadu_ps(r.as_ptr().add(i0));
                let mut best = _mm512_setzero_ps();
                for j in 0..k {
                    let at = _mm512_add_epi32(lanes, _mm512_set1_epi32((i0 * k + j) as i32));
                    let zv = _mm512_i32gather_ps::<4>(at, z.as_ptr());
                    let jv = _mm512_loadu_si512(nb.of_rank(j).as_ptr().add(i0).cast());
                    let sv = _mm512_i32gather_ps::<4>(jv, s.as_ptr());
                    let y = _mm512_add_ps(_mm512_mul_ps(_mm512_sub_ps(zv, mean), a), shift);
                    let v = _mm512_add_ps(y, _mm512_sub_ps(ri, sv));
                    best = _mm512_max_ps(v, best);
                }
                _mm512_storeu_ps(out.as_mut_ptr().add(i0), best);
            }
        }
        full
    }

    /// [`super::edge_differences`] for every point, one point's `k <= 16` edges per step
    /// (masked to `k` lanes); returns `nb.n`.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `nb.k <= 16`, `p` and `q` hold `nb.n` values and `row`
    /// `nb.n * nb.k`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn edge_differences(
        row: &mut [f32],
        nb: &Neighbours,
        p: &[f32],
        q: &[f32],
    ) -> usize {
        let (n, k) = (nb.n, nb.k);
        let m: __mmask16 = ((1u32 << k) - 1) as u16;
        for (i, &pi) in p.iter().enumerate().take(n) {
            // SAFETY: the masked lanes read and write `i k .. i k + k` (< n k, the length
            // of `row` and of the lists); the gathered indices are below n (`q`'s length)
            // and the masked-off lanes read nothing.
            unsafe {
                let jv = _mm512_maskz_loadu_epi32(m, nb.idx.as_ptr().add(i * k).cast());
                let qv = _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), m, jv, q.as_ptr());
                let v = _mm512_sub_ps(_mm512_set1_ps(pi), qv);
                _mm512_mask_storeu_ps(row.as_mut_ptr().add(i * k), m, v);
            }
        }
        n
    }

    /// [`super::relu_centre_minus_taps`] for the first `16 * (n / 16)` points, 16 at a
    /// time; returns how many points it did. `_mm512_max_ps(x, 0)` is `x.max(0)`: 0 when
    /// `x` is NaN.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `out`, `p` and each `q` hold `nb.n` values and
    /// `t0 + 3 <= nb.k`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn relu_centre_minus_taps(
        out: &mut [f32],
        nb: &Neighbours,
        p: &[f32],
        q: [&[f32]; 3],
        t0: usize,
    ) -> usize {
        let full = nb.n / 16 * 16;
        let ranks = [nb.of_rank(t0), nb.of_rank(t0 + 1), nb.of_rank(t0 + 2)];
        for i0 in (0..full).step_by(16) {
            // SAFETY: loads and stores at `i0 .. i0 + 16` <= n of `n`-long slices; the
            // gathered indices are below n, the length of each `q`.
            unsafe {
                let g = |t: usize| {
                    let jv = _mm512_loadu_si512(ranks[t].as_ptr().add(i0).cast());
                    _mm512_i32gather_ps::<4>(jv, q[t].as_ptr())
                };
                let sum = _mm512_add_ps(_mm512_add_ps(g(0), g(1)), g(2));
                let v = _mm512_sub_ps(_mm512_loadu_ps(p.as_ptr().add(i0)), sum);
                _mm512_storeu_ps(
                    out.as_mut_ptr().add(i0),
                    _mm512_max_ps(v, _mm512_setzero_ps()),
                );
            }
        }
        full
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `max_over_neighbours` against the scalar formula's bits (NaNs and ties included),
    /// on this machine's path: the vector one with AVX-512, the scalar one otherwise.
    fn check_max() {
        let (n, k) = (203, 9);
        let val = |i: usize, m: usize| ((i * m % 1013) as f32 / 37.0 - 13.0).sin() * 4.0;
        let mut z: Vec<f32> = (0..n * k).map(|i| val(i, 7919)).collect();
        z[5] = f32::NAN;
        z[40] = z[41];
        let idx: Vec<u32> = (0..n * k).map(|i| ((i * 2654435761) % n) as u32).collect();
        let r: Vec<f32> = (0..n).map(|i| val(i, 104729)).collect();
        let s: Vec<f32> = (0..n).map(|i| val(i, 7907)).collect();
        let nb = Neighbours::new(&idx, n, k);
        let (mean, a, shift) = (0.3f32, 1.7f32, -0.2f32);
        let mut got = vec![0f32; n];
        max_over_neighbours(&mut got, &z, &nb, &r, &s, mean, a, shift);
        let want: Vec<f32> = (0..n)
            .map(|i| {
                (0..k).fold(0f32, |best, j| {
                    let y = (z[i * k + j] - mean) * a + shift;
                    best.max(y + (r[i] - s[idx[i * k + j] as usize]))
                })
            })
            .collect();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want));
        assert!(got.iter().all(|v| !v.is_nan()));
    }

    /// The two gathers against the scalar formulas' bits, on this machine's path.
    fn check_gathers() {
        let (n, k) = (203, 9);
        let val = |i: usize, m: usize| ((i * m % 1013) as f32 / 37.0 - 13.0).sin() * 4.0;
        let idx: Vec<u32> = (0..n * k).map(|i| ((i * 2654435761) % n) as u32).collect();
        let nb = Neighbours::new(&idx, n, k);
        let p: Vec<f32> = (0..n).map(|i| val(i, 104729)).collect();
        let q: Vec<Vec<f32>> = (0..3)
            .map(|t| (0..n).map(|i| val(i + t, 7907)).collect())
            .collect();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let mut row = vec![0f32; n * k];
        edge_differences(&mut row, &nb, &p, &q[0]);
        let want: Vec<f32> = (0..n * k)
            .map(|e| p[e / k] - q[0][idx[e] as usize])
            .collect();
        assert_eq!(bits(&row), bits(&want));
        for t0 in [0, 3, 6] {
            let mut out = vec![0f32; n];
            relu_centre_minus_taps(&mut out, &nb, &p, [&q[0], &q[1], &q[2]], t0);
            let want: Vec<f32> = (0..n)
                .map(|i| {
                    let e = |t: usize| idx[i * k + t0 + t] as usize;
                    (p[i] - (q[0][e(0)] + q[1][e(1)] + q[2][e(2)])).max(0.0)
                })
                .collect();
            assert_eq!(bits(&out), bits(&want));
        }
    }

    #[test]
    fn max_is_the_scalar_formula() {
        check_max();
    }

    #[test]
    fn gathers_are_the_scalar_formulas() {
        check_gathers();
    }

    // The vector paths run only with AVX-512: these are ignored by default and reported
    // as such (`super::super::simd::require_avx512`).
    #[test]
    #[ignore = "needs AVX-512 (F, VL, DQ, BW); .ci/run runs it where the CPU has it"]
    fn avx512_kernel_max_is_the_scalar_max() {
        super::super::simd::require_avx512();
        check_max();
    }

    #[test]
    #[ignore = "needs AVX-512 (F, VL, DQ, BW); .ci/run runs it where the CPU has it"]
    fn avx512_kernel_gathers_are_the_scalar_gathers() {
        super::super::simd::require_avx512();
        check_gathers();
    }

    #[test]
    #[should_panic(expected = "out of range")]
    fn an_index_past_the_points_is_refused() {
        Neighbours::new(&[0, 3], 2, 1);
    }
}
