//! float64 parity, tight: the engine run in f64 on the float64 goldens of our PyTorch
//! reference (`convert/make_golden.py`). Every recorded layer and output must agree to a
//! relative error `max|a-b| / max|b|` of at most 1e-9 (E up to sign), and every discrete
//! choice (kNN order, sampled and kept indices) must be identical. On every backend.
//!
//! The fundamental-matrix-mode set (docs/architecture.md, "Fundamental-matrix mode")
//! starts from pixels: the engine's own input transform must give the reference's
//! normalised coordinates and transforms, and the network run on them every layer, `F_n`
//! and the un-normalised `F`.

mod common;

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use common::{
    backend_name, backends, index_values, load_network, rel_err, rel_err_up_to_sign, values,
    Golden, Report,
};
use gctnet::geometry::Correspondence;
use gctnet::model::{normalise_pixel_pairs, unnormalise_fundamental};
use gctnet::nalgebra::Matrix3;
use gctnet::Trace;

const TOL: f64 = 1e-9;

/// The input transform against the reference's, as the largest absolute difference: the
/// normalised coordinates are O(1) and both sides compute them in f64 from the same
/// pixels, so they differ only by the order of the centroid's and mean distance's sums.
const TRANSFORM_TOL: f64 = 1e-12;

const FUNDAMENTAL_SET: &str = "b1_n512_fundamental";

/// Compares every golden name (mapped by `trace_name` to the name the engine records it
/// under) with the engine's trace; returns each float layer's largest absolute difference
/// (up to sign where the relative error is), for the record.
fn compare_layers(
    golden: &Golden,
    names: &[String],
    trace_name: fn(&str) -> &str,
    got: &BTreeMap<String, Tensor>,
    report: &mut Report,
) -> Vec<(String, f64)> {
    let mut abs = Vec::new();
    for name in names {
        let want = golden.array(name);
        let Some(t) = got.get(trace_name(name)) else {
            report.fail(format!("{name}: the engine records no such tensor"));
            continue;
        };
        if want.is_float() {
            let (a, b) = (values(t), want.to_f64());
            if a.len() != b.len() {
                report.fail(format!(
                    "{name}: {} values, golden has {} ({:?})",
                    a.len(),
                    b.len(),
                    want.shape
                ));
                continue;
            }
            let err = if matches!(name.as_str(), "E" | "F_n") {
                let neg: Vec<f64> = a.iter().map(|v| -v).collect();
                abs.push((name.clone(), max_abs(&a, &b).min(max_abs(&neg, &b))));
                rel_err_up_to_sign(&a, &b)
            } else {
                abs.push((name.clone(), max_abs(&a, &b)));
                rel_err(&a, &b)
            };
            report.check(name, err, TOL);
        } else {
            report.check_equal(name, &index_values(t), &want.to_i64().expect("indices"));
        }
    }
    abs
}

fn every_recorded_layer_matches(set: &'static str) {
    for backend in backends() {
        every_recorded_layer_matches_on(set, &backend);
    }
}

fn every_recorded_layer_matches_on(set: &'static str, backend: &gctnet::Backend) {
    let golden = Golden::new("f64", set);
    let net = load_network("gctnet-random.safetensors", DType::F64, backend);
    let trace = Trace::recording();
    net.forward_traced(&golden.input(), &trace)
        .unwrap_or_else(|e| panic!("{e}"));
    let mut report = Report::default();
    let _ = compare_layers(
        &golden,
        &golden.names(),
        |n| n,
        &trace.tensors(),
        &mut report,
    );
    report.finish(&format!(
        "f64 {set} on {}: unforced forward, every layer",
        backend_name(backend)
    ));
}

#[test]
fn f64_b2_n256_every_layer_matches_reference() {
    every_recorded_layer_matches("b2_n256");
}

#[test]
fn f64_b1_n2000_end_to_end_matches_reference() {
    every_recorded_layer_matches("b1_n2000");
}

/// In fundamental-matrix mode the eight-point output, which the engine records as E, is
/// `F_n`.
fn fundamental_name(name: &str) -> &str {
    if name == "F_n" {
        "E"
    } else {
        name
    }
}

/// Largest absolute difference.
fn max_abs(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "compared arrays differ in length");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn row_major(m: &Matrix3<f64>) -> Vec<f64> {
    (0..9).map(|i| m[(i / 3, i % 3)]).collect()
}

#[test]
fn f64_fundamental_mode_from_pixels_matches_reference() {
    let golden = Golden::new("f64", FUNDAMENTAL_SET);
    let pixels = golden.array("x_px");
    let (b, n) = (pixels.shape[0], pixels.shape[2]);
    let pairs: Vec<Vec<Correspondence>> = pixels
        .to_f64()
        .chunks(n * 4)
        .map(|pair| pair.chunks(4).map(|r| [r[0], r[1], r[2], r[3]]).collect())
        .collect();
    let normalised = normalise_pixel_pairs(&pairs).unwrap_or_else(|e| panic!("{e}"));
    let x: Vec<f64> = normalised
        .iter()
        .flat_map(|p| p.correspondences.iter().flatten().copied())
        .collect();
    let transforms: Vec<_> = normalised.iter().map(|p| p.transforms).collect();
    let t1: Vec<f64> = transforms.iter().flat_map(|t| row_major(&t.t1)).collect();
    let t2: Vec<f64> = transforms.iter().flat_map(|t| row_major(&t.t2)).collect();
    let mut report = Report::default();
    for (name, ours) in [("x", &x), ("T1", &t1), ("T2", &t2)] {
        let err = max_abs(ours, &golden.array(name).to_f64());
        report.check(
            &format!("{name} (max abs, input transform)"),
            err,
            TRANSFORM_TOL,
        );
    }
    report.finish(&format!(
        "f64 {FUNDAMENTAL_SET}: the input transform from pixels"
    ));

    let input = Tensor::from_vec(x, (b, n, 4), &Device::Cpu).expect("input");
    // Every traced layer; the pixel input, transforms and F are checked apart.
    let layers: Vec<String> = golden
        .names()
        .into_iter()
        .filter(|n| !matches!(n.as_str(), "x_px" | "T1" | "T2" | "F"))
        .collect();
    for backend in backends() {
        let net = load_network("gctnet-random.safetensors", DType::F64, &backend);
        let trace = Trace::recording();
        let out = net
            .forward_traced(&input, &trace)
            .unwrap_or_else(|e| panic!("{e}"));
        let got = trace.tensors();
        let mut report = Report::default();
        let mut abs = compare_layers(&golden, &layers, fundamental_name, &got, &mut report);
        let f =
            unnormalise_fundamental(&out.essential, &transforms).unwrap_or_else(|e| panic!("{e}"));
        let f: Vec<f64> = f
            .iter()
            .flat_map(|f| row_major(&f.expect("every pair has F_n")))
            .collect();
        let want = golden.array("F").to_f64();
        let neg: Vec<f64> = f.iter().map(|v| -v).collect();
        abs.push(("F".into(), max_abs(&f, &want).min(max_abs(&neg, &want))));
        report.check("F = T2^T F_n T1", rel_err_up_to_sign(&f, &want), TOL);
        println!(
            "largest absolute differences on {}:",
            backend_name(&backend)
        );
        for (name, a) in &abs {
            println!("  {name:<28} {a:>10.3e}");
        }
        report.finish(&format!(
            "f64 {FUNDAMENTAL_SET} on {}: forward from the engine's normalised input, every layer",
            backend_name(&backend)
        ));
    }
}
