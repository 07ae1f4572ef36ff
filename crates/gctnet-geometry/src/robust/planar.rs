//! Dominant planes in the fundamental-matrix search (DEGENSAC, Chum, Werner & Matas,
//! CVPR 2005; the degeneracy module of USAC).
//!
//! Seven correspondences of which five lie on one plane give a seven-point F that fits
//! the plane and the two others, and nothing else: every F of the two-parameter family
//! `[e2]x H` fits the plane, and the sample fixes the wrong one. Such a model can still
//! collect the plane's many inliers and win. So a promising minimal model is tested:
//! the homography that F and three of the sample's points imply (Hartley & Zisserman,
//! Result 13.6) is checked on the whole sample for five of the seven; if one is found,
//! the epipole is re-estimated from pairs of correspondences off the plane (plane and
//! parallax: the line through `H x1` and `x2` passes through it) and the best
//! `[e2]x H` replaces the model where it scores lower.
//!
//! At the end, [`plane_support`] says whether the result's inliers themselves lie on
//! one plane, which no search can recover from: F is then not determined.

use nalgebra::{Matrix3, SMatrix, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::super::fundamental::{as_matrix, ascending_eigen, dependent, normalised};
use super::super::svd::svd3;
use super::super::Correspondence;
use super::scorer::{Model, Scorer};

/// The triplets of the seven-point sample whose homographies are tested (DEGENSAC's: a
/// plane holding five of the seven holds all three points of one of them).
const TRIPLETS: [[usize; 3]; 5] = [[0, 1, 2], [3, 4, 5], [0, 1, 6], [3, 4, 6], [2, 5, 6]];

/// The plane tests' reach: a correspondence is on a homography's plane when its
/// Sampson error to it ([`plane_error_sq`]) is at most this many thresholds. The
/// homography's error has two degrees of freedom where F's has one, so the same share
/// of inliers passes at about 1.5 times the reach; 2 keeps almost every inlier of a
/// plane on it.
const PLANE_REACH: f64 = 2.0;

/// The fewest and the most pairs of off-plane correspondences drawn for the epipole of
/// a degenerate sample, and the confidence that decides between them.
const MIN_PARALLAX_SAMPLES: usize = 50;
const MAX_PARALLAX_SAMPLES: usize = 2_000;
const PARALLAX_CONFIDENCE: f64 = 0.99;

/// Refits of a homography on the correspondences near it.
const PLANE_REFITS: usize = 3;

/// Four-point samples of the final plane test.
const PLANE_SAMPLES: usize = 500;

/// The result is planar when fewer of its inliers than this share, and fewer than
/// [`MIN_PARALLAX_POINTS`], lie off the best plane: so few off-plane points sit within
/// the count of mismatches that pass the inlier test by chance.
const MIN_PARALLAX_SHARE: f64 = 0.05;

/// See [`MIN_PARALLAX_SHARE`]: F needs seven points in general position.
const MIN_PARALLAX_POINTS: usize = 7;

fn image1(p: &Correspondence) -> Vector3<f64> {
    Vector3::new(p[0], p[1], 1.0)
}

fn image2(p: &Correspondence) -> Vector3<f64> {
    Vector3::new(p[2], p[3], 1.0)
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0)
}

/// The squared Sampson error of a correspondence to the homography `h`: the first-order
/// distance in the four coordinates to the nearest correspondence that `h` maps exactly,
/// from the two equations of `x2 x (H x1) = 0` (Hartley & Zisserman, section 4.2.6).
/// Comparable to the fundamental matrix's Sampson error, and fair to both images where
/// the transfer error in image 2 magnifies the noise of image 1 by the homography's
/// scale. Infinite where the equations give no distance.
pub fn plane_error_sq(h: &Matrix3<f64>, p: &Correspondence) -> f64 {
    let y = h * image1(p);
    let (u2, v2) = (p[2], p[3]);
    let e = [v2 * y[2] - y[1], y[0] - u2 * y[2]];
    let j = [
        [
            v2 * h[(2, 0)] - h[(1, 0)],
            v2 * h[(2, 1)] - h[(1, 1)],
            0.0,
            y[2],
        ],
        [
            h[(0, 0)] - u2 * h[(2, 0)],
            h[(0, 1)] - u2 * h[(2, 1)],
            -y[2],
            0.0,
        ],
    ];
    let dot = |a: &[f64; 4], b: &[f64; 4]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    let (a, b, c) = (dot(&j[0], &j[0]), dot(&j[0], &j[1]), dot(&j[1], &j[1]));
    let det = a * c - b * b;
    if !(det > 0.0 && det.is_finite()) {
        return f64::INFINITY;
    }
    // e^T (J J^T)^-1 e for the 2x2 [[a, b], [b, c]].
    (c * e[0] * e[0] - 2.0 * b * e[0] * e[1] + a * e[1] * e[1]) / det
}

/// The homography of the plane through three correspondences that `f` implies:
/// `H = A - e2 (M^-1 b)^T` with `A = [e2]x F`, `M`'s rows the points `x1_i` and
/// `b_i = (x2_i x A x1_i) . (x2_i x e2) / |x2_i x e2|^2` (Hartley & Zisserman,
/// Result 13.6). `None` where the points are collinear or one is the epipole.
fn homography_from_fundamental(
    f: &Matrix3<f64>,
    e2: &Vector3<f64>,
    points: [&Correspondence; 3],
) -> Option<Matrix3<f64>> {
    let a = skew(e2) * f;
    let mut m = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for (i, p) in points.iter().enumerate() {
        let (x1, x2) = (image1(p), image2(p));
        let c = x2.cross(e2);
        let c_sq = c.norm_squared();
        if c_sq < f64::MIN_POSITIVE {
            return None;
        }
        m.set_row(i, &x1.transpose());
        b[i] = x2.cross(&(a * x1)).dot(&c) / c_sq;
    }
    let v = m.try_inverse()? * b;
    Some(a - e2 * v.transpose())
}

/// The left epipole of `f` (`F^T e2 = 0`): its left singular vector of the smallest
/// singular value.
fn epipole2(f: &Matrix3<f64>) -> Vector3<f64> {
    let (u, _, _) = svd3(f);
    u.column(2).into_owned()
}

/// A homography of one of the sample's triplets under `f` that maps at least five of
/// the seven sample points within `reach_sq` (squared pixels), if there is one.
fn sample_homography(
    f: &Matrix3<f64>,
    corr: &[Correspondence],
    sample: &[usize],
    reach_sq: f64,
) -> Option<Matrix3<f64>> {
    if sample.len() != 7 {
        return None;
    }
    let e2 = epipole2(f);
    TRIPLETS.iter().find_map(|t| {
        let h = homography_from_fundamental(f, &e2, t.map(|i| &corr[sample[i]]))?;
        let on_plane = sample
            .iter()
            .filter(|&&i| plane_error_sq(&h, &corr[i]) <= reach_sq)
            .count();
        (on_plane >= 5).then_some(h)
    })
}

/// `model` (a seven-point F of `sample`), or the best plane-and-parallax F where the
/// sample is degenerate and that F scores lower.
///
/// The plane's homography is refitted (DLT) on the sample's points on it, then on all
/// correspondences within reach of it: the one that F and three noisy points imply
/// extrapolates poorly. Pairs of off-plane correspondences are drawn until, with
/// probability [`PARALLAX_CONFIDENCE`], one pair was of off-plane inliers of the best
/// model (between [`MIN_PARALLAX_SAMPLES`] and [`MAX_PARALLAX_SAMPLES`]).
pub fn recover_from_plane(scorer: &Scorer<'_>, model: Model, sample: &[usize]) -> Model {
    let reach_sq = scorer.threshold_sq() * PLANE_REACH * PLANE_REACH;
    let corr = scorer.correspondences();
    let Some(h) = sample_homography(&model.matrix, corr, sample, reach_sq) else {
        return model;
    };
    let on_plane = |h: &Matrix3<f64>, points: &mut dyn Iterator<Item = &Correspondence>| {
        points
            .filter(|p| plane_error_sq(h, p) <= reach_sq)
            .copied()
            .collect::<Vec<_>>()
    };
    let mut h = homography_dlt(&on_plane(&h, &mut sample.iter().map(|&i| &corr[i]))).unwrap_or(h);
    for _ in 0..PLANE_REFITS {
        match homography_dlt(&on_plane(&h, &mut corr.iter())) {
            Some(refit) => h = refit,
            None => break,
        }
    }
    let off: Vec<&Correspondence> = corr
        .iter()
        .filter(|p| plane_error_sq(&h, p) > reach_sq)
        .collect();
    if off.len() < 2 {
        return model;
    }
    let plane = corr.len() - off.len();
    let seed = sample.iter().fold(off.len() as u64, |acc, &i| {
        acc.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ i as u64
    });
    let mut rng = StdRng::seed_from_u64(seed);
    let mut best = model;
    let mut needed = MAX_PARALLAX_SAMPLES;
    let mut drawn = 0;
    while drawn < needed.max(MIN_PARALLAX_SAMPLES) {
        drawn += 1;
        let a = rng.random_range(0..off.len());
        let b = loop {
            let b = rng.random_range(0..off.len());
            if b != a {
                break b;
            }
        };
        let line = |p: &Correspondence| (h * image1(p)).cross(&image2(p));
        let e2 = line(off[a]).cross(&line(off[b]));
        if e2.norm_squared() < f64::MIN_POSITIVE || !e2.iter().all(|v| v.is_finite()) {
            continue;
        }
        if let Some(m) = scorer.score_below(&(skew(&e2) * h), Some(best.score)) {
            best = m;
            // The best model's inliers off the plane, as a share of the off-plane points.
            let w = best.inliers.saturating_sub(plane) as f64 / off.len() as f64;
            let miss = 1.0 - w * w;
            needed = if miss <= 0.0 {
                0
            } else if miss >= 1.0 {
                MAX_PARALLAX_SAMPLES
            } else {
                ((1.0 - PARALLAX_CONFIDENCE).ln() / miss.ln()).ceil() as usize
            }
            .min(MAX_PARALLAX_SAMPLES);
        }
    }
    best
}

/// The homography of four or more correspondences by the normalised direct linear
/// transform (least squares on `x2 x H x1 = 0`), or `None` where it is not unique.
fn homography_dlt(points: &[Correspondence]) -> Option<Matrix3<f64>> {
    if points.len() < 4 {
        return None;
    }
    let frames = normalised(points).ok()?;
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for p in &frames.corr {
        let x = image1(p);
        let (u, v) = (p[2], p[3]);
        let mut r1 = SMatrix::<f64, 9, 1>::zeros();
        let mut r2 = SMatrix::<f64, 9, 1>::zeros();
        for k in 0..3 {
            r1[3 + k] = -x[k];
            r1[6 + k] = v * x[k];
            r2[k] = x[k];
            r2[6 + k] = -u * x[k];
        }
        ata += r1 * r1.transpose() + r2 * r2.transpose();
    }
    let (values, vectors) = ascending_eigen(ata).ok()?;
    if dependent(values[1], values[8]) {
        return None;
    }
    let h = frames.t2.try_inverse()? * as_matrix(&vectors[0]) * frames.t1;
    h.iter().all(|v| v.is_finite()).then_some(h)
}

/// What [`plane_support`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlaneSupport {
    /// Inliers on the best plane.
    pub plane_inliers: usize,
    /// Too few inliers off it to determine F.
    pub planar: bool,
}

/// The largest share of the inliers of `mask` that one homography maps within the plane
/// reach (a seeded four-point search, refitted on its inliers), and whether the rest are
/// too few to determine F ([`MIN_PARALLAX_SHARE`], [`MIN_PARALLAX_POINTS`]).
pub fn plane_support(scorer: &Scorer<'_>, mask: &[bool], seed: u64) -> PlaneSupport {
    let inliers: Vec<Correspondence> = scorer
        .correspondences()
        .iter()
        .zip(mask)
        .filter(|(_, &m)| m)
        .map(|(p, _)| *p)
        .collect();
    let reach_sq = scorer.threshold_sq() * PLANE_REACH * PLANE_REACH;
    let count = |h: &Matrix3<f64>| {
        inliers
            .iter()
            .filter(|p| plane_error_sq(h, p) <= reach_sq)
            .count()
    };
    let mut best: Option<(usize, Matrix3<f64>)> = None;
    if inliers.len() >= 4 {
        // A stream apart from the search's sampler and scorer.
        let mut rng = StdRng::seed_from_u64(seed ^ 0x91a7_e5ea_c40f);
        let mut pick = [0usize; 4];
        for _ in 0..PLANE_SAMPLES {
            for i in 0..4 {
                pick[i] = loop {
                    let c = rng.random_range(0..inliers.len());
                    if !pick[..i].contains(&c) {
                        break c;
                    }
                };
            }
            let Some(h) = homography_dlt(&pick.map(|i| inliers[i])) else {
                continue;
            };
            let n = count(&h);
            if best.is_none_or(|(b, _)| n > b) {
                best = Some((n, h));
            }
        }
    }
    // Refitted on its inliers while that gains some: a four-point fit to noisy points
    // extrapolates poorly.
    let mut plane_inliers = 0;
    if let Some((n, mut h)) = best {
        plane_inliers = n;
        for _ in 0..PLANE_REFITS + 1 {
            let on: Vec<Correspondence> = inliers
                .iter()
                .filter(|p| plane_error_sq(&h, p) <= reach_sq)
                .copied()
                .collect();
            let Some(refit) = homography_dlt(&on) else {
                break;
            };
            let n = count(&refit);
            if n <= plane_inliers {
                break;
            }
            (plane_inliers, h) = (n, refit);
        }
    }
    let off = inliers.len() - plane_inliers;
    let needed =
        MIN_PARALLAX_POINTS.max((MIN_PARALLAX_SHARE * inliers.len() as f64).ceil() as usize);
    PlaneSupport {
        plane_inliers,
        planar: inliers.len() >= 4 && off < needed,
    }
}
