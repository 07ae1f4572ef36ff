//! SIFT keypoints and descriptors (Lowe, "Distinctive image features from
//! scale-invariant keypoints", IJCV 2004) as OpenCV's `SIFT_create` computes them, the
//! detector GCT-Net's training data was made with: extrema of the difference of
//! Gaussians in a 3 x 3 x 3 neighbourhood, refined by a 3-D quadratic fit (section 4),
//! kept on contrast and on the ratio of principal curvatures (4.1), one keypoint per peak
//! of the orientation histogram within 80 % of the highest (5), and the 4 x 4 x 8
//! descriptor (6.1, [`super::sift_descriptor`]).
//!
//! Where OpenCV's floating-point details decide which keypoints survive, they are
//! OpenCV's: the contrast pre-threshold floored to an integer on the 0..255 scale, the
//! refinement's Cramer's-rule solve with its fused multiply-adds, `cvRound`'s ties to
//! even. One shortcut changes no output: orientations are assigned in order of response
//! and only until the strongest `max_keypoints` are known, since OpenCV's `retainBest`
//! discards the rest after computing them.

use rayon::prelude::*;

use super::scale_space::{self, cv_round, Octave, Plane, ScaleSpaceParams};
pub use super::sift_descriptor::DESCRIPTOR_LEN;
use super::sift_descriptor::{describe, fast_atan2_deg, DescriptorScratch};
use crate::model::fused::kernels::simd_each;

/// Layers per octave (Lowe's s = 3).
const LAYERS: usize = 3;
/// Blur of each octave's first layer.
const SIGMA: f64 = 1.6;
/// Ratio of principal curvatures above which an extremum is an edge (Lowe's r = 10).
const EDGE_THRESHOLD: f32 = 10.0;
/// Pixels at the border of each octave where no extremum is sought (`SIFT_IMG_BORDER`).
const BORDER: usize = 5;
/// Refinement steps before an extremum that keeps moving is dropped.
const MAX_INTERP_STEPS: usize = 5;
/// Orientation histogram bins.
const ORI_BINS: usize = 36;
/// Gaussian window of the orientation histogram, in units of the keypoint's scale.
const ORI_SIG_FCTR: f32 = 1.5;
/// Its radius: 3 window sigmas.
const ORI_RADIUS: f32 = 3.0 * ORI_SIG_FCTR;
/// A peak within this share of the highest also gives a keypoint.
const ORI_PEAK_RATIO: f32 = 0.8;

/// What to detect.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SiftParams {
    /// Keypoints kept, the strongest by response (OpenCV's `nfeatures`).
    pub max_keypoints: usize,
    /// Lowe's contrast threshold on the 0..1 scale, divided by the layers per octave as
    /// OpenCV does (`contrastThreshold`).
    pub contrast_threshold: f64,
    /// Double the image before the first octave (`firstOctave = -1`).
    pub upsample: bool,
}

/// A keypoint in OpenCV's conventions (pixels of the input image, degrees, the size a
/// diameter).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SiftKeypoint {
    pub x: f32,
    pub y: f32,
    pub size: f32,
    pub angle: f32,
    pub response: f32,
    /// Octave in OpenCV's numbering (-1 for the doubled image).
    pub octave: i32,
    /// Layer within the octave, 1..=3.
    pub layer: usize,
}

/// A refined extremum before orientation assignment.
#[derive(Debug, Clone, Copy)]
struct Extremum {
    /// Index into the pyramid (0 = the first octave, doubled or not).
    octave: usize,
    layer: usize,
    row: usize,
    col: usize,
    /// In pixels of the pyramid's base.
    x: f32,
    y: f32,
    size: f32,
    response: f32,
}

/// `a * b - c * d` with the product `c * d` rounded and the rest fused, as OpenCV's
/// build contracts that expression.
#[inline(always)]
fn mul_sub(a: f32, b: f32, c: f32, d: f32) -> f32 {
    a.mul_add(b, -(c * d))
}

/// `p0 p1 - q0 q1 + r0 r1`, contracted left to right.
#[inline(always)]
fn sum3(p0: f32, p1: f32, q0: f32, q1: f32, r0: f32, r1: f32) -> f32 {
    r0.mul_add(r1, p0.mul_add(p1, -(q0 * q1)))
}

/// Whether `v` is an extremum among its 26 neighbours in `dogs[layer - 1..=layer + 1]`:
/// positive and at least each, or negative and at most each (OpenCV's non-strict test;
/// plateaus give duplicates, which selection removes).
#[inline(always)]
fn is_extremum(dogs: &[Plane], layer: usize, r: usize, c: usize, v: f32) -> bool {
    let w = dogs[layer].width;
    let positive = v > 0.0;
    for (l, plane) in dogs[layer - 1..=layer + 1].iter().enumerate() {
        for rr in r - 1..=r + 1 {
            let row = &plane.pixels()[rr * w + c - 1..rr * w + c + 2];
            for (cc, &n) in row.iter().enumerate() {
                if l == 1 && rr == r && cc == 1 {
                    continue;
                }
                let keeps = if positive { v >= n } else { v <= n };
                if !keeps {
                    return false;
                }
            }
        }
    }
    true
}

/// OpenCV's `adjustLocalExtrema`: Newton steps on the DoG's quadratic fit until the
/// offset is under half a pixel in x, y and scale, then the contrast and edge tests.
#[inline(always)]
fn refine(
    oct: &Octave,
    octave: usize,
    mut layer: usize,
    mut r: usize,
    mut c: usize,
    contrast_threshold: f32,
) -> Option<Extremum> {
    // Derivatives on the 0..1 scale, as Lowe's thresholds are stated.
    const IMG_SCALE: f32 = 1.0 / 255.0;
    const DERIV: f32 = IMG_SCALE * 0.5;
    const SECOND: f32 = IMG_SCALE;
    const CROSS: f32 = IMG_SCALE * 0.25;
    let (w, h) = (oct.dogs[0].width, oct.dogs[0].height);
    let (mut xi, mut xr, mut xc) = (0.0f32, 0.0f32, 0.0f32);
    let mut converged = false;
    for _ in 0..MAX_INTERP_STEPS {
        let (img, prev, next) = (&oct.dogs[layer], &oct.dogs[layer - 1], &oct.dogs[layer + 1]);
        let gx = (img.at(c + 1, r) - img.at(c - 1, r)) * DERIV;
        let gy = (img.at(c, r + 1) - img.at(c, r - 1)) * DERIV;
        let gs = (next.at(c, r) - prev.at(c, r)) * DERIV;
        let v2 = img.at(c, r) * 2.0;
        let dxx = (img.at(c + 1, r) + img.at(c - 1, r) - v2) * SECOND;
        let dyy = (img.at(c, r + 1) + img.at(c, r - 1) - v2) * SECOND;
        let dss = (next.at(c, r) + prev.at(c, r) - v2) * SECOND;
        let dxy = (img.at(c + 1, r + 1) - img.at(c - 1, r + 1) - img.at(c + 1, r - 1)
            + img.at(c - 1, r - 1))
            * CROSS;
        let dxs =
            (next.at(c + 1, r) - next.at(c - 1, r) - prev.at(c + 1, r) + prev.at(c - 1, r)) * CROSS;
        let dys =
            (next.at(c, r + 1) - next.at(c, r - 1) - prev.at(c, r + 1) + prev.at(c, r - 1)) * CROSS;

        // H X = g by Cramer's rule (OpenCV's `Matx33f::solve` with `DECOMP_LU`), with
        // the cofactors written as OpenCV's expressions so that they round alike.
        let m0 = mul_sub(dyy, dss, dys, dys);
        let m1 = mul_sub(dxy, dss, dys, dxs);
        let m2 = mul_sub(dxy, dys, dyy, dxs);
        let det = sum3(dxx, m0, dxy, m1, dxs, m2);
        if det == 0.0 {
            return None;
        }
        let inv = 1.0 / det;
        let b1 = mul_sub(gy, dss, dys, gs);
        let b2 = mul_sub(gy, dys, dyy, gs);
        let x0 = inv * sum3(gx, m0, dxy, b1, dxs, b2);
        let x1 = inv * sum3(dxx, b1, gx, m1, dxs, mul_sub(dxy, gs, gy, dxs));
        let x2 = inv * sum3(dxx, -b2, dxy, mul_sub(dxy, gs, gy, dxs), gx, m2);
        (xi, xr, xc) = (-x2, -x1, -x0);

        if xi.abs() < 0.5 && xr.abs() < 0.5 && xc.abs() < 0.5 {
            converged = true;
            break;
        }
        const FAR: f32 = (i32::MAX / 3) as f32;
        if xi.abs() > FAR || xr.abs() > FAR || xc.abs() > FAR {
            return None;
        }
        let (nc, nr, nl) = (
            c as i64 + i64::from(cv_round(xc)),
            r as i64 + i64::from(cv_round(xr)),
            layer as i64 + i64::from(cv_round(xi)),
        );
        if nl < 1
            || nl > LAYERS as i64
            || nc < BORDER as i64
            || nc >= (w - BORDER) as i64
            || nr < BORDER as i64
            || nr >= (h - BORDER) as i64
        {
            return None;
        }
        (c, r, layer) = (nc as usize, nr as usize, nl as usize);
    }
    if !converged {
        return None;
    }

    let (img, prev, next) = (&oct.dogs[layer], &oct.dogs[layer - 1], &oct.dogs[layer + 1]);
    let gx = (img.at(c + 1, r) - img.at(c - 1, r)) * DERIV;
    let gy = (img.at(c, r + 1) - img.at(c, r - 1)) * DERIV;
    let gs = (next.at(c, r) - prev.at(c, r)) * DERIV;
    let t = gs.mul_add(xi, gy.mul_add(xr, gx * xc));
    let contrast = img.at(c, r).mul_add(IMG_SCALE, t * 0.5);
    if contrast.abs() * (LAYERS as f32) < contrast_threshold {
        return None;
    }
    // Lowe's edge test: tr(H)^2 / det(H) below (r + 1)^2 / r on the 2-D Hessian.
    let v2 = img.at(c, r) * 2.0;
    let dxx = (img.at(c + 1, r) + img.at(c - 1, r) - v2) * SECOND;
    let dyy = (img.at(c, r + 1) + img.at(c, r - 1) - v2) * SECOND;
    let dxy = (img.at(c + 1, r + 1) - img.at(c - 1, r + 1) - img.at(c + 1, r - 1)
        + img.at(c - 1, r - 1))
        * CROSS;
    let tr = dxx + dyy;
    let det = mul_sub(dxx, dyy, dxy, dxy);
    let e = EDGE_THRESHOLD;
    if det <= 0.0 || tr * tr * e >= (e + 1.0) * (e + 1.0) * det {
        return None;
    }
    let scale = (1u32 << octave) as f32;
    let size = SIGMA as f32 * ((layer as f32 + xi) / LAYERS as f32).exp2() * scale * 2.0;
    Some(Extremum {
        octave,
        layer,
        row: r,
        col: c,
        x: (c as f32 + xc) * scale,
        y: (r as f32 + xr) * scale,
        size,
        response: contrast.abs(),
    })
}

/// The refined extrema of one octave's layer `layer`, row by row.
fn extrema(oct: &Octave, octave: usize, layer: usize, params: &SiftParams) -> Vec<Extremum> {
    let dogs = &oct.dogs;
    let (w, h) = (dogs[layer].width, dogs[layer].height);
    if w <= 2 * BORDER || h <= 2 * BORDER {
        return Vec::new();
    }
    // OpenCV floors the pre-threshold on the 0..255 scale to an integer.
    let threshold = (0.5 * params.contrast_threshold / LAYERS as f64 * 255.0).floor() as f32;
    let contrast = params.contrast_threshold as f32;
    (BORDER..h - BORDER)
        .into_par_iter()
        .fold(Vec::new, |mut found, r| {
            let rows = |p: usize| [dogs[p].row(r - 1), dogs[p].row(r), dogs[p].row(r + 1)];
            let planes = [rows(layer - 1), rows(layer), rows(layer + 1)];
            let cur = planes[1][1];
            let mut flags = [false; SCAN];
            let mut c0 = BORDER;
            while c0 < w - BORDER {
                let n = (w - BORDER - c0).min(SCAN);
                if n == SCAN {
                    simd_each!(scan(&planes, c0, threshold, &mut flags));
                } else {
                    for (i, f) in flags[..n].iter_mut().enumerate() {
                        let v = cur[c0 + i];
                        *f = v.abs() > threshold && is_extremum(dogs, layer, r, c0 + i, v);
                    }
                }
                for (i, _) in flags[..n].iter().enumerate().filter(|(_, &f)| f) {
                    if let Some(e) = simd_each!(refine(oct, octave, layer, r, c0 + i, contrast)) {
                        found.push(e);
                    }
                }
                c0 += n;
            }
            found
        })
        .reduce(Vec::new, |mut a, mut b| {
            a.append(&mut b);
            a
        })
}

/// Columns per block of the extremum scan.
const SCAN: usize = 64;

/// [`is_extremum`] above the pre-threshold for the `SCAN` columns from `c0`, as
/// branch-free maxima and minima over the 26 neighbours that LLVM vectorises.
/// `planes[l][k]` is row `r - 1 + k` of DoG layer `layer - 1 + l`.
#[inline(always)]
fn scan(planes: &[[&[f32]; 3]; 3], c0: usize, threshold: f32, flags: &mut [bool; SCAN]) {
    #[inline(always)]
    fn max(a: f32, b: f32) -> f32 {
        if a > b {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn min(a: f32, b: f32) -> f32 {
        if a < b {
            a
        } else {
            b
        }
    }
    let block = |row: &[f32]| -> [f32; SCAN + 2] { row[c0 - 1..c0 + SCAN + 1].try_into().unwrap() };
    let mut hi = [f32::NEG_INFINITY; SCAN];
    let mut lo = [f32::INFINITY; SCAN];
    for (l, plane) in planes.iter().enumerate() {
        for (k, row) in plane.iter().enumerate() {
            let b = block(row);
            for i in 0..SCAN {
                let (a, c) = (b[i], b[i + 2]);
                let m = if l == 1 && k == 1 {
                    a
                } else {
                    max(a, b[i + 1])
                };
                let n = if l == 1 && k == 1 {
                    a
                } else {
                    min(a, b[i + 1])
                };
                hi[i] = max(hi[i], max(m, c));
                lo[i] = min(lo[i], min(n, c));
            }
        }
    }
    let v = block(planes[1][1]);
    for i in 0..SCAN {
        let v = v[i + 1];
        flags[i] = (v > threshold && v >= hi[i]) | (v < -threshold && v <= lo[i]);
    }
}

/// Gradient samples around a keypoint, reused from keypoint to keypoint.
#[derive(Default)]
struct OrientationScratch {
    dx: Vec<f32>,
    dy: Vec<f32>,
    weight: Vec<f32>,
    angle: Vec<f32>,
}

/// OpenCV's `calcOrientationHist`: gradient orientations within 3 window sigmas of the
/// extremum, weighted by magnitude and a Gaussian of 1.5 x the keypoint's scale, in 36
/// bins, smoothed by [1 4 6 4 1] / 16; returns the histogram's maximum.
#[inline(always)]
fn orientation_histogram(
    img: &Plane,
    col: usize,
    row: usize,
    radius: i32,
    sigma: f32,
    s: &mut OrientationScratch,
    hist: &mut [f32; ORI_BINS],
) -> f32 {
    let exp_scale = -1.0 / (2.0 * sigma * sigma);
    // The window is separable: exp(-(i^2 + j^2) / 2s^2) = exp(-i^2 / 2s^2) exp(-j^2 / 2s^2).
    let n = (2 * radius + 1) as usize;
    s.dx.clear();
    s.dy.clear();
    s.weight.clear();
    let mut window = [0.0f32; 128];
    for (k, g) in window[..n].iter_mut().enumerate() {
        let i = k as i32 - radius;
        *g = ((i * i) as f32 * exp_scale).exp();
    }
    let (w, h) = (img.width as i32, img.height as i32);
    for i in -radius..=radius {
        let y = row as i32 + i;
        if y <= 0 || y >= h - 1 {
            continue;
        }
        let (above, here, below) = (
            img.row(y as usize - 1),
            img.row(y as usize),
            img.row(y as usize + 1),
        );
        let wi = window[(i + radius) as usize];
        for j in -radius..=radius {
            let x = col as i32 + j;
            if x <= 0 || x >= w - 1 {
                continue;
            }
            let x = x as usize;
            s.dx.push(here[x + 1] - here[x - 1]);
            s.dy.push(above[x] - below[x]);
            s.weight.push(wi * window[(j + radius) as usize]);
        }
    }
    s.angle.resize(s.dx.len(), 0.0);
    for ((a, &x), &y) in s.angle.iter_mut().zip(&s.dx).zip(&s.dy) {
        *a = fast_atan2_deg(y, x);
    }
    let mut raw = [0.0f32; ORI_BINS + 4];
    for k in 0..s.dx.len() {
        let magnitude = s.dx[k].mul_add(s.dx[k], s.dy[k] * s.dy[k]).sqrt();
        let mut bin = cv_round((ORI_BINS as f32 / 360.0) * s.angle[k]);
        if bin >= ORI_BINS as i32 {
            bin -= ORI_BINS as i32;
        }
        if bin < 0 {
            bin += ORI_BINS as i32;
        }
        raw[bin as usize + 2] += s.weight[k] * magnitude;
    }
    // Circular: two bins of padding each side.
    raw[1] = raw[ORI_BINS + 1];
    raw[0] = raw[ORI_BINS];
    raw[ORI_BINS + 2] = raw[2];
    raw[ORI_BINS + 3] = raw[3];
    let mut max = 0.0f32;
    for (i, out) in hist.iter_mut().enumerate() {
        let t = &raw[i..i + 5];
        *out = (t[0] + t[4]).mul_add(
            1.0 / 16.0,
            (t[1] + t[3]).mul_add(4.0 / 16.0, t[2] * (6.0 / 16.0)),
        );
        max = if i == 0 { *out } else { max.max(*out) };
    }
    max
}

/// Keypoints at the orientation peaks of one extremum (Lowe's section 5: every local
/// peak within 80 % of the highest, its position refined by a parabola through the
/// three bins).
fn orient(
    e: &Extremum,
    described: &[Vec<Plane>],
    first_octave: i32,
    scratch: &mut OrientationScratch,
    out: &mut Vec<SiftKeypoint>,
) {
    let img = &described[e.octave][e.layer - 1];
    let scale_octave = e.size * 0.5 / (1u32 << e.octave) as f32;
    let radius = cv_round(ORI_RADIUS * scale_octave);
    let mut hist = [0.0f32; ORI_BINS];
    let sigma = ORI_SIG_FCTR * scale_octave;
    let max = simd_each!(orientation_histogram(
        img, e.col, e.row, radius, sigma, scratch, &mut hist
    ));
    let threshold = max * ORI_PEAK_RATIO;
    // Back in the input image's pixels (OpenCV scales by 2^firstOctave at the end).
    let back = if first_octave < 0 { 0.5f32 } else { 1.0 };
    for j in 0..ORI_BINS {
        let l = if j > 0 { j - 1 } else { ORI_BINS - 1 };
        let r = if j < ORI_BINS - 1 { j + 1 } else { 0 };
        if hist[j] > hist[l] && hist[j] > hist[r] && hist[j] >= threshold {
            let mut bin =
                j as f32 + 0.5 * (hist[l] - hist[r]) / (hist[l] - 2.0 * hist[j] + hist[r]);
            if bin < 0.0 {
                bin += ORI_BINS as f32;
            } else if bin >= ORI_BINS as f32 {
                bin -= ORI_BINS as f32;
            }
            let mut angle = 360.0 - (360.0 / ORI_BINS as f32) * bin;
            if (angle - 360.0).abs() < f32::EPSILON {
                angle = 0.0;
            }
            out.push(SiftKeypoint {
                x: e.x * back,
                y: e.y * back,
                size: e.size * back,
                angle,
                response: e.response,
                octave: e.octave as i32 + first_octave,
                layer: e.layer,
            });
        }
    }
}

/// Detects SIFT keypoints in a row-major image of intensities in 0..255, keeps the
/// `max_keypoints` strongest, ordered by descending response then x then y, and
/// describes them. `width` and `height` are at least 16 (the caller checks).
pub(crate) fn detect_and_describe(
    pixels: &[f32],
    width: usize,
    height: usize,
    params: &SiftParams,
) -> (Vec<SiftKeypoint>, Vec<[f32; DESCRIPTOR_LEN]>) {
    let sp = ScaleSpaceParams {
        layers: LAYERS,
        sigma: SIGMA,
        upsample: params.upsample,
    };
    let first_octave = if params.upsample { -1 } else { 0 };

    // Octave by octave: its extrema, then only the Gaussian layers keypoints are
    // described in are kept, and the rest of its planes go back to the pool for the next
    // octave (a fresh process pays for every new page it writes).
    let n_octaves = scale_space::octave_count(width, height, params.upsample);
    let mut described: Vec<Vec<Plane>> = Vec::with_capacity(n_octaves);
    let mut found: Vec<Extremum> = Vec::new();
    let mut oct = scale_space::first_octave(pixels, width, height, &sp);
    for o in 0..n_octaves {
        for layer in 1..=LAYERS {
            found.extend(extrema(&oct, o, layer, params));
        }
        let Octave {
            mut gaussians,
            dogs,
        } = oct;
        drop(dogs);
        gaussians.truncate(LAYERS + 1);
        gaussians.remove(0);
        if o + 1 < n_octaves {
            oct = scale_space::next_octave(&gaussians[LAYERS - 1], &sp);
        } else {
            oct = Octave::default();
        }
        described.push(gaussians);
    }
    drop(oct);
    // Several starting pixels can converge on one extremum; OpenCV's
    // `removeDuplicatedSorted` keeps one of the identical keypoints they give.
    found.sort_unstable_by(|a, b| {
        b.response
            .total_cmp(&a.response)
            .then((a.octave, a.layer, a.row, a.col).cmp(&(b.octave, b.layer, b.row, b.col)))
    });
    found.dedup_by(|a, b| (a.octave, a.layer, a.row, a.col) == (b.octave, b.layer, b.row, b.col));

    // Orientations in order of response until the strongest `max_keypoints` are known,
    // ties with the last one included (OpenCV's `retainBest`); in batches across the
    // thread pool, the first about as many extrema as keypoints wanted (most give one).
    let mut keypoints: Vec<SiftKeypoint> = Vec::new();
    let mut start = 0;
    'batches: while start < found.len() {
        let size = if start == 0 {
            params.max_keypoints * 7 / 8
        } else {
            params.max_keypoints / 8
        };
        let end = (start + size.max(64)).min(found.len());
        let oriented: Vec<Vec<(usize, SiftKeypoint)>> = found[start..end]
            .par_chunks(16)
            .enumerate()
            .map_init(OrientationScratch::default, |scratch, (chunk, extrema)| {
                let mut out = Vec::new();
                let mut one = Vec::new();
                for (k, e) in extrema.iter().enumerate() {
                    one.clear();
                    orient(e, &described, first_octave, scratch, &mut one);
                    out.extend(one.iter().map(|&kp| (start + 16 * chunk + k, kp)));
                }
                out
            })
            .collect();
        let mut oriented = oriented.into_iter().flatten().peekable();
        for i in start..end {
            while let Some((_, kp)) = oriented.next_if(|&(j, _)| j == i) {
                keypoints.push(kp);
            }
            let e = &found[i];
            if keypoints.len() >= params.max_keypoints
                && found.get(i + 1).is_none_or(|n| n.response < e.response)
            {
                break 'batches;
            }
        }
        start = end;
    }
    // The `max_keypoints` strongest, ties broken by position so that the choice is
    // fixed (convert/make_motorcycle.py sorts OpenCV's output the same way).
    keypoints.sort_by(|a, b| {
        b.response
            .total_cmp(&a.response)
            .then(a.x.total_cmp(&b.x))
            .then(a.y.total_cmp(&b.y))
    });
    keypoints.truncate(params.max_keypoints);

    let descriptors = keypoints
        .par_iter()
        .map_init(DescriptorScratch::default, |s, k| {
            let layers = &described[(k.octave - first_octave) as usize];
            simd_each!(describe(
                &layers[k.layer - 1],
                (k.x, k.y),
                k.size,
                k.angle,
                k.octave,
                s
            ))
        })
        .collect();
    (keypoints, descriptors)
}
