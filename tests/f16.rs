//! f16 weights. The f16 conversion of the fixture: every tensor equals the f32 one
//! rounded to f16, and the f16 file runs end to end (computed in f32); how far its
//! outputs move from the f32 goldens is printed as information, not asserted as parity
//! (the random-weight network is chaotic under rounding). The bundled f16 weights against
//! the f32 sources they could have been rounded from, on real pairs: bounded.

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

/// An f32 weights file whose every value lies in the f16 rounding cell of the bundled
/// weights, near one of its corners: each value moved from the stored one by `0.49` of
/// the way to a neighbouring f16 value, chosen at random (`seed`). Returns the
/// file's bytes after checking that every value rounds back to the stored bits.
fn f32_source_of_bundled(seed: u64) -> Vec<u8> {
    use half::f16;
    use rand::{Rng, SeedableRng};
    use safetensors::tensor::Dtype;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let path = common::repository().join("crates/gctnet-weights/gctnet-default.safetensors");
    common::rewrite_weights(&path, |tensors, metadata| {
        metadata.insert("dtype".into(), "f32".into());
        for (key, dtype, _, bytes) in tensors.iter_mut() {
            assert_eq!(*dtype, Dtype::F16, "{key}: the bundled weights are f16");
            let mut source = Vec::with_capacity(2 * bytes.len());
            for c in bytes.chunks_exact(2) {
                let stored = f16::from_le_bytes([c[0], c[1]]);
                assert!(stored.is_finite(), "{key}: {stored}");
                let v = stored.to_f32();
                // The neighbour away from zero or towards it (sign-magnitude bits: one
                // up or one down), at random; a zero's cell lies on its own sign's side.
                let away = v == 0.0 || rng.random::<bool>();
                let bits = stored.to_bits();
                let neighbour = f16::from_bits(if away { bits + 1 } else { bits - 1 }).to_f32();
                let moved = v + 0.49 * (neighbour - v);
                assert_eq!(
                    f16::from_f32(moved).to_bits(),
                    stored.to_bits(),
                    "{key}: {moved} does not round to {stored}"
                );
                source.extend(moved.to_le_bytes());
            }
            *dtype = Dtype::F32;
            *bytes = source;
        }
    })
}

/// The bundled weights are an f16 rounding of the trained f32 checkpoint, which is not
/// in the repository. Whatever that source was, each of its values lies in the f16
/// rounding cell of the stored one; three sources near the cells' corners (every value
/// 0.49 of an f16 step away, the largest change rounding could hide) run on the bundled
/// real pairs beside the stored weights, all computing in f32 with the default robust
/// pose. This bounds what storing the model in f16 costs. Measured (AMD EPYC, AVX-512
/// kernels): 0.89 % of the network's inlier decisions differ, the poses agree at the
/// median (0.0000 degrees), and 3 of the 42 pair-sources are 1 degree or more apart,
/// all chessboards, whose pose turns on rounding (their plane admits a second motion:
/// 44 and 86 degrees off). The limits leave room for other kernels' summation orders.
#[test]
fn bundled_f16_weights_against_the_f32_sources_they_round_from() {
    use gctnet::dataset::Dataset;
    use gctnet::geometry::pose_error;
    use gctnet::Pruner;
    let pruner = |weights: Weights| Pruner::builder().weights(weights).build().expect("pruner");
    let stored = pruner(Weights::bundled().expect("bundled weights"));
    let sources: Vec<Pruner> = (0..3)
        .map(|seed| {
            let w = Weights::from_bytes(f32_source_of_bundled(seed), format!("<source {seed}>"))
                .expect("the source file opens");
            pruner(w)
        })
        .collect();
    let mut data = Dataset::open(common::testdata().join("stereo_pairs")).expect("pairs");
    let (mut flips, mut total, mut worst_probability) = (0usize, 0usize, 0.0f64);
    let mut degrees = Vec::new();
    println!("f32 sources at the f16 cells' corners against the bundled weights:");
    for i in 0..data.len() {
        let pair = data.read(i).expect("pair");
        let a = stored.prune(&pair.correspondences).expect("stored");
        for (seed, source) in sources.iter().enumerate() {
            let b = source.prune(&pair.correspondences).expect("source");
            let (na, nb) = (&a.network, &b.network);
            let differ = na
                .inlier_mask
                .iter()
                .zip(&nb.inlier_mask)
                .filter(|(x, y)| x != y)
                .count();
            let probability = na
                .probability
                .iter()
                .zip(&nb.probability)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max);
            let (eq, et) = pose_error(
                &b.pose().expect("source pose").pose,
                &a.pose().expect("stored pose").pose,
            );
            let deg = eq.max(et).to_degrees();
            println!(
                "  {:<16} source {seed}: {differ:>3} decisions differ, probabilities {probability:.4} apart, pose {deg:.3} deg",
                pair.name,
            );
            flips += differ;
            total += na.inlier_mask.len();
            worst_probability = worst_probability.max(probability);
            degrees.push(deg);
        }
    }
    let rate = flips as f64 / total as f64;
    let over = degrees.iter().filter(|&&d| d >= 1.0).count();
    degrees.sort_by(f64::total_cmp);
    let median = degrees[degrees.len() / 2];
    println!(
        "  all: {:.3} % of decisions differ, probabilities at most {worst_probability:.4} apart; pose median {median:.4} deg, {over} of {} 1 deg or more apart",
        100.0 * rate,
        degrees.len()
    );
    assert!(
        rate < 0.015,
        "{:.3} % of inlier decisions differ",
        100.0 * rate
    );
    assert!(median < 0.05, "poses {median:.4} deg apart at the median");
    assert!(over <= 6, "{over} poses 1 deg or more apart");
}
