//! The Gaussian scale space and its differences of Gaussians (Lowe 2004, section 3), built
//! as OpenCV's `SIFT::detectAndCompute` builds them: the image doubled by bilinear
//! interpolation (or not), blurred from an assumed 0.5 px to sigma, `layers + 3` Gaussian
//! layers per octave, each octave starting from the previous one's layer `layers` taken
//! at every second pixel.
//!
//! The arithmetic follows OpenCV's float filters operation for operation, because a DoG
//! value one rounding away from OpenCV's can move a refined keypoint or flip a
//! comparison that decides whether it survives: the row pass accumulates every tap in
//! order with a fused multiply-add, the column pass adds each symmetric pair of rows
//! before its multiply-add, borders reflect without repeating the edge (`BORDER_REFLECT_101`).
//! The loops run on blocks of [`LANES`] columns inside `simd_each!`, so LLVM compiles them to
//! the CPU's widest vector FMA.

use std::cell::RefCell;

use rayon::prelude::*;

use crate::model::fused::kernels::simd_each;

/// Columns per vector block of the blur loops: four AVX-512 registers of accumulators.
const LANES: usize = 64;

/// Rows per parallel task: enough work to outweigh a task's start.
const ROWS_PER_TASK: usize = 32;

thread_local! {
    /// Buffers of this thread's earlier pyramids, reused: a pyramid of a 741 x 500
    /// image doubled is about 90 MB, and writing that much fresh memory costs about as
    /// much as a third of the detection.
    static POOL: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// The most f32 values [`POOL`] keeps per thread (256 MB).
const POOL_LIMIT: usize = 64 << 20;

/// A buffer of at least `n` values (of unspecified contents), from the pool where it
/// has one: the smallest that fits, else the largest, grown.
fn buffer(n: usize) -> Vec<f32> {
    let mut v = POOL
        .with_borrow_mut(|pool| {
            let fits = (0..pool.len())
                .filter(|&i| pool[i].len() >= n)
                .min_by_key(|&i| pool[i].len());
            let pick = fits.or_else(|| (0..pool.len()).max_by_key(|&i| pool[i].len()));
            pick.map(|i| pool.swap_remove(i))
        })
        .unwrap_or_default();
    if v.len() < n {
        v.resize(n, 0.0);
    }
    v
}

/// A row-major plane of f32 values, its buffer returned to the pool when dropped.
#[derive(Debug, Default)]
pub(crate) struct Plane {
    pub width: usize,
    pub height: usize,
    /// At least `width * height` values, the plane's first.
    data: Vec<f32>,
}

impl Drop for Plane {
    fn drop(&mut self) {
        let data = std::mem::take(&mut self.data);
        if data.is_empty() {
            return;
        }
        // Not during the thread's teardown, and within the limit.
        let _ = POOL.try_with(|pool| {
            let mut pool = pool.borrow_mut();
            if pool.iter().map(Vec::len).sum::<usize>() + data.len() <= POOL_LIMIT {
                pool.push(data);
            }
        });
    }
}

impl Plane {
    /// A plane of unspecified contents, every value of which the caller writes.
    fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: buffer(width * height),
        }
    }

    /// The values, row-major.
    #[inline(always)]
    pub fn pixels(&self) -> &[f32] {
        &self.data[..self.width * self.height]
    }

    #[inline(always)]
    fn pixels_mut(&mut self) -> &mut [f32] {
        &mut self.data[..self.width * self.height]
    }

    /// Row `y`.
    #[inline(always)]
    pub fn row(&self, y: usize) -> &[f32] {
        &self.data[y * self.width..(y + 1) * self.width]
    }

    /// The value at column `x`, row `y`.
    #[inline(always)]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }
}

/// One octave: `layers + 3` Gaussian layers and the `layers + 2` differences between
/// neighbouring ones.
#[derive(Debug, Default)]
pub(crate) struct Octave {
    pub gaussians: Vec<Plane>,
    pub dogs: Vec<Plane>,
}

/// `cvRound`: to nearest, ties to even (`lrint` in the default rounding mode).
#[inline(always)]
pub(crate) fn cv_round(v: f32) -> i32 {
    v.round_ties_even() as i32
}

/// Index `i` reflected into `0..n` without repeating the edge pixel (OpenCV's
/// `BORDER_REFLECT_101`, periodic for offsets beyond one image width).
fn reflect_101(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let period = 2 * (n as isize - 1);
    let m = i.rem_euclid(period);
    (if m >= n as isize { period - m } else { m }) as usize
}

/// OpenCV's Gaussian kernel for a float image: 4 sigma each side (`GaussianBlur` with
/// an empty size), weights from `getGaussianKernel`'s exact computation in f64 (the
/// centre weight is the reciprocal of the sum), rounded to f32.
fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let n = ((sigma * 8.0 + 1.0).round_ties_even() as usize) | 1;
    let half = n / 2;
    let side: Vec<f64> = (0..half)
        .map(|i| {
            let x = (half - i) as f64;
            (-x * x / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let sum = 2.0 * side.iter().sum::<f64>() + 1.0;
    let mut k = vec![(1.0 / sum) as f32; n];
    for (i, &t) in side.iter().enumerate() {
        k[i] = (t / sum) as f32;
        k[n - 1 - i] = k[i];
    }
    k
}

/// One row of the row pass: `out[x] = sum_j k[j] pad[x + j]`, tap by tap in order, the
/// first a plain product and the rest fused multiply-adds (OpenCV's `RowFilter`).
#[inline(always)]
fn row_filter(pad: &[f32], kernel: &[f32], out: &mut [f32]) {
    let w = out.len();
    let mut x = 0;
    while x + LANES <= w {
        let mut acc = [0.0f32; LANES];
        let p: &[f32; LANES] = pad[x..x + LANES].try_into().unwrap();
        for l in 0..LANES {
            acc[l] = p[l] * kernel[0];
        }
        for (j, &k) in kernel.iter().enumerate().skip(1) {
            let p: &[f32; LANES] = pad[x + j..x + j + LANES].try_into().unwrap();
            for l in 0..LANES {
                acc[l] = p[l].mul_add(k, acc[l]);
            }
        }
        out[x..x + LANES].copy_from_slice(&acc);
        x += LANES;
    }
    for (xx, o) in out.iter_mut().enumerate().skip(x) {
        let mut acc = pad[xx] * kernel[0];
        for (j, &k) in kernel.iter().enumerate().skip(1) {
            acc = pad[xx + j].mul_add(k, acc);
        }
        *o = acc;
    }
}

/// One row of the column pass: `out[x] = k[c] s[0][x] + sum_j k[c + j] (s[+j][x] +
/// s[-j][x])` over the pairs in order (OpenCV's `SymmColumnFilter`); `pairs[j - 1]` holds
/// the rows at `+j` and `-j`.
#[inline(always)]
fn column_filter(centre: &[f32], pairs: &[(&[f32], &[f32])], kernel: &[f32], out: &mut [f32]) {
    let w = out.len();
    let half = kernel.len() / 2;
    let kc = kernel[half];
    let mut x = 0;
    while x + LANES <= w {
        let mut acc = [0.0f32; LANES];
        let c: &[f32; LANES] = centre[x..x + LANES].try_into().unwrap();
        for l in 0..LANES {
            acc[l] = c[l] * kc;
        }
        for (j, &(a, b)) in pairs.iter().enumerate() {
            let k = kernel[half + 1 + j];
            let a: &[f32; LANES] = a[x..x + LANES].try_into().unwrap();
            let b: &[f32; LANES] = b[x..x + LANES].try_into().unwrap();
            for l in 0..LANES {
                acc[l] = (a[l] + b[l]).mul_add(k, acc[l]);
            }
        }
        out[x..x + LANES].copy_from_slice(&acc);
        x += LANES;
    }
    for xx in x..w {
        let mut acc = centre[xx] * kc;
        for (j, &(a, b)) in pairs.iter().enumerate() {
            acc = (a[xx] + b[xx]).mul_add(kernel[half + 1 + j], acc);
        }
        out[xx] = acc;
    }
}

/// `out = a - b`.
#[inline(always)]
fn difference(a: &[f32], b: &[f32], out: &mut [f32]) {
    for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
        *o = a - b;
    }
}

/// `out = a (1 - f) + b f`, as OpenCV's linear resize writes it (no fused multiply-add).
#[inline(always)]
fn lerp(a: &[f32], b: &[f32], f: f32, out: &mut [f32]) {
    for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
        *o = a * (1.0 - f) + b * f;
    }
}

/// `GaussianBlur(src, sigma)` into `dst` (which has `src`'s size), through `tmp` (the
/// row pass's output, at least as large). With `dog`, also `dog = dst - src`, the
/// difference of Gaussians, from the rows while they are in cache.
fn blur(src: &Plane, sigma: f64, tmp: &mut [f32], dst: &mut Plane, dog: Option<&mut Plane>) {
    let kernel = gaussian_kernel(sigma);
    let half = kernel.len() / 2;
    let (w, h) = (src.width, src.height);
    let tmp = &mut tmp[..w * h];
    tmp.par_chunks_mut(w * ROWS_PER_TASK)
        .enumerate()
        .for_each(|(band, rows)| {
            let mut pad = vec![0.0f32; w + 2 * half];
            for (i, out) in rows.chunks_mut(w).enumerate() {
                let s = src.row(band * ROWS_PER_TASK + i);
                pad[half..half + w].copy_from_slice(s);
                for p in (0..half).chain(half + w..w + 2 * half) {
                    pad[p] = s[reflect_101(p as isize - half as isize, w)];
                }
                simd_each!(row_filter(&pad, &kernel, out));
            }
        });
    let tmp = &*tmp;
    let row = |y: isize| {
        let y = reflect_101(y, h);
        &tmp[y * w..(y + 1) * w]
    };
    let column_band = |band: usize, rows: &mut [f32], dog: Option<&mut [f32]>| {
        let mut pairs = Vec::with_capacity(half);
        let mut dog = dog.map(|d| d.chunks_mut(w));
        for (i, out) in rows.chunks_mut(w).enumerate() {
            let y = band * ROWS_PER_TASK + i;
            pairs.clear();
            pairs.extend((1..=half as isize).map(|j| (row(y as isize + j), row(y as isize - j))));
            let d = dog.as_mut().map(|d| d.next().unwrap());
            simd_each!(column_filter(row(y as isize), &pairs, &kernel, out));
            if let Some(d) = d {
                simd_each!(difference(out, src.row(y), d));
            }
        }
    };
    let chunk = w * ROWS_PER_TASK;
    match dog {
        Some(dog) => dst
            .pixels_mut()
            .par_chunks_mut(chunk)
            .zip(dog.pixels_mut().par_chunks_mut(chunk))
            .enumerate()
            .for_each(|(band, (rows, d))| column_band(band, rows, Some(d))),
        None => dst
            .pixels_mut()
            .par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(band, rows)| column_band(band, rows, None)),
    }
}

/// The image doubled with `resize(INTER_LINEAR)`: output pixel `x` samples the input at
/// `(x + 0.5) / 2 - 0.5`, clamped at the edges, horizontally then vertically.
fn upsample(src: &Plane) -> Plane {
    let (sw, sh) = (src.width, src.height);
    let (dw, dh) = (2 * sw, 2 * sh);
    // (first tap, weight of the second); for a 2x scale the weights are 0.75 and 0.25.
    let tap = |d: usize, n: usize| -> (usize, f32) {
        let (s, f) = if d % 2 == 1 {
            (d as isize / 2, 0.25f32)
        } else {
            (d as isize / 2 - 1, 0.75f32)
        };
        if s < 0 {
            (0, 0.0)
        } else if s as usize >= n - 1 {
            (n - 1, 0.0)
        } else {
            (s as usize, f)
        }
    };
    let mut horizontal = Plane::new(dw, sh);
    horizontal
        .pixels_mut()
        .par_chunks_mut(dw)
        .enumerate()
        .for_each(|(y, out)| {
            let s = src.row(y);
            for (x, o) in out.iter_mut().enumerate() {
                let (sx, f) = tap(x, sw);
                *o = s[sx] * (1.0 - f) + s[(sx + 1).min(sw - 1)] * f;
            }
        });
    let mut dst = Plane::new(dw, dh);
    dst.pixels_mut()
        .par_chunks_mut(dw)
        .enumerate()
        .for_each(|(y, out)| {
            let (sy, f) = tap(y, sh);
            let (a, b) = (horizontal.row(sy), horizontal.row((sy + 1).min(sh - 1)));
            simd_each!(lerp(a, b, f, out));
        });
    dst
}

/// Every second pixel of every second row (`resize(INTER_NEAREST)` to half size).
fn downsample(src: &Plane) -> Plane {
    let mut dst = Plane::new(src.width / 2, src.height / 2);
    let w = dst.width;
    for (y, out) in dst.pixels_mut().chunks_mut(w.max(1)).enumerate() {
        for (o, &v) in out.iter_mut().zip(src.row(2 * y).iter().step_by(2)) {
            *o = v;
        }
    }
    dst
}

/// The scale space of Lowe's detector with OpenCV's parameters.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ScaleSpaceParams {
    /// Layers per octave in which extrema are sought (`nOctaveLayers`, 3).
    pub layers: usize,
    /// Blur of each octave's first layer (`sigma`, 1.6).
    pub sigma: f64,
    /// Double the image first (`firstOctave = -1`).
    pub upsample: bool,
}

/// OpenCV's octave count: `round(log2(min side of the base image)) - 2 - firstOctave`,
/// the base image being already doubled where it is.
pub(crate) fn octave_count(width: usize, height: usize, upsample: bool) -> usize {
    let base = if upsample {
        2 * width.min(height)
    } else {
        width.min(height)
    };
    let n =
        ((base as f64).ln() / 2f64.ln() - 2.0).round_ties_even() as isize + isize::from(upsample);
    n.max(1) as usize
}

/// The first octave of the pyramid of a `width` x `height` image: the image (doubled
/// where `p.upsample`), blurred to sigma, and its layers.
pub(crate) fn first_octave(
    pixels: &[f32],
    width: usize,
    height: usize,
    p: &ScaleSpaceParams,
) -> Octave {
    // The image is assumed blurred by 0.5 px (1 px once doubled); the first layer
    // adds what is missing to reach sigma (OpenCV's `createInitialImage`, in f32).
    const INIT_SIGMA: f32 = 0.5;
    let sigma = p.sigma as f32;
    let mut image = Plane::new(width, height);
    image.pixels_mut().copy_from_slice(pixels);
    let (source, assumed) = if p.upsample {
        (upsample(&image), INIT_SIGMA * INIT_SIGMA * 4.0)
    } else {
        (image, INIT_SIGMA * INIT_SIGMA)
    };
    let sig_diff = (sigma * sigma - assumed).max(0.01).sqrt();
    let mut base = Plane::new(source.width, source.height);
    {
        let mut tmp = Plane::new(source.width, source.height);
        blur(
            &source,
            f64::from(sig_diff),
            tmp.pixels_mut(),
            &mut base,
            None,
        );
    }
    drop(source);
    layers(base, p)
}

/// The next octave, from layer `p.layers` of the previous one (blurred by twice the
/// previous octave's sigma) taken at every second pixel.
pub(crate) fn next_octave(previous: &Plane, p: &ScaleSpaceParams) -> Octave {
    layers(downsample(previous), p)
}

/// An octave's Gaussian layers from its first, and their differences.
fn layers(first: Plane, p: &ScaleSpaceParams) -> Octave {
    // The blur that takes layer i - 1 to layer i: sigma k^i in all, k = 2^(1 / layers).
    let k = 2f64.powf(1.0 / p.layers as f64);
    let (w, h) = (first.width, first.height);
    let mut tmp = Plane::new(w, h);
    let mut gaussians = Vec::with_capacity(p.layers + 3);
    gaussians.push(first);
    let mut dogs = Vec::with_capacity(p.layers + 2);
    for i in 1..p.layers + 3 {
        let prev_sigma = k.powi(i as i32 - 1) * p.sigma;
        let total = prev_sigma * k;
        let step = (total * total - prev_sigma * prev_sigma).sqrt();
        let prev = gaussians.last().unwrap();
        let mut next = Plane::new(w, h);
        let mut dog = Plane::new(w, h);
        blur(prev, step, tmp.pixels_mut(), &mut next, Some(&mut dog));
        dogs.push(dog);
        gaussians.push(next);
    }
    Octave { gaussians, dogs }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflect_101_mirrors_without_repeating_the_edge() {
        let got: Vec<usize> = (-6..9).map(|i| reflect_101(i, 4)).collect();
        assert_eq!(got, [0, 1, 2, 3, 2, 1, 0, 1, 2, 3, 2, 1, 0, 1, 2]);
        assert_eq!(reflect_101(-3, 1), 0);
    }

    #[test]
    fn gaussian_kernel_is_opencvs() {
        // The bits of cv2.getGaussianKernel(11, sigma, cv2.CV_32F)[:6] (OpenCV 5.1.0) for
        // the first octave's initial blur, sqrt(1.6^2 - 1) in f32.
        let k = gaussian_kernel(f64::from((1.6f32 * 1.6 - 1.0).sqrt()));
        let want = [
            954063186u32,
            989341112,
            1016214781,
            1035305401,
            1047356056,
            1050905062,
        ];
        assert_eq!(k.len(), 11);
        assert_eq!(k[..6].iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want);
        assert_eq!(
            k[..5].iter().rev().collect::<Vec<_>>(),
            k[6..].iter().collect::<Vec<_>>()
        );
    }
}
