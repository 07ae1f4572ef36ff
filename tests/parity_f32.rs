//! float32 end to end, statistical. GCT-Net's discrete choices (kNN order, samples, keeps)
//! flip under float32 rounding differences, so an unforced float32 run agrees with the
//! reference only as closely as the reference agrees with itself when its input moves by
//! 1e-7 (spec, "Numerics"). `make_golden.py` reran the reference on 32 such perturbed
//! inputs, stored them with its outputs (`golden/f32/b1_n2000_noise`) and the distribution
//! of each metric (`manifest.json`, `f32_sensitivity`).
//!
//! The engine runs on the same 32 inputs; each run is measured against the reference's
//! output on that input, and for each metric the engine's median over the 32 runs must
//! stay within the range the reference itself spans under the noise (its maximum over the
//! 32 seeds). One run against that maximum would be a lottery: the distributions are
//! heavy-tailed (one flipped neighbour slot can put a point next to an epipole and
//! multiply `ed`'s error by 100), so any change to the rounding of a correct engine could
//! cross it, while a systematic error moves the median. The engine is not held to the
//! reference's quartiles: its rounding differs in every layer, not only in the input, so
//! its spread is a little wider by construction. Exact parity is the f64 tests' job, and
//! the block tests (`blocks.rs`, discrete choices given) hold every f32 layer to 1e-4.
//!
//! Every backend of `common::backends` runs. The candle backend on the CPU takes several
//! seconds per N = 2000 pass, so by default it runs on every fourth seed (8 runs, still a
//! median); `GCTNET_TEST_ALL_SEEDS=1` runs it on all 32 (`bench/gpu_check.sh` does).

mod common;

use std::collections::{HashMap, HashSet};

use candle_core::{DType, Device, Tensor};
use common::{
    backend_name, backends, index_values, load_network, manifest, rel_err, rel_err_up_to_sign,
    values, Golden,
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

/// The median, as numpy's `percentile(v, 50)`.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// One run's outputs, by the manifest's names, flattened.
struct Run {
    floats: HashMap<&'static str, Vec<f64>>,
    ds_0_keep: Vec<i64>,
    ds_1_keep: Vec<i64>,
}

const FLOATS: [&str; 6] = ["ds_0.w0", "ds_0.w1", "ds_1.w0", "ds_1.w1", "E", "ed"];

/// The manifest's metrics of run `a` against run `b` (`make_golden.compare`).
fn metrics(a: &Run, b: &Run) -> Vec<(&'static str, f64)> {
    let mut out: Vec<(&str, f64)> = ["ds_0.w0", "ds_0.w1", "ds_1.w0", "ds_1.w1", "ed"]
        .into_iter()
        .map(|k| (k, rel_err(&a.floats[k], &b.floats[k])))
        .collect();
    out.push(("E", rel_err_up_to_sign(&a.floats["E"], &b.floats["E"])));
    let (ea, eb) = (&a.floats["ed"], &b.floats["ed"]);
    let flips = ea
        .iter()
        .zip(eb)
        .filter(|(x, y)| (**x < 1e-4) != (**y < 1e-4))
        .count();
    out.push(("inlier_flip", flips as f64 / eb.len() as f64));
    let n1 = b.ds_0_keep.len();
    out.push(("ds_0.keep", set_diff(&a.ds_0_keep, &b.ds_0_keep, n1)));
    let to_input = |r: &Run| -> Vec<i64> {
        r.ds_1_keep
            .iter()
            .map(|&j| r.ds_0_keep[j as usize])
            .collect()
    };
    let n2 = b.ds_1_keep.len();
    out.push((
        "ds_1.keep_input_order",
        set_diff(&to_input(a), &to_input(b), n2),
    ));
    out
}

#[test]
fn f32_end_to_end_distributed_like_the_reference_noise_sensitivity() {
    for backend in backends() {
        end_to_end_on(&backend);
    }
}

fn end_to_end_on(backend: &gctnet::Backend) {
    let sens = &manifest()["f32_sensitivity"];
    let quantile = |q: &str| -> HashMap<String, f64> {
        sens[q]
            .as_object()
            .unwrap_or_else(|| panic!("manifest has no f32_sensitivity.{q}"))
            .iter()
            .map(|(k, v)| (k.clone(), v.as_f64().expect("number")))
            .collect()
    };
    let (p50, p75, max) = (quantile("median"), quantile("p75"), quantile("max"));

    let golden = Golden::new("f32", "b1_n2000_noise");
    let x = golden.array("x");
    let (seeds, n) = (x.shape[0], x.shape[2]);
    assert_eq!(
        seeds,
        sens["seeds"].as_array().expect("seeds").len(),
        "one stored input per seed"
    );
    let x = x.to_f64();
    let stored: HashMap<&str, Vec<f64>> = FLOATS
        .iter()
        .map(|&k| (k, golden.array(k).to_f64()))
        .collect();
    let keeps = |k: &str| golden.array(k).to_i64().expect("indices");
    let (keep0, keep1) = (keeps("ds_0.keep"), keeps("ds_1.keep"));
    let row = |v: &[f64], s: usize| v.chunks(v.len() / seeds).nth(s).unwrap().to_vec();
    let irow = |v: &[i64], s: usize| v.chunks(v.len() / seeds).nth(s).unwrap().to_vec();

    let net = load_network("gctnet-random.safetensors", DType::F32, backend);
    let mut per_metric: HashMap<&str, Vec<f64>> = HashMap::new();
    let all = std::env::var_os("GCTNET_TEST_ALL_SEEDS").is_some();
    let stride = if all || matches!(backend, gctnet::Backend::Fused) {
        1
    } else {
        4
    };
    let runs: Vec<usize> = (0..seeds).step_by(stride).collect();
    for &s in &runs {
        let input = Tensor::from_vec(row(&x, s), (1, n, 4), &Device::Cpu)
            .and_then(|t| t.to_dtype(DType::F32))
            .expect("input");
        let trace = Trace::recording();
        net.forward_traced(&input, &trace)
            .unwrap_or_else(|e| panic!("seed {s}: {e}"));
        let got = trace.tensors();
        let ours = Run {
            floats: FLOATS.iter().map(|&k| (k, values(&got[k]))).collect(),
            ds_0_keep: index_values(&got["ds_0.keep"]),
            ds_1_keep: index_values(&got["ds_1.keep"]),
        };
        let reference = Run {
            floats: FLOATS.iter().map(|&k| (k, row(&stored[k], s))).collect(),
            ds_0_keep: irow(&keep0, s),
            ds_1_keep: irow(&keep1, s),
        };
        for (name, v) in metrics(&ours, &reference) {
            per_metric.entry(name).or_default().push(v);
        }
    }

    println!(
        "f32 b1_n2000 on {}, engine vs reference on the same {} perturbed inputs",
        backend_name(backend),
        runs.len()
    );
    println!(
        "  {:<24} {:>10} {:>10} | reference noise: {:>9} {:>9} {:>9}",
        "metric", "median", "max", "median", "p75", "max"
    );
    let mut failures = Vec::new();
    let mut names: Vec<&str> = per_metric.keys().copied().collect();
    names.sort();
    for name in names {
        let v = &per_metric[name];
        let worst = v.iter().copied().fold(0.0, f64::max);
        let m = median(v.clone());
        let limit = *max
            .get(name)
            .unwrap_or_else(|| panic!("manifest has no f32_sensitivity.max.{name}"));
        println!(
            "  {name:<24} {m:>10.3e} {worst:>10.3e} | {:>25.3e} {:>9.3e} {limit:>9.3e}",
            p50[name], p75[name]
        );
        // NaN fails too.
        if m.is_nan() || m > limit {
            failures.push(format!(
                "{}: {name}: median {m:.3e} over {} runs exceeds the reference's maximum {limit:.3e}",
                backend_name(backend),
                runs.len()
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
