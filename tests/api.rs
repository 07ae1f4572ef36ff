//! The library API: limits on N, batch independence, the input forms a matcher has, and
//! sharing one pruner across threads.

mod common;

use std::sync::Arc;

use gctnet::geometry::Intrinsics;
use gctnet::model::Bf16Kernel;
use gctnet::nalgebra::Point2;
use gctnet::{Error, Guidance, InputError, PoseFrom, Precision, Pruner, RobustOptions, Weights};

fn fixture() -> Weights {
    Weights::open(common::fixture("gctnet-random.safetensors")).expect("fixture")
}

/// The random-weight fixture with the network's own pose: these tests are about the
/// network's outputs, which the robust stage would only slow down.
fn pruner(precision: Precision) -> Pruner {
    Pruner::builder()
        .weights(fixture())
        .precision(precision)
        .pose(PoseFrom::Evaluation)
        .build()
        .expect("builds")
}

/// Correspondences from the f64 golden input (a synthetic two-view scene), pair `b`.
fn scene(b: usize, n: usize) -> Vec<[f64; 4]> {
    let x = common::Golden::new("f64", "b2_n256").array("x").to_f64();
    x[b * 256 * 4..(b * 256 + n) * 4]
        .chunks_exact(4)
        .map(|r| [r[0], r[1], r[2], r[3]])
        .collect()
}

#[test]
fn minimum_number_of_points() {
    let p = pruner(Precision::F32);
    assert_eq!(p.min_points(), 32);
    p.prune(&scene(0, 32)).expect("32 points run");
    match p.prune(&scene(0, 31)) {
        Err(Error::Input(InputError::TooFewPoints {
            got: 31,
            min: 32,
            architecture: "GCT-Net",
        })) => {}
        other => panic!("expected TooFewPoints, got {other:?}"),
    }
}

#[test]
fn pairs_in_a_batch_do_not_mix() {
    let p = pruner(Precision::F64);
    let pairs = vec![scene(0, 200), scene(1, 200), scene(0, 200)];
    let batch = p.prune_batch(&pairs).expect("batch");
    for (i, pair) in pairs.iter().enumerate() {
        let alone = p.prune(pair).expect("alone");
        let err = common::rel_err(&batch[i].network.logits[3], &alone.network.logits[3]);
        assert!(
            err < 1e-12,
            "pair {i}: batched differs from alone by {err:e}"
        );
        assert_eq!(batch[i].network.keep, alone.network.keep);
        let (e_batch, e_alone) = (batch[i].essential().unwrap(), alone.essential().unwrap());
        assert!((e_batch - e_alone).norm() < 1e-12);
    }
    let err = p.prune_batch(&[scene(0, 100), scene(0, 99)]).unwrap_err();
    assert!(
        matches!(
            err,
            Error::Input(InputError::UnequalPairs {
                pair: 1,
                matches: 99,
                first: 100
            })
        ),
        "{err:?}"
    );
    assert!(
        err.to_string()
            .contains("pair 1 has 99 matches but pair 0 has 100"),
        "{err}"
    );
}

#[test]
fn every_input_form_gives_the_same_result() {
    let p = pruner(Precision::F64);
    let corr = scene(0, 128);
    let base = p.prune(&corr).expect("rows");
    let p1: Vec<Point2<f64>> = corr.iter().map(|c| Point2::new(c[0], c[1])).collect();
    let p2: Vec<Point2<f64>> = corr.iter().map(|c| Point2::new(c[2], c[3])).collect();
    let from_points = p.prune(&(p1.as_slice(), p2.as_slice())).expect("points");
    assert_eq!(from_points.network.logits, base.network.logits);
    let a1: Vec<[f64; 2]> = corr.iter().map(|c| [c[0], c[1]]).collect();
    let a2: Vec<[f64; 2]> = corr.iter().map(|c| [c[2], c[3]]).collect();
    let from_arrays = p.prune(&(a1.as_slice(), a2.as_slice())).expect("arrays");
    assert_eq!(from_arrays.network.logits, base.network.logits);

    // Pixels: map through K and back.
    let k1 = Intrinsics::new(800.0, 810.0, 320.0, 240.0);
    let k2 = Intrinsics::new(900.0, 905.0, 330.0, 250.0);
    let px: Vec<[f64; 4]> = corr
        .iter()
        .map(|c| {
            let (a, b) = (k1.denormalize([c[0], c[1]]), k2.denormalize([c[2], c[3]]));
            [a[0], a[1], b[0], b[1]]
        })
        .collect();
    let from_px = p.prune_pixels(&px, &k1, &k2).expect("pixels");
    let w0 = |p: &gctnet::Pruned| p.network.w0().expect("GCT-Net").to_vec();
    assert!(common::rel_err(&w0(&from_px), &w0(&base)) < 1e-9);

    let mismatched = p.prune(&(p1.as_slice(), &p2[..100]));
    assert!(
        matches!(
            mismatched,
            Err(Error::Input(InputError::UnpairedPoints {
                image1: 128,
                image2: 100
            }))
        ),
        "{mismatched:?}"
    );
    let f32_rows: Vec<[f32; 4]> = corr.iter().map(|c| c.map(|v| v as f32)).collect();
    pruner(Precision::F32).prune(&f32_rows).expect("f32 rows");
}

#[test]
fn one_pruner_serves_many_threads() {
    let p = Arc::new(pruner(Precision::F32));
    let corr = scene(1, 256);
    let want = p.prune(&corr).expect("runs").essential();
    let handles: Vec<_> = (0..3)
        .map(|_| {
            let (p, corr) = (p.clone(), corr.clone());
            std::thread::spawn(move || p.prune(&corr).expect("runs").essential())
        })
        .collect();
    for h in handles {
        assert_eq!(h.join().expect("thread"), want);
    }
}

#[test]
fn non_finite_input_is_named() {
    let p = pruner(Precision::F32);
    let mut corr = scene(0, 64);
    corr[17][2] = f64::INFINITY;
    let err = p.prune(&corr).unwrap_err();
    assert_eq!(
        err.to_string(),
        "correspondence 17 of pair 0 holds a non-finite value (inf)"
    );
}

#[test]
fn an_empty_batch_is_an_error() {
    let p = pruner(Precision::F32);
    assert!(matches!(
        p.prune_batch(&[]),
        Err(Error::Input(InputError::EmptyBatch))
    ));
    use gctnet::candle_core::{DType, Device, Tensor};
    let x = Tensor::zeros((0, 64, 4), DType::F32, &Device::Cpu).unwrap();
    let err = p.forward(&x).unwrap_err();
    assert_eq!(err.to_string(), "the batch holds no pairs (B = 0)");
}

#[test]
fn values_beyond_f32_are_named_in_f32_only() {
    let mut corr = scene(1, 64);
    corr[9][3] = -2e39;
    let err = pruner(Precision::F32).prune(&corr).unwrap_err();
    assert!(
        matches!(err, Error::Input(InputError::OutOfF32Range { pair: 0, index: 9, value }) if value == -2e39),
        "{err:?}"
    );
    // In f64 the value is representable, and far outside the normalised range.
    let err = pruner(Precision::F64).prune(&corr).unwrap_err();
    assert!(
        matches!(
            err,
            Error::Input(InputError::NotNormalised {
                pair: 0,
                index: 9,
                ..
            })
        ),
        "{err:?}"
    );
}

#[test]
fn pixel_coordinates_are_refused_and_normalised_ones_at_the_limit_pass() {
    let p = pruner(Precision::F64);
    let k = Intrinsics::new(700.0, 700.0, 320.0, 240.0);
    let corr = scene(0, 128);
    let px: Vec<[f64; 4]> = corr
        .iter()
        .map(|c| {
            let (a, b) = (k.denormalize([c[0], c[1]]), k.denormalize([c[2], c[3]]));
            [a[0], a[1], b[0], b[1]]
        })
        .collect();
    let max = px.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    let err = p.prune(&px).unwrap_err();
    match &err {
        Error::Input(InputError::NotNormalised {
            pair: 0,
            index,
            value,
        }) => {
            assert_eq!(value.abs(), max);
            assert!(px[*index].contains(value));
        }
        other => panic!("{other:?}"),
    }
    assert!(
        err.to_string()
            .contains("these look like pixel coordinates"),
        "{err}"
    );
    p.prune_pixels(&px, &k, &k).expect("with the intrinsics");
    // A ray 89 degrees off the axis (|x| = 57) is unusual but normalised: accepted.
    let mut wide = corr.clone();
    wide[3][0] = 57.0;
    p.prune(&wide).expect("a wide-angle coordinate");
}

#[test]
fn degenerate_pairs_are_named() {
    let p = pruner(Precision::F32);
    let same = vec![[0.25, -0.5, 0.1, 0.3]; 200];
    let err = p.prune_batch(&[scene(0, 200), same]).unwrap_err();
    assert!(
        matches!(&err, Error::Input(InputError::Degenerate { pair: 1, .. })),
        "{err:?}"
    );
    assert_eq!(
        err.to_string(),
        "pair 1 is degenerate: every point of image 1 is the same point (0.25, -0.5)"
    );
    // Image 2 on a line through the origin at an angle: collinear, not axis-aligned.
    let mut line = scene(0, 200);
    for r in &mut line {
        r[3] = -0.7 * r[2];
    }
    let err = p.prune(&line).unwrap_err();
    assert_eq!(
        err.to_string(),
        "pair 0 is degenerate: the points of image 2 lie on one line, which leaves E undetermined"
    );
    // Eight distinct points, each repeated, are enough.
    let eight: Vec<[f64; 4]> = (0..200).map(|i| scene(0, 8)[i % 8]).collect();
    p.prune(&eight).expect("8 distinct points");
}

#[test]
fn backends_are_selected_by_name_and_agree() {
    use gctnet::Backend;
    for name in ["candle", "candle:cpu"] {
        let b: Backend = name.parse().expect("candle on the CPU");
        assert!(matches!(b, Backend::Candle(_)), "{name}");
    }
    for name in ["fused", "fused:cpu"] {
        assert!(matches!(name.parse(), Ok(Backend::Fused)), "{name}");
    }
    let build = |backend: Backend| {
        Pruner::builder()
            .weights(fixture())
            .precision(Precision::F64)
            .backend(backend)
            .pose(PoseFrom::Evaluation)
            .build()
    };
    let fused = build(Backend::Fused).expect("fused");
    let graph = build("candle".parse().unwrap()).expect("candle");
    let corr = scene(0, 200);
    let (a, b) = (
        fused.prune(&corr).expect("fused"),
        graph.prune(&corr).expect("candle"),
    );
    assert_eq!(a.network.keep, b.network.keep);
    assert!(common::rel_err(&b.network.logits[3], &a.network.logits[3]) < 1e-9);

    let message = |name: &str| name.parse::<Backend>().expect_err("must fail").to_string();
    assert!(message("fused:cuda").contains("CPU only"));
    assert!(message("candle:tpu").contains("unknown device"));
    assert!(message("candle:cuda:x").contains("cuda:N"));
    assert!(matches!(
        "other".parse::<Backend>(),
        Err(Error::UnknownName {
            what: "backend",
            ..
        })
    ));
    if !cfg!(feature = "cuda") {
        let m = message("candle:cuda:0");
        assert!(m.contains("--features cuda"), "{m}");
    }
    if !cfg!(feature = "metal") {
        let m = message("candle:metal");
        assert!(m.contains("--features metal"), "{m}");
    }
}

#[test]
fn a_pair_without_a_network_e_still_gets_the_robust_pose() {
    use gctnet::geometry::{robust_essential, GeometryError, RobustOptions};
    use gctnet::GeometryStage;
    // The head's weight logit biased to -1e4: exp(-1e4) is 0, so every eight-point
    // weight is zero and the network has no E, while its stage logits are unchanged.
    let bytes = common::rewrite_fixture(|tensors, _| {
        let bias = tensors
            .iter_mut()
            .find(|t| t.0 == "linear.bias")
            .expect("the head's bias");
        assert_eq!(
            bias.1,
            safetensors::tensor::Dtype::F32,
            "the fixture is f32"
        );
        bias.3 = [0.0f32, -1e4]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
    });
    let weights = || Weights::from_bytes(bytes.clone(), "head-rejects-all.safetensors").unwrap();
    let corr = scene(0, 256);
    let opts = RobustOptions::default();
    // The library's default pose is the robust one.
    let robust = Pruner::builder()
        .weights(weights())
        .precision(Precision::F64)
        .build()
        .expect("builds");
    assert_eq!(robust.options().pose_from, PoseFrom::Robust(opts));
    let pruned = robust
        .prune(&corr)
        .expect("a robust pose without a network E");
    let net = &pruned.network;
    assert!(net.essential.is_none() && net.epipolar_distance.is_none() && net.pose.is_none());
    assert!(net.inlier_mask.iter().all(|&m| !m));
    let est = pruned.robust.as_ref().expect("the robust estimate");
    let (order, prior) = (net.sampling_scores(), net.inlier_probabilities());
    let want = robust_essential(
        &corr,
        Guidance::order(&order).with_inlier_probability(&prior),
        &opts,
    )
    .expect("robust");
    assert_eq!(est.essential, want.essential);
    assert_eq!(pruned.essential(), Some(est.essential));
    assert_eq!(pruned.inlier_mask(), want.inlier_mask);
    assert_eq!(pruned.pose().map(|p| p.pose), Some(want.pose.pose));
    // The network's own pose has nothing to start from: an error naming the step.
    let own = Pruner::builder()
        .weights(weights())
        .precision(Precision::F64)
        .pose(PoseFrom::Evaluation)
        .build()
        .expect("builds");
    match own.prune(&corr) {
        Err(Error::Geometry {
            stage: GeometryStage::EightPoint,
            source: GeometryError::AllWeightsZero { .. },
            ..
        }) => {}
        other => panic!("expected the eight-point step's error, got {other:?}"),
    }
}

#[test]
fn the_builder_checks_its_options() {
    use gctnet::{Options, Unsupported};
    let build = |b: gctnet::PrunerBuilder| b.weights(fixture()).build().map(|_| ()).unwrap_err();
    for (bad, option) in [
        (Pruner::builder().threads(0), "threads"),
        (
            Pruner::builder().epipolar_threshold(-1.0),
            "epipolar_threshold",
        ),
        (
            Pruner::builder().epipolar_threshold(f64::NAN),
            "epipolar_threshold",
        ),
        (
            Pruner::builder().bf16_kernel(gctnet::model::Bf16Kernel::Emulated),
            "bf16_kernel",
        ),
    ] {
        match build(bad) {
            Error::InvalidOption { option: o, .. } => assert_eq!(o, option),
            other => panic!("{option}: expected InvalidOption, got {other:?}"),
        }
    }
    let mut robust = gctnet::RobustOptions::default();
    robust.sampson_threshold = 0.0;
    let err = build(Pruner::builder().pose(PoseFrom::Robust(robust)));
    assert!(
        matches!(
            err,
            Error::InvalidOption {
                option: "sampson_threshold",
                ..
            }
        ),
        "{err:?}"
    );
    let err = build(
        Pruner::builder()
            .precision(Precision::Bf16)
            .backend(gctnet::Backend::Candle(gctnet::candle_core::Device::Cpu)),
    );
    assert!(
        matches!(err, Error::Unsupported(Unsupported::Bf16OnCandle)),
        "{err:?}"
    );
    // A kernel asked for where the CPU lacks it: an error at build time, not at the first
    // forward pass. Whether the CPU has it is read here from /proc/cpuinfo, apart from the
    // library's own detection (and the variable that turns the kernel off).
    let cpu = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flag = |f: &str| cpu.split_whitespace().any(|w| w == f);
    let avx512_bf16 = flag("avx512f")
        && flag("avx512bw")
        && flag("avx512_bf16")
        && std::env::var_os("GCTNET_NO_AVX512_BF16").is_none();
    for (kernel, present) in [
        (Bf16Kernel::Amx, gctnet::model::amx_available()),
        (Bf16Kernel::Avx512Bf16, avx512_bf16),
        (Bf16Kernel::Emulated, true),
    ] {
        let built = Pruner::builder()
            .weights(fixture())
            .precision(Precision::Bf16)
            .bf16_kernel(kernel)
            .build();
        if present {
            let p = built.unwrap_or_else(|e| panic!("{kernel:?} where the CPU has it: {e}"));
            assert_eq!(p.bf16_kernel(), Some(kernel));
        } else {
            let err = built.expect_err("a kernel the CPU lacks");
            assert!(
                matches!(err, Error::Unsupported(Unsupported::Bf16KernelUnavailable { kernel: k }) if k == kernel),
                "{err:?}"
            );
            assert!(err.to_string().contains(kernel.name()), "{err}");
        }
    }
    // A missing file is named at build().
    let err = Pruner::builder()
        .weights_file("no/such/weights.safetensors")
        .build()
        .unwrap_err();
    assert!(
        err.to_string().contains("no/such/weights.safetensors"),
        "{err}"
    );
    // Options::default() is the robust pose at the training labels' threshold.
    let d = Options::default();
    assert_eq!(d.epipolar_threshold, 1e-4);
    assert!(d.pose_from.is_robust());
}

#[test]
fn precisions_parse_and_print_by_name() {
    for p in Precision::ALL {
        assert_eq!(p.name().parse::<Precision>().unwrap(), p);
        assert_eq!(p.to_string(), p.name());
    }
    assert!(matches!(
        "f16".parse::<Precision>(),
        Err(Error::UnknownName {
            what: "precision",
            ..
        })
    ));
}

#[test]
fn an_own_thread_pool_gives_the_same_result() {
    let corr = scene(1, 256);
    let global = pruner(Precision::F32);
    let own = Pruner::builder()
        .weights(fixture())
        .pose(PoseFrom::Evaluation)
        .threads(1)
        .build()
        .expect("builds");
    assert_eq!(own.threads(), Some(1));
    assert_eq!(global.threads(), None);
    let (a, b) = (global.prune(&corr).unwrap(), own.prune(&corr).unwrap());
    assert_eq!(a.network.logits, b.network.logits);
    assert_eq!(a.essential(), b.essential());
}

#[test]
fn a_matchers_scores_order_the_robust_stage_in_place_of_the_networks() {
    let robust = Pruner::builder()
        .weights(fixture())
        .pose(PoseFrom::Robust(RobustOptions::default()))
        .build()
        .expect("builds");
    let corr = scene(0, 256);
    let base = robust.prune(&corr).expect("prune");
    // The network's own order given as scores is the default guided pose.
    let same = robust
        .prune_with_scores(&corr, &base.network.sampling_scores())
        .expect("own scores");
    assert_eq!(same.essential(), base.essential());
    // Another order gives what the robust stage alone gives with it; the network's
    // outputs are those of `prune`.
    let order: Vec<f64> = (0..corr.len()).map(|i| -(i as f64)).collect();
    let guided = robust.prune_with_scores(&corr, &order).expect("scores");
    let prior = base.network.inlier_probabilities();
    let alone = gctnet::robust_essential(
        &corr,
        Guidance::order(&order).with_inlier_probability(&prior),
        &RobustOptions::default(),
    )
    .expect("robust alone");
    assert_eq!(guided.essential(), Some(alone.essential));
    assert_eq!(
        guided.robust.as_ref().map(|r| r.iterations),
        Some(alone.iterations)
    );
    assert_eq!(guided.network.logits, base.network.logits);
    match robust.prune_with_scores(&corr, &order[..10]) {
        Err(Error::Input(InputError::UnpairedScores {
            scores: 10,
            matches: 256,
        })) => {}
        other => panic!("expected UnpairedScores, got {other:?}"),
    }
    match pruner(Precision::F32).prune_with_scores(&corr, &order) {
        Err(Error::InvalidOption {
            option: "scores", ..
        }) => {}
        other => panic!("expected InvalidOption for the evaluation pose, got {other:?}"),
    }
}

fn npy_f64(path: &std::path::Path) -> Vec<f64> {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    npyz::NpyFile::new(std::io::BufReader::new(file))
        .and_then(|f| f.into_vec::<f64>())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The Motorcycle pair of `testdata/motorcycle/`: matches in pixels, K1, K2 (ground
/// truth: rectified stereo, `R = I`, `t = (-1, 0, 0)`).
fn motorcycle() -> (Vec<[f64; 4]>, Intrinsics, Intrinsics) {
    let dir = common::testdata().join("motorcycle");
    let px = npy_f64(&dir.join("pairs_px.npy"));
    let k = npy_f64(&dir.join("K1K2.npy"));
    let k_at = |i: usize| {
        Intrinsics::from_matrix(&gctnet::nalgebra::Matrix3::from_row_slice(
            &k[9 * i..9 * i + 9],
        ))
        .expect("K")
    };
    let rows = px
        .chunks_exact(4)
        .map(|r| [r[0], r[1], r[2], r[3]])
        .collect();
    (rows, k_at(0), k_at(1))
}

#[test]
fn the_fundamental_matrix_of_pixels_does_not_depend_on_the_intrinsics_guess() {
    let (px, k1, k2) = motorcycle();
    let pruner = Pruner::builder().build().expect("bundled weights");
    let calibrated = pruner
        .prune_fundamental(&px, &k1, &k2, None)
        .expect("with K");
    let f = calibrated.fundamental.as_ref().expect("F");
    assert_eq!(calibrated.model(), gctnet::EpipolarModel::Fundamental);
    assert!(calibrated.robust.is_none());
    assert_eq!(calibrated.inlier_mask(), f.estimate.inlier_mask);
    assert!(!f.estimate.planar);
    // With the true intrinsics, E = K2^T F K1 gives the rectified rig's pose.
    let pose = calibrated.pose().expect("pose");
    let (err_r, err_t) = gctnet::geometry::pose_error(
        &pose.pose,
        &gctnet::geometry::Pose {
            r: gctnet::nalgebra::Matrix3::identity(),
            t: gctnet::nalgebra::Vector3::new(-1.0, 0.0, 0.0),
        },
    );
    println!(
        "Motorcycle, F mode with K: {} inliers, rotation error {:.2} deg, translation {:.2} deg",
        f.estimate.num_inliers,
        err_r.to_degrees(),
        err_t.to_degrees()
    );
    // F has two degrees of freedom more than E (in effect the focal lengths), which this
    // nearly rectified pair constrains poorly: from F on the same matches, OpenCV 5.1's
    // findFundamentalMat (1 px) gives t 2.6 (USAC_MAGSAC) to 8.8 (USAC_ACCURATE)
    // degrees off, PoseLib 2.0.5 4.6 degrees; the E mode 0.24 degrees.
    assert!(err_r.to_degrees() < 1.0 && err_t.to_degrees() < 10.0);
    // F is estimated on the pixels; the intrinsics reach it only through the network's
    // guidance. With the same sampling order and the network's prior ignored (a floor of
    // 1), other intrinsics (a guess from the image size) give the same F bit for bit.
    let order = calibrated.network.sampling_scores();
    let (g1, g2) = (Intrinsics::guess(741, 500), Intrinsics::guess(741, 500));
    let mut no_prior = RobustOptions::fundamental();
    no_prior.prior_floor = 1.0;
    let unweighted = Pruner::builder()
        .fundamental_options(no_prior)
        .build()
        .expect("bundled weights");
    let a = unweighted
        .prune_fundamental(&px, &k1, &k2, Some(&order))
        .unwrap();
    let b = unweighted
        .prune_fundamental(&px, &g1, &g2, Some(&order))
        .unwrap();
    let (fa, fb) = (a.fundamental.unwrap(), b.fundamental.unwrap());
    assert_eq!(fa.estimate, fb.estimate);
    let alone = gctnet::robust_fundamental(&px, Guidance::order(&order), &no_prior)
        .expect("robust F alone");
    assert_eq!(fa.estimate, alone);
    // With the prior, it is what the robust stage alone finds with the network's order
    // and inlier probabilities.
    let prior = calibrated.network.inlier_probabilities();
    let guided = gctnet::robust_fundamental(
        &px,
        Guidance::order(&order).with_inlier_probability(&prior),
        &RobustOptions::fundamental(),
    )
    .expect("robust F alone");
    assert_eq!(f.estimate, guided);
    match pruner.prune_fundamental(&px, &k1, &k2, Some(&order[..5])) {
        Err(Error::Input(InputError::UnpairedScores { scores: 5, .. })) => {}
        other => panic!("expected UnpairedScores, got {other:?}"),
    }
    let mut bad = RobustOptions::fundamental();
    bad.confidence = 1.5;
    match Pruner::builder().fundamental_options(bad).build() {
        Err(Error::InvalidOption {
            option: "confidence",
            ..
        }) => {}
        other => panic!("expected InvalidOption, got {other:?}"),
    }
}

#[test]
fn a_checkpoint_trained_in_fundamental_mode_takes_pixels_and_gives_its_own_f() {
    let bytes = common::rewrite_fixture(|_, m| {
        let mut cfg: serde_json::Value = serde_json::from_str(&m["config"]).expect("config");
        cfg["fundamental"] = serde_json::json!(true);
        m.insert("config".into(), cfg.to_string());
    });
    let weights = Weights::from_bytes(bytes, "fundamental-mode.safetensors").expect("weights");
    let pruner = Pruner::builder()
        .weights(weights)
        .precision(Precision::F64)
        .build()
        .expect("builds");
    // The f64 golden of fundamental-matrix mode: pixels in, the authors' F out.
    let golden = common::Golden::new("f64", "b1_n512_fundamental");
    let px: Vec<[f64; 4]> = golden
        .array("x_px")
        .to_f64()
        .chunks_exact(4)
        .map(|r| [r[0], r[1], r[2], r[3]])
        .collect();
    let f_golden = golden.array("F").to_f64();
    // The intrinsics do not reach this network (its input is each image's own frame).
    let k = Intrinsics::new(700.0, 700.0, 320.0, 240.0);
    let pruned = pruner
        .prune_fundamental(&px, &k, &k, None)
        .expect("prunes pixels");
    let f = pruned.fundamental.as_ref().expect("F");
    let network = f.network.expect("the network's own F");
    let err = common::rel_err_up_to_sign(network.transpose().as_slice(), &f_golden);
    println!("the network's F against the golden's: {err:.1e}");
    assert!(err < 1e-9, "{err:e}");
    match pruner.prune(&px) {
        Err(Error::Unsupported(gctnet::Unsupported::ModelMismatch {
            trained: "fundamental",
            ..
        })) => {}
        other => panic!("expected ModelMismatch, got {other:?}"),
    }
}
