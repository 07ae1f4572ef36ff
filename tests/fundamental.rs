//! Fundamental-matrix mode around the network (docs/architecture.md, "Fundamental-matrix
//! mode"): the input transform from pixels and the un-normalisation of `F_n`, held
//! against what each must satisfy (the normalised frames' centroid and spread, the
//! epipolar constraint of a known F), and every input that cannot be normalised refused
//! by a typed error instead of a panic or a NaN. The parity with the reference is
//! `parity_f64.rs`'s.

use gctnet::geometry::Correspondence;
use gctnet::model::{normalise_pixel_pairs, unnormalise_fundamental, ImageTransforms};
use gctnet::nalgebra::{Matrix3, Rotation3, Vector3};
use gctnet::{Error, GeometryStage, InputError};

/// Pixel correspondences of a rigid scene seen by two cameras of a 640x480 pair, and its
/// fundamental matrix `K2^-T [t]x R K1^-1`.
fn scene(n: usize) -> (Vec<Correspondence>, Matrix3<f64>) {
    let k1 = Matrix3::new(610.0, 0.0, 322.0, 0.0, 605.0, 236.0, 0.0, 0.0, 1.0);
    let k2 = Matrix3::new(840.0, 0.0, 315.0, 0.0, 850.0, 244.0, 0.0, 0.0, 1.0);
    let r = Rotation3::from_euler_angles(0.05, -0.12, 0.03).into_inner();
    let t = Vector3::new(0.8, 0.1, -0.2);
    let pixels = (0..n)
        .map(|i| {
            // A deterministic spread of points 4-7 units in front of camera 1.
            let a = i as f64;
            let p = Vector3::new(
                ((a * 0.618).fract() - 0.5) * 4.0,
                ((a * 0.382 + 0.1).fract() - 0.5) * 3.0,
                4.0 + (a * 0.7549).fract() * 3.0,
            );
            let x1 = k1 * p;
            let x2 = k2 * (r * p + t);
            [x1.x / x1.z, x1.y / x1.z, x2.x / x2.z, x2.y / x2.z]
        })
        .collect();
    let tx = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
    let f = k2.try_inverse().unwrap().transpose() * tx * r * k1.try_inverse().unwrap();
    (pixels, f / f.norm())
}

#[test]
fn normalised_frames_have_the_centroid_at_the_origin_and_mean_distance_sqrt2() {
    let (pixels, _) = scene(200);
    let out = normalise_pixel_pairs(&[pixels.as_slice()]).expect("normalises");
    let pair = &out[0];
    assert_eq!(pair.correspondences.len(), pixels.len());
    for offset in [0, 2] {
        let n = pixels.len() as f64;
        let (mx, my) = pair.correspondences.iter().fold((0.0, 0.0), |(a, b), c| {
            (a + c[offset] / n, b + c[offset + 1] / n)
        });
        let spread = pair
            .correspondences
            .iter()
            .map(|c| (c[offset] - mx).hypot(c[offset + 1] - my))
            .sum::<f64>()
            / n;
        assert!(
            mx.abs() < 1e-14 && my.abs() < 1e-14,
            "centroid ({mx}, {my})"
        );
        assert!(
            (spread - std::f64::consts::SQRT_2).abs() < 1e-14,
            "{spread}"
        );
    }
    // Each normalised point is its transform applied to the pixel point.
    let ImageTransforms { t1, t2 } = pair.transforms;
    for (c, p) in pair.correspondences.iter().zip(&pixels) {
        let a = t1 * Vector3::new(p[0], p[1], 1.0);
        let b = t2 * Vector3::new(p[2], p[3], 1.0);
        for (got, want) in c.iter().zip([a.x, a.y, b.x, b.y]) {
            assert!((got - want).abs() < 1e-13, "{got} vs {want}");
        }
    }
}

#[test]
fn the_normalised_fundamental_matrix_goes_back_to_the_pixel_one() {
    let (pixels, f) = scene(64);
    let pair = &normalise_pixel_pairs(&[pixels.as_slice()]).expect("normalises")[0];
    let ImageTransforms { t1, t2 } = pair.transforms;
    // The F of the normalised frames, as a network trained in this mode estimates it:
    // x2'^T F_n x1' = 0 with x' = T x, so F_n = T2^-T F T1^-1 (any scale, either sign).
    let f_n = t2.try_inverse().unwrap().transpose() * f * t1.try_inverse().unwrap();
    for (c, _) in pair.correspondences.iter().zip(0..8) {
        let r = Vector3::new(c[2], c[3], 1.0).dot(&(f_n * Vector3::new(c[0], c[1], 1.0)));
        assert!(r.abs() < 1e-12 * f_n.norm(), "residual {r}");
    }
    for scale in [1.0 / f_n.norm(), -3.0 / f_n.norm()] {
        let back = unnormalise_fundamental(&[Some(f_n * scale), None], &[pair.transforms; 2])
            .expect("un-normalises");
        assert!(back[1].is_none(), "a pair without F_n stays without F");
        let back = back[0].expect("F");
        assert!((back.norm() - 1.0).abs() < 1e-15);
        // The sign is F_n's.
        let want = f * scale.signum();
        assert!((back - want).abs().max() < 1e-12, "{back} vs {want}");
        for p in &pixels {
            let r = Vector3::new(p[2], p[3], 1.0).dot(&(back * Vector3::new(p[0], p[1], 1.0)));
            assert!(r.abs() < 1e-12, "pixel residual {r}");
        }
    }
}

#[test]
fn pixels_that_cannot_be_normalised_are_typed_errors_naming_the_pair() {
    let (good, _) = scene(16);
    let with = |edit: &dyn Fn(&mut Vec<Correspondence>)| {
        let mut bad = good.clone();
        edit(&mut bad);
        normalise_pixel_pairs(&[good.clone(), bad]).unwrap_err()
    };
    let err = with(&|b| b[5][2] = f64::NAN);
    assert!(
        matches!(err, Error::Input(InputError::NonFinite { pair: 1, index: 5, value }) if value.is_nan()),
        "{err:?}"
    );
    let err = with(&|b| b[3][1] = f64::NEG_INFINITY);
    assert!(
        matches!(
            err,
            Error::Input(InputError::NonFinite {
                pair: 1,
                index: 3,
                ..
            })
        ),
        "{err:?}"
    );
    // Every point of image 2 the same: no scale.
    let err = with(&|b| b.iter_mut().for_each(|c| [c[2], c[3]] = [100.0, 200.0]));
    let msg = err.to_string();
    assert!(
        matches!(&err, Error::Input(InputError::Degenerate { pair: 1, .. }))
            && msg.contains("image 2")
            && msg.contains("same point"),
        "{msg}"
    );
    // Distinct points with a subnormal spread: sqrt(2) / spread overflows.
    let err = with(&|b| {
        for (i, c) in b.iter_mut().enumerate() {
            [c[0], c[1]] = [(i as f64) * 5e-324, 0.0];
        }
    });
    let msg = err.to_string();
    assert!(
        matches!(&err, Error::Input(InputError::Degenerate { pair: 1, .. }))
            && msg.contains("image 1")
            && msg.contains("spread too little"),
        "{msg}"
    );
    // Offsets below the coordinates' resolution leave one point.
    let err = with(&|b| {
        for (i, c) in b.iter_mut().enumerate() {
            [c[0], c[1]] = [5.0 + (i as f64) * 1e-310, 5.0];
        }
    });
    assert!(
        matches!(&err, Error::Input(InputError::Degenerate { pair: 1, .. })),
        "{err:?}"
    );
    // Points far out but resolvable normalise like any others.
    let far: Vec<Correspondence> = good
        .iter()
        .map(|c| [c[0] * 1e290, c[1] * 1e290, c[2], c[3]])
        .collect();
    let pair = &normalise_pixel_pairs(&[far]).expect("normalises")[0];
    assert!(pair.correspondences.iter().flatten().all(|v| v.is_finite()));
    let err = normalise_pixel_pairs(&[Vec::<Correspondence>::new()]).unwrap_err();
    assert!(
        matches!(&err, Error::Input(InputError::Degenerate { pair: 0, .. })),
        "{err:?}"
    );
    assert!(normalise_pixel_pairs::<Vec<Correspondence>>(&[])
        .expect("no pairs")
        .is_empty());
}

#[test]
fn an_fn_that_cannot_be_unnormalised_is_a_typed_error_naming_the_pair() {
    let (pixels, _) = scene(16);
    let t = normalise_pixel_pairs(&[pixels.as_slice()]).expect("normalises")[0].transforms;
    let unit = Some(Matrix3::identity() / 3f64.sqrt());
    let stage_of = |err: &Error| match err {
        Error::Geometry {
            pair,
            stage: GeometryStage::Unnormalisation,
            source,
        } => (*pair, source.to_string()),
        other => panic!("{other:?}"),
    };
    let mut nan = Matrix3::identity();
    nan[(1, 2)] = f64::NAN;
    let err = unnormalise_fundamental(&[unit, Some(nan)], &[t, t]).unwrap_err();
    assert_eq!(
        stage_of(&err),
        (1, "non-finite value in F_n at index 5".into())
    );
    let err = unnormalise_fundamental(&[Some(Matrix3::zeros())], &[t]).unwrap_err();
    assert!(stage_of(&err).1.contains("no direction"), "{err}");
    let huge = ImageTransforms {
        t1: t.t1 * 1e200,
        t2: t.t2 * 1e200,
    };
    let err = unnormalise_fundamental(&[unit], &[huge]).unwrap_err();
    assert!(stage_of(&err).1.contains("no direction"), "{err}");
    let mut bad_t = t;
    bad_t.t2[(0, 0)] = f64::INFINITY;
    let err = unnormalise_fundamental(&[unit], &[bad_t]).unwrap_err();
    assert_eq!(
        stage_of(&err),
        (0, "non-finite value in T2 at index 0".into())
    );
    let err = unnormalise_fundamental(&[unit, unit], &[t]).unwrap_err();
    assert_eq!(stage_of(&err).0, 1);
    assert!(
        err.to_string()
            .contains("transforms has 1 entries, expected 2"),
        "{err}"
    );
}
