//! Accuracy of bf16 matrix products (`Precision::Bf16`): operands of the convolutions and
//! linear layers rounded to bf16, f32 accumulation, everything else f32 (with one term,
//! each DS block's embedding and first ResNet stack too).
//!
//! Against the float64 reference (the golden `f64/b1_n2000` set, random-weight fixture):
//! the first stage's logits, the first block's kept set, E and the inlier decisions, next
//! to the same measures of the plain f32 engine. On the bundled real pairs
//! (`testdata/stereo_pairs`, Motorcycle among them) with the bundled weights: inlier
//! decisions and pose against the f32 engine.
//!
//! The emulation (operands rounded, products in f32) runs on every machine; the AMX and
//! AVX512-BF16 tests are ignored by default and run by `.ci/run` where the CPU has the
//! instructions. The limits are the measured values
//! (bench/README.md, "bf16 matrix products") with a margin, and all lie well below what
//! OpenVINO's bf16 mode measured on the same input (34 % of the first block's kept set
//! differs, E off by 0.37, 3.9 % of inlier decisions differ).

mod common;

use candle_core::{DType, Tensor};
use common::{fixture, index_values, values, Golden};
use gctnet::dataset::Dataset;
use gctnet::geometry::pose_error;
use gctnet::model::{amx_available, Bf16Kernel, Terms};
use gctnet::{GctNet, Precision, Pruner, Trace, Weights};

/// The outputs the measures compare.
struct Outcome {
    w0: Vec<f64>,
    keep0: Vec<i64>,
    essential: Vec<f64>,
    distance: Vec<f64>,
}

/// The agreement of one outcome with another.
#[derive(Debug)]
struct Agreement {
    /// Largest and mean absolute difference of the first stage's logits `ds_0.w0`.
    w0_max: f64,
    w0_mean: f64,
    /// Fraction of the reference's first-block kept set missing from this one.
    keep_diff: f64,
    /// `min_s |E - s E_ref|_F` (both of unit norm).
    essential: f64,
    /// Fraction of inlier decisions (symmetric epipolar distance below 1e-4) that differ.
    inlier_flip: f64,
}

fn agreement(a: &Outcome, reference: &Outcome) -> Agreement {
    let diffs: Vec<f64> =
        a.w0.iter()
            .zip(&reference.w0)
            .map(|(x, y)| (x - y).abs())
            .collect();
    let kept: std::collections::HashSet<_> = a.keep0.iter().collect();
    let missing = reference.keep0.iter().filter(|i| !kept.contains(i)).count();
    let frob = |s: f64| {
        a.essential
            .iter()
            .zip(&reference.essential)
            .map(|(x, y)| (x - s * y).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let flips = a
        .distance
        .iter()
        .zip(&reference.distance)
        .filter(|(x, y)| (**x < 1e-4) != (**y < 1e-4))
        .count();
    Agreement {
        w0_max: diffs.iter().copied().fold(0.0, f64::max),
        w0_mean: diffs.iter().sum::<f64>() / diffs.len() as f64,
        keep_diff: missing as f64 / reference.keep0.len() as f64,
        essential: frob(1.0).min(frob(-1.0)),
        inlier_flip: flips as f64 / reference.distance.len() as f64,
    }
}

/// The golden float64 reference and its input.
fn reference() -> (Tensor, Outcome) {
    let g = Golden::new("f64", "b1_n2000");
    let out = Outcome {
        w0: g.array("ds_0.w0").to_f64(),
        keep0: g.array("ds_0.keep").to_i64().expect("indices"),
        essential: g.array("E").to_f64(),
        distance: g.array("ed").to_f64(),
    };
    let x = g.input().to_dtype(DType::F32).expect("f32 input");
    (x, out)
}

/// The random-weight fixture in f32, with bf16 products on `kernel` when given.
fn fixture_net(kernel: Option<(Bf16Kernel, Terms)>) -> GctNet {
    let weights = Weights::open(fixture("gctnet-random.safetensors")).expect("fixture");
    let cfg = weights.config().expect("a GCT-Net checkpoint").clone();
    weights
        .build(DType::F32, |vb| match kernel {
            Some((k, t)) => GctNet::with_bf16_products(vb, &cfg, k, t),
            None => GctNet::new(vb, &cfg),
        })
        .expect("network")
}

fn run(net: &GctNet, x: &Tensor) -> Outcome {
    let trace = Trace::recording();
    net.forward(x, &trace).expect("forward");
    let got = trace.tensors();
    Outcome {
        w0: values(&got["ds_0.w0"]),
        keep0: index_values(&got["ds_0.keep"]),
        essential: values(&got["E"]),
        distance: values(&got["ed"]),
    }
}

/// The limits for bf16 against the float64 reference, from the measured values (f32 for
/// comparison; bench/README.md).
fn check_against_reference(kernel: Bf16Kernel, terms: Terms, limits: Agreement) {
    let (x, reference) = reference();
    let f32 = agreement(&run(&fixture_net(None), &x), &reference);
    let net = fixture_net(Some((kernel, terms)));
    assert_eq!(net.bf16_products(), Some((kernel, terms)));
    let bf16 = agreement(&run(&net, &x), &reference);
    println!("against the float64 reference (N = 2000, random-weight fixture):");
    println!("  f32:          {f32:?}");
    println!("  bf16 {kernel:?} {terms:?}: {bf16:?}");
    // The f32 engine first: a sanity check that the measures see the small f32 error.
    assert!(f32.w0_max < 1e-3 && f32.keep_diff < 0.01, "f32: {f32:?}");
    let within = bf16.w0_max <= limits.w0_max
        && bf16.w0_mean <= limits.w0_mean
        && bf16.keep_diff <= limits.keep_diff
        && bf16.essential <= limits.essential
        && bf16.inlier_flip <= limits.inlier_flip;
    assert!(
        within,
        "bf16 {kernel:?} {terms:?}: {bf16:?}, limits {limits:?}"
    );
}

/// One bf16 product per f32 product, each DS block's embedding and first ResNet stack in
/// f32. Measured (emulation / AMX): `w0` up to 0.63 / 0.65 off, 0.078 / 0.076 on average;
/// 4.1 % / 4.1 % of the kept set differ; E off by 0.52 / 0.53; 3.35 % / 3.2 % of inlier
/// decisions differ. (With those layers in bf16 too: `w0` 0.84 off on average, 30 % of
/// the kept set, E 0.91.) E is still further off than OpenVINO's bf16 mode: these limits
/// guard the measured level, they do not make the single-term mode accurate.
const ONE_TERM: Agreement = Agreement {
    w0_max: 1.0,
    w0_mean: 0.12,
    keep_diff: 0.06,
    essential: 0.8,
    inlier_flip: 0.04,
};

/// Three bf16 products per f32 product. Measured (emulation / AMX): `w0` up to 0.67 /
/// 2.9 off, 0.0075 / 0.026 on average; 0.7 % / 1.0 % of the kept set differs; E off by
/// 0.20 / 0.056; 3.5 % / 3.55 % of inlier decisions differ (the f32 engine: `w0` within
/// 2e-4, the same kept set, E off by 0.034, 2.45 % of decisions differ).
const THREE_TERMS: Agreement = Agreement {
    w0_max: 4.0,
    w0_mean: 0.04,
    keep_diff: 0.02,
    essential: 0.30,
    inlier_flip: 0.038,
};

#[test]
fn bf16_emulation_against_the_float64_reference() {
    check_against_reference(Bf16Kernel::Emulated, Terms::One, ONE_TERM);
}

#[test]
fn bf16x3_emulation_against_the_float64_reference() {
    check_against_reference(Bf16Kernel::Emulated, Terms::Three, THREE_TERMS);
}

// The AMX kernel's tests need a CPU with AMX: ignored by default (and so reported), run
// by `.ci/run` (`cargo test --release amx_kernel -- --ignored`) where the CPU has AMX.
fn require_amx() {
    assert!(
        amx_available(),
        "no AMX on this machine: these tests need it"
    );
}

#[test]
#[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
fn amx_kernel_bf16_against_the_float64_reference() {
    require_amx();
    check_against_reference(Bf16Kernel::Amx, Terms::One, ONE_TERM);
    check_against_reference(Bf16Kernel::Amx, Terms::Three, THREE_TERMS);
}

// Likewise the AVX512-BF16 kernel's (`cargo test --release avx512_bf16_kernel --
// --ignored` where /proc/cpuinfo lists `avx512_bf16`).
fn require_avx512_bf16() {
    assert!(
        Bf16Kernel::Avx512Bf16.is_available(),
        "no AVX512-BF16 on this machine: these tests need it"
    );
}

#[test]
#[ignore = "needs AVX512-BF16; .ci/run runs it where the CPU has it"]
fn avx512_bf16_kernel_bf16_against_the_float64_reference() {
    require_avx512_bf16();
    check_against_reference(Bf16Kernel::Avx512Bf16, Terms::One, ONE_TERM);
    check_against_reference(Bf16Kernel::Avx512Bf16, Terms::Three, THREE_TERMS);
}

/// AMX and the emulation compute the same exact products and differ only in the order of
/// f32 additions (the kernel tests in `model::fused::kernels::bf16` hold both to the exact sum).
/// Through the whole network those differences move discrete choices (kNN neighbours,
/// kept sets) as the f32-vs-bf16 differences do, so the two kernels agree here as closely
/// as either agrees with the reference. Measured, three terms: `w0` 0.026 apart on
/// average, 1.3 % of the kept set and 3.85 % of inlier decisions differ; one term: 0.025,
/// 1.6 %, 3.05 % (the inlier limit is the one-term mode's limit against the reference).
#[test]
#[ignore = "needs Intel AMX; .ci/run runs it where the CPU has it"]
fn amx_kernel_agrees_with_the_emulation() {
    require_amx();
    agrees_with_the_emulation(Bf16Kernel::Amx);
}

/// The same for AVX512-BF16, to the same limits. Measured (AMD EPYC, Zen 5), three terms:
/// `w0` 0.0058 apart on average, 0.7 % of the kept set and 2.55 % of inlier decisions
/// differ; one term: 0.024, 1.9 %, 3.0 %.
#[test]
#[ignore = "needs AVX512-BF16; .ci/run runs it where the CPU has it"]
fn avx512_bf16_kernel_agrees_with_the_emulation() {
    require_avx512_bf16();
    agrees_with_the_emulation(Bf16Kernel::Avx512Bf16);
}

/// The whole network on `kernel` against the emulation, to the limits above.
fn agrees_with_the_emulation(kernel: Bf16Kernel) {
    let (x, _) = reference();
    for (terms, w0_mean, keep_diff, inlier_flip) in [
        (Terms::Three, 0.04, 0.02, 0.045),
        (Terms::One, 0.05, 0.03, 0.04),
    ] {
        let emulated = run(&fixture_net(Some((Bf16Kernel::Emulated, terms))), &x);
        let native = run(&fixture_net(Some((kernel, terms))), &x);
        let a = agreement(&native, &emulated);
        println!("{} against the emulation, {terms:?}: {a:?}", kernel.name());
        assert!(
            a.w0_mean <= w0_mean && a.keep_diff <= keep_diff && a.inlier_flip <= inlier_flip,
            "{terms:?}: {a:?}"
        );
    }
}

/// Inlier decisions and pose of bf16 against f32 on the bundled real pairs, on the kernel
/// this machine has: a regression guard on an inaccurate mode. Measured with the bundled
/// model, the emulated kernel (AMD EPYC, AVX2): 1.06 % of decisions differ, poses 0.39
/// degrees apart at the median, 6 of 14 pairs 1 degree or more apart; AVX512-BF16 (AMD
/// EPYC, Zen 5): 1.14 %, 0.49 degrees, 6 pairs. With AMX (a
/// previous bundled model, Sapphire Rapids): 1.48 %, 0.57 degrees, 6 pairs.
#[test]
fn bf16_on_real_pairs_against_f32() {
    real_pairs(Precision::Bf16, 0.025, 1.5, 9);
}

/// The same for three terms. Measured with the bundled model, emulated (AMD EPYC,
/// AVX2): 0.021 % of decisions differ, poses 0.003 degrees apart at the median, none 1
/// degree or more. With AMX (a previous bundled model): 0.55 %, 0.002 degrees, one pair
/// (chessboard_07, whose outcome turns on rounding) 9.6 degrees apart.
#[test]
fn bf16x3_on_real_pairs_against_f32() {
    real_pairs(Precision::Bf16x3, 0.01, 0.05, 1);
}

/// Fails if more than `max_rate` of the decisions differ, if the median pose difference
/// exceeds `max_median_deg`, or if more than `max_over_1deg` pairs' poses are 1 degree
/// or more apart.
fn real_pairs(precision: Precision, max_rate: f64, max_median_deg: f64, max_over_1deg: usize) {
    let weights = Weights::bundled().expect("bundled weights");
    // The network's own pose: the comparison is of the network's outputs.
    let build = |weights: Weights, precision: Precision| {
        Pruner::builder()
            .weights(weights)
            .precision(precision)
            .pose(gctnet::PoseFrom::Evaluation)
            .build()
    };
    let f32 = build(weights.clone(), Precision::F32).expect("f32");
    let bf16 = build(weights, precision).expect("bf16");
    let kernel = bf16.bf16_kernel().expect("a bf16 network");
    let mut data = Dataset::open(common::testdata().join("stereo_pairs")).expect("pairs");
    let (mut flips, mut total) = (0usize, 0usize);
    let mut degrees = Vec::new();
    let count = |m: &[bool]| m.iter().filter(|&&v| v).count();
    println!("{precision:?} ({kernel:?}) against f32, bundled weights:");
    for i in 0..data.len() {
        let pair = data.read(i).expect("pair");
        let a = f32.prune(&pair.correspondences).expect("f32 prune");
        let b = bf16.prune(&pair.correspondences).expect("bf16 prune");
        let differ = a
            .network
            .inlier_mask
            .iter()
            .zip(&b.network.inlier_mask)
            .filter(|(x, y)| x != y)
            .count();
        flips += differ;
        total += a.network.inlier_mask.len();
        let (pa, pb) = (a.pose().expect("f32 pose"), b.pose().expect("bf16 pose"));
        let (eq, et) = pose_error(&pb.pose, &pa.pose);
        let deg = eq.max(et).to_degrees();
        degrees.push(deg);
        println!(
            "  {:<16} inliers {:>4} / {:>4}, {differ:>3} decisions differ, pose {deg:.3} deg apart",
            pair.name,
            count(&a.network.inlier_mask),
            count(&b.network.inlier_mask)
        );
    }
    let rate = flips as f64 / total as f64;
    let over = degrees.iter().filter(|&&d| d >= 1.0).count();
    degrees.sort_by(f64::total_cmp);
    let median = (degrees[(degrees.len() - 1) / 2] + degrees[degrees.len() / 2]) / 2.0;
    println!(
        "  all: {:.3} % of decisions differ; pose median {median:.3} deg, {over} pairs 1 deg or more apart",
        100.0 * rate
    );
    assert!(
        rate < max_rate,
        "{:.3} % of inlier decisions differ",
        100.0 * rate
    );
    assert!(
        median < max_median_deg,
        "poses {median:.3} deg apart at the median"
    );
    assert!(over <= max_over_1deg, "{over} poses 1 deg or more apart");
}

/// The candle backend has no bf16 products: a typed error, not a silent f32 run.
#[test]
fn bf16_on_the_candle_backend_is_refused() {
    let weights = Weights::open(fixture("gctnet-random.safetensors")).expect("fixture");
    let candle = gctnet::Backend::Candle(gctnet::candle_core::Device::Cpu);
    let err = Pruner::builder()
        .weights(weights)
        .precision(Precision::Bf16)
        .backend(candle)
        .build()
        .unwrap_err();
    assert!(
        matches!(
            err,
            gctnet::Error::Unsupported(gctnet::Unsupported::Bf16OnCandle)
        ),
        "{err}"
    );
    assert!(err.to_string().contains("fused"), "{err}");
}
