//! The SIFT descriptor (Lowe 2004, section 6.1) as OpenCV's `calcSIFTDescriptor`
//! computes it: gradients in a window rotated to the keypoint's orientation, 3 x its
//! scale per spatial bin, weighted by a Gaussian of half the window, spread over 4 x 4
//! spatial and 8 orientation bins by trilinear interpolation; the vector normalised,
//! clamped at 0.2, renormalised and scaled by 512 to integers in 0..=255.

use super::scale_space::{cv_round, Plane};

/// Length of a SIFT descriptor: 4 x 4 spatial bins of 8 orientations.
pub const DESCRIPTOR_LEN: usize = WIDTH * WIDTH * BINS;

/// Spatial bins per side (Lowe's 4 x 4).
const WIDTH: usize = 4;
/// Orientation bins.
const BINS: usize = 8;
/// Pixels per spatial bin, in units of the keypoint's scale.
const SCALE_FACTOR: f32 = 3.0;
/// Lowe's clamp on normalised entries, against large gradient magnitudes.
const MAGNITUDE_THRESHOLD: f32 = 0.2;
/// OpenCV's scale from the unit vector to integers.
const INT_FACTOR: f32 = 512.0;

/// OpenCV's `fastAtan2` in degrees, 0..360: a degree-7 odd polynomial on the octant,
/// accurate to about 0.01 degree, with its exact constants and operation order.
#[inline(always)]
pub(crate) fn fast_atan2_deg(y: f32, x: f32) -> f32 {
    const DEG: f32 = (180.0 / std::f64::consts::PI) as f32;
    const P1: f32 = 0.999_787_841_279_480_7_f64 as f32 * DEG;
    const P3: f32 = -0.325_808_397_464_097_5_f64 as f32 * DEG;
    const P5: f32 = 0.155_578_651_846_328_1_f64 as f32 * DEG;
    const P7: f32 = -0.044_326_555_547_921_28_f64 as f32 * DEG;
    let (ax, ay) = (x.abs(), y.abs());
    let c = ax.min(ay) / (ax.max(ay) + f64::EPSILON as f32);
    let c2 = c * c;
    let mut a = c2.mul_add(P7, P5).mul_add(c2, P3).mul_add(c2, P1) * c;
    if ax < ay {
        a = 90.0 - a;
    }
    if x < 0.0 {
        a = 180.0 - a;
    }
    if y < 0.0 {
        a = 360.0 - a;
    }
    a
}

/// Samples of one descriptor window, reused from keypoint to keypoint.
#[derive(Default)]
pub(crate) struct DescriptorScratch {
    dx: Vec<f32>,
    dy: Vec<f32>,
    weight: Vec<f32>,
    row_bin: Vec<f32>,
    col_bin: Vec<f32>,
    angle: Vec<f32>,
    window: Vec<f32>,
}

/// The descriptor of the keypoint at `(x, y)` (pixels of the input image) of diameter
/// `size` and orientation `angle` (degrees, OpenCV's), detected in octave `octave`
/// (OpenCV's numbering), from its Gaussian layer `img` (the octave's own pixels).
#[inline(always)]
pub(crate) fn describe(
    img: &Plane,
    (x, y): (f32, f32),
    size: f32,
    angle: f32,
    octave: i32,
    s: &mut DescriptorScratch,
) -> [f32; DESCRIPTOR_LEN] {
    // Into the octave's pixels, as OpenCV's `calcDescriptors` unpacks the octave.
    let scale = if octave >= 0 {
        1.0 / (1u32 << octave) as f32
    } else {
        (1u32 << -octave) as f32
    };
    let (px, py) = (x * scale, y * scale);
    let scl = size * scale * 0.5;
    let mut ori = 360.0 - angle;
    if (ori - 360.0).abs() < f32::EPSILON {
        ori = 0.0;
    }
    let (col0, row0) = (cv_round(px), cv_round(py));
    let angle_rad = ori * (std::f64::consts::PI / 180.0) as f32;
    let bins_per_degree = BINS as f32 / 360.0;
    let exp_scale = -1.0 / (WIDTH as f32 * WIDTH as f32 * 0.5);
    let hist_width = SCALE_FACTOR * scl;
    let (w, h) = (img.width as i32, img.height as i32);
    let diagonal = f64::from(w).hypot(f64::from(h)) as i32;
    let radius =
        cv_round(hist_width * std::f32::consts::SQRT_2 * (WIDTH as f32 + 1.0) * 0.5).min(diagonal);
    let cos_t = angle_rad.cos() / hist_width;
    let sin_t = angle_rad.sin() / hist_width;
    let d = WIDTH as f32;

    // The Gaussian is separable, the rotation keeping distances: exp(-(i^2 + j^2) c)
    // = exp(-i^2 c) exp(-j^2 c) with c = 1 / (2 (d / 2)^2 hist_width^2).
    let n = (2 * radius + 1) as usize;
    let norm_sq = cos_t.mul_add(cos_t, sin_t * sin_t);
    s.window.clear();
    s.window
        .extend((-radius..=radius).map(|i| ((i * i) as f32 * norm_sq * exp_scale).exp()));
    debug_assert_eq!(s.window.len(), n);
    let capacity = n * n;
    for v in [
        &mut s.dx,
        &mut s.dy,
        &mut s.weight,
        &mut s.row_bin,
        &mut s.col_bin,
        &mut s.angle,
    ] {
        if v.len() < capacity {
            v.resize(capacity, 0.0);
        }
    }
    let mut len = 0;
    for i in -radius..=radius {
        let r = row0 + i;
        if r <= 0 || r >= h - 1 {
            continue;
        }
        // The samples of a row inside the rotated window are one run of j (both bin
        // coordinates are affine in j); the run found in exact arithmetic, widened by a
        // pixel, bounds the loop, and the test below still decides in f32 as OpenCV's.
        let (mut lo, mut hi) = ((-radius) as f32, radius as f32);
        for (slope, offset) in [(sin_t, i as f32 * cos_t), (cos_t, -(i as f32) * sin_t)] {
            let offset = offset + d / 2.0 - 0.5;
            if slope.abs() > 1e-12 {
                let (a, b) = ((-1.0 - offset) / slope, (d - offset) / slope);
                lo = lo.max(a.min(b) - 1.0);
                hi = hi.min(a.max(b) + 1.0);
            } else if !(offset > -1.0 && offset < d) {
                hi = lo - 1.0;
            }
        }
        let j_lo = (lo.floor() as i32).max(-radius).max(1 - col0);
        let j_hi = (hi.ceil() as i32).min(radius).min(w - 2 - col0);
        if j_lo > j_hi {
            continue;
        }
        let (above, here, below) = (
            img.row(r as usize - 1),
            img.row(r as usize),
            img.row(r as usize + 1),
        );
        let wi = s.window[(i + radius) as usize];
        for j in j_lo..=j_hi {
            // Coordinates in bins, rotated to the keypoint's orientation; minus 0.5 so
            // that a sample at a bin's centre falls wholly in that bin.
            let c_rot = j as f32 * cos_t - i as f32 * sin_t;
            let r_rot = j as f32 * sin_t + i as f32 * cos_t;
            let rbin = r_rot + d / 2.0 - 0.5;
            let cbin = c_rot + d / 2.0 - 0.5;
            if rbin > -1.0 && rbin < d && cbin > -1.0 && cbin < d {
                let c = (col0 + j) as usize;
                s.dx[len] = here[c + 1] - here[c - 1];
                s.dy[len] = above[c] - below[c];
                s.row_bin[len] = rbin;
                s.col_bin[len] = cbin;
                s.weight[len] = wi * s.window[(j + radius) as usize];
                len += 1;
            }
        }
    }
    for (((a, m), &x), &y) in s.angle[..len]
        .iter_mut()
        .zip(&mut s.weight[..len])
        .zip(&s.dx[..len])
        .zip(&s.dy[..len])
    {
        *a = fast_atan2_deg(y, x);
        *m *= x.mul_add(x, y * y).sqrt();
    }

    // (d + 2) x (d + 2) x (n + 2) bins: one of padding around each axis for the
    // interpolation to spill into.
    const ROW: usize = (WIDTH + 2) * (BINS + 2);
    let mut hist = [0.0f32; (WIDTH + 2) * ROW];
    for k in 0..len {
        let magnitude = s.weight[k];
        let (mut rbin, mut cbin) = (s.row_bin[k], s.col_bin[k]);
        let mut obin = (s.angle[k] - ori) * bins_per_degree;
        let (r0, c0, mut o0) = (
            rbin.floor() as i32,
            cbin.floor() as i32,
            obin.floor() as i32,
        );
        rbin -= r0 as f32;
        cbin -= c0 as f32;
        obin -= o0 as f32;
        if o0 < 0 {
            o0 += BINS as i32;
        }
        if o0 >= BINS as i32 {
            o0 -= BINS as i32;
        }
        let v_r1 = magnitude * rbin;
        let v_r0 = magnitude - v_r1;
        let v_rc11 = v_r1 * cbin;
        let v_rc10 = v_r1 - v_rc11;
        let v_rc01 = v_r0 * cbin;
        let v_rc00 = v_r0 - v_rc01;
        let v_rco111 = v_rc11 * obin;
        let v_rco101 = v_rc10 * obin;
        let v_rco011 = v_rc01 * obin;
        let v_rco001 = v_rc00 * obin;
        let idx = ((r0 + 1) as usize * (WIDTH + 2) + (c0 + 1) as usize) * (BINS + 2) + o0 as usize;
        let h: &mut [f32; ROW + BINS + 4] =
            (&mut hist[idx..idx + ROW + BINS + 4]).try_into().unwrap();
        h[0] += v_rc00 - v_rco001;
        h[1] += v_rco001;
        h[BINS + 2] += v_rc01 - v_rco011;
        h[BINS + 3] += v_rco011;
        h[ROW] += v_rc10 - v_rco101;
        h[ROW + 1] += v_rco101;
        h[ROW + BINS + 2] += v_rc11 - v_rco111;
        h[ROW + BINS + 3] += v_rco111;
    }

    // Orientation is circular: the two padding bins wrap onto the first two.
    let mut out = [0.0f32; DESCRIPTOR_LEN];
    for i in 0..WIDTH {
        for j in 0..WIDTH {
            let idx = ((i + 1) * (WIDTH + 2) + j + 1) * (BINS + 2);
            hist[idx] += hist[idx + BINS];
            hist[idx + 1] += hist[idx + BINS + 1];
            out[(i * WIDTH + j) * BINS..][..BINS].copy_from_slice(&hist[idx..idx + BINS]);
        }
    }
    let norm: f32 = out.iter().map(|v| v * v).sum::<f32>().sqrt();
    let threshold = norm * MAGNITUDE_THRESHOLD;
    let mut norm2 = 0.0f32;
    for v in &mut out {
        *v = v.min(threshold);
        norm2 += *v * *v;
    }
    let factor = INT_FACTOR / norm2.sqrt().max(f32::EPSILON);
    for v in &mut out {
        *v = (*v * factor).round_ties_even().clamp(0.0, 255.0);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_atan2_is_within_its_accuracy_in_every_quadrant() {
        for k in 0..720 {
            let t = (k as f64 + 0.3) * std::f64::consts::PI / 360.0;
            let (y, x) = ((3.0 * t.sin()) as f32, (3.0 * t.cos()) as f32);
            let want = t.to_degrees();
            let got = f64::from(fast_atan2_deg(y, x));
            assert!((got - want).abs() < 0.02, "{got} for {want}");
        }
        assert_eq!(fast_atan2_deg(0.0, 0.0), 0.0);
    }
}
