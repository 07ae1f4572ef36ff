//! Robust essential matrix and pose against closed-form truth and OpenCV.
//!
//! The synthetic cases come from `convert/make_robust_cases.py` (see
//! `testdata/robust/manifest.json`): `cargo test --release -p gctnet-geometry robust --
//! --nocapture` prints the accuracy table next to OpenCV's on the same correspondences.
//! Unit tests, so that the search's parts (samplers, scorer, SPRT, local optimisation)
//! are tested without being public.

use std::path::PathBuf;

use nalgebra::{Matrix3, Vector3};

use super::{
    five_point, five_point_essentials, in_front, iterations_needed, iterations_needed_sprt,
    local_optimisation, oriented_epipolar, Model, OrderedSampler, Sampler, Scorer, Sprt,
    UniformSampler, MAX_SOLUTIONS, SAMPLE_SIZE,
};
use crate::*;

type Npz = npyz::npz::NpzArchive<std::io::BufReader<std::fs::File>>;

/// The repository's `testdata/`, shared by the crates of the workspace.
fn testdata() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../testdata")
}

fn read<T: npyz::Deserialize>(npz: &mut Npz, name: &str) -> Vec<T> {
    npz.by_name(name)
        .unwrap_or_else(|e| panic!("{name}: {e}"))
        .unwrap_or_else(|| panic!("no array {name}"))
        .into_vec::<T>()
        .unwrap_or_else(|e| panic!("{name}: {e}"))
}

struct Cases {
    npz: Npz,
}

impl Cases {
    fn open() -> Self {
        let path = testdata().join("robust/cases.npz");
        let npz = npyz::npz::NpzArchive::open(&path).unwrap_or_else(|e| {
            panic!("{}: {e} (run convert/make_robust_cases.py)", path.display())
        });
        Self { npz }
    }
    fn f64s(&mut self, name: &str) -> Vec<f64> {
        read::<f64>(&mut self.npz, name)
    }
}

fn rows4(v: &[f64]) -> Vec<Correspondence> {
    v.chunks_exact(4)
        .map(|r| [r[0], r[1], r[2], r[3]])
        .collect()
}

fn dist_up_to_sign(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    (a - b).amax().min((a + b).amax())
}

fn degrees((q, t): (f64, f64)) -> f64 {
    q.max(t).to_degrees()
}

/// The robust cases: correspondences, labels, outlier share and true pose per case.
struct RobustCase {
    corr: Vec<Correspondence>,
    is_inlier: Vec<bool>,
    outlier_share: f64,
    gt: Pose,
    opencv_err: [f64; 2],
    /// PoseLib 2.0.5 at its defaults on the same case, seed 0 (larger of the rotation
    /// and translation errors, degrees; `testdata/robust/poselib.npz`,
    /// `convert/make_robust_poselib.py`).
    poselib_err: f64,
}

fn robust_cases() -> Vec<RobustCase> {
    let mut c = Cases::open();
    let corr = c.f64s("corr");
    let labels: Vec<bool> = read::<bool>(&mut c.npz, "is_inlier");
    let offsets = read::<i64>(&mut c.npz, "offsets");
    let share = c.f64s("outlier_share");
    let r = c.f64s("R_gt");
    let t = c.f64s("t_gt");
    let ransac = c.f64s("ransac_err_deg");
    let accurate = c.f64s("usac_accurate_err_deg");
    let path = testdata().join("robust/poselib.npz");
    let mut poselib = npyz::npz::NpzArchive::open(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (run convert/make_robust_poselib.py)",
            path.display()
        )
    });
    let poselib_q = read::<f64>(&mut poselib, "err_q_deg_defaults");
    let poselib_t = read::<f64>(&mut poselib, "err_t_deg_defaults");
    assert_eq!(
        poselib_q.len(),
        share.len(),
        "{}: one row per case",
        path.display()
    );
    (0..share.len())
        .map(|i| {
            let (a, b) = (offsets[i] as usize, offsets[i + 1] as usize);
            RobustCase {
                corr: rows4(&corr[4 * a..4 * b]),
                is_inlier: labels[a..b].to_vec(),
                outlier_share: share[i],
                gt: Pose {
                    r: Matrix3::from_row_slice(&r[9 * i..9 * i + 9]),
                    t: Vector3::from_column_slice(&t[3 * i..3 * i + 3]),
                },
                opencv_err: [
                    ransac[2 * i].max(ransac[2 * i + 1]),
                    accurate[2 * i].max(accurate[2 * i + 1]),
                ],
                poselib_err: poselib_q[i].max(poselib_t[i]),
            }
        })
        .collect()
}

#[test]
fn five_point_solutions_contain_the_true_e() {
    let mut c = Cases::open();
    let corr = c.f64s("minimal_corr");
    let e = c.f64s("minimal_e");
    let cases = e.len() / 9;
    assert!(cases >= 20, "too few minimal cases: {cases}");
    let sample: [usize; SAMPLE_SIZE] = [0, 1, 2, 3, 4];
    for i in 0..cases {
        let pts = rows4(&corr[20 * i..20 * i + 20]);
        let truth = Matrix3::from_row_slice(&e[9 * i..9 * i + 9]);
        let mut out = Vec::new();
        five_point(&pts, &sample, &mut out);
        let best = out
            .iter()
            .map(|s| dist_up_to_sign(&(s / s.norm()), &truth))
            .fold(f64::INFINITY, f64::min);
        assert!(
            best < 1e-8,
            "case {i}: nearest of {} solutions is {best:e} from the true E",
            out.len()
        );
    }
}

fn share_within(errors: &[f64], limit_deg: f64) -> f64 {
    errors.iter().filter(|&&e| e < limit_deg).count() as f64 / errors.len() as f64
}

#[test]
fn robust_pose_within_one_degree_up_to_80_percent_outliers() {
    let cases = robust_cases();
    let opts = RobustOptions::default();
    let mut ours = Vec::new();
    println!("share  ours(<1deg)  RANSAC  USAC_ACCURATE  PoseLib  (stored by make_robust_cases.py, make_robust_poselib.py)");
    let mut by_share = std::collections::BTreeMap::<u64, [Vec<f64>; 4]>::new();
    for c in &cases {
        let est = robust_essential(&c.corr, Guidance::default(), &opts).expect("robust estimate");
        let err = degrees(pose_error(&est.pose.pose, &c.gt));
        // The inlier decisions agree with the labels where the labels are clear.
        let tp = est
            .inlier_mask
            .iter()
            .zip(&c.is_inlier)
            .filter(|(&a, &b)| a && b)
            .count();
        assert!(
            tp as f64 >= 0.5 * est.num_inliers as f64,
            "fewer than half of the inliers are true ones"
        );
        if err >= 1.0 {
            let (eq, et) = pose_error(&est.pose.pose, &c.gt);
            println!(
                "{:.0} % outliers: err_q {:.3} err_t {:.3} deg, {} inliers ({tp} true of {}), {} iterations",
                100.0 * c.outlier_share,
                eq.to_degrees(),
                et.to_degrees(),
                est.num_inliers,
                c.is_inlier.iter().filter(|&&b| b).count(),
                est.iterations
            );
        }
        ours.push(err);
        let e = by_share
            .entry((c.outlier_share * 100.0).round() as u64)
            .or_default();
        e[0].push(err);
        e[1].push(c.opencv_err[0]);
        e[2].push(c.opencv_err[1]);
        e[3].push(c.poselib_err);
    }
    for (share, [o, r, a, p]) in &by_share {
        let (o, r, a, p) = (
            share_within(o, 1.0),
            share_within(r, 1.0),
            share_within(a, 1.0),
            share_within(p, 1.0),
        );
        println!("{share:>4} %  {o:>10.2}  {r:>6.2}  {a:>13.2}  {p:>7.2}");
        // Every case up to 50 % outliers; at 80 % (where both OpenCV estimators find
        // none within a degree) at least half; never below OpenCV or PoseLib at any
        // share.
        let floor = if *share <= 50 { 1.0 } else { 0.5 };
        assert!(
            o >= floor && o >= r.max(a) && o >= p,
            "{share} % outliers: {o:.2} within 1 degree (OpenCV {r:.2} / {a:.2}, PoseLib {p:.2})"
        );
    }
    let ok = share_within(&ours, 1.0);
    println!("all    {ok:>10.2}");
}

#[test]
fn scores_order_the_search_but_do_not_decide_it() {
    // Scores that rank the true inliers first, and scores that rank them last: both
    // must keep the accuracy of unguided search (consensus is measured on all points).
    let cases: Vec<RobustCase> = robust_cases()
        .into_iter()
        .filter(|c| (c.outlier_share - 0.5).abs() < 1e-9)
        .take(4)
        .collect();
    let opts = RobustOptions::default();
    let mut iters = [0usize; 3];
    let mut within = [0usize; 3];
    for c in &cases {
        let good: Vec<f64> = c.is_inlier.iter().map(|&b| b as u8 as f64).collect();
        let bad: Vec<f64> = good.iter().map(|s| 1.0 - s).collect();
        for (k, scores) in [None, Some(&good[..]), Some(&bad[..])]
            .into_iter()
            .enumerate()
        {
            let guidance = scores.map_or_else(Guidance::default, Guidance::order);
            let est = robust_essential(&c.corr, guidance, &opts).expect("robust estimate");
            iters[k] += est.iterations;
            within[k] += (degrees(pose_error(&est.pose.pose, &c.gt)) < 1.0) as usize;
        }
    }
    println!("iterations (uniform, good order, inverted order): {iters:?}; within 1 deg: {within:?} of {}", cases.len());
    assert!(
        within[1] >= within[0] && within[2] + 1 >= within[0],
        "guided search lost accuracy: {within:?}"
    );
    // What ordering buys: early samples drawn from the confident matches. (The stopping
    // rule is RANSAC's on all points, so the total sample count barely changes.)
    let c = &cases[0];
    let good: Vec<f64> = c.is_inlier.iter().map(|&b| b as u8 as f64).collect();
    let all_inliers = |sampler: &mut dyn Sampler| {
        let mut s = [0usize; SAMPLE_SIZE];
        (0..200)
            .filter(|_| {
                sampler.draw(&mut s);
                s.iter().all(|&i| c.is_inlier[i])
            })
            .count()
    };
    let ordered = all_inliers(&mut OrderedSampler::new(
        &good,
        SAMPLE_SIZE,
        opts.max_iterations,
        0,
    ));
    let uniform = all_inliers(&mut UniformSampler::new(c.corr.len(), 0));
    println!("all-inlier samples among the first 200: ordered {ordered}, uniform {uniform}");
    assert!(
        ordered >= 190 && uniform < 30,
        "ordered {ordered}, uniform {uniform}"
    );
}

#[test]
fn same_seed_same_result() {
    let cases = robust_cases();
    let c = cases
        .iter()
        .find(|c| c.outlier_share > 0.4)
        .expect("a case");
    let opts = RobustOptions {
        seed: 7,
        ..Default::default()
    };
    let a = robust_essential(&c.corr, Guidance::default(), &opts).unwrap();
    let b = robust_essential(&c.corr, Guidance::default(), &opts).unwrap();
    assert_eq!(a, b);
}

#[test]
fn samplers_draw_distinct_indices_and_prosac_starts_at_the_top() {
    let n = 50;
    let mut u = UniformSampler::new(n, 3);
    let scores: Vec<f64> = (0..n).map(|i| (i * 37 % n) as f64).collect();
    let mut o = OrderedSampler::new(&scores, SAMPLE_SIZE, 1000, 3);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let mut s = [0usize; SAMPLE_SIZE];
    o.draw(&mut s);
    let mut first = s.to_vec();
    first.sort();
    let mut top5 = order[..5].to_vec();
    top5.sort();
    assert_eq!(first, top5, "PROSAC's first sample is the five best");
    for _ in 0..2000 {
        for sampler in [&mut u as &mut dyn Sampler, &mut o] {
            sampler.draw(&mut s);
            let mut v = s.to_vec();
            v.sort();
            v.dedup();
            assert_eq!(v.len(), SAMPLE_SIZE, "repeated index in {s:?}");
            assert!(s.iter().all(|&i| i < n));
        }
    }
    assert_eq!(
        o.pool(),
        n,
        "after T_N samples PROSAC draws from all points"
    );
}

#[test]
fn termination_bound_closed_form() {
    // log(1 - 0.99) / log(1 - 0.5^5) = 145.07
    assert_eq!(iterations_needed(0.99, 50, 100, 5, 10_000), 145);
    assert_eq!(iterations_needed(0.999, 100, 100, 5, 10_000), 0);
    assert_eq!(iterations_needed(0.999, 0, 100, 5, 10_000), 10_000);
    assert_eq!(iterations_needed(0.999, 20, 100, 5, 10_000), 10_000);
    // Seven-point samples: log(1 - 0.99) / log(1 - 0.5^7) = 587.1
    assert_eq!(iterations_needed(0.99, 50, 100, 7, 10_000), 587);
    // With good models rejected 1 time in 10: log(0.01) / log(1 - 0.5^5 * 0.9) = 161.3
    assert_eq!(iterations_needed_sprt(0.99, 50, 100, 5, 10_000, 10.0), 161);
    assert_eq!(
        iterations_needed_sprt(0.99, 50, 100, 5, 10_000, f64::INFINITY),
        145
    );
}

#[test]
fn sprt_rejects_wrong_models_early_and_keeps_the_true_one() {
    // Against closed-form truth: the true E of a case with half outliers passes the test
    // and gets the exact score; an E of a rotated pose is rejected after far fewer
    // correspondences than N (the rejection is recorded, and the estimate of delta is
    // the rejected model's consistent share).
    let cases = robust_cases();
    let c = cases
        .iter()
        .find(|c| (c.outlier_share - 0.5).abs() < 1e-9)
        .expect("a case with half outliers");
    let truth = c.gt.t.cross_matrix() * c.gt.r;
    let scorer = Scorer::shuffled(&c.corr, 1e-3, 1.0, 0, None);
    let exact = scorer.score_below(&truth, None).expect("true model scores");
    let mut passed = 0;
    let mut sprt = Sprt::default();
    sprt.record_sample(3);
    sprt.set_epsilon(exact.inliers as f64 / c.corr.len() as f64);
    assert!(sprt.threshold().is_finite() && sprt.threshold() > 1.0);
    for seed in 0..20 {
        let scorer = Scorer::shuffled(&c.corr, 1e-3, 1.0, seed, None);
        if let Some(m) = scorer.verify(&truth, None, &mut sprt.clone()) {
            assert!((m.score - exact.score).abs() <= 1e-12 * exact.score.max(1e-300));
            assert_eq!(m.inliers, exact.inliers);
            passed += 1;
        }
    }
    assert!(passed >= 19, "the true model passed {passed} of 20 orders");
    let off = nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 0.1).into_inner();
    let wrong = c.gt.t.cross_matrix() * off * c.gt.r;
    assert!(scorer.score_below(&wrong, None).is_some());
    let before = sprt.threshold();
    assert!(scorer.verify(&wrong, None, &mut sprt).is_none());
    assert!(
        sprt.rejected_points() < c.corr.len() / 4,
        "rejected after {} of {} correspondences",
        sprt.rejected_points(),
        c.corr.len()
    );
    assert_ne!(
        sprt.threshold(),
        before,
        "the rejection updates delta and A"
    );
}

/// `n` distinct correspondences on one line in each image.
fn line_scene(n: usize) -> Vec<Correspondence> {
    (0..n)
        .map(|i| {
            let s = i as f64 / n as f64;
            [s - 0.5, 2.0 * s - 0.3, s - 0.45, 2.0 * s - 0.1]
        })
        .collect()
}

#[test]
fn short_and_degenerate_input_is_an_error() {
    let opts = RobustOptions::default();
    let cases = robust_cases();
    let good = &cases[0].corr;
    let err = |corr: &[Correspondence], scores: Option<&[f64]>, o: &RobustOptions| {
        robust_essential(
            corr,
            scores.map_or_else(Guidance::default, Guidance::order),
            o,
        )
        .expect_err("must be an error")
    };
    assert_eq!(
        err(&good[..4], None, &opts),
        GeometryError::TooFewPoints { needed: 5, got: 4 }
    );
    assert_eq!(
        err(&[], None, &opts),
        GeometryError::TooFewPoints { needed: 5, got: 0 }
    );
    let same = vec![[0.1, 0.2, 0.3, 0.4]; 100];
    assert!(matches!(
        err(&same, None, &opts),
        GeometryError::Degenerate { .. }
    ));
    assert!(matches!(
        err(&line_scene(100), None, &opts),
        GeometryError::Degenerate { .. }
    ));
    // Collinear in image 1 only (a plane through the first camera centre).
    let mut one = good.clone();
    for (i, p) in one.iter_mut().enumerate() {
        p[0] = 0.01 * i as f64;
        p[1] = -0.5 * p[0] + 0.1;
    }
    assert!(matches!(
        err(&one, None, &opts),
        GeometryError::Degenerate { .. }
    ));
    let mut nan = good.clone();
    nan[3][2] = f64::NAN;
    assert!(matches!(
        err(&nan, None, &opts),
        GeometryError::NonFinite { index: 3, .. }
    ));
    assert!(matches!(
        err(good, Some(&[1.0; 3]), &opts),
        GeometryError::LengthMismatch { what: "scores", .. }
    ));
    for bad in [
        RobustOptions {
            sampson_threshold: 0.0,
            ..opts
        },
        RobustOptions {
            confidence: 1.0,
            ..opts
        },
        RobustOptions {
            max_iterations: 0,
            ..opts
        },
        RobustOptions {
            selection_factor: 0.5,
            ..opts
        },
        RobustOptions {
            selection_factor: f64::NAN,
            ..opts
        },
    ] {
        assert!(matches!(
            err(good, None, &bad),
            GeometryError::InvalidOption { .. }
        ));
    }
}

#[test]
fn local_optimisation_improves_minimal_models() {
    // From the best five-point model of five true inliers (what the search has when it
    // first draws an all-inlier sample), local optimisation must lower the score (by
    // construction) and the pose error (what it is for).
    let (mut before, mut after) = (Vec::new(), Vec::new());
    for c in robust_cases() {
        let scorer = Scorer::new(&c.corr, RobustOptions::default().sampson_threshold);
        let inl: Vec<usize> = (0..c.corr.len()).filter(|&k| c.is_inlier[k]).collect();
        let sample = [inl[0], inl[1], inl[2], inl[3], inl[4]];
        let mut cands = Vec::new();
        five_point(&c.corr, &sample, &mut cands);
        let Some(model) = cands
            .iter()
            .filter_map(|e| scorer.score_below(e, None))
            .min_by(|a, b| a.score.total_cmp(&b.score))
        else {
            continue;
        };
        let refined = local_optimisation(&scorer, model, 5);
        assert!(refined.score <= model.score);
        let err = |m: &Model| {
            let mask = scorer.inlier_mask(&m.matrix);
            let pose = recover_pose(&m.matrix, &c.corr, Some(&mask)).unwrap();
            degrees(pose_error(&pose.pose, &c.gt))
        };
        before.push(err(&model));
        after.push(err(&refined));
    }
    assert!(before.len() >= 30, "too few cases gave a model");
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (b, a) = (median(&mut before), median(&mut after));
    println!(
        "median pose error {b:.3} deg from five inliers, {a:.3} after local optimisation ({} cases)",
        before.len()
    );
    assert!(a < 0.5 * b, "local optimisation did not improve the pose");
}

/// Five noise-free correspondences of a random scene (points 2-10 units in front of the
/// first camera and in front of the second, a rotation up to ~30 degrees about a random axis, a unit baseline) and
/// the true E, unit norm.
fn random_minimal_sample(rng: &mut rand::rngs::StdRng) -> ([Correspondence; 5], Matrix3<f64>) {
    use rand::Rng;
    let mut unit = || rng.random_range(-1.0..1.0);
    let r = nalgebra::Rotation3::new(Vector3::new(unit(), unit(), unit()) * 0.5).into_inner();
    let t = Vector3::new(unit(), unit(), unit()).normalize();
    let pts = std::array::from_fn(|_| loop {
        let x = Vector3::new(unit(), unit(), 1.0) * (6.0 + 4.0 * unit());
        let y = r * x + t;
        // In front of both cameras.
        if y[2] > 0.5 {
            break [x[0] / x[2], x[1] / x[2], y[0] / y[2], y[1] / y[2]];
        }
    });
    let e = t.cross_matrix() * r;
    (pts, e / e.norm())
}

/// The largest violation of the epipolar constraints on the sample and of the
/// essential-matrix constraints `2 E E^T E - tr(E E^T) E = 0`, `det E = 0` (unit-norm E).
fn essential_residual(e: &Matrix3<f64>, pts: &[Correspondence; 5]) -> f64 {
    let epipolar = pts
        .iter()
        .map(|p| {
            (Vector3::new(p[2], p[3], 1.0).transpose() * e * Vector3::new(p[0], p[1], 1.0))[0].abs()
        })
        .fold(0.0, f64::max);
    let eet = e * e.transpose();
    let trace = (2.0 * eet * e - eet.trace() * e).amax();
    epipolar.max(trace).max(e.determinant().abs())
}

#[test]
fn five_point_random_scenes_true_e_and_constraints() {
    use rand::SeedableRng;
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let (mut found, mut worst, mut total) = (0, 0.0_f64, 0);
    let samples = 500;
    for _ in 0..samples {
        let (pts, truth) = random_minimal_sample(&mut rng);
        let sols = five_point_essentials(&pts);
        let sols = sols.as_slice();
        assert!(sols.len() <= MAX_SOLUTIONS);
        found += sols.iter().any(|e| dist_up_to_sign(e, &truth) < 1e-9) as usize;
        for e in sols {
            assert!((e.norm() - 1.0).abs() < 1e-12);
            worst = worst.max(essential_residual(e, &pts));
        }
        total += sols.len();
    }
    println!("five-point: true E to 1e-9 in {found} / {samples} samples, {total} solutions, worst residual {worst:.1e}");
    assert!(
        found >= samples - 2,
        "true E found in only {found} of {samples} samples"
    );
    assert!(
        worst < 1e-9,
        "a returned E violates the constraints by {worst:e}"
    );
}

#[test]
fn cheirality_checks_accept_the_true_pose_only() {
    use rand::SeedableRng;
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for _ in 0..200 {
        let (pts, truth) = random_minimal_sample(&mut rng);
        assert!(oriented_epipolar(&truth, &pts));
        // Of the four decompositions of the true E, only the true pose (which the
        // sample's generator used) puts all five points in front.
        let poses = decompose_essential(&truth).unwrap();
        let all_in_front: Vec<bool> = poses
            .iter()
            .map(|p| pts.iter().all(|c| in_front(p, c)))
            .collect();
        assert_eq!(all_in_front.iter().filter(|&&b| b).count(), 1);
    }
    // Robust estimation with the cheirality option still recovers the pose.
    let c = robust_cases()
        .into_iter()
        .find(|c| c.outlier_share > 0.4)
        .expect("a case");
    let opts = RobustOptions {
        cheirality: true,
        ..Default::default()
    };
    let est = robust_essential(&c.corr, Guidance::default(), &opts).unwrap();
    assert!(degrees(pose_error(&est.pose.pose, &c.gt)) < 1.0);
}

#[test]
fn a_prior_of_ones_is_no_prior() {
    // Weight 1 on every term is the plain MSAC score, so every decision is the same.
    let cases = robust_cases();
    let c = cases
        .iter()
        .find(|c| c.outlier_share > 0.4)
        .expect("a case");
    let opts = RobustOptions::default();
    let ones = vec![1.0; c.corr.len()];
    assert_eq!(
        robust_essential(
            &c.corr,
            Guidance::default().with_inlier_probability(&ones),
            &opts
        )
        .unwrap(),
        robust_essential(&c.corr, Guidance::default(), &opts).unwrap()
    );
}

#[test]
fn a_bad_prior_is_an_error_naming_it() {
    let cases = robust_cases();
    let corr = &cases[0].corr;
    let opts = RobustOptions::default();
    let with = |p: &[f64], o: &RobustOptions| {
        robust_essential(corr, Guidance::default().with_inlier_probability(p), o)
            .expect_err("must be an error")
    };
    let mut p = vec![0.5; corr.len()];
    assert_eq!(
        with(&p[1..], &opts),
        GeometryError::LengthMismatch {
            what: "inlier_probability",
            expected: corr.len(),
            got: corr.len() - 1
        }
    );
    p[7] = f64::NAN;
    assert_eq!(
        with(&p, &opts),
        GeometryError::NonFinite {
            array: "inlier_probability",
            index: 7
        }
    );
    p[7] = 1.5;
    assert_eq!(
        with(&p, &opts),
        GeometryError::NotAProbability {
            index: 7,
            value: 1.5
        }
    );
    p[7] = 0.5;
    let floor = RobustOptions {
        prior_floor: 1.5,
        ..opts
    };
    assert_eq!(
        with(&p, &floor),
        GeometryError::InvalidOption {
            what: "prior_floor",
            value: 1.5
        }
    );
}

/// Noise-free correspondences of one pose, then uniform outliers in `[-1, 1]^4`, and
/// the pose's unit-norm E.
fn scene_with_outliers(
    inliers: usize,
    outliers: usize,
    seed: u64,
) -> (Vec<Correspondence>, Matrix3<f64>) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut unit = || rng.random_range(-1.0..1.0);
    let r = nalgebra::Rotation3::new(Vector3::new(0.1, -0.2, 0.05)).into_inner();
    let t = Vector3::new(1.0, 0.2, 0.1).normalize();
    let mut corr = Vec::new();
    while corr.len() < inliers {
        let x = Vector3::new(unit(), unit(), 1.0) * (6.0 + 4.0 * unit());
        let y = r * x + t;
        if y[2] > 0.5 {
            corr.push([x[0] / x[2], x[1] / x[2], y[0] / y[2], y[1] / y[2]]);
        }
    }
    corr.extend((0..outliers).map(|_| [unit(), unit(), unit(), unit()]));
    let e = t.cross_matrix() * r;
    (corr, e / e.norm())
}

#[test]
fn without_sprt_every_candidate_is_scored_and_the_plain_bound_stops_the_search() {
    // 150 exact inliers among 300: the winner has every inlier (and the rare outlier that
    // falls within the threshold), and without the SPRT the search stops where the field's
    // bound says, log(1 - p) / log(1 - w^5) samples (Fischler & Bolles), computed here
    // from the winner's own inlier share. With the test on, the bound allows for the good
    // models it may reject, so it is never lower.
    let (corr, truth) = scene_with_outliers(150, 150, 7);
    let base = RobustOptions {
        min_iterations: 1,
        sprt: SprtPolicy::Always,
        ..RobustOptions::default()
    };
    let plain = RobustOptions {
        sprt: SprtPolicy::Never,
        ..base
    };
    for seed in 0..4 {
        let off = robust_essential(&corr, Guidance::default(), &RobustOptions { seed, ..plain })
            .expect("estimate without SPRT");
        let on = robust_essential(&corr, Guidance::default(), &RobustOptions { seed, ..base })
            .expect("estimate with SPRT");
        for est in [&off, &on] {
            assert!(
                dist_up_to_sign(&est.essential, &truth) < 1e-6,
                "seed {seed}: E off"
            );
            assert!(
                est.num_inliers >= 150,
                "seed {seed}: {} inliers",
                est.num_inliers
            );
        }
        let w = off.num_inliers as f64 / corr.len() as f64;
        let bound = ((1.0f64 - 0.9999).ln() / (1.0 - w.powi(5)).ln()).round() as usize;
        assert_eq!(off.iterations, bound, "seed {seed}: w = {w}");
        assert!(
            on.iterations >= bound,
            "seed {seed}: {} < {bound}",
            on.iterations
        );
    }
}

#[test]
fn by_default_only_a_guided_search_runs_the_sprt() {
    // The default policy is `Never` without an order and `Always` with one: the whole
    // estimate equals that policy's, bit for bit, and differs from the other's (the
    // SPRT's allowance for rejected good models changes the stopping bound).
    let (corr, _) = scene_with_outliers(150, 150, 11);
    let order: Vec<f64> = (0..corr.len())
        .map(|i| if i < 150 { 1.0 } else { 0.0 } + 0.01 * ((i * 37) % 101) as f64)
        .collect();
    let opts = |sprt| RobustOptions {
        min_iterations: 1,
        sprt,
        ..RobustOptions::default()
    };
    assert_eq!(RobustOptions::default().sprt, SprtPolicy::Guided);
    assert_eq!(RobustOptions::fundamental().sprt, SprtPolicy::Always);
    assert_eq!(RobustOptions::fundamental().selection_factor, 1.0);
    for (guidance, runs) in [
        (Guidance::default(), SprtPolicy::Never),
        (Guidance::order(&order), SprtPolicy::Always),
    ] {
        let guided = guidance.order.is_some();
        let estimate =
            |policy| robust_essential(&corr, guidance, &opts(policy)).expect("robust estimate");
        let (default, always, never) = (
            estimate(SprtPolicy::Guided),
            estimate(SprtPolicy::Always),
            estimate(SprtPolicy::Never),
        );
        assert_ne!(always, never, "guided {guided}: the policy changes nothing");
        let expected = if runs == SprtPolicy::Always {
            &always
        } else {
            &never
        };
        assert_eq!(
            &default, expected,
            "guided {guided}: the default is not {runs:?}"
        );
        assert!(SprtPolicy::Guided.applies(guided) == (runs == SprtPolicy::Always));
    }
    for policy in SprtPolicy::ALL {
        assert_eq!(SprtPolicy::from_name(policy.name()), Some(policy));
    }
    assert_eq!(SprtPolicy::from_name("sometimes"), None);
}
