//! Shared helpers of the parity tests: the golden fixtures written by
//! `convert/make_golden.py` (see `testdata/golden/manifest.json`), tensors made from them,
//! the error measures of the parity method (docs/parity.md), and the documented output
//! fields (docs/cli.md).
#![allow(dead_code)]

use std::path::PathBuf;

use gctnet::candle_core::{DType, Device, Tensor};
use gctnet::io::{read_npy, Array};
use gctnet::{Backend, GctNet, Network, Precision, Weights};

/// The repository's root: the tests of every crate of the workspace share its
/// `testdata/` and `docs/`. `GCTNET_REPOSITORY` names it where a test binary runs away from
/// the tree it was built in (`bench/gpu_check.sh` on a GPU machine).
pub fn repository() -> PathBuf {
    if let Some(root) = std::env::var_os("GCTNET_REPOSITORY") {
        return PathBuf::from(root);
    }
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    manifest
        .ancestors()
        .find(|dir| dir.join("testdata").is_dir())
        .unwrap_or_else(|| panic!("no testdata/ above {}", manifest.display()))
        .to_path_buf()
}

pub fn testdata() -> PathBuf {
    repository().join("testdata")
}

pub fn manifest() -> serde_json::Value {
    let path = testdata().join("golden/manifest.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("manifest.json is valid JSON")
}

/// One golden set: `precision` is `f32` or `f64`, `set` is `b2_n256` or `b1_n2000`.
pub struct Golden {
    pub precision: &'static str,
    pub set: &'static str,
}

impl Golden {
    pub fn new(precision: &'static str, set: &'static str) -> Self {
        Self { precision, set }
    }

    pub fn dtype(&self) -> DType {
        match self.precision {
            "f64" => DType::F64,
            _ => DType::F32,
        }
    }

    /// The golden names of this set, from the manifest.
    pub fn names(&self) -> Vec<String> {
        manifest()["files"]
            .as_array()
            .expect("manifest has files")
            .iter()
            .filter(|f| f["set"] == self.set && f["precision"] == self.precision)
            .map(|f| f["name"].as_str().expect("name").to_string())
            .collect()
    }

    pub fn array(&self, name: &str) -> Array {
        let path = testdata()
            .join("golden")
            .join(self.precision)
            .join(self.set)
            .join(format!("{name}.npy"));
        read_npy(&path).unwrap_or_else(|e| panic!("{e}"))
    }

    /// A golden float tensor in this set's dtype, reshaped to `shape`.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Tensor {
        let a = self.array(name);
        let v = a.to_f64();
        assert_eq!(
            v.len(),
            shape.iter().product::<usize>(),
            "{name}: golden shape {:?} vs {shape:?}",
            a.shape
        );
        Tensor::from_vec(v, shape, &Device::Cpu)
            .and_then(|t| t.to_dtype(self.dtype()))
            .expect("tensor")
    }

    /// A golden index array as `u32` tensor of `shape`.
    pub fn indices(&self, name: &str, shape: &[usize]) -> Tensor {
        let v: Vec<u32> = self
            .array(name)
            .to_i64()
            .expect("indices")
            .iter()
            .map(|&i| i as u32)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    /// The golden network input as `[B, N, 4]`.
    pub fn input(&self) -> Tensor {
        let shape = self.array("x").shape;
        self.tensor("x", &[shape[0], shape[2], shape[3]])
    }
}

pub fn fixture(name: &str) -> PathBuf {
    testdata().join("fixture").join(name)
}

pub fn load_net(file: &str, dtype: DType) -> GctNet {
    let weights = Weights::open(fixture(file)).unwrap_or_else(|e| panic!("{e}"));
    let cfg = weights.config().expect("a GCT-Net checkpoint").clone();
    weights
        .build(dtype, |vb| GctNet::new(vb, &cfg))
        .unwrap_or_else(|e| panic!("{e}"))
}

/// The backends every parity suite runs on: the fused CPU engine, and the candle graph on
/// the device `GCTNET_TEST_DEVICE` names (default `cpu`; `cuda:0` in a `--features cuda`
/// build, as `bench/gpu_check.sh` runs it).
pub fn backends() -> Vec<Backend> {
    let spec = std::env::var("GCTNET_TEST_DEVICE").unwrap_or_else(|_| "cpu".into());
    let device = gctnet::api::device(&spec).unwrap_or_else(|e| panic!("GCTNET_TEST_DEVICE: {e}"));
    vec![Backend::Fused, Backend::Candle(device)]
}

/// A short name for reports: `fused` or `candle(Cpu)`.
pub fn backend_name(b: &Backend) -> String {
    match b {
        Backend::Fused => "fused".into(),
        Backend::Candle(d) => format!("candle({:?})", d.location()),
        other => format!("{other:?}"),
    }
}

/// A fixture network on `backend`.
pub fn load_network(file: &str, dtype: DType, backend: &Backend) -> Network {
    load_network_from(fixture(file), dtype, backend)
}

/// The network of the weights file `path` (any architecture) on `backend`.
pub fn load_network_from(
    path: impl AsRef<std::path::Path>,
    dtype: DType,
    backend: &Backend,
) -> Network {
    let weights = Weights::open(path).unwrap_or_else(|e| panic!("{e}"));
    let precision = match dtype {
        DType::F32 => Precision::F32,
        DType::F64 => Precision::F64,
        other => panic!("no precision computes in {other:?}"),
    };
    Network::build(&weights, precision, backend, None).unwrap_or_else(|e| panic!("{e}"))
}

pub fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<f64>())
        .expect("values")
}

pub fn index_values(t: &Tensor) -> Vec<i64> {
    t.to_dtype(DType::I64)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<i64>())
        .expect("indices")
}

/// The parity method's relative error, `max|a - b| / max|b|`.
pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "compared arrays differ in length");
    let num = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    let den = b.iter().map(|y| y.abs()).fold(0.0, f64::max);
    if den == 0.0 {
        num
    } else {
        num / den
    }
}

/// Relative error of essential matrices (rows of 9), each up to its sign.
pub fn rel_err_up_to_sign(a: &[f64], b: &[f64]) -> f64 {
    a.chunks(9)
        .zip(b.chunks(9))
        .map(|(x, y)| {
            let neg: Vec<f64> = x.iter().map(|v| -v).collect();
            rel_err(x, y).min(rel_err(&neg, y))
        })
        .fold(0.0, f64::max)
}

/// Collects named comparisons; fails once at the end listing every failure, so a run shows
/// all disagreeing layers, each under its own name.
#[derive(Default)]
pub struct Report {
    rows: Vec<(String, f64, f64)>,
    failures: Vec<String>,
}

impl Report {
    pub fn check(&mut self, name: &str, err: f64, tol: f64) {
        self.rows.push((name.to_string(), err, tol));
        // NaN fails too.
        if err.is_nan() || err > tol {
            self.failures.push(format!(
                "{name}: relative error {err:.3e} exceeds {tol:.1e}"
            ));
        }
    }

    pub fn check_equal(&mut self, name: &str, got: &[i64], want: &[i64]) {
        let differ = got.len() != want.len() || got.iter().zip(want).any(|(a, b)| a != b);
        self.rows.push((name.to_string(), differ as u8 as f64, 0.0));
        if differ {
            let n = got.iter().zip(want).filter(|(a, b)| a != b).count();
            self.failures
                .push(format!("{name}: {n} of {} indices differ", want.len()));
        }
    }

    pub fn fail(&mut self, msg: String) {
        self.failures.push(msg);
    }

    /// Prints the table (visible with `--nocapture`) and fails on any failure.
    pub fn finish(self, title: &str) {
        println!("{title}");
        for (name, err, tol) in &self.rows {
            println!("  {name:<28} {err:>10.3e}  (limit {tol:.1e})");
        }
        assert!(
            self.failures.is_empty(),
            "{title}:\n{}",
            self.failures.join("\n")
        );
    }
}

/// One tensor of a rewritten safetensors file: name, dtype, shape, bytes.
pub type TensorEntry = (String, safetensors::tensor::Dtype, Vec<usize>, Vec<u8>);

/// The f32 fixture's bytes, rewritten: `edit` may change the tensor list (sorted by name)
/// and the metadata.
pub fn rewrite_fixture(
    edit: impl FnOnce(&mut Vec<TensorEntry>, &mut std::collections::HashMap<String, String>),
) -> Vec<u8> {
    rewrite_weights(&fixture("gctnet-random.safetensors"), edit)
}

/// [`rewrite_fixture`] of any weights file.
pub fn rewrite_weights(
    path: &std::path::Path,
    edit: impl FnOnce(&mut Vec<TensorEntry>, &mut std::collections::HashMap<String, String>),
) -> Vec<u8> {
    use safetensors::tensor::{SafeTensors, TensorView};
    let bytes = std::fs::read(path).expect("weights file");
    let st = SafeTensors::deserialize(&bytes).expect("fixture parses");
    let (_, meta) = SafeTensors::read_metadata(&bytes).expect("header");
    let mut metadata = meta.metadata().clone().unwrap_or_default();
    let mut tensors: Vec<TensorEntry> = st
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
    safetensors::serialize(views, Some(metadata)).expect("serialize")
}

/// A version 1.0 `.npy` file with the header dictionary `dict` (e.g.
/// `{'descr': '<f8', 'fortran_order': False, 'shape': (2, 4), }`) followed by `data`,
/// padded as numpy pads it (header a multiple of 64 bytes, ending in a newline).
pub fn npy_with_header(dict: &str, data: &[u8]) -> Vec<u8> {
    let mut header = dict.to_string();
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    out.extend(data);
    out
}

/// Runs `cmd` to completion, killing it and failing the test if it takes longer than
/// `limit` (a hang).
pub fn run_within(
    cmd: &mut std::process::Command,
    limit: std::time::Duration,
) -> std::process::Output {
    use std::process::Stdio;
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starts");
    // Drain the pipes on threads so a full pipe cannot stall the child.
    let mut out = child.stdout.take().expect("stdout");
    let mut err = child.stderr.take().expect("stderr");
    let out = std::thread::spawn(move || {
        let mut v = Vec::new();
        std::io::Read::read_to_end(&mut out, &mut v).map(|_| v)
    });
    let err = std::thread::spawn(move || {
        let mut v = Vec::new();
        std::io::Read::read_to_end(&mut err, &mut v).map(|_| v)
    });
    let start = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{cmd:?} still running after {limit:?}: a hang");
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    };
    std::process::Output {
        status,
        stdout: out.join().expect("reader").expect("stdout"),
        stderr: err.join().expect("reader").expect("stderr"),
    }
}

/// A seeded-cases archive (`testdata/geometry/cases.npz`, `testdata/robust/cases.npz`).
pub type Npz = npyz::npz::NpzArchive<std::io::BufReader<std::fs::File>>;

/// Array `name` of a cases archive, panicking with its name when absent or mistyped.
pub fn npz_read<T: npyz::Deserialize>(npz: &mut Npz, name: &str) -> Vec<T> {
    npz.by_name(name)
        .unwrap_or_else(|e| panic!("cases.npz {name}: {e}"))
        .unwrap_or_else(|| panic!("cases.npz has no array {name}"))
        .into_vec::<T>()
        .unwrap_or_else(|e| panic!("cases.npz {name}: {e}"))
}

/// One row of an output-field table of docs/cli.md: its JSON names (dotted for nested
/// objects), its NPZ names (empty: JSON only) and when it is present.
pub struct DocField {
    pub json: Vec<String>,
    pub npz: Vec<String>,
    pub present: String,
}

/// The rows of docs/cli.md's table between `<!-- NAME:begin -->` and `<!-- NAME:end -->`.
pub fn documented_fields(name: &str) -> Vec<DocField> {
    let page = std::fs::read_to_string(repository().join("docs/cli.md")).expect("docs/cli.md");
    let (_, rest) = page
        .split_once(&format!("<!-- {name}:begin -->"))
        .unwrap_or_else(|| panic!("docs/cli.md has no table {name}"));
    let (table, _) = rest
        .split_once(&format!("<!-- {name}:end -->"))
        .expect("table end");
    let quoted = |cell: &str| -> Vec<String> {
        cell.split('`')
            .skip(1)
            .step_by(2)
            .map(String::from)
            .collect()
    };
    let rows: Vec<DocField> = table
        .lines()
        .filter(|l| l.starts_with('|'))
        .skip(2)
        .map(|l| {
            let cells: Vec<&str> = l.trim_matches('|').split('|').map(str::trim).collect();
            assert_eq!(cells.len(), 5, "docs/cli.md {name}: {l}");
            DocField {
                json: quoted(cells[0]),
                npz: quoted(cells[1]),
                present: cells[3].to_string(),
            }
        })
        .collect();
    assert!(!rows.is_empty(), "docs/cli.md {name} is empty");
    rows
}

/// The keys of one JSON result, nested objects' keys as `outer.inner`.
pub fn json_field_names(v: &serde_json::Value) -> std::collections::BTreeSet<String> {
    let mut names = std::collections::BTreeSet::new();
    for (k, x) in v.as_object().expect("a JSON object") {
        match x.as_object() {
            Some(inner) => names.extend(inner.keys().map(|i| format!("{k}.{i}"))),
            None => {
                names.insert(k.clone());
            }
        }
    }
    names
}

/// The array names of an NPZ file.
pub fn npz_names(path: &std::path::Path) -> std::collections::BTreeSet<String> {
    npyz::npz::NpzArchive::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .array_names()
        .map(String::from)
        .collect()
}

/// The documented names of `table`'s rows present under `present` (JSON, NPZ), with each
/// `STAGE` placeholder replaced by the given stages.
pub fn expected_fields(
    table: &str,
    present: &[&str],
    stages: &[&str],
) -> (
    std::collections::BTreeSet<String>,
    std::collections::BTreeSet<String>,
) {
    let expand = |names: &[String]| -> Vec<String> {
        names
            .iter()
            .flat_map(|n| match n.strip_suffix("STAGE") {
                Some(prefix) => stages.iter().map(|s| format!("{prefix}{s}")).collect(),
                None => vec![n.clone()],
            })
            .collect()
    };
    let rows = documented_fields(table);
    let chosen = rows
        .iter()
        .filter(|r| present.contains(&r.present.as_str()));
    let mut json = std::collections::BTreeSet::new();
    let mut npz = std::collections::BTreeSet::new();
    for r in chosen {
        json.extend(expand(&r.json));
        npz.extend(expand(&r.npz));
    }
    (json, npz)
}
