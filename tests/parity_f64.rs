//! float64 parity, tight: the engine run in f64 on the float64 goldens of our PyTorch
//! reference (`convert/make_golden.py`). Every recorded layer and output must agree to a
//! relative error `max|a-b| / max|b|` of at most 1e-9 (E up to sign), and every discrete
//! choice (kNN order, sampled and kept indices) must be identical. On every backend.

mod common;

use candle_core::DType;
use common::{
    backend_name, backends, index_values, load_network, rel_err, rel_err_up_to_sign, values,
    Golden, Report,
};
use gctnet::Trace;

const TOL: f64 = 1e-9;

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
    let got = trace.tensors();
    let mut report = Report::default();
    for name in golden.names() {
        let want = golden.array(&name);
        let Some(t) = got.get(&name) else {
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
            let err = if name == "E" {
                rel_err_up_to_sign(&a, &b)
            } else {
                rel_err(&a, &b)
            };
            report.check(&name, err, TOL);
        } else {
            report.check_equal(&name, &index_values(t), &want.to_i64().expect("indices"));
        }
    }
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
