//! Seeded mutation fuzzing of the readers: valid `.npy`, `.npz` and `.safetensors` files,
//! truncated, bit-flipped, overwritten, and with edited headers (shape, dtype, order,
//! offsets, configuration), go through the library's loaders in-process and through the
//! `gct-infer` binary. Every case must end in a result or a typed error: never a panic,
//! an abort or a hang. The counts are printed (`--nocapture`).

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::collections::BTreeMap;
use std::io::Write;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use gctnet::io::{parse_npy, parse_npz, write_npy_to, Array, ArrayData};
use gctnet::Weights;

/// A seeded generator (fastrand's wyrand), so every run tries the same cases.
struct Rng(fastrand::Rng);

impl Rng {
    fn seeded(seed: u64) -> Self {
        Self(fastrand::Rng::with_seed(seed))
    }

    fn next(&mut self) -> u64 {
        self.0.u64(..)
    }

    /// Uniform in `0..n` (0 when `n` is 0).
    fn below(&mut self, n: usize) -> usize {
        self.0.usize(..n.max(1))
    }

    fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
}

/// How far a case got: refused when read, read but refused later (weights: opened, then
/// refused while building the network), or accepted.
#[derive(Clone, Copy)]
enum Outcome {
    Refused = 0,
    RefusedLater = 1,
    Accepted = 2,
}

/// What each kind of mutation did, counted by outcome.
#[derive(Default)]
struct Tally(BTreeMap<String, [usize; 3]>);

impl Tally {
    fn add(&mut self, what: &str, outcome: Outcome) {
        self.0.entry(what.to_string()).or_default()[outcome as usize] += 1;
    }

    fn read(&mut self, what: &str, ok: bool) {
        self.add(
            what,
            if ok {
                Outcome::Accepted
            } else {
                Outcome::Refused
            },
        );
    }

    fn total(&self) -> usize {
        self.0.values().flatten().sum()
    }

    fn print(&self, title: &str) {
        println!(
            "{title}: {} cases (refused when read / refused later / accepted)",
            self.total()
        );
        for (what, [a, b, c]) in &self.0 {
            println!(
                "  {what:<22} {:>5} tried: {a:>5} / {b:>5} / {c:>5}",
                a + b + c
            );
        }
    }
}

/// Byte-level mutations any file format gets: truncation, bit flips, overwritten bytes,
/// inserted or deleted bytes. `hot` is the length of the header, where most are aimed.
fn mutate_bytes(rng: &mut Rng, bytes: &[u8], hot: usize) -> (&'static str, Vec<u8>) {
    let mut b = bytes.to_vec();
    let at = |rng: &mut Rng, len: usize| {
        if rng.below(4) > 0 {
            rng.below(hot.min(len))
        } else {
            rng.below(len)
        }
    };
    let kind = match rng.below(5) {
        0 => {
            b.truncate(at(rng, bytes.len()));
            "truncate"
        }
        1 => {
            for _ in 0..=rng.below(8) {
                let i = at(rng, b.len());
                b[i] ^= 1 << rng.below(8);
            }
            "bit flips"
        }
        2 => {
            let i = at(rng, b.len());
            for j in i..(i + 1 + rng.below(16)).min(b.len()) {
                let random = rng.next() as u8;
                b[j] = *rng.pick(&[0, 0xFF, b'9', b'(', b')', b',', b'"', b'-', random]);
            }
            "overwrite"
        }
        3 => {
            let i = at(rng, b.len());
            let n = 1 + rng.below(8);
            b.splice(i..i, (0..n).map(|_| rng.next() as u8));
            "insert bytes"
        }
        _ => {
            let i = at(rng, b.len());
            let end = (i + 1 + rng.below(8)).min(b.len());
            b.drain(i..end);
            "delete bytes"
        }
    };
    (kind, b)
}

fn npy_bytes(array: &Array) -> Vec<u8> {
    let mut c = std::io::Cursor::new(Vec::new());
    write_npy_to(&mut c, array).expect("write");
    c.into_inner()
}

/// The valid `.npy` seeds: the motorcycle pair's first rows in several dtypes and shapes.
fn npy_seeds() -> Vec<Vec<u8>> {
    let rows = gctnet::io::read_npy(common::testdata().join("motorcycle/pairs.npy"))
        .expect("pairs")
        .to_f64();
    let v: Vec<f64> = rows[..64 * 4].to_vec();
    [
        Array {
            shape: vec![64, 4],
            data: ArrayData::F64(v.clone()),
        },
        Array {
            shape: vec![2, 32, 4],
            data: ArrayData::F32(v.iter().map(|&x| x as f32).collect()),
        },
        Array {
            shape: vec![64, 4],
            data: ArrayData::I64(v.iter().map(|&x| (x * 1e3) as i64).collect()),
        },
        Array {
            shape: vec![16, 16],
            data: ArrayData::Bool(v.iter().map(|&x| x > 0.0).collect()),
        },
    ]
    .iter()
    .map(npy_bytes)
    .collect()
}

const DESCRS: &[&str] = &[
    "<f8", "<f4", ">f8", "<f2", "<i8", "<i4", "|u1", "|b1", "<c16", "|O", "<U3", "|V8", "<M8",
    "f8", "", "<f16",
];
const DIMS: &[&str] = &[
    "0",
    "1",
    "4",
    "64",
    "-1",
    "4294967296",
    "4611686018427387904",
    "18446744073709551615",
    "18446744073709551616",
    "1e3",
    "None",
];

/// A header rewritten with random values for its three keys (or a key missing or
/// malformed), followed by the seed's data or a cut of it.
fn edit_npy_header(rng: &mut Rng, data: &[u8]) -> (&'static str, Vec<u8>) {
    let shape = match rng.below(4) {
        0 => "()".to_string(),
        1 => format!("({},)", rng.pick(DIMS)),
        2 => format!(
            "({}, {})",
            rng.pick(DIMS),
            rng.pick(&["4", "3", "0", "4294967296"])
        ),
        _ => format!(
            "({}, {}, {})",
            rng.pick(DIMS),
            rng.pick(DIMS),
            rng.pick(&["4", "0", "2"])
        ),
    };
    let descr = rng.pick(DESCRS);
    let order = rng.pick(&["False", "True", "0", "'no'"]);
    let dict = match rng.below(6) {
        0 => format!("{{'descr': '{descr}', 'shape': {shape}, }}"),
        1 => format!("{{'descr': '{descr}', 'fortran_order': {order}, 'shape': {shape}"),
        2 => format!("{{'descr': [('a', '{descr}')], 'fortran_order': False, 'shape': {shape}, }}"),
        _ => format!("{{'descr': '{descr}', 'fortran_order': {order}, 'shape': {shape}, }}"),
    };
    let cut = if rng.below(3) == 0 {
        rng.below(data.len() + 1)
    } else {
        data.len()
    };
    ("header edit", common::npy_with_header(&dict, &data[..cut]))
}

fn npy_mutation(rng: &mut Rng, seeds: &[Vec<u8>]) -> (&'static str, Vec<u8>) {
    let seed = rng.pick(seeds);
    let header_len = 10 + u16::from_le_bytes([seed[8], seed[9]]) as usize;
    if rng.below(3) == 0 {
        edit_npy_header(rng, &seed[header_len..])
    } else {
        mutate_bytes(rng, seed, header_len)
    }
}

/// An `.npz` holding `entries` (name, raw bytes), deflated or stored.
fn npz_bytes(entries: &[(&str, Vec<u8>)], deflate: bool) -> Vec<u8> {
    use npyz::zip::{write::FileOptions, CompressionMethod, ZipWriter};
    let mut zip = ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let method = if deflate {
        CompressionMethod::Deflated
    } else {
        CompressionMethod::Stored
    };
    for (name, bytes) in entries {
        zip.start_file(*name, FileOptions::default().compression_method(method))
            .expect("entry");
        zip.write_all(bytes).expect("write");
    }
    zip.finish().expect("finish").into_inner()
}

fn npz_mutation(rng: &mut Rng, npy: &[Vec<u8>]) -> (&'static str, Vec<u8>) {
    let deflate = rng.below(2) == 0;
    if rng.below(2) == 0 {
        // A mutated array inside a well-formed archive.
        let (_, inner) = npy_mutation(rng, npy);
        let entries = [("x.npy", npy[0].clone()), ("y.npy", inner)];
        return ("inner array mutated", npz_bytes(&entries, deflate));
    }
    let valid = npz_bytes(
        &[("x.npy", npy[0].clone()), ("k.npy", npy[2].clone())],
        deflate,
    );
    let len = valid.len();
    mutate_bytes(rng, &valid, len)
}

/// A safetensors file with its header JSON `edit`ed structurally and re-assembled.
fn edit_safetensors_header(rng: &mut Rng, bytes: &[u8]) -> (&'static str, Vec<u8>) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).expect("json");
    let map = header.as_object_mut().expect("object");
    let names: Vec<String> = map
        .keys()
        .filter(|k| *k != "__metadata__")
        .cloned()
        .collect();
    let name = rng.pick(&names).clone();
    let what = match rng.below(5) {
        0 => {
            let dtype = rng.pick(&[
                "F32", "F16", "BF16", "F64", "I8", "I64", "BOOL", "U8", "F8_E4M3", "X",
            ]);
            map[&name]["dtype"] = (*dtype).into();
            "dtype edit"
        }
        1 => {
            let big = [0u64, 1, 7, 1 << 20, 1 << 32, 1 << 62, u64::MAX];
            let shape: Vec<u64> = (0..1 + rng.below(4)).map(|_| *rng.pick(&big)).collect();
            map[&name]["shape"] = serde_json::json!(shape);
            "shape edit"
        }
        2 => {
            let a = rng.next() % (bytes.len() as u64 * 2);
            let b = a + rng.next() % 4096;
            let offsets = if rng.below(2) == 0 { [a, b] } else { [b, a] };
            map[&name]["data_offsets"] = serde_json::json!(offsets);
            "offset edit"
        }
        3 => {
            let meta = map["__metadata__"].as_object_mut().expect("metadata");
            let mut cfg: serde_json::Value =
                serde_json::from_str(meta["config"].as_str().unwrap()).unwrap();
            let key = *rng.pick(&[
                "channels",
                "k",
                "gcet_clusters",
                "gcgt_clusters",
                "keep_rate",
                "sample_rate",
                "res_blocks",
                "heads",
                "aff_reduction",
                "attention_reduction",
                "input_channels",
            ]);
            let values = [
                serde_json::json!(0),
                serde_json::json!(-1),
                serde_json::json!(1e-9),
                serde_json::json!(1e300),
                serde_json::json!(u64::MAX),
                serde_json::json!(3),
                serde_json::json!("x"),
                serde_json::json!(null),
                serde_json::json!([4, 6, 8]),
            ];
            cfg[key] = rng.pick(&values).clone();
            meta.insert("config".into(), cfg.to_string().into());
            "config edit"
        }
        _ => {
            let meta = map["__metadata__"].as_object_mut().expect("metadata");
            let key = rng
                .pick(&["format", "format_version", "config"])
                .to_string();
            if rng.below(2) == 0 {
                meta.remove(&key);
            } else {
                meta.insert(key, "garbage".into());
            }
            "metadata edit"
        }
    };
    let text = header.to_string();
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend(text.as_bytes());
    out.extend(&bytes[8 + n..]);
    (what, out)
}

/// A small valid weights file: the fixture's metadata and a few of its tensors (building a
/// network from it stops at the first missing tensor, a typed error).
fn small_weights() -> Vec<u8> {
    common::rewrite_fixture(|t, _| t.retain(|e| e.0.starts_with("ds_0.conv.")))
}

fn safetensors_mutation(rng: &mut Rng, seed: &[u8]) -> (&'static str, Vec<u8>) {
    let hot = 8 + u64::from_le_bytes(seed[..8].try_into().unwrap()) as usize;
    if rng.below(2) == 0 {
        edit_safetensors_header(rng, seed)
    } else {
        mutate_bytes(rng, seed, hot)
    }
}

/// Opens mutated weights and, if they open, builds the network from them.
fn load_weights(bytes: Vec<u8>) -> Outcome {
    let Ok(w) = Weights::from_bytes(bytes, "<fuzz>") else {
        return Outcome::Refused;
    };
    let cfg = w.config().expect("a GCT-Net checkpoint").clone();
    match w.build(gctnet::candle_core::DType::F32, |vb| {
        gctnet::GctNet::new(vb, &cfg)
    }) {
        Ok(_) => Outcome::Accepted,
        Err(_) => Outcome::RefusedLater,
    }
}

/// Runs `cases` on a worker thread; a panic fails the test naming the case, a case that
/// does not finish within `limit` fails it as a hang.
fn in_process(
    title: &str,
    count: usize,
    limit: Duration,
    case: impl Fn(&mut Rng, &mut Tally) + Send + 'static,
) {
    let (tx, rx) = mpsc::channel();
    let worker = std::thread::spawn(move || {
        let mut tally = Tally::default();
        for i in 0..count {
            let mut rng = Rng::seeded(0x5EED_0000 + i as u64);
            let result = catch_unwind(AssertUnwindSafe(|| case(&mut rng, &mut tally)));
            if result.is_err() {
                let _ = tx.send(Err(i));
                return tally;
            }
            let _ = tx.send(Ok(i));
        }
        tally
    });
    for _ in 0..count {
        match rx.recv_timeout(limit) {
            Ok(Ok(_)) => {}
            Ok(Err(i)) => panic!(
                "{title}: case {i} (seed {:#x}) panicked",
                0x5EED_0000 + i as u64
            ),
            Err(_) => panic!("{title}: a case ran longer than {limit:?} (a hang)"),
        }
    }
    worker.join().expect("worker").print(title);
}

#[test]
fn npy_mutations_never_panic() {
    let seeds = npy_seeds();
    in_process(
        ".npy through parse_npy",
        4000,
        Duration::from_secs(10),
        move |rng, tally| {
            let (what, bytes) = npy_mutation(rng, &seeds);
            tally.read(what, parse_npy(&bytes).is_ok());
        },
    );
}

#[test]
fn npz_mutations_never_panic() {
    let npy = npy_seeds();
    in_process(
        ".npz through parse_npz",
        2000,
        Duration::from_secs(10),
        move |rng, tally| {
            let (what, bytes) = npz_mutation(rng, &npy);
            tally.read(what, parse_npz(&bytes).is_ok());
        },
    );
}

#[test]
fn safetensors_mutations_never_panic() {
    let small = small_weights();
    in_process(
        "small .safetensors through Weights",
        2000,
        Duration::from_secs(10),
        move |rng, tally| {
            let (what, bytes) = safetensors_mutation(rng, &small);
            tally.add(what, load_weights(bytes));
        },
    );
    // The whole f16 fixture, so that data-region damage reaches every tensor's checks.
    let full = std::fs::read(common::fixture("gctnet-random-f16.safetensors")).expect("fixture");
    let start = Instant::now();
    in_process(
        "full .safetensors through Weights",
        150,
        Duration::from_secs(30),
        move |rng, tally| {
            if rng.below(5) > 0 {
                let (what, bytes) = safetensors_mutation(rng, &full);
                return tally.add(what, load_weights(bytes));
            }
            // Damage to the tensor data alone: f16 values overwritten with an infinity, a NaN
            // or random bits, past the header (tensors are 2-byte aligned there).
            let hot = 8 + u64::from_le_bytes(full[..8].try_into().unwrap()) as usize;
            let mut bytes = full.clone();
            for _ in 0..=rng.below(4) {
                let i = hot + 2 * rng.below((bytes.len() - hot) / 2);
                let random = rng.next() as u16;
                let v = *rng.pick(&[0x7C00u16, 0xFC00, 0x7E00, random]);
                bytes[i..i + 2].copy_from_slice(&v.to_le_bytes());
            }
            tally.add("tensor data damage", load_weights(bytes));
        },
    );
    println!("  ({:.1} s)", start.elapsed().as_secs_f64());
}

/// Mutated inputs and weights through `gct-infer`: every run exits 0 or 1 (never a panic's
/// 101 or a signal), and every input is either in the results or named as failed.
#[test]
fn mutated_files_through_the_binary() {
    let dir = tempfile::tempdir().expect("dir");
    let seeds = npy_seeds();
    let weights = common::fixture("gctnet-random.safetensors");
    let mut rng = Rng::seeded(0xC11);
    let (mut inputs, mut runs, mut failed_inputs) = (0, 0, 0);
    let check = |o: &std::process::Output, args: &str| {
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(
            matches!(o.status.code(), Some(0 | 1)),
            "{args}: {:?}: {err}",
            o.status
        );
        assert!(!err.contains("panicked"), "{args}: {err}");
        err
    };
    for run in 0..10 {
        let files: Vec<String> = (0..20)
            .map(|i| {
                let (_, bytes) = npy_mutation(&mut rng, &seeds);
                // Some valid inputs among them, so results and failures mix.
                let bytes = if i % 5 == 0 { seeds[0].clone() } else { bytes };
                let path = dir.path().join(format!("r{run}_{i}.npy"));
                std::fs::write(&path, bytes).unwrap();
                path.display().to_string()
            })
            .collect();
        let o = common::run_within(
            std::process::Command::new(env!("CARGO_BIN_EXE_gct-infer"))
                .args(&files)
                .arg("--weights")
                .arg(&weights)
                .arg("--json"),
            Duration::from_secs(120),
        );
        check(&o, &format!("run {run}"));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON on stdout");
        let mut seen: Vec<String> = v["results"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["pair"] == 0)
            .map(|r| r["file"].as_str().unwrap().to_string())
            .collect();
        let failed = v["failed"].as_array().unwrap();
        failed_inputs += failed.len();
        seen.extend(
            failed
                .iter()
                .map(|f| f["file"].as_str().unwrap().to_string()),
        );
        seen.sort();
        let mut want = files.clone();
        want.sort();
        assert_eq!(seen, want, "run {run}: every input is accounted for");
        inputs += files.len();
        runs += 1;
    }
    let full = std::fs::read(&weights).expect("fixture");
    let pairs = common::testdata().join("motorcycle/pairs.npy");
    for i in 0..10 {
        let (what, bytes) = safetensors_mutation(&mut rng, &full);
        let path = dir.path().join(format!("w{i}.safetensors"));
        std::fs::write(&path, bytes).unwrap();
        let o = common::run_within(
            std::process::Command::new(env!("CARGO_BIN_EXE_gct-infer"))
                .arg(&pairs)
                .arg("--weights")
                .arg(&path)
                .arg("--quiet"),
            Duration::from_secs(120),
        );
        check(&o, what);
        runs += 1;
    }
    println!(
        "gct-infer: {runs} runs, {inputs} mutated or valid .npy inputs ({failed_inputs} refused), 10 mutated weights files"
    );
}

/// Found by `cargo fuzz`: a format 3 header whose length field claims 3.8 GB made the
/// header parser allocate that much from a 211-byte file.
#[test]
fn a_header_length_beyond_the_file_is_refused() {
    let mut bytes = b"\x93NUMPY\x03\x00".to_vec();
    bytes.extend(0xE3E3_E37Eu32.to_le_bytes());
    bytes.extend([b' '; 64]);
    assert_eq!(
        parse_npy(&bytes).unwrap_err(),
        "the header's length field says it ends at byte 3823362954, but the file has 76 bytes (truncated?)"
    );
}
