//! float32 end to end, statistical: GCT-Net's discrete choices (kNN order, samples, keeps)
//! flip under float32 rounding differences, so an unforced float32 run can only agree with
//! the float32 goldens as closely as the reference agrees with itself when its input is
//! perturbed by 1e-7 noise. `make_golden.py` measured that over several seeds and stored
//! the maximum per metric in `manifest.json` (`f32_sensitivity.max`); each metric here
//! must stay at or below it.

mod common;

use std::collections::{HashMap, HashSet};

use candle_core::DType;
use common::{
    index_values, load_net, manifest, rel_err, rel_err_up_to_sign, values, Golden, Report,
};
use gctnet::Trace;

/// `1 - |A ∩ B| / |B|` per row, pooled over rows (the manifest's set difference).
fn set_diff(a: &[i64], b: &[i64], row: usize) -> f64 {
    let (mut total, mut differ) = (0usize, 0usize);
    for (ra, rb) in a.chunks(row).zip(b.chunks(row)) {
        let sa: HashSet<_> = ra.iter().collect();
        let sb: HashSet<_> = rb.iter().collect();
        total += sb.len();
        differ += sb.len() - sb.intersection(&sa).count();
    }
    differ as f64 / total as f64
}

#[test]
fn f32_end_to_end_within_reference_noise_sensitivity() {
    let golden = Golden::new("f32", "b1_n2000");
    let max: HashMap<String, f64> = manifest()["f32_sensitivity"]["max"]
        .as_object()
        .expect("f32_sensitivity.max")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_f64().expect("number")))
        .collect();
    let net = load_net("gctnet-random.safetensors", DType::F32);
    let trace = Trace::recording();
    net.forward(&golden.input(), &trace)
        .unwrap_or_else(|e| panic!("{e}"));
    let got = trace.tensors();
    let f = |name: &str| values(&got[name]);
    let i = |name: &str| index_values(&got[name]);
    let gf = |name: &str| golden.array(name).to_f64();
    let gi = |name: &str| golden.array(name).to_i64().expect("indices");

    let mut measured: Vec<(&str, f64)> = Vec::new();
    for name in ["ds_0.w0", "ds_0.w1", "ds_1.w0", "ds_1.w1", "ed"] {
        measured.push((name, rel_err(&f(name), &gf(name))));
    }
    measured.push(("E", rel_err_up_to_sign(&f("E"), &gf("E"))));
    let flips = f("ed")
        .iter()
        .zip(gf("ed"))
        .filter(|(a, b)| (**a < 1e-4) != (*b < 1e-4))
        .count();
    measured.push(("inlier_flip", flips as f64 / gf("ed").len() as f64));
    let n1 = gi("ds_0.keep").len();
    measured.push(("ds_0.keep", set_diff(&i("ds_0.keep"), &gi("ds_0.keep"), n1)));
    let to_input = |keep0: &[i64], keep1: &[i64]| -> Vec<i64> {
        keep1.iter().map(|&j| keep0[j as usize]).collect()
    };
    let n2 = gi("ds_1.keep").len();
    measured.push((
        "ds_1.keep_input_order",
        set_diff(
            &to_input(&i("ds_0.keep"), &i("ds_1.keep")),
            &to_input(&gi("ds_0.keep"), &gi("ds_1.keep")),
            n2,
        ),
    ));

    let mut report = Report::default();
    for (name, err) in measured {
        let limit = *max
            .get(name)
            .unwrap_or_else(|| panic!("manifest has no f32_sensitivity.max.{name}"));
        report.check(name, err, limit);
    }
    report.finish("f32 b1_n2000 end to end vs the reference's own 1e-7 noise sensitivity");
}
