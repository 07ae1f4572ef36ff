//! The loader's errors: each bad weights file gives a typed error whose message names the
//! file and the tensor at fault. Files are derived from the converted fixture.

mod common;

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use candle_core::DType;
use gctnet::{Error, GctNet, Weights, WeightsError};
use safetensors::tensor::Dtype;
use tempfile::TempPath;

fn fixture_bytes() -> Vec<u8> {
    std::fs::read(common::fixture("gctnet-random.safetensors")).expect("fixture")
}

/// `bytes` in a temporary `.safetensors` file, deleted when the path is dropped.
fn temp_file(bytes: &[u8]) -> TempPath {
    let mut f = tempfile::Builder::new()
        .prefix("gctnet-test-")
        .suffix(".safetensors")
        .tempfile()
        .expect("temp file");
    f.write_all(bytes).expect("write");
    f.into_temp_path()
}

/// The fixture rewritten by `edit` (see [`common::rewrite_fixture`]) in a temporary file.
fn rewrite(
    edit: impl FnOnce(&mut Vec<common::TensorEntry>, &mut HashMap<String, String>),
) -> TempPath {
    temp_file(&common::rewrite_fixture(edit))
}

fn build(path: &Path) -> Result<GctNet, Error> {
    let w = Weights::open(path)?;
    let cfg = w.config().expect("a GCT-Net checkpoint").clone();
    w.build(DType::F32, |vb| GctNet::new(vb, &cfg))
}

#[test]
fn fixture_loads_and_every_tensor_is_used() {
    let w = Weights::open(common::fixture("gctnet-random.safetensors")).expect("opens");
    assert_eq!(w.config().expect("GCT-Net"), &gctnet::Config::default());
    assert_eq!(w.metadata()["format"], "gctnet");
    build(&common::fixture("gctnet-random.safetensors")).expect("builds");
}

#[test]
fn missing_key_is_named() {
    let key = "ds_0.gc.inter1.gamma";
    let path = rewrite(|t, _| t.retain(|e| e.0 != key));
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
    let path = rewrite(|t, _| {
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
    let path = rewrite(|t, _| {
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
    let path =
        rewrite(|t, _| t.push(("ds_2.conv.0.weight".into(), Dtype::F32, vec![1], vec![0; 4])));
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
    let path = rewrite(|t, _| {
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
    let path = temp_file(&bytes);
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
    let path = temp_file(&bytes);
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
    let path = rewrite(|_, m| {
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

/// An OANet file from the converter (`testdata/oanet-model/`) is refused by its
/// architecture, not by the GCT-Net configuration it lacks; `gctnet` is GCT-Net's own.
/// An OANet file opens as OANet, and asking it for GCT-Net's configuration names the file
/// and both architectures; an architecture this engine does not run is refused by name,
/// and `gctnet` is GCT-Net.
#[test]
fn the_architecture_entry_selects_the_network() {
    let path = common::testdata().join("oanet-model/plain.safetensors");
    let oanet = Weights::open(&path).unwrap_or_else(|e| panic!("{e}"));
    let mut want = gctnet::OaNetConfig::default();
    (want.channels, want.clusters) = (32, 16);
    assert_eq!(oanet.architecture(), &gctnet::Architecture::OaNet(want));
    let err = oanet.config().unwrap_err();
    assert_eq!(
        err.to_string(),
        format!("{}: holds an OANet checkpoint, not GCT-Net", path.display())
    );
    let path = rewrite(|_, m| {
        m.insert("architecture".into(), "clnet".into());
    });
    let err = Weights::open(&path).unwrap_err();
    assert!(
        matches!(&err, WeightsError::UnsupportedArchitecture { architecture, .. } if architecture == "clnet"),
        "{err:?}"
    );
    assert!(err.to_string().contains("a `clnet` checkpoint"), "{err}");
    let path = rewrite(|_, m| {
        m.insert("architecture".into(), "gctnet".into());
    });
    build(&path).expect("architecture `gctnet` is GCT-Net");
}

/// An OANet file whose metadata or tensors do not match: each problem named by its key.
#[test]
fn oanet_files_that_do_not_match_are_refused_by_key() {
    use serde_json::json;
    let plain = common::testdata().join("oanet-model/plain.safetensors");
    type Edit<'a> = &'a dyn Fn(&mut Vec<common::TensorEntry>, &mut HashMap<String, String>);
    let edited = |edit: Edit| temp_file(&common::rewrite_weights(&plain, |t, m| edit(t, m)));
    let with_config = |key: &str, value: serde_json::Value| {
        edited(&|_, m| {
            let mut cfg: serde_json::Value = serde_json::from_str(&m["config"]).expect("config");
            cfg[key] = value.clone();
            m.insert("config".into(), cfg.to_string());
        })
    };
    let build = |path: &Path| {
        let w = Weights::open(path)?;
        gctnet::Network::build(&w, gctnet::Precision::F32, &gctnet::Backend::Fused, None)
    };
    for (key, value, reason) in [
        ("side_channels", json!(3), "must be 0, 1 or 2"),
        ("stage_depth", json!(3), "must be even"),
        ("clusters", json!(0), "must lie in 1..=65536"),
    ] {
        let path = with_config(key, value.clone());
        match Weights::open(&path) {
            Err(WeightsError::BadConfig { source, .. }) => {
                assert_eq!(source.key, key);
                assert!(source.reason.contains(reason), "{key}: {}", source.reason);
            }
            other => panic!("{key} = {value}: expected BadConfig, got {other:?}"),
        }
    }
    // GCT-Net's configuration under `architecture` = `oanet`: an unknown field, named.
    let path = edited(&|_, m| {
        m.insert(
            "config".into(),
            serde_json::to_string(&gctnet::Config::default()).unwrap(),
        );
    });
    let err = Weights::open(&path).unwrap_err().to_string();
    assert!(err.contains("unknown field `k`"), "{err}");
    // One block more per group than the file holds: the first missing tensor is named.
    let err = build(&with_config("stage_depth", json!(8))).unwrap_err();
    assert!(
        matches!(&err, Error::Weights(WeightsError::MissingKey { key, .. }) if key.starts_with("weights_init.l1_1.3.")),
        "{err:?}"
    );
    // One fewer: the tensors no block reads are named.
    let err = build(&with_config("stage_depth", json!(4))).unwrap_err();
    assert!(
        matches!(&err, Error::Weights(WeightsError::UnexpectedKey { key, .. }) if key.contains(".2.")),
        "{err:?}"
    );
    let key = "weights_iter.0.l2.1.conv2.2.weight";
    let err = build(&edited(&|t, _| t.retain(|e| e.0 != key))).unwrap_err();
    assert!(
        matches!(&err, Error::Weights(WeightsError::MissingKey { key: k, .. }) if k == key),
        "{err:?}"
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

/// The converter's `config` entry with one key set to `value` (JSON).
fn with_config(key: &str, value: serde_json::Value) -> TempPath {
    rewrite(|_, m| {
        let mut cfg: serde_json::Value = serde_json::from_str(&m["config"]).expect("config");
        cfg[key] = value;
        m.insert("config".into(), cfg.to_string());
    })
}

#[test]
fn config_values_out_of_range_are_named() {
    use serde_json::json;
    for (key, value, reason) in [
        // 1e-9 keeps no correspondence: every forward pass used to search for a minimum N
        // forever.
        (
            "keep_rate",
            json!(1e-9),
            "no input of up to 4294967295 correspondences keeps 8",
        ),
        ("keep_rate", json!(0.0), "must lie in (0, 1]"),
        ("keep_rate", json!(1.5), "must lie in (0, 1]"),
        ("sample_rate", json!(-0.2), "must lie in (0, 1]"),
        ("k", json!(8), "need k = 9"),
        ("channels", json!(0), "must lie in 1..=65536"),
        ("gcgt_clusters", json!(1u64 << 40), "must lie in 1..=65536"),
        ("heads", json!(3), "must divide channels = 128"),
        ("res_blocks", json!(0), "must lie in 1..=65536"),
        (
            "input_channels",
            json!([4, 4]),
            "ds_0 reads (x1, y1, x2, y2)",
        ),
    ] {
        let path = with_config(key, value.clone());
        let start = std::time::Instant::now();
        let err = Weights::open(&path).unwrap_err();
        assert!(start.elapsed().as_secs_f64() < 1.0, "{key}: slow to refuse");
        assert!(
            matches!(&err, WeightsError::BadConfig { source, .. } if source.key == key),
            "{key} = {value}: {err:?}"
        );
        let msg = err.to_string();
        assert!(
            msg.starts_with(&format!(
                "{}: metadata `config`: `{key}` = ",
                path.display()
            )) && msg.contains(reason),
            "{key} = {value}: {msg}"
        );
    }
}

/// Fundamental-matrix mode is the converter's `"fundamental": true` (docs/converting.md);
/// a file without the key, as every file converted before it existed, is E mode.
#[test]
fn fundamental_mode_is_read_from_the_config_and_absent_means_e_mode() {
    let fixture = Weights::open(common::fixture("gctnet-random.safetensors")).expect("opens");
    let stored: serde_json::Value =
        serde_json::from_str(&fixture.metadata()["config"]).expect("config");
    assert!(
        stored.get("fundamental").is_none(),
        "the fixture predates the key"
    );
    assert!(!fixture.config().expect("GCT-Net").fundamental);

    let path = with_config("fundamental", serde_json::json!(true));
    let w = Weights::open(&path).expect("opens");
    assert!(w.config().expect("GCT-Net").fundamental);
    let mut fundamental = gctnet::Config::default();
    fundamental.fundamental = true;
    assert_eq!(w.config().expect("GCT-Net"), &fundamental);
    let cfg = w.config().expect("a GCT-Net checkpoint").clone();
    w.build(DType::F32, |vb| GctNet::new(vb, &cfg))
        .expect("the same tensors build the same network");
    assert!(
        !Weights::open(with_config("fundamental", serde_json::json!(false)))
            .expect("opens")
            .config()
            .expect("GCT-Net")
            .fundamental
    );

    // The key written back as the converter writes it: only in fundamental-matrix mode.
    let written = serde_json::to_value(gctnet::Config::default()).expect("serialises");
    assert!(written.get("fundamental").is_none());
    let written = serde_json::to_value(cfg).expect("serialises");
    assert_eq!(written["fundamental"], serde_json::json!(true));

    let path = with_config("fundamental", serde_json::json!("yes"));
    let err = Weights::open(&path).unwrap_err();
    assert!(
        matches!(&err, WeightsError::NotGctnet { reason, .. } if reason.contains("fundamental") || reason.contains("boolean")),
        "{err:?}"
    );
}

#[test]
fn min_points_ends_for_every_rate() {
    let base = gctnet::Config::default();
    assert_eq!(base.min_points(), 32);
    for keep_rate in [1e-9, 1e-300, 0.0, -1.0, f64::NAN] {
        let mut cfg = base.clone();
        cfg.keep_rate = keep_rate;
        assert_eq!(cfg.min_points(), usize::MAX, "keep_rate {keep_rate}");
    }
    // The bisection agrees with the definition: the first N that passes every block.
    for keep_rate in [0.1, 0.25, 0.5, 0.7, 1.0] {
        for sample_rate in [0.01, 0.2, 1.0] {
            let mut cfg = base.clone();
            cfg.keep_rate = keep_rate;
            cfg.sample_rate = sample_rate;
            let first = (1..10_000)
                .find(|&n| {
                    let n1 = cfg.kept_after_first(n);
                    n1 >= 9
                        && cfg.kept_after_second(n) >= 8
                        && (n1 as f64 * sample_rate).floor() >= 1.0
                })
                .expect("found");
            assert_eq!(cfg.min_points(), first, "{keep_rate} {sample_rate}");
        }
    }
}

#[test]
fn a_directory_is_not_a_weights_file() {
    let dir = tempfile::tempdir().expect("dir");
    let err = Weights::open(dir.path()).unwrap_err();
    assert!(matches!(err, WeightsError::IsDirectory { .. }), "{err:?}");
    assert_eq!(
        err.to_string(),
        format!(
            "{}: is a directory, not a safetensors weights file",
            dir.path().display()
        )
    );
}

/// The file is read once, not mapped: replacing or truncating it after `open` changes
/// nothing in the loaded weights.
#[test]
fn weights_are_read_not_mapped() {
    let path = temp_file(&fixture_bytes());
    let w = Weights::open(&path).expect("opens");
    std::fs::write(&path, b"").expect("truncate");
    let cfg = w.config().expect("a GCT-Net checkpoint").clone();
    w.build(DType::F32, |vb| GctNet::new(vb, &cfg))
        .expect("builds from the bytes read at open");
}
