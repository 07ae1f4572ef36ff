//! The loader's errors: each bad weights file gives a typed error whose message names the
//! file and the tensor at fault. Files are derived from the converted fixture.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::DType;
use gctnet::{Error, GctNet, Weights, WeightsError};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

fn fixture_bytes() -> Vec<u8> {
    std::fs::read(common::fixture("gctnet-random.safetensors")).expect("fixture")
}

/// Rewrites the fixture: `edit` may change the tensor list (name -> (dtype, shape, bytes))
/// and the metadata.
fn rewrite(
    name: &str,
    edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut HashMap<String, String>),
) -> PathBuf {
    let bytes = fixture_bytes();
    let st = SafeTensors::deserialize(&bytes).expect("fixture parses");
    let (_, meta) = SafeTensors::read_metadata(&bytes).expect("header");
    let mut metadata = meta.metadata().clone().unwrap_or_default();
    let mut tensors: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(k, v)| (k, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    edit(&mut tensors, &mut metadata);
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(k, d, s, b)| (k.clone(), TensorView::new(*d, s.clone(), b).expect("view")))
        .collect();
    let out = safetensors::serialize(views, Some(metadata)).expect("serialize");
    let path = std::env::temp_dir().join(format!(
        "gctnet-test-{}-{name}.safetensors",
        std::process::id()
    ));
    std::fs::write(&path, out).expect("write");
    path
}

fn build(path: &Path) -> Result<GctNet, Error> {
    let w = Weights::open(path)?;
    let cfg = w.config().clone();
    w.build(DType::F32, |vb| GctNet::new(vb, &cfg))
}

#[test]
fn fixture_loads_and_every_tensor_is_used() {
    let w = Weights::open(common::fixture("gctnet-random.safetensors")).expect("opens");
    assert_eq!(w.config(), &gctnet::Config::default());
    assert_eq!(w.metadata()["format"], "gctnet");
    build(&common::fixture("gctnet-random.safetensors")).expect("builds");
}

#[test]
fn missing_key_is_named() {
    let key = "ds_0.gc.inter1.gamma";
    let path = rewrite("missing", |t, _| t.retain(|e| e.0 != key));
    let err = build(&path).unwrap_err();
    assert!(
        matches!(&err, Error::Weights(WeightsError::MissingKey { key: k, .. }) if k == key),
        "{err:?}"
    );
    assert_eq!(
        err.to_string(),
        format!("{}: missing tensor `{key}`", path.display())
    );
}

#[test]
fn wrong_shape_is_named() {
    let key = "ds_1.gsg.conv2.2.weight";
    let path = rewrite("shape", |t, _| {
        let e = t.iter_mut().find(|e| e.0 == key).expect("key");
        e.2 = vec![512, 256, 1, 2];
    });
    let err = build(&path).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "{}: tensor `{key}` has shape [512, 256, 1, 2], expected [512, 512, 1, 1]",
            path.display()
        )
    );
}

#[test]
fn integer_tensor_is_rejected() {
    let key = "linear.bias";
    let path = rewrite("dtype", |t, _| {
        let e = t.iter_mut().find(|e| e.0 == key).expect("key");
        e.1 = Dtype::I32;
    });
    let err = build(&path).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "{}: tensor `{key}` has dtype I32, expected a float type (f32, f16, bf16, f64)",
            path.display()
        )
    );
}

#[test]
fn unexpected_key_is_named() {
    let path = rewrite("extra", |t, _| {
        t.push(("ds_2.conv.0.weight".into(), Dtype::F32, vec![1], vec![0; 4]))
    });
    let err = build(&path).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "{}: unexpected tensor `ds_2.conv.0.weight` (is this a checkpoint of another architecture?)",
            path.display()
        )
    );
}

#[test]
fn non_finite_weight_is_named() {
    let key = "ds_0.conv.0.bias";
    let path = rewrite("nan", |t, _| {
        let e = t.iter_mut().find(|e| e.0 == key).expect("key");
        e.3[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    let err = build(&path).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "{}: tensor `{key}` holds a non-finite value",
            path.display()
        )
    );
}

#[test]
fn truncated_file_is_corrupt() {
    let mut bytes = fixture_bytes();
    bytes.truncate(bytes.len() - 1000);
    let path = std::env::temp_dir().join(format!(
        "gctnet-test-{}-truncated.safetensors",
        std::process::id()
    ));
    std::fs::write(&path, &bytes).expect("write");
    let err = Weights::open(&path).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "{}: not a valid safetensors file: tensor data does not match the file length (truncated?)",
            path.display()
        )
    );
}

#[test]
fn corrupt_header_is_reported() {
    let mut bytes = fixture_bytes();
    bytes[8] = b'#';
    let path = std::env::temp_dir().join(format!(
        "gctnet-test-{}-header.safetensors",
        std::process::id()
    ));
    std::fs::write(&path, &bytes).expect("write");
    let err = Weights::open(&path).unwrap_err();
    assert!(matches!(err, WeightsError::Corrupt { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.starts_with(&format!(
            "{}: not a valid safetensors file: header is not valid JSON",
            path.display()
        )),
        "{msg}"
    );
}

#[test]
fn file_without_gctnet_metadata_is_refused() {
    let path = rewrite("meta", |_, m| {
        m.remove("format");
    });
    let err = Weights::open(&path).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "{}: not a gctnet weights file: no `format` metadata entry (convert checkpoints with convert/convert.py)",
            path.display()
        )
    );
}

#[test]
fn missing_file_is_named() {
    let err = Weights::open("/nonexistent/gctnet.safetensors").unwrap_err();
    assert!(
        err.to_string()
            .starts_with("/nonexistent/gctnet.safetensors: cannot read the file:"),
        "{err}"
    );
}
