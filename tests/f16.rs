//! The f16 conversion of the fixture: every tensor equals the f32 one rounded to f16, and
//! the f16 file runs end to end (computed in f32). How far its outputs move from the f32
//! goldens is printed as information, not asserted as parity.

mod common;

use candle_core::DType;
use common::{load_net, rel_err, rel_err_up_to_sign, values, Golden};
use gctnet::{Trace, Weights};

#[test]
fn f16_tensors_are_the_f32_ones_rounded() {
    let w32 = Weights::open(common::fixture("gctnet-random.safetensors")).expect("f32 fixture");
    let w16 = Weights::open(common::fixture("gctnet-random-f16.safetensors")).expect("f16 fixture");
    assert_eq!(w32.tensor_names(), w16.tensor_names());
    assert_eq!(w32.architecture(), w16.architecture());
    for key in w32.tensor_names() {
        let a = w32.raw_tensor(&key).expect("read").expect("present");
        let b = w16.raw_tensor(&key).expect("read").expect("present");
        assert_eq!(b.dtype(), DType::F16, "{key}");
        let rounded = a.to_dtype(DType::F16).expect("round");
        let bits = |t: &candle_core::Tensor| -> Vec<u16> {
            t.flatten_all()
                .and_then(|t| t.to_vec1::<half::f16>())
                .expect("f16 values")
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        assert_eq!(
            bits(&rounded),
            bits(&b),
            "{key}: f16 tensor is not the f32 one rounded to nearest"
        );
    }
}

#[test]
fn f16_weights_run_end_to_end() {
    let golden = Golden::new("f32", "b1_n2000");
    let net = load_net("gctnet-random-f16.safetensors", DType::F32);
    let trace = Trace::recording();
    let out = net
        .forward(&golden.input(), &trace)
        .unwrap_or_else(|e| panic!("{e}"));
    let got = trace.tensors();
    println!("f16 weights vs f32 goldens (information, not parity):");
    for name in ["ds_0.w0", "ds_0.w1", "ds_1.w0", "ds_1.w1", "ed"] {
        let v = values(&got[name]);
        assert!(v.iter().all(|x| x.is_finite()), "{name} not finite");
        println!(
            "  {name:<10} {:.3e}",
            rel_err(&v, &golden.array(name).to_f64())
        );
    }
    println!(
        "  E          {:.3e}",
        rel_err_up_to_sign(&values(&got["E"]), &golden.array("E").to_f64())
    );
    let ed = out.epipolar_distance[0]
        .as_ref()
        .expect("the golden pair has a network E");
    let flips = ed
        .iter()
        .zip(golden.array("ed").to_f64())
        .filter(|(a, b)| (**a < 1e-4) != (*b < 1e-4))
        .count();
    println!("  inlier decisions that differ: {flips} of {}", ed.len());
}

/// bf16 files (`convert.py --dtype bf16`) load too and compute in f32. The file is made
/// here from the f32 fixture, rounding each tensor to bf16.
#[test]
fn bf16_weights_load_and_run() {
    use safetensors::tensor::{Dtype, SafeTensors, TensorView};
    let bytes = std::fs::read(common::fixture("gctnet-random.safetensors")).expect("fixture");
    let st = SafeTensors::deserialize(&bytes).expect("parses");
    let (_, meta) = SafeTensors::read_metadata(&bytes).expect("header");
    let mut metadata = meta.metadata().clone().unwrap_or_default();
    metadata.insert("dtype".into(), "bf16".into());
    let converted: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(name, v)| {
            let data: Vec<u8> = v
                .data()
                .chunks_exact(4)
                .flat_map(|c| {
                    half::bf16::from_f32(f32::from_le_bytes([c[0], c[1], c[2], c[3]])).to_le_bytes()
                })
                .collect();
            (name, v.shape().to_vec(), data)
        })
        .collect();
    let views: Vec<(String, TensorView)> = converted
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                TensorView::new(Dtype::BF16, s.clone(), d).expect("view"),
            )
        })
        .collect();
    // Deleted when `path` is dropped.
    let path = tempfile::Builder::new()
        .suffix(".safetensors")
        .tempfile()
        .expect("temp file")
        .into_temp_path();
    std::fs::write(
        &path,
        safetensors::serialize(views, Some(metadata)).expect("serialize"),
    )
    .expect("write");

    let w = Weights::open(&path).expect("bf16 opens");
    let gamma = w
        .raw_tensor("ds_0.gc.inter1.gamma")
        .expect("read")
        .expect("present");
    assert_eq!(gamma.dtype(), DType::BF16);
    let cfg = w.config().expect("a GCT-Net checkpoint").clone();
    let net = w
        .build(DType::F32, |vb| gctnet::GctNet::new(vb, &cfg))
        .expect("builds in f32");
    let golden = Golden::new("f32", "b2_n256");
    let out = net.forward(&golden.input(), &Trace::off()).expect("runs");
    assert!(out.epipolar_distance.iter().all(|ed| ed
        .as_ref()
        .is_some_and(|ed| ed.iter().all(|d| d.is_finite()))));
    let w1 = values(&out.logits[1]);
    let err = rel_err(&w1, &golden.array("ds_0.w1").to_f64());
    println!("bf16 weights: ds_0.w1 moves {err:.2e} from the f32 golden (information)");
    assert!(w1.iter().all(|v| v.is_finite()));
}
