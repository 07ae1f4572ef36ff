//! OANet against OANet's own code (docs/oanet.md, "What is proven"): the two fixtures of
//! `testdata/oanet-model/` (random weights drawn and saved by OANet's code, converted by
//! `convert/convert.py`) through both backends, in f64 layer by layer against the
//! reference's goldens and at the end against OANet's recorded outputs, in f32 against
//! f64; and the architecture through the library's API.

mod common;

use std::collections::BTreeMap;

use common::{backend_name, backends, rel_err, rel_err_up_to_sign, testdata, values, Report};
use gctnet::candle_core::{DType, Device, Tensor};
use gctnet::io::{read_npz, Array};
use gctnet::{
    Architecture, Backend, Error, ForwardOutput, InputError, Network, Precision, Pruner, Trace,
    Unsupported, Weights,
};

/// The relative error allowed in f64 (docs/parity.md): rounding only.
const TOL_F64: f64 = 1e-9;

/// One fixture: `plain` (C 32, three blocks per group, one iteration) or `sides` (C 16,
/// one block per group, two iterations, ratio and mutual side channels).
struct Fixture {
    name: &'static str,
}

impl Fixture {
    const ALL: [Fixture; 2] = [Fixture { name: "plain" }, Fixture { name: "sides" }];

    fn npz(&self, what: &str) -> BTreeMap<String, Array> {
        let path = testdata().join("oanet-model").join(format!("{what}.npz"));
        read_npz(&path)
            .unwrap_or_else(|e| panic!("{e}"))
            .into_iter()
            .collect()
    }

    fn goldens(&self) -> BTreeMap<String, Array> {
        self.npz(&format!("golden-{}", self.name))
    }

    fn path(&self) -> std::path::PathBuf {
        testdata()
            .join("oanet-model")
            .join(format!("{}.safetensors", self.name))
    }

    fn weights(&self) -> Weights {
        Weights::open(self.path()).unwrap_or_else(|e| panic!("{e}"))
    }

    /// The network input `[B, N, 4 + S]`: `xs` and, where the fixture has them, `sides`.
    fn input(&self, dtype: DType) -> Tensor {
        let input = self.npz(&format!("{}-input", self.name));
        let xs = &input["xs"];
        let (b, n) = (xs.shape[0], xs.shape[2]);
        let x = Tensor::from_vec(xs.to_f64(), (b, n, 4), &Device::Cpu).expect("xs");
        let x = match input.get("sides") {
            Some(sides) => {
                let s = sides.shape[2];
                let sides = Tensor::from_vec(sides.to_f64(), (b, n, s), &Device::Cpu);
                Tensor::cat(&[x, sides.expect("sides")], 2).expect("cat")
            }
            None => x,
        };
        x.to_dtype(dtype).expect("dtype")
    }

    /// The first pair's correspondences (its coordinates only), in f64.
    fn first_pair(&self) -> Vec<[f64; 4]> {
        self.input(DType::F64)
            .get(0)
            .and_then(|t| t.to_vec2::<f64>())
            .expect("pair 0")
            .into_iter()
            .map(|r| [r[0], r[1], r[2], r[3]])
            .collect()
    }

    fn network(&self, dtype: DType, backend: &Backend) -> Network {
        common::load_network_from(self.path(), dtype, backend)
    }

    fn stages(&self) -> Vec<String> {
        let Architecture::OaNet(cfg) = self.weights().architecture().clone() else {
            panic!("{} is not an OANet checkpoint", self.name);
        };
        std::iter::once("weights_init".to_string())
            .chain((0..cfg.iterations).map(|i| format!("weights_iter.{i}")))
            .collect()
    }
}

/// Each stage's `[logits, E, residual]` of a forward pass, per pair flattened: the
/// residual of the last stage is the epipolar distance, of the others recomputed from
/// their E by the trace.
fn stage_e(out: &ForwardOutput, stage: usize) -> Vec<f64> {
    let es = match out.stage_essential.get(stage) {
        Some(es) => es,
        None => &out.essential,
    };
    es.iter()
        .flat_map(|e| {
            let e = e.expect("every stage of the fixtures has non-zero weights");
            (0..3).flat_map(move |i| (0..3).map(move |j| e[(i, j)]))
        })
        .collect()
}

/// Stage `s` (named `stage`) of a forward pass against `want`'s `{stage}.logits` and
/// `{stage}.E` (up to sign), each within `tol`; `source` ends each row's name.
fn check_stage(
    report: &mut Report,
    out: &ForwardOutput,
    want: &BTreeMap<String, Array>,
    (s, stage): (usize, &str),
    tol: f64,
    source: &str,
) {
    let logits = want[&format!("{stage}.logits")].to_f64();
    report.check(
        &format!("{stage}.logits{source}"),
        rel_err(&values(&out.logits[s]), &logits),
        tol,
    );
    let e = want[&format!("{stage}.E")].to_f64();
    report.check(
        &format!("{stage}.E{source} (up to sign)"),
        rel_err_up_to_sign(&stage_e(out, s), &e),
        tol,
    );
}

/// f64, both backends: every traced layer (each block's output, the eight-point weights
/// and system, E up to sign, the residual) against the reference's goldens, and each
/// stage's logits, E and the last residual against OANet's own outputs.
#[test]
fn f64_every_layer_matches_the_reference_and_oanets_code() {
    for fixture in Fixture::ALL {
        let goldens = fixture.goldens();
        let oanet = fixture.npz(&format!("{}-oanet", fixture.name));
        let input = fixture.input(DType::F64);
        for backend in backends() {
            let net = fixture.network(DType::F64, &backend);
            let trace = Trace::recording();
            let out = net
                .forward_traced(&input, &trace)
                .unwrap_or_else(|e| panic!("{e}"));
            let got = trace.tensors();
            let mut report = Report::default();
            let mut compared = 0;
            for (name, golden) in &goldens {
                // The assignments are inside DiffPool and DiffUnpool, checked through
                // their outputs.
                if name.ends_with(".assign") {
                    continue;
                }
                let ours = got
                    .get(name)
                    .unwrap_or_else(|| panic!("{name} was not traced"));
                let (ours, want) = (values(ours), golden.to_f64());
                let err = if name.ends_with(".E") {
                    rel_err_up_to_sign(&ours, &want)
                } else {
                    rel_err(&ours, &want)
                };
                report.check(name, err, TOL_F64);
                compared += 1;
            }
            assert!(compared >= 20, "only {compared} layers compared");
            let stages = fixture.stages();
            assert_eq!(out.logits.len(), stages.len());
            assert!(out.keep.is_empty() && out.sample.is_empty() && out.w2.is_none());
            for (s, stage) in stages.iter().enumerate() {
                check_stage(
                    &mut report,
                    &out,
                    &oanet,
                    (s, stage),
                    TOL_F64,
                    " (OANet's code)",
                );
            }
            let last = stages.last().expect("a stage");
            let residual: Vec<f64> = out
                .epipolar_distance
                .iter()
                .flat_map(|d| d.clone().expect("an E"))
                .collect();
            let want = oanet[&format!("{last}.residual")].to_f64();
            report.check(
                &format!("{last}.residual (OANet's code)"),
                rel_err(&residual, &want),
                TOL_F64,
            );
            report.finish(&format!(
                "OANet {} f64 on {}",
                fixture.name,
                backend_name(&backend)
            ));
        }
    }
}

/// f32 on both backends against the f64 goldens. The first stage is the network's own
/// rounding (the reference in f32 measured 2.8e-6 in its logits); later stages read the
/// first stage's residual, which amplifies it (the reference: 2.4e-4 in the second stage's
/// logits, 2.5e-3 in its E), so they are held to the looser bound.
#[test]
fn f32_stays_near_f64() {
    const FIRST_STAGE: f64 = 1e-4;
    const LATER_STAGES: f64 = 1e-2;
    for fixture in Fixture::ALL {
        let goldens = fixture.goldens();
        let input = fixture.input(DType::F32);
        for backend in backends() {
            let out = fixture
                .network(DType::F32, &backend)
                .forward(&input)
                .unwrap_or_else(|e| panic!("{e}"));
            let mut report = Report::default();
            for (s, stage) in fixture.stages().iter().enumerate() {
                let tol = if s == 0 { FIRST_STAGE } else { LATER_STAGES };
                assert_eq!(out.logits[s].dtype(), DType::F32);
                check_stage(&mut report, &out, &goldens, (s, stage), tol, "");
            }
            report.finish(&format!(
                "OANet {} f32 on {}",
                fixture.name,
                backend_name(&backend)
            ));
        }
    }
}

/// Through the [`Pruner`]: the network's probability is its last stage's, every
/// correspondence reaches the eight-point step, E is the last stage's, and the guided
/// robust stage runs on its scores. A side-channel checkpoint refuses matches without
/// their side channels, naming the shape it needs; bf16 is refused by name.
#[test]
fn the_pruner_runs_oanet_checkpoints() {
    let fixture = Fixture { name: "plain" };
    let corr = fixture.first_pair();
    let pruner = Pruner::builder()
        .weights(fixture.weights())
        .precision(Precision::F64)
        .build()
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(pruner.min_points(), 8);
    let pruned = pruner.prune(&corr[..]).unwrap_or_else(|e| panic!("{e}"));
    let net = &pruned.network;
    let oanet = fixture.npz("plain-oanet");
    let last = oanet["weights_iter.0.logits"].to_f64();
    let n = corr.len();
    let sigmoid: Vec<f64> = last[..n]
        .iter()
        .map(|&w| 1.0 / (1.0 + (-w).exp()))
        .collect();
    assert!(rel_err(&net.probability, &sigmoid) <= TOL_F64);
    assert_eq!(net.logits.len(), 2);
    assert!(net.keep.is_empty());
    assert_eq!(net.final_kept(), (0..n).collect::<Vec<_>>());
    let e = net.essential.expect("an E");
    let e: Vec<f64> = (0..3)
        .flat_map(|i| (0..3).map(move |j| e[(i, j)]))
        .collect();
    let want = &oanet["weights_iter.0.E"].to_f64()[..9];
    assert!(rel_err_up_to_sign(&e, want) <= TOL_F64);
    assert_eq!(net.sampling_scores(), net.probability);
    assert!(
        pruned.robust.is_some(),
        "the default pose is the guided robust one"
    );

    let sides = Fixture { name: "sides" };
    let pruner = Pruner::builder()
        .weights(sides.weights())
        .build()
        .unwrap_or_else(|e| panic!("{e}"));
    match pruner.prune(&corr[..]) {
        Err(Error::Input(InputError::BadSideChannels {
            side_channels: 2, ..
        })) => {}
        other => panic!("expected the side channels to be asked for, got {other:?}"),
    }
    // With them, as columns after the coordinates, the forward pass runs.
    let out = pruner
        .forward(&sides.input(DType::F32))
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(out.logits.len(), 3);
    let refused = Pruner::builder()
        .weights(fixture.weights())
        .precision(Precision::Bf16)
        .build();
    assert!(
        matches!(refused, Err(Error::Unsupported(Unsupported::Bf16OnOaNet))),
        "{refused:?}"
    );
}

/// A fundamental-matrix OANet checkpoint (`"fundamental": true`, as OANet's GL3D models
/// are trained) runs through `prune_fundamental`: the network sees each image's pixels in
/// its normalising frame, and its F in pixels is `T2^T F_n T1` of the F_n it computes
/// there; camera-normalised matches are refused.
#[test]
fn a_fundamental_matrix_checkpoint_sees_normalised_pixels() {
    let fixture = Fixture { name: "plain" };
    let bytes = common::rewrite_weights(&fixture.path(), |_, m| {
        let mut cfg: serde_json::Value = serde_json::from_str(&m["config"]).expect("config");
        cfg["fundamental"] = serde_json::json!(true);
        m.insert("config".into(), cfg.to_string());
    });
    let weights = Weights::from_bytes(bytes, "plain-fundamental").unwrap_or_else(|e| panic!("{e}"));
    assert!(weights.architecture().fundamental());
    let pruner = Pruner::builder()
        .weights(weights.clone())
        .precision(Precision::F64)
        .build()
        .unwrap_or_else(|e| panic!("{e}"));
    // The fixture's first pair in pixels of a 640 x 480 camera with a 500-pixel focal.
    let k = gctnet::Intrinsics::new(500.0, 500.0, 320.0, 240.0);
    let corr = fixture.first_pair();
    let px: Vec<[f64; 4]> = corr
        .iter()
        .map(|c| {
            [
                k.fx * c[0] + k.cx,
                k.fy * c[1] + k.cy,
                k.fx * c[2] + k.cx,
                k.fy * c[3] + k.cy,
            ]
        })
        .collect();
    let pruned = pruner
        .prune_fundamental(&px[..], &k, &k, None)
        .unwrap_or_else(|e| panic!("{e}"));
    let f = pruned
        .fundamental
        .as_ref()
        .and_then(|f| f.network)
        .expect("the network's F in pixels");
    // The same network on the normalised pixels, by hand.
    let normalised =
        gctnet::model::normalise_pixel_pairs(std::slice::from_ref(&px)).expect("normalise");
    let rows: Vec<f64> = normalised[0]
        .correspondences
        .iter()
        .flatten()
        .copied()
        .collect();
    let x = Tensor::from_vec(rows, (1, px.len(), 4), &Device::Cpu).expect("x");
    let net = Network::build(&weights, Precision::F64, &Backend::Fused, None).expect("net");
    let f_n = net.forward(&x).expect("forward").essential[0].expect("F_n");
    let t = normalised[0].transforms;
    let want = t.t2.transpose() * f_n * t.t1;
    let flat = |m: &gctnet::nalgebra::Matrix3<f64>| {
        let m = m / m.norm();
        (0..3)
            .flat_map(move |i| (0..3).map(move |j| m[(i, j)]))
            .collect::<Vec<_>>()
    };
    assert!(rel_err_up_to_sign(&flat(&f), &flat(&want)) < 1e-12);
    match pruner.prune(&corr[..]) {
        Err(Error::Unsupported(Unsupported::ModelMismatch {
            trained: "fundamental",
            ..
        })) => {}
        other => panic!("camera-normalised matches to an F-mode checkpoint: {other:?}"),
    }
}
