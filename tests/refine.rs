//! Levenberg-Marquardt refinement of a relative pose ([`refine_pose`]) against
//! closed-form truth: noise-free scenes whose true pose has zero Sampson residuals.

use gctnet::geometry::{
    pose_error, refine_pose, sampson_distance, Correspondence, GeometryError, Loss, Pose,
    RefineOptions,
};
use nalgebra::{Rotation3, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

mod scene;
use scene::scene;

fn random_pose(rng: &mut StdRng) -> Pose {
    let axis = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    );
    let t = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    );
    Pose {
        r: Rotation3::new(axis * 0.4).into_inner(),
        t: t.normalize(),
    }
}

/// `pose` turned by about `deg` degrees and its translation tilted by about as much.
fn perturb(rng: &mut StdRng, pose: &Pose, deg: f64) -> Pose {
    let a = deg.to_radians();
    let w = Vector3::new(
        rng.random_range(-a..a),
        rng.random_range(-a..a),
        rng.random_range(-a..a),
    );
    let dt = Vector3::new(
        rng.random_range(-a..a),
        rng.random_range(-a..a),
        rng.random_range(-a..a),
    );
    Pose {
        r: pose.r * Rotation3::new(w).into_inner(),
        t: (pose.t + dt).normalize(),
    }
}

fn degrees(est: &Pose, gt: &Pose) -> f64 {
    let (q, t) = pose_error(est, gt);
    q.max(t).to_degrees()
}

fn robust_cost(corr: &[Correspondence], pose: &Pose, loss: Loss) -> f64 {
    let opts = RefineOptions::new(loss).with_max_iterations(0);
    refine_pose(corr, None, pose, &opts).unwrap().cost
}

#[test]
fn returns_the_true_pose_from_a_perturbed_one_on_noise_free_inliers() {
    let mut rng = StdRng::seed_from_u64(7);
    for case in 0..20 {
        let gt = random_pose(&mut rng);
        let corr = scene(&mut rng, &gt, 60, 0.0);
        let start = perturb(&mut rng, &gt, 3.0);
        for loss in [
            Loss::Squared,
            Loss::Cauchy { scale: 1e-3 },
            Loss::Truncated { scale: 0.05 },
        ] {
            let refined = refine_pose(&corr, None, &start, &RefineOptions::new(loss)).unwrap();
            let r_err = (refined.pose.r - gt.r).amax();
            let t_err = (refined.pose.t - gt.t).amax();
            assert!(
                r_err < 1e-9 && t_err < 1e-9,
                "case {case}, {loss:?}: |R - R_gt| = {r_err:e}, |t - t_gt| = {t_err:e} after {} iterations",
                refined.iterations
            );
            assert!(refined.cost < 1e-20 && refined.cost <= refined.initial_cost);
        }
    }
}

#[test]
fn lowers_the_robust_cost_on_noisy_correspondences_with_outliers() {
    let mut rng = StdRng::seed_from_u64(8);
    let mut worst = 0.0f64;
    for _ in 0..20 {
        let gt = random_pose(&mut rng);
        let mut corr = scene(&mut rng, &gt, 200, 1e-3);
        // 30 % outliers: random points in both images.
        for p in corr.iter_mut().take(60) {
            *p = std::array::from_fn(|_| rng.random_range(-0.6..0.6));
        }
        // The truncated loss sees only residuals below its scale, so it starts nearer
        // (as local optimisation does, from a model that already has inliers).
        for (loss, deg) in [
            (Loss::Cauchy { scale: 1e-3 }, 1.0),
            (Loss::Truncated { scale: 3e-3 }, 0.1),
        ] {
            let start = perturb(&mut rng, &gt, deg);
            let refined = refine_pose(&corr, None, &start, &RefineOptions::new(loss)).unwrap();
            assert!(
                refined.cost < refined.initial_cost,
                "{loss:?}: {} -> {}",
                refined.initial_cost,
                refined.cost
            );
            assert!((robust_cost(&corr, &refined.pose, loss) - refined.cost).abs() < 1e-12);
            assert!((robust_cost(&corr, &start, loss) - refined.initial_cost).abs() < 1e-12);
            worst = worst.max(degrees(&refined.pose, &gt));
        }
    }
    // At this noise (1e-3 on coordinates within +-0.6: a pixel at f = 1000) the
    // least-squares pose itself lies 0.03-0.45 degrees from the truth on these scenes;
    // the refinements land within that, whether they start 1 or 0.1 degree away.
    assert!(worst < 0.6, "{worst:.3} degrees from the truth");
}

#[test]
fn leaves_a_pose_with_zero_residuals_where_it_is() {
    let mut rng = StdRng::seed_from_u64(9);
    // Exactly representable image points of a sideways motion, so that the true pose's
    // residuals are exactly zero: X2 = X1 + t, t = (1, 0, 0).
    let gt = Pose {
        r: nalgebra::Matrix3::identity(),
        t: Vector3::new(1.0, 0.0, 0.0),
    };
    let corr: Vec<Correspondence> = (0..30)
        .map(|_| {
            let (x, y) = (
                rng.random_range(-4i32..4) as f64 * 0.125,
                rng.random_range(-4i32..4) as f64 * 0.125,
            );
            // Depth 2: x2 = x1 + 0.5, y2 = y1.
            [x, y, x + 0.5, y]
        })
        .collect();
    assert!(sampson_distance(&corr, &gt.essential())
        .iter()
        .all(|&d| d == 0.0));
    for loss in [Loss::Squared, Loss::Cauchy { scale: 1e-3 }] {
        let refined = refine_pose(&corr, None, &gt, &RefineOptions::new(loss)).unwrap();
        assert_eq!(refined.pose, gt, "{loss:?}");
        assert_eq!(refined.cost, 0.0);
    }
}

#[test]
fn forward_motion_with_points_at_the_epipoles_stays_finite() {
    let mut rng = StdRng::seed_from_u64(10);
    // Translation along the optical axis: the epipoles are the image centres, where the
    // Sampson residual's denominator vanishes.
    let gt = Pose {
        r: Rotation3::new(Vector3::new(0.0, 0.01, 0.0)).into_inner(),
        t: Vector3::new(0.0, 0.0, 1.0),
    };
    let mut corr = scene(&mut rng, &gt, 40, 1e-4);
    // The epipoles: camera 2's centre, -R^T t, seen by camera 1; camera 1's, t, by
    // camera 2 (the image centre). The pair of them, several times, and a point very near.
    let c2 = gt.r.transpose() * -gt.t;
    let e1 = [c2[0] / c2[2], c2[1] / c2[2]];
    corr.extend([[e1[0], e1[1], 0.0, 0.0]; 3]);
    corr.push([e1[0] + 1e-9, e1[1], 1e-9, 0.0]);
    let start = perturb(&mut rng, &gt, 2.0);
    let refined = refine_pose(&corr, None, &start, &RefineOptions::new(Loss::Squared)).unwrap();
    assert!(refined.cost.is_finite() && refined.cost <= refined.initial_cost);
    assert!(refined
        .pose
        .r
        .iter()
        .chain(refined.pose.t.iter())
        .all(|v| v.is_finite()));
    assert!(
        degrees(&refined.pose, &gt) < 1.0,
        "{}",
        degrees(&refined.pose, &gt)
    );
}

#[test]
fn few_points_and_bad_input_are_errors() {
    let mut rng = StdRng::seed_from_u64(11);
    let gt = random_pose(&mut rng);
    let corr = scene(&mut rng, &gt, 8, 0.0);
    let opts = RefineOptions::default();
    assert_eq!(
        refine_pose(&corr[..4], None, &gt, &opts),
        Err(GeometryError::TooFewPoints { needed: 5, got: 4 })
    );
    // Five points: determined, and the truth stays put.
    let five = refine_pose(&corr[..5], None, &perturb(&mut rng, &gt, 0.5), &opts).unwrap();
    assert!(five.cost.is_finite() && five.pose.t.iter().all(|v| v.is_finite()));
    let mut nan = corr.clone();
    nan[3][2] = f64::NAN;
    assert!(matches!(
        refine_pose(&nan, None, &gt, &opts),
        Err(GeometryError::NonFinite { index: 3, .. })
    ));
    assert!(matches!(
        refine_pose(&corr, Some(&[1.0; 3]), &gt, &opts),
        Err(GeometryError::LengthMismatch { got: 3, .. })
    ));
    let mut w = vec![1.0; corr.len()];
    w[2] = -1.0;
    assert!(matches!(
        refine_pose(&corr, Some(&w), &gt, &opts),
        Err(GeometryError::NegativeWeight { index: 2, .. })
    ));
    for scale in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            refine_pose(
                &corr,
                None,
                &gt,
                &RefineOptions::new(Loss::Cauchy { scale })
            ),
            Err(GeometryError::InvalidOption {
                what: "loss scale",
                ..
            })
        ));
    }
    let zero_t = Pose {
        t: Vector3::zeros(),
        ..gt
    };
    assert!(matches!(
        refine_pose(&corr, None, &zero_t, &opts),
        Err(GeometryError::Degenerate { .. })
    ));
    let not_rotation = Pose {
        r: gt.r * 2.0,
        ..gt
    };
    assert!(matches!(
        refine_pose(&corr, None, &not_rotation, &opts),
        Err(GeometryError::Degenerate { .. })
    ));
}

#[test]
fn zero_weight_is_the_same_as_leaving_the_correspondence_out() {
    let mut rng = StdRng::seed_from_u64(12);
    let gt = random_pose(&mut rng);
    let mut corr = scene(&mut rng, &gt, 50, 5e-4);
    corr[0] = [0.3, -0.2, -0.4, 0.1];
    corr[1] = [-0.1, 0.5, 0.2, 0.2];
    let start = perturb(&mut rng, &gt, 1.0);
    let mut w = vec![1.0; corr.len()];
    w[0] = 0.0;
    w[1] = 0.0;
    let opts = RefineOptions::new(Loss::Squared);
    let weighted = refine_pose(&corr, Some(&w), &start, &opts).unwrap();
    let subset = refine_pose(&corr[2..], None, &start, &opts).unwrap();
    assert!((weighted.pose.r - subset.pose.r).amax() < 1e-12);
    assert!((weighted.pose.t - subset.pose.t).amax() < 1e-12);
    assert!((weighted.cost - subset.cost).abs() < 1e-18);
}
