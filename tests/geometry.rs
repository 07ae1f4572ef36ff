//! Geometry against closed-form truth and OpenCV (docs/architecture.md, "Geometry").
//!
//! The OpenCV cases come from `convert/make_geometry_cases.py` (see
//! `testdata/geometry/manifest.json`): `cargo test --release --test geometry -- --nocapture`
//! prints the agreement table and every disagreement.

use std::f64::consts::PI;
use std::path::PathBuf;

mod common;
mod scene;

use common::npz_read as read;
use gctnet::geometry::*;
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

// ---------------------------------------------------------------- helpers

/// Small deterministic generator (SplitMix64) so scenes need no crate.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }
}

/// A noise-free scene: points in front of both cameras at depths 3..10, unit baseline.
fn scene(rng: &mut Rng, n: usize, angle_deg: f64) -> (Vec<Correspondence>, Pose) {
    let axis = Unit::new_normalize(Vector3::new(
        rng.uniform(-1.0, 1.0),
        rng.uniform(-1.0, 1.0),
        rng.uniform(-1.0, 1.0),
    ));
    let r = Rotation3::from_axis_angle(&axis, angle_deg.to_radians()).into_inner();
    let t = Vector3::new(
        rng.uniform(-1.0, 1.0),
        rng.uniform(-1.0, 1.0),
        rng.uniform(-1.0, 1.0),
    )
    .normalize();
    let mut corr = Vec::new();
    while corr.len() < n {
        let z = rng.uniform(3.0, 10.0);
        let x = Vector3::new(rng.uniform(-0.6, 0.6) * z, rng.uniform(-0.6, 0.6) * z, z);
        let y = r * x + t;
        if y[2] > 0.5 {
            corr.push([x[0] / x[2], x[1] / x[2], y[0] / y[2], y[1] / y[2]]);
        }
    }
    (corr, Pose { r, t })
}

fn dist_up_to_sign(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    (a - b).amax().min((a + b).amax())
}

fn unit_e(p: &Pose) -> Matrix3<f64> {
    let e = p.essential();
    e / e.norm()
}

// ---------------------------------------------------------------- closed form

#[test]
fn noise_free_scenes_recover_e_r_t() {
    let mut rng = Rng(4);
    let mut worst = (0.0f64, 0.0f64, 0.0f64);
    for i in 0..50 {
        let (corr, gt) = scene(&mut rng, 40 + 4 * i, 2.0 + i as f64);
        let w: Vec<f64> = (0..corr.len()).map(|_| rng.uniform(0.1, 1.0)).collect();
        let e = weighted_eight_point(&corr, &w).unwrap();
        let de = dist_up_to_sign(&e, &unit_e(&gt));
        assert!(de < 1e-9, "scene {i}: E off by {de:e}");
        assert!((e.norm() - 1.0).abs() < 1e-12);
        let rec = recover_pose(&e, &corr, None).unwrap();
        let dr = (rec.pose.r - gt.r).amax();
        let dt = (rec.pose.t - gt.t).amax();
        assert!(
            dr < 1e-9 && dt < 1e-9,
            "scene {i}: R off {dr:e}, t off {dt:e}"
        );
        assert_eq!(
            rec.inliers,
            corr.len(),
            "scene {i}: every point is in front"
        );
        assert!(rec.mask.iter().all(|&b| b));
        // The evaluation path on the same scene gives the same pose.
        let ed = symmetric_epipolar_distance(&corr, &e);
        let ev = evaluation_pose(&e, &corr, &ed).unwrap().unwrap();
        assert!((ev.pose.r - gt.r).amax() < 1e-9 && (ev.pose.t - gt.t).amax() < 1e-9);
        let (eq, et) = pose_error(&rec.pose, &gt);
        worst = (worst.0.max(de), worst.1.max(eq), worst.2.max(et));
    }
    println!(
        "noise-free: max |E - E_gt| {:e}, max err_q {:e}, max err_t {:e}",
        worst.0, worst.1, worst.2
    );
}

#[test]
fn network_weights_follow_the_documented_form() {
    let logits: [[f64; 2]; 3] = [[0.0, 0.0], [2.0, -1.0], [-3.0, 0.5]];
    let raw: Vec<f64> = logits
        .iter()
        .map(|&[a, b]| b.exp() / (1.0 + (-a).exp()))
        .collect();
    let s: f64 = raw.iter().sum::<f64>() + 1e-5;
    for (w, r) in network_weights(&logits).iter().zip(&raw) {
        assert!((w - r / s).abs() < 1e-15);
    }
    // Network form and the plain form agree, and the weights matter.
    let mut rng = Rng(9);
    let (mut corr, _) = scene(&mut rng, 30, 10.0);
    corr[0][2] += 0.3; // one gross outlier
    let mut logits: Vec<[f64; 2]> = vec![[3.0, 0.0]; corr.len()];
    logits[0] = [-30.0, 0.0];
    let e1 = eight_point_from_logits(&corr, &logits).unwrap();
    let e2 = weighted_eight_point(&corr, &network_weights(&logits)).unwrap();
    assert!(dist_up_to_sign(&e1, &e2) < 1e-12);
    let uniform = weighted_eight_point(&corr, &vec![1.0; corr.len()]).unwrap();
    assert!(dist_up_to_sign(&e1, &uniform) > 1e-3);
}

#[test]
fn projection_gives_the_nearest_essential_matrix() {
    let mut rng = Rng(11);
    let (_, gt) = scene(&mut rng, 8, 20.0);
    let e = unit_e(&gt);
    assert!(
        (project_to_essential(&e) - e).amax() < 1e-14,
        "an essential matrix is a fixed point"
    );
    let mut noisy = e;
    for v in noisy.iter_mut() {
        *v += rng.uniform(-1e-2, 1e-2);
    }
    let p = project_to_essential(&noisy);
    let s = p.singular_values();
    let mut s = [s[0], s[1], s[2]];
    s.sort_by(|a, b| b.total_cmp(a));
    assert!(
        (s[0] - s[1]).abs() < 1e-13 && s[2].abs() < 1e-13,
        "singular values {s:?}"
    );
    // Nearest: no worse than the true essential matrix rescaled optimally.
    let scaled = e * (e.dot(&noisy));
    assert!((p - noisy).norm() <= (scaled - noisy).norm() + 1e-15);
}

#[test]
fn decomposition_contains_the_truth_in_opencv_structure() {
    let mut rng = Rng(12);
    for i in 0..20 {
        let (_, gt) = scene(&mut rng, 8, 5.0 + 4.0 * i as f64);
        let c = decompose_essential(&unit_e(&gt)).unwrap();
        assert_eq!(c[0].r, c[2].r);
        assert_eq!(c[1].r, c[3].r);
        assert_eq!(c[0].t, -c[2].t);
        assert_eq!(c[0].t, c[1].t);
        for p in &c {
            assert!((p.r.determinant() - 1.0).abs() < 1e-12);
            assert!((p.r.transpose() * p.r - Matrix3::identity()).amax() < 1e-12);
            assert!(dist_up_to_sign(&unit_e(p), &unit_e(&gt)) < 1e-12);
        }
        let hits = c
            .iter()
            .filter(|p| (p.r - gt.r).amax() < 1e-12 && (p.t - gt.t).amax() < 1e-12)
            .count();
        assert_eq!(hits, 1, "exactly one candidate is the truth");
    }
}

#[test]
fn distances_match_the_closed_form() {
    // E = [t]_x with t = (1, 0, 0), R = I: epipolar lines are y = const in both
    // images, so both point-to-line distances are |y1 - y2|, with unit line normals.
    let e = Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
    let corr = [
        [0.3, 0.1, -0.2, 0.25],
        [0.0, 0.0, 5.0, 0.0],
        [1.0, -2.0, 3.0, 1.0],
    ];
    let ed = symmetric_epipolar_distance(&corr, &e);
    let sd = sampson_distance(&corr, &e);
    for (i, c) in corr.iter().enumerate() {
        let d2 = (c[1] - c[3]).powi(2);
        assert!(
            (ed[i] - 2.0 * d2 / (1.0 + 1e-15)).abs() <= 1e-15 * d2.max(1.0),
            "ed {i}"
        );
        assert!(
            (sd[i] - d2 / 2.0).abs() <= 1e-15 * d2.max(1.0),
            "sampson {i}"
        );
    }
    // General E: the documented ed is the sum of the squared point-to-line distances in
    // both images (up to its 1e-15 terms), measured here with explicit line geometry.
    let mut rng = Rng(13);
    let (corr, gt) = scene(&mut rng, 40, 15.0);
    let noisy: Vec<Correspondence> = corr
        .iter()
        .map(|c| {
            [
                c[0],
                c[1],
                c[2] + rng.uniform(-0.01, 0.01),
                c[3] + rng.uniform(-0.01, 0.01),
            ]
        })
        .collect();
    let e = unit_e(&gt);
    let ed = symmetric_epipolar_distance(&noisy, &e);
    for (c, d) in noisy.iter().zip(&ed) {
        let l2 = e * Vector3::new(c[0], c[1], 1.0);
        let l1 = e.transpose() * Vector3::new(c[2], c[3], 1.0);
        let line_dist =
            |l: &Vector3<f64>, x: f64, y: f64| (l[0] * x + l[1] * y + l[2]) / l.xy().norm();
        let want = line_dist(&l2, c[2], c[3]).powi(2) + line_dist(&l1, c[0], c[1]).powi(2);
        assert!((d - want).abs() <= 1e-12 * want + 1e-20, "{d} vs {want}");
    }
    // Points on their lines have zero distance; the pair of epipoles gives 0, not NaN.
    assert!(symmetric_epipolar_distance(&corr, &e)
        .iter()
        .all(|&d| d < 1e-25));
    assert_eq!(
        sampson_distance(&[[0.0, 0.0, 0.0, 0.0]], &Matrix3::zeros()),
        vec![0.0]
    );
}

#[test]
fn metrics_closed_form() {
    let gt = Pose {
        r: Matrix3::identity(),
        t: Vector3::new(0.0, 0.0, 1.0),
    };
    for deg in [0.5, 3.0, 20.0, 90.0, 170.0] {
        let a = f64::to_radians(deg);
        let est = Pose {
            r: Rotation3::from_axis_angle(&Vector3::y_axis(), a).into_inner(),
            t: Vector3::new(a.sin(), 0.0, -a.cos()) * 3.0,
        };
        let (eq, et) = pose_error(&est, &gt);
        assert!((eq - a).abs() < 1e-9, "{deg}: err_q {eq}");
        // Sign-free: the direction error of -t at angle a is min(a, pi - a).
        let want_t = (PI - a).min(a);
        assert!((et - want_t).abs() < 1e-9, "{deg}: err_t {et}");
    }
    let zero_t = Pose {
        r: gt.r,
        t: Vector3::zeros(),
    };
    assert!((pose_error(&zero_t, &gt).1 - PI / 2.0).abs() < 1e-12);
    let d = f64::to_radians;
    let errs = [
        (d(1.0), d(2.0)),   // < 5
        (d(4.0), d(7.0)),   // < 10
        (d(12.0), d(1.0)),  // < 15
        (d(19.9), d(19.0)), // < 20
        (d(5.0), d(0.0)),   // exactly 5: not below 5
        FAILED_POSE_ERROR,
    ];
    assert!((map_at(&errs, 5) - 1.0 / 6.0).abs() < 1e-15);
    assert!((map_at(&errs, 10) - (1.0 / 6.0 + 3.0 / 6.0) / 2.0).abs() < 1e-15);
    let m20 = (1.0 + 3.0 + 4.0 + 5.0) / 6.0 / 4.0;
    assert!((map_at(&errs, 20) - m20).abs() < 1e-15);
    assert!(map_at(&[], 5).is_nan() && map_at(&errs, 4).is_nan());
    assert!(map_at(&[(f64::NAN, 0.0)], 20) == 0.0);

    let p = precision_recall_f1(&[true, true, false, false], &[true, false, true, false]);
    assert_eq!((p.precision, p.recall, p.f1), (0.5, 0.5, 0.5));
    let p = precision_recall_f1(&[true, true, true, false], &[true, true, false, false]);
    assert!((p.f1 - 0.8).abs() < 1e-15);
    let none = precision_recall_f1(&[false; 3], &[false; 3]);
    assert_eq!((none.precision, none.recall, none.f1), (0.0, 0.0, 0.0));
    assert!(precision_recall_f1(&[true], &[true, false]).f1.is_nan());
    assert!(try_precision_recall_f1(&[true], &[true, false]).is_err());
}

#[test]
fn intrinsics_round_trip() {
    let k = Intrinsics::new(500.0, 480.0, 320.0, 240.0);
    assert_eq!(Intrinsics::from_matrix(&k.to_matrix()).unwrap(), k);
    let p = k.normalize([820.0, 0.0]);
    assert_eq!(p, [1.0, -0.5]);
    assert_eq!(k.denormalize(p), [820.0, 0.0]);
    let k2 = Intrinsics::new(1.0, 1.0, 0.0, 0.0);
    let n = normalize_correspondences(&[[820.0, 0.0, 3.0, 4.0]], &k, &k2);
    assert_eq!(n, vec![[1.0, -0.5, 3.0, 4.0]]);
    let mut skewed = k.to_matrix();
    skewed[(0, 1)] = 0.5;
    assert!(Intrinsics::from_matrix(&skewed).is_err());
    assert!(Intrinsics::from_matrix(&Matrix3::zeros()).is_err());
}

#[test]
fn degenerate_input_is_an_error() {
    let mut rng = Rng(5);
    let (corr, gt) = scene(&mut rng, 12, 10.0);
    let e = gt.essential();
    let w = vec![1.0; 12];
    use GeometryError as G;
    let err = |r: Result<Matrix3<f64>, GeometryError>| r.unwrap_err();
    assert_eq!(
        err(weighted_eight_point(&corr[..7], &w[..7])),
        G::TooFewPoints { needed: 8, got: 7 }
    );
    assert_eq!(
        err(weighted_eight_point(&corr, &[0.0; 12])),
        G::AllWeightsZero { count: 12 }
    );
    let mut few = vec![0.0; 12];
    few[..7].fill(1.0);
    assert_eq!(
        err(weighted_eight_point(&corr, &few)),
        G::TooFewPoints { needed: 8, got: 7 }
    );
    let mut nan = corr.clone();
    nan[3][2] = f64::NAN;
    assert_eq!(
        err(weighted_eight_point(&nan, &w)),
        G::NonFinite {
            array: "correspondences",
            index: 3
        }
    );
    let mut wn = w.clone();
    wn[5] = f64::INFINITY;
    assert_eq!(
        err(weighted_eight_point(&corr, &wn)),
        G::NonFinite {
            array: "weights",
            index: 5
        }
    );
    wn[5] = -1.0;
    assert!(matches!(
        err(weighted_eight_point(&corr, &wn)),
        G::NegativeWeight { index: 5, .. }
    ));
    assert!(matches!(
        err(weighted_eight_point(&corr, &w[..11])),
        G::LengthMismatch { .. }
    ));
    let mut huge = w.clone();
    huge[0] = 1e308;
    huge[1] = 1e308;
    assert!(matches!(
        err(weighted_eight_point(&corr, &huge)),
        G::Degenerate { .. }
    ));
    let mut l = vec![[0.0, 0.0]; 12];
    l[2][1] = f64::NAN;
    assert_eq!(
        err(eight_point_from_logits(&corr, &l)),
        G::NonFinite {
            array: "logits",
            index: 2
        }
    );
    // exp overflow in the documented weight formula is caught, not solved.
    l[2] = [0.0, 1000.0];
    assert!(eight_point_from_logits(&corr, &l).is_err());

    assert!(decompose_essential(&Matrix3::zeros()).is_err());
    let mut en = e;
    en[(1, 1)] = f64::NAN;
    assert!(decompose_essential(&en).is_err());
    assert!(recover_pose(&en, &corr, None).is_err());
    assert!(recover_pose(&e, &[], None).is_err());
    assert!(recover_pose(&e, &nan, None).is_err());
    assert!(recover_pose(&e, &corr, Some(&[true; 3])).is_err());
    let ed = symmetric_epipolar_distance(&corr, &e);
    assert!(evaluation_pose(&e, &corr, &ed[..5]).is_err());
    let mut edn = ed.clone();
    edn[0] = f64::NAN;
    assert!(evaluation_pose(&e, &corr, &edn).is_err());
    // Too few selected is the protocol's failure, not an error.
    assert!(evaluation_pose(&e, &corr[..4], &ed[..4]).unwrap().is_none());
    assert!(evaluation_pose(&e, &corr[..1], &ed[..1]).unwrap().is_none());
}

#[test]
fn recover_pose_respects_the_input_mask_and_ties() {
    let mut rng = Rng(6);
    let (corr, gt) = scene(&mut rng, 30, 12.0);
    let e = gt.essential();
    let mut m = vec![true; 30];
    m[..10].fill(false);
    let rec = recover_pose(&e, &corr, Some(&m)).unwrap();
    assert_eq!(rec.inliers, 20);
    assert_eq!(rec.mask, m);
    // An all-false mask ties all four at zero: OpenCV then returns (R1, t).
    let none = recover_pose(&e, &corr, Some(&[false; 30])).unwrap();
    let c = decompose_essential(&e).unwrap();
    assert_eq!((none.inliers, none.pose), (0, c[0]));
}

// ---------------------------------------------------------------- OpenCV cases

struct Cases {
    offsets: Vec<i64>,
    f: std::collections::HashMap<&'static str, Vec<f64>>,
    i: std::collections::HashMap<&'static str, Vec<i64>>,
    b: std::collections::HashMap<&'static str, Vec<bool>>,
}

fn load() -> Cases {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("testdata/geometry/cases.npz");
    let mut npz = npyz::npz::NpzArchive::open(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (run convert/make_geometry_cases.py)",
            path.display()
        )
    });
    let mut f = std::collections::HashMap::new();
    for k in [
        "corr",
        "ed",
        "noise",
        "outlier_share",
        "e",
        "r_gt",
        "t_gt",
        "r_all",
        "t_all",
        "r_mask",
        "t_mask",
        "r_eval",
        "t_eval",
        "err",
        "map",
        "cv_r1",
        "cv_r2",
        "cv_t",
    ] {
        f.insert(k, read::<f64>(&mut npz, k));
    }
    let mut i = std::collections::HashMap::new();
    for k in [
        "category",
        "source",
        "good_all",
        "good_mask",
        "good_eval",
        "eval_ok",
    ] {
        i.insert(k, read::<i64>(&mut npz, k));
    }
    let mut b = std::collections::HashMap::new();
    for k in [
        "label",
        "mask_in",
        "mask_all",
        "mask_mask",
        "sel",
        "mask_eval",
    ] {
        b.insert(
            k,
            read::<u8>(&mut npz, k)
                .into_iter()
                .map(|v| v != 0)
                .collect(),
        );
    }
    let offsets = read::<i64>(&mut npz, "offsets");
    Cases { offsets, f, i, b }
}

impl Cases {
    fn n(&self) -> usize {
        self.offsets.len() - 1
    }
    fn range(&self, c: usize) -> std::ops::Range<usize> {
        self.offsets[c] as usize..self.offsets[c + 1] as usize
    }
    fn corr(&self, c: usize) -> Vec<Correspondence> {
        let v = &self.f["corr"];
        self.range(c)
            .map(|p| [v[4 * p], v[4 * p + 1], v[4 * p + 2], v[4 * p + 3]])
            .collect()
    }
    fn mat(&self, k: &str, c: usize) -> Matrix3<f64> {
        Matrix3::from_row_slice(&self.f[k][9 * c..9 * c + 9])
    }
    fn vec3(&self, k: &str, c: usize) -> Vector3<f64> {
        Vector3::from_column_slice(&self.f[k][3 * c..3 * c + 3])
    }
    fn mask(&self, k: &str, c: usize) -> Vec<bool> {
        self.b[k][self.range(c)].to_vec()
    }
}

const CATEGORIES: [&str; 7] = [
    "general",
    "large_rotation",
    "small_baseline",
    "far_points",
    "near_planar",
    "forward_motion",
    "noise_free",
];
const SOURCES: [&str; 3] = ["ransac", "gt_perturbed", "eight_point"];

/// Compares one call form; `None` when Rust and OpenCV agree, else the reason.
fn compare(
    ours: &RecoveredPose,
    cands: &[RecoveredPose; 4],
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    good: i64,
    mask: &[bool],
) -> Option<String> {
    let dr = (ours.pose.r - r).amax();
    let dt = (ours.pose.t - t).amax();
    let same_mask = ours.mask == mask;
    if dr < 1e-6 && dt < 1e-6 && ours.inliers as i64 == good && same_mask {
        return None;
    }
    let counts: Vec<usize> = cands.iter().map(|c| c.inliers).collect();
    let max = *counts.iter().max().unwrap();
    let tie = counts.iter().filter(|&&c| c == max).count() > 1;
    let diff = ours.mask.iter().zip(mask).filter(|(a, b)| a != b).count();
    Some(format!(
        "|dR| {dr:.1e} |dt| {dt:.1e} inliers ours {} cv {good}, {diff} mask entries differ, \
         candidate counts {counts:?}{}",
        ours.inliers,
        if tie { " (TIE: order decides)" } else { "" }
    ))
}

#[test]
fn agrees_with_opencv_recover_pose() {
    let cs = load();
    let n = cs.n();
    let mut disagree: Vec<String> = Vec::new();
    let mut bad_pairs = std::collections::BTreeSet::new();
    let mut per_form = [0usize; 3];
    let mut max_e8 = 0.0f64;
    let mut order_same = 0;
    let mut max_ed_rel = 0.0f64;
    let mut selection_flips: Vec<String> = Vec::new();
    for c in 0..n {
        let corr = cs.corr(c);
        let e = cs.mat("e", c);
        let tag = format!(
            "case {c} ({}, E from {}, noise {:.0e}, outliers {:.0}%)",
            CATEGORIES[cs.i["category"][c] as usize],
            SOURCES[cs.i["source"][c] as usize],
            cs.f["noise"][c],
            100.0 * cs.f["outlier_share"][c]
        );
        // Our decomposition yields OpenCV's candidate set; record whether the order matches.
        let ours = decompose_essential(&e).unwrap();
        let (r1, r2, t) = (cs.mat("cv_r1", c), cs.mat("cv_r2", c), cs.vec3("cv_t", c));
        let has = |r: &Matrix3<f64>| ours.iter().any(|p| (p.r - r).amax() < 1e-6);
        assert!(
            has(&r1) && has(&r2),
            "{tag}: OpenCV's rotations are not among ours"
        );
        assert!(ours.iter().any(|p| (p.t - t).amax() < 1e-6), "{tag}: t");
        if (ours[0].r - r1).amax() < 1e-6 && (ours[0].t - t).amax() < 1e-6 {
            order_same += 1;
        }
        // The eight-point E source was solved by numpy's LAPACK eigh with the labels as weights.
        if cs.i["source"][c] == 2 {
            let w: Vec<f64> = cs
                .mask("label", c)
                .iter()
                .map(|&b| f64::from(u8::from(b)))
                .collect();
            let e8 = weighted_eight_point(&corr, &w).unwrap();
            max_e8 = max_e8.max(dist_up_to_sign(&e8, &e));
        }

        let forms: [(&str, Option<Vec<bool>>); 2] =
            [("all", None), ("mask", Some(cs.mask("mask_in", c)))];
        for (fi, (form, m)) in forms.iter().enumerate() {
            let rec = recover_pose(&e, &corr, m.as_deref()).unwrap();
            let cands = recover_pose_candidates(&e, &corr, m.as_deref()).unwrap();
            let good = cs.i[if fi == 0 { "good_all" } else { "good_mask" }][c];
            let (rk, tk, mk) = if fi == 0 {
                ("r_all", "t_all", "mask_all")
            } else {
                ("r_mask", "t_mask", "mask_mask")
            };
            if let Some(why) = compare(
                &rec,
                &cands,
                &cs.mat(rk, c),
                &cs.vec3(tk, c),
                good,
                &cs.mask(mk, c),
            ) {
                per_form[fi] += 1;
                bad_pairs.insert(c);
                disagree.push(format!("{tag} [{form}]: {why}"));
            }
        }
        // The authors' evaluation form. Distances first: they must equal numpy's to
        // rounding; then the selection, which may differ only where a point's ed is
        // within that rounding of the threshold (noise-free scenes: all ed ~ 1e-30).
        let ed = symmetric_epipolar_distance(&corr, &e);
        let ed_py = &cs.f["ed"][cs.range(c)];
        let ed_max = ed_py.iter().cloned().fold(0.0, f64::max);
        let ed_diff = ed
            .iter()
            .zip(ed_py)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        // ed is a squared residual: rounding of x2^T E x1 (terms of order 1 cancelling
        // to ~0) is absolute, so compare sqrt(ed) with an absolute tolerance.
        let root_diff = ed
            .iter()
            .zip(ed_py)
            .map(|(a, b)| (a.sqrt() - b.sqrt()).abs() / (1.0 + b.sqrt()))
            .fold(0.0, f64::max);
        assert!(
            root_diff <= 1e-12,
            "{tag}: sqrt(ed) differs from numpy by {root_diff:e}"
        );
        max_ed_rel = max_ed_rel.max(root_diff);
        let sel_py = cs.mask("sel", c);
        let k = (corr.len() / 10).max(1);
        let th_py = {
            let mut s = ed_py.to_vec();
            s.sort_by(f64::total_cmp);
            s[k]
        };
        let ours_eval = evaluation_pose(&e, &corr, &ed).unwrap();
        let kept_ours = ours_eval.as_ref().map(|r| r.mask.len());
        let kept_py = sel_py.iter().filter(|&&s| s).count();
        let sel_ours: Vec<bool> = {
            let mut s = ed.clone();
            s.sort_by(f64::total_cmp);
            ed.iter().map(|&d| d <= s[k]).collect()
        };
        let n_sel = sel_ours.iter().filter(|&&s| s).count();
        // evaluation_pose decomposes exactly the selected subset, or reports a failure.
        assert_eq!(
            kept_ours,
            (n_sel >= EVALUATION_MIN_POINTS).then_some(n_sel),
            "{tag}"
        );
        if sel_ours != sel_py {
            for p in (0..corr.len()).filter(|&p| sel_ours[p] != sel_py[p]) {
                assert!(
                    (ed_py[p] - th_py).abs() <= 4.0 * ed_diff,
                    "{tag}: point {p} selected differently, ed {} vs threshold {th_py} beyond rounding {ed_diff:e}",
                    ed_py[p]
                );
            }
            selection_flips.push(format!(
                "{tag}: ed max {ed_max:.1e}, rounding {ed_diff:.1e}"
            ));
        }
        // recoverPose on exactly numpy's selection, against OpenCV's answer for it.
        let kept: Vec<Correspondence> = corr
            .iter()
            .zip(&sel_py)
            .filter(|(_, &s)| s)
            .map(|(p, _)| *p)
            .collect();
        let why = match (kept.len() >= EVALUATION_MIN_POINTS, cs.i["eval_ok"][c] != 0) {
            (false, false) => None,
            (true, true) => {
                let rec = recover_pose(&e, &kept, None).unwrap();
                let cands = recover_pose_candidates(&e, &kept, None).unwrap();
                let cv_mask: Vec<bool> = cs
                    .mask("mask_eval", c)
                    .into_iter()
                    .zip(&sel_py)
                    .filter(|(_, &s)| s)
                    .map(|(m, _)| m)
                    .collect();
                compare(
                    &rec,
                    &cands,
                    &cs.mat("r_eval", c),
                    &cs.vec3("t_eval", c),
                    cs.i["good_eval"][c],
                    &cv_mask,
                )
            }
            _ => Some(format!("failure flag differs ({kept_py} kept)")),
        };
        if let Some(why) = why {
            per_form[2] += 1;
            bad_pairs.insert(c);
            disagree.push(format!("{tag} [eval]: {why}"));
        }
    }
    let rate = 1.0 - bad_pairs.len() as f64 / n as f64;
    println!(
        "OpenCV recoverPose agreement: {} / {n} pairs ({:.2} %) agree in all three call forms; \
         disagreements per form all/mask/eval: {per_form:?}",
        n - bad_pairs.len(),
        100.0 * rate
    );
    println!("decomposition order equals OpenCV's (R1 and t first) in {order_same} / {n}");
    println!("eight-point vs numpy eigh: max |E - E_np| up to sign {max_e8:.1e}");
    println!("symmetric epipolar distance vs numpy: max |sqrt(ed) - sqrt(ed_np)| / (1 + sqrt(ed_np)) = {max_ed_rel:.1e}");
    println!(
        "evaluation selection differs from numpy's only by rounding ties at the threshold in {} pairs",
        selection_flips.len()
    );
    for d in &selection_flips {
        println!("SELECTION-ROUNDING {d}");
    }
    for d in &disagree {
        println!("DISAGREE {d}");
    }
    assert!(
        max_e8 < 1e-8,
        "eight-point differs from numpy by {max_e8:e}"
    );
    assert!(rate >= 0.99, "agreement {rate} below 99 %");
}

#[test]
fn metrics_match_the_python_reference() {
    let cs = load();
    let n = cs.n();
    let mut worst = 0.0f64;
    let mut ours_errors = Vec::new();
    for c in 0..n {
        let gt = Pose {
            r: cs.mat("r_gt", c),
            t: cs.vec3("t_gt", c),
        };
        let want = (cs.f["err"][2 * c], cs.f["err"][2 * c + 1]);
        let got = if cs.i["eval_ok"][c] != 0 {
            pose_error(
                &Pose {
                    r: cs.mat("r_eval", c),
                    t: cs.vec3("t_eval", c),
                },
                &gt,
            )
        } else {
            FAILED_POSE_ERROR
        };
        let d = (got.0 - want.0).abs().max((got.1 - want.1).abs());
        assert!(d < 1e-9, "case {c}: ours {got:?}, Python {want:?}");
        worst = worst.max(d);
        // The full Rust pipeline on the same E.
        let corr = cs.corr(c);
        let e = cs.mat("e", c);
        let ed = symmetric_epipolar_distance(&corr, &e);
        ours_errors.push(match evaluation_pose(&e, &corr, &ed).unwrap() {
            Some(rec) => pose_error(&rec.pose, &gt),
            None => FAILED_POSE_ERROR,
        });
    }
    let py: Vec<(f64, f64)> = (0..n)
        .map(|c| (cs.f["err"][2 * c], cs.f["err"][2 * c + 1]))
        .collect();
    for (i, deg) in [5, 10, 20].into_iter().enumerate() {
        let want = cs.f["map"][i];
        let got = map_at(&py, deg);
        let pipeline = map_at(&ours_errors, deg);
        println!("mAP@{deg}: Python {want:.6}, Rust on Python errors {got:.6}, Rust pipeline {pipeline:.6}");
        assert!((got - want).abs() < 1e-9, "mAP@{deg}: {got} vs {want}");
        assert!(
            (pipeline - want).abs() < 1e-9,
            "pipeline mAP@{deg}: {pipeline} vs {want}"
        );
    }
    println!("max |pose error - Python| {worst:.1e}");
}

// ------------------------------------------------- fundamental matrix (pixels)

fn fundamental_cases() -> common::Npz {
    let path = common::testdata().join("fundamental/cases.npz");
    npyz::npz::NpzArchive::open(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (run convert/make_fundamental_cases.py)",
            path.display()
        )
    })
}

fn matrix_at(values: &[f64], i: usize) -> Matrix3<f64> {
    Matrix3::from_row_slice(&values[9 * i..9 * i + 9])
}

/// `|x2^T F x1|` over the rows, for F of unit norm and `x = (u, v, 1)`, relative to the
/// size of the homogeneous points.
fn worst_algebraic_residual(f: &Matrix3<f64>, corr: &[Correspondence]) -> f64 {
    corr.iter()
        .map(|p| {
            let (a, b) = (Vector3::new(p[0], p[1], 1.0), Vector3::new(p[2], p[3], 1.0));
            (b.transpose() * f * a)[0].abs() / (a.norm() * b.norm())
        })
        .fold(0.0, f64::max)
}

#[test]
fn fundamental_seven_point_solutions_are_opencvs_and_one_is_the_true_f() {
    let mut npz = fundamental_cases();
    let px: Vec<f64> = read(&mut npz, "seven_px");
    let truth: Vec<f64> = read(&mut npz, "seven_true");
    let opencv: Vec<f64> = read(&mut npz, "seven_opencv");
    let count: Vec<i64> = read(&mut npz, "seven_opencv_count");
    let (mut worst_true, mut worst_opencv) = (0.0_f64, 0.0_f64);
    for (case, &k) in count.iter().enumerate() {
        let sample: [Correspondence; 7] = std::array::from_fn(|i| {
            let r = &px[(case * 7 + i) * 4..(case * 7 + i) * 4 + 4];
            [r[0], r[1], r[2], r[3]]
        });
        let solutions = seven_point_fundamentals(&sample).expect("finite sample");
        let ours = solutions.as_slice();
        for f in ours {
            assert!((f.norm() - 1.0).abs() < 1e-12);
            assert!(
                f.determinant().abs() < 1e-9,
                "case {case}: det {:e}",
                f.determinant()
            );
            assert!(worst_algebraic_residual(f, &sample) < 1e-10, "case {case}");
        }
        let nearest = |set: &[Matrix3<f64>], g: &Matrix3<f64>| {
            set.iter()
                .map(|f| dist_up_to_sign(f, g))
                .fold(f64::INFINITY, f64::min)
        };
        worst_true = worst_true.max(nearest(ours, &matrix_at(&truth, case)));
        // OpenCV rounds the points to f32 before solving; on the same rounded points
        // the solution sets are the same.
        let rounded = sample.map(|p| p.map(|v| v as f32 as f64));
        let on_rounded = seven_point_fundamentals(&rounded).expect("finite sample");
        assert_eq!(
            on_rounded.as_slice().len(),
            k as usize,
            "case {case}: solution count"
        );
        for j in 0..k as usize {
            let g = matrix_at(&opencv, case * 3 + j);
            worst_opencv = worst_opencv.max(nearest(on_rounded.as_slice(), &g));
        }
    }
    println!("seven-point: true F within {worst_true:e}, OpenCV's within {worst_opencv:e}");
    assert!(worst_true < 1e-9, "true F off by {worst_true:e}");
    assert!(
        worst_opencv < 1e-9,
        "OpenCV's solutions off by {worst_opencv:e}"
    );
}

#[test]
fn fundamental_eight_point_is_opencvs_and_the_true_f_without_noise() {
    let mut npz = fundamental_cases();
    let px: Vec<f64> = read(&mut npz, "eight_px");
    let offsets: Vec<i64> = read(&mut npz, "eight_offsets");
    let truth: Vec<f64> = read(&mut npz, "eight_true");
    let opencv: Vec<f64> = read(&mut npz, "eight_opencv");
    let noise: Vec<f64> = read(&mut npz, "eight_noise_px");
    let (mut worst_true, mut worst_opencv) = (0.0_f64, 0.0_f64);
    for case in 0..noise.len() {
        let (a, b) = (offsets[case] as usize, offsets[case + 1] as usize);
        let corr: Vec<Correspondence> = px[4 * a..4 * b]
            .chunks_exact(4)
            .map(|r| [r[0], r[1], r[2], r[3]])
            .collect();
        let f = eight_point_fundamental(&corr).expect("eight-point");
        assert!(f.determinant().abs() < 1e-12, "case {case}: rank 2");
        // OpenCV rounds the points to f32 before solving: the same algorithm on the
        // same rounded points differs by rounding only.
        let rounded: Vec<Correspondence> =
            corr.iter().map(|p| p.map(|v| v as f32 as f64)).collect();
        let g = eight_point_fundamental(&rounded).expect("eight-point");
        worst_opencv = worst_opencv.max(dist_up_to_sign(&g, &matrix_at(&opencv, case)));
        if noise[case] == 0.0 {
            worst_true = worst_true.max(dist_up_to_sign(&f, &matrix_at(&truth, case)));
        }
    }
    println!(
        "eight-point: true F within {worst_true:e} (noise-free), OpenCV's within {worst_opencv:e}"
    );
    assert!(worst_true < 1e-12, "true F off by {worst_true:e}");
    assert!(
        worst_opencv < 1e-12,
        "OpenCV's FM_8POINT off by {worst_opencv:e}"
    );
}

/// Pixel correspondences of points on one plane (a homography between the images).
fn planar_pixels(rng: &mut Rng, n: usize) -> Vec<Correspondence> {
    let h = Matrix3::new(1.1, 0.05, 30.0, -0.04, 0.95, -12.0, 1e-4, -5e-5, 1.0);
    (0..n)
        .map(|_| {
            let a = Vector3::new(rng.uniform(0.0, 640.0), rng.uniform(0.0, 480.0), 1.0);
            let b = h * a;
            [a[0], a[1], b[0] / b[2], b[1] / b[2]]
        })
        .collect()
}

#[test]
fn fundamental_degenerate_inputs_are_named_never_a_panic() {
    let mut rng = Rng(7);
    // All points on a plane: a family of fundamental matrices, not one.
    let plane = planar_pixels(&mut rng, 30);
    match eight_point_fundamental(&plane) {
        Err(GeometryError::Degenerate { what }) => assert!(what.contains("more than one")),
        other => panic!("planar input: expected Degenerate, got {other:?}"),
    }
    let sample: [Correspondence; 7] = std::array::from_fn(|i| plane[i]);
    assert!(seven_point_fundamentals(&sample)
        .unwrap()
        .as_slice()
        .is_empty());
    // Collinear points in both images.
    let line: Vec<Correspondence> = (0..12)
        .map(|i| {
            let s = i as f64;
            [10.0 + s, 20.0 + 2.0 * s, 5.0 + 3.0 * s, 7.0 - s]
        })
        .collect();
    assert!(matches!(
        eight_point_fundamental(&line),
        Err(GeometryError::Degenerate { .. })
    ));
    let sample: [Correspondence; 7] = std::array::from_fn(|i| line[i]);
    assert!(seven_point_fundamentals(&sample)
        .unwrap()
        .as_slice()
        .is_empty());
    // The same point seven times.
    let same = [[100.0, 200.0, 110.0, 190.0]; 7];
    assert!(seven_point_fundamentals(&same)
        .unwrap()
        .as_slice()
        .is_empty());
    match eight_point_fundamental(&[[100.0, 200.0, 110.0, 190.0]; 9]) {
        Err(GeometryError::Degenerate { what }) => assert!(what.contains("same point")),
        other => panic!("coinciding points: expected Degenerate, got {other:?}"),
    }
    // Too few, and non-finite.
    assert_eq!(
        eight_point_fundamental(&plane[..7]),
        Err(GeometryError::TooFewPoints { needed: 8, got: 7 })
    );
    let mut bad = plane.clone();
    bad[3][2] = f64::NAN;
    assert!(matches!(
        eight_point_fundamental(&bad),
        Err(GeometryError::NonFinite { index: 3, .. })
    ));
    let nan_sample: [Correspondence; 7] = std::array::from_fn(|i| bad[i]);
    assert!(matches!(
        seven_point_fundamentals(&nan_sample),
        Err(GeometryError::NonFinite { index: 3, .. })
    ));
}

#[test]
fn fundamental_normalising_transform_centres_and_scales_to_root_two() {
    let mut rng = Rng(11);
    let pts: Vec<[f64; 2]> = (0..50)
        .map(|_| [rng.uniform(100.0, 1800.0), rng.uniform(50.0, 1000.0)])
        .collect();
    let t = normalising_transform(&pts).expect("transform");
    let moved: Vec<Vector3<f64>> = pts
        .iter()
        .map(|p| t * Vector3::new(p[0], p[1], 1.0))
        .collect();
    let n = moved.len() as f64;
    let (cx, cy) = (
        moved.iter().map(|m| m[0]).sum::<f64>() / n,
        moved.iter().map(|m| m[1]).sum::<f64>() / n,
    );
    let mean = moved.iter().map(|m| m[0].hypot(m[1])).sum::<f64>() / n;
    assert!(
        cx.abs() < 1e-12 && cy.abs() < 1e-12,
        "centroid ({cx}, {cy})"
    );
    assert!((mean - 2f64.sqrt()).abs() < 1e-12, "mean distance {mean}");
    assert_eq!((t[(0, 1)], t[(1, 0)], t[(2, 2)]), (0.0, 0.0, 1.0));
    assert!(matches!(
        normalising_transform(&[]),
        Err(GeometryError::TooFewPoints { .. })
    ));
}

/// The robust cases of `testdata/fundamental/` (see its manifest).
struct RobustFundamentalCase {
    corr: Vec<Correspondence>,
    truth: Matrix3<f64>,
    is_inlier: Vec<bool>,
    /// The noise-free points of the inliers.
    clean: Vec<Correspondence>,
    /// 0 general, 1 a dominant plane, 2 planar.
    kind: i64,
    outlier_share: f64,
    /// OpenCV's F per method of `ROBUST_METHODS` (NaN where it found none).
    opencv: Vec<Matrix3<f64>>,
}

const OPENCV_FUNDAMENTAL_METHODS: [&str; 3] = ["fm_ransac", "usac_magsac", "usac_accurate"];

fn rows(values: &[f64], a: usize, b: usize) -> Vec<Correspondence> {
    values[4 * a..4 * b]
        .chunks_exact(4)
        .map(|r| [r[0], r[1], r[2], r[3]])
        .collect()
}

fn robust_fundamental_cases() -> Vec<RobustFundamentalCase> {
    let mut npz = fundamental_cases();
    let px: Vec<f64> = read(&mut npz, "robust_px");
    let offsets: Vec<i64> = read(&mut npz, "robust_offsets");
    let truth: Vec<f64> = read(&mut npz, "robust_true");
    let labels: Vec<bool> = read(&mut npz, "robust_is_inlier");
    let clean: Vec<f64> = read(&mut npz, "robust_clean");
    let clean_offsets: Vec<i64> = read(&mut npz, "robust_clean_offsets");
    let kind: Vec<i64> = read(&mut npz, "robust_kind");
    let share: Vec<f64> = read(&mut npz, "robust_outlier_share");
    let opencv: Vec<Vec<f64>> = OPENCV_FUNDAMENTAL_METHODS
        .iter()
        .map(|m| read(&mut npz, &format!("robust_{m}")))
        .collect();
    (0..kind.len())
        .map(|i| {
            let (a, b) = (offsets[i] as usize, offsets[i + 1] as usize);
            let (c, d) = (clean_offsets[i] as usize, clean_offsets[i + 1] as usize);
            RobustFundamentalCase {
                corr: rows(&px, a, b),
                truth: matrix_at(&truth, i),
                is_inlier: labels[a..b].to_vec(),
                clean: rows(&clean, c, d),
                kind: kind[i],
                outlier_share: share[i],
                opencv: opencv.iter().map(|f| matrix_at(f, i)).collect(),
            }
        })
        .collect()
}

/// The root-mean-square Sampson error (pixels) of the noise-free inliers under `f`: how
/// far `f` is from the true geometry where the scene has any (infinite without an F).
fn rms_sampson(f: &Matrix3<f64>, clean: &[Correspondence]) -> f64 {
    if !f.iter().all(|v| v.is_finite()) {
        return f64::INFINITY;
    }
    let d = sampson_distance(clean, f);
    (d.iter().sum::<f64>() / d.len() as f64).sqrt()
}

#[test]
fn robust_fundamental_is_as_accurate_as_opencvs_up_to_80_percent_outliers() {
    let cases = robust_fundamental_cases();
    let opts = RobustOptions::fundamental();
    println!("case  kind  outliers   ours   FM_RANSAC  USAC_MAGSAC  USAC_ACCURATE  (RMS Sampson px of the true inliers)  recall precision planar");
    let (mut ours_sum, mut opencv_sum, mut general) = (0.0, [0.0; 3], 0);
    for (i, c) in cases.iter().enumerate() {
        let est = robust_fundamental(&c.corr, Guidance::default(), &opts).expect("robust F");
        assert!(
            est.fundamental.determinant().abs() < 1e-12,
            "case {i}: rank 2"
        );
        assert!((est.fundamental.norm() - 1.0).abs() < 1e-12);
        let ours = rms_sampson(&est.fundamental, &c.clean);
        let theirs: Vec<f64> = c.opencv.iter().map(|f| rms_sampson(f, &c.clean)).collect();
        let best = theirs.iter().copied().fold(f64::INFINITY, f64::min);
        let hits = est
            .inlier_mask
            .iter()
            .zip(&c.is_inlier)
            .filter(|(a, b)| **a && **b)
            .count();
        let recall = hits as f64 / c.is_inlier.iter().filter(|b| **b).count() as f64;
        let precision = hits as f64 / est.num_inliers.max(1) as f64;
        println!(
            "{i:4}  {:4}  {:8.1}  {ours:6.3}  {:9.3}  {:11.3}  {:13.3}  {recall:41.3} {precision:9.3} {}",
            c.kind, c.outlier_share, theirs[0], theirs[1], theirs[2], est.planar
        );
        // The truth fits the noise-free points exactly, so this is an error measure.
        assert!(rms_sampson(&c.truth, &c.clean) < 1e-9);
        assert_eq!(
            est.planar,
            c.kind == 2,
            "case {i} (kind {}): planar flag {}, {} of {} inliers on the best plane",
            c.kind,
            est.planar,
            est.plane_inliers,
            est.num_inliers
        );
        if c.kind == 2 {
            // F is not determined by a plane; only the flag is asked of it.
            continue;
        }
        // Per case: within a tenth of a pixel of the best of OpenCV's three methods
        // (noise 0.5 px on each coordinate).
        assert!(
            ours <= best + 0.1,
            "case {i}: RMS Sampson error {ours:.3} px against OpenCV's best {best:.3}"
        );
        assert!(
            recall > 0.85 && precision > 0.9,
            "case {i}: recall {recall}, precision {precision}"
        );
        ours_sum += ours;
        for (sum, e) in opencv_sum.iter_mut().zip(&theirs) {
            *sum += e;
        }
        general += 1;
    }
    let ours_mean = ours_sum / general as f64;
    println!("mean over the {general} non-planar cases: ours {ours_mean:.3} px");
    // Over the cases: at least as accurate as each of OpenCV's methods.
    for (method, sum) in OPENCV_FUNDAMENTAL_METHODS.iter().zip(opencv_sum) {
        let mean = sum / general as f64;
        println!("  OpenCV {method}: {mean:.3} px");
        assert!(
            ours_mean <= mean,
            "mean {ours_mean:.3} px against {method}'s {mean:.3}"
        );
    }
}

#[test]
fn robust_fundamental_same_seed_same_result_and_scores_guide_the_search() {
    let cases = robust_fundamental_cases();
    let c = cases
        .iter()
        .find(|c| c.kind == 0 && c.outlier_share == 0.7)
        .expect("case");
    let opts = RobustOptions::fundamental();
    let a = robust_fundamental(&c.corr, Guidance::default(), &opts).unwrap();
    assert_eq!(
        a,
        robust_fundamental(&c.corr, Guidance::default(), &opts).unwrap()
    );
    let good: Vec<f64> = c.is_inlier.iter().map(|&b| b as u8 as f64).collect();
    let guided = robust_fundamental(&c.corr, Guidance::order(&good), &opts).unwrap();
    let (ea, eg) = (
        rms_sampson(&a.fundamental, &c.clean),
        rms_sampson(&guided.fundamental, &c.clean),
    );
    println!("unguided {ea:.3} px, guided by the labels {eg:.3} px");
    assert!(eg <= ea + 0.05, "guided {eg} against unguided {ea}");
}

#[test]
fn robust_fundamental_degenerate_inputs_are_named_or_flagged_never_a_panic() {
    let mut rng = Rng(13);
    let opts = RobustOptions::fundamental();
    let plane = planar_pixels(&mut rng, 60);
    // Noisy points on one plane: a result, flagged planar.
    let noisy: Vec<Correspondence> = plane
        .iter()
        .map(|p| p.map(|v| v + rng.uniform(-0.3, 0.3)))
        .collect();
    let est = robust_fundamental(&noisy, Guidance::default(), &opts).expect("a flagged result");
    assert!(
        est.planar,
        "{} of {} on a plane",
        est.plane_inliers, est.num_inliers
    );
    // Exactly on a plane: no sample has an isolated solution, and the error says why.
    match robust_fundamental(&plane, Guidance::default(), &opts) {
        Err(GeometryError::Degenerate { what }) => assert!(what.contains("plane"), "{what}"),
        other => panic!("exact plane: expected Degenerate, got {other:?}"),
    }
    let line: Vec<Correspondence> = (0..12)
        .map(|i| {
            let s = i as f64;
            [10.0 + s, 20.0 + 2.0 * s, 5.0 + 3.0 * s, 7.0 - s]
        })
        .collect();
    match robust_fundamental(&line, Guidance::default(), &opts) {
        Err(GeometryError::Degenerate { what }) => assert!(what.contains("one line"), "{what}"),
        other => panic!("collinear: expected Degenerate, got {other:?}"),
    }
    assert_eq!(
        robust_fundamental(&noisy[..6], Guidance::default(), &opts),
        Err(GeometryError::TooFewPoints { needed: 7, got: 6 })
    );
    let mut bad = noisy.clone();
    bad[5][1] = f64::INFINITY;
    assert!(matches!(
        robust_fundamental(&bad, Guidance::default(), &opts),
        Err(GeometryError::NonFinite { .. })
    ));
    assert!(matches!(
        robust_fundamental(&noisy, Guidance::order(&[1.0; 3]), &opts),
        Err(GeometryError::LengthMismatch { .. })
    ));
    let mut bad_opts = opts;
    bad_opts.sampson_threshold = -1.0;
    assert!(matches!(
        robust_fundamental(&noisy, Guidance::default(), &bad_opts),
        Err(GeometryError::InvalidOption {
            what: "sampson_threshold",
            ..
        })
    ));
}

#[test]
fn essential_from_fundamental_is_k2t_f_k1() {
    let mut rng = Rng(17);
    let (corr, pose) = scene(&mut rng, 40, 12.0);
    let (k1, k2) = (
        Intrinsics::new(800.0, 790.0, 320.0, 240.0),
        Intrinsics::new(650.0, 660.0, 300.0, 250.0),
    );
    let px: Vec<Correspondence> = corr
        .iter()
        .map(|p| {
            let [a, b] = k1.denormalize([p[0], p[1]]);
            let [c, d] = k2.denormalize([p[2], p[3]]);
            [a, b, c, d]
        })
        .collect();
    let f = eight_point_fundamental(&px).unwrap();
    let e = essential_from_fundamental(&f, &k1, &k2);
    let truth = pose.essential();
    assert!(dist_up_to_sign(&e, &(truth / truth.norm())) < 1e-9);
}

/// Two coherent motions and uniform outliers: 300 correspondences of the true motion,
/// 450 of another (a moving object, or repeated structure matched consistently), 250
/// uniform, with a prior that trusts the true group.
fn two_motions() -> (Vec<Correspondence>, Vec<f64>, Pose, Pose) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let truth = Pose {
        r: Rotation3::from_euler_angles(0.05, 0.2, -0.03).into_inner(),
        t: Vector3::new(1.0, 0.1, 0.2).normalize(),
    };
    let other = Pose {
        r: Rotation3::from_euler_angles(-0.1, -0.15, 0.08).into_inner(),
        t: Vector3::new(-0.2, 1.0, 0.1).normalize(),
    };
    let mut corr = scene::scene(&mut rng, &truth, 300, 2e-4);
    corr.extend(scene::scene(&mut rng, &other, 450, 2e-4));
    corr.extend((0..250).map(|_| std::array::from_fn(|_| rng.random_range(-0.6..0.6))));
    let prior: Vec<f64> = (0..corr.len())
        .map(|i| match i {
            0..300 => 0.9,
            300..750 => 0.1,
            _ => 0.3,
        })
        .collect();
    (corr, prior, truth, other)
}

#[test]
fn an_inlier_prior_decides_between_two_motions() {
    // MSAC alone must choose the larger group; a prior that trusts the true group's
    // correspondences must choose the true motion.
    let (corr, prior, truth, other) = two_motions();
    let opts = RobustOptions::default();
    let unguided = robust_essential(&corr, Guidance::default(), &opts).unwrap();
    let to = |est: &RobustEstimate, pose: &Pose| {
        let (q, t) = pose_error(&est.pose.pose, pose);
        q.max(t).to_degrees()
    };
    assert!(
        to(&unguided, &other) < 1.0 && to(&unguided, &truth) > 10.0,
        "without a prior the larger group wins: {:.2} deg from it, {:.2} from the true motion",
        to(&unguided, &other),
        to(&unguided, &truth)
    );
    let t2 = opts.sampson_threshold * opts.sampson_threshold;
    for guidance in [
        Guidance::default().with_inlier_probability(&prior),
        Guidance::probabilities(&prior),
    ] {
        let guided = robust_essential(&corr, guidance, &opts).unwrap();
        assert!(
            to(&guided, &truth) < 1.0,
            "with the prior: {:.2} deg from the true motion",
            to(&guided, &truth)
        );
        // The mask is the plain threshold test and the score the unweighted MSAC,
        // recomputed here from the Sampson distances.
        let d = sampson_distance(&corr, &guided.essential);
        let mask: Vec<bool> = d.iter().map(|&d| d <= t2).collect();
        assert_eq!(guided.inlier_mask, mask);
        let msac: f64 = d.iter().map(|&d| d.min(t2)).sum();
        assert!(
            (guided.score - msac).abs() <= 1e-12 * msac,
            "{} against {msac}",
            guided.score
        );
        let true_group = mask[..300].iter().filter(|&&m| m).count();
        assert!(
            true_group >= 280,
            "{true_group} of 300 true correspondences"
        );
    }
    // A floor of 1 ignores the prior: the result is the unguided one, bit for bit.
    let mut ignored = opts;
    ignored.prior_floor = 1.0;
    assert_eq!(
        robust_essential(
            &corr,
            Guidance::default().with_inlier_probability(&prior),
            &ignored
        )
        .unwrap(),
        unguided
    );
}
