//! Evaluation: the summary metrics equal the authors' formulas as Python computes them
//! (python/gctnet_tools/evaluation/metrics.py on the formulas of
//! python/gctnet_tools/evaluation/evaluate.py, numbers made by
//! convert/make_eval_data.py), the OANet-format HDF5 reader returns what h5py wrote
//! (default and `libver='latest'` layouts), the `.npz` directory reader, and
//! `gct-infer eval`: its JSON keys, per-pair output, and a clear error naming file,
//! group and pair for every kind of malformed input (or a count with `--skip-bad`).

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::PathBuf;
use std::process::{Command, Output};

use gctnet::dataset::{Dataset, NpzDir, OanetFile};
use gctnet::eval::{summarise, Method, PairRecord};
use gctnet::geometry::{precision_recall_f1, FAILED_POSE_ERROR};
use gctnet::io::{read_npz, write_npz, Array, ArrayData};
use gctnet::DatasetErrorKind;
use serde_json::Value;

fn oanet(name: &str) -> PathBuf {
    common::testdata().join("oanet").join(name)
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gct-infer"))
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn tmp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gctnet-eval-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("tmp dir");
    dir
}

#[test]
fn summary_metrics_equal_the_python_formulas() {
    let path = common::testdata().join("eval_metrics/cases.json");
    let cases: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let cases = cases.as_array().unwrap();
    assert!(cases.len() >= 5);
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let bools = |v: &Value| -> Vec<bool> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|b| b.as_bool().unwrap())
                .collect()
        };
        let records: Vec<PairRecord> = case["errors_rad"]
            .as_array()
            .unwrap()
            .iter()
            .zip(case["masks"].as_array().unwrap())
            .map(|(e, m)| {
                let (q, t) = (e[0].as_f64().unwrap(), e[1].as_f64().unwrap());
                let (pred, labels) = (bools(&m["predicted"]), bools(&m["labels"]));
                PairRecord {
                    method: Method::Network,
                    seed: 0,
                    err_q: q,
                    err_t: t,
                    failed: (q, t) == FAILED_POSE_ERROR,
                    prf: precision_recall_f1(&pred, &labels),
                    n: pred.len(),
                    labelled: labels.iter().filter(|&&l| l).count(),
                    predicted: pred.iter().filter(|&&p| p).count(),
                    ms: 0.0,
                }
            })
            .collect();
        let got = summarise(&records);
        let want = &case["expected"];
        let mut compared = 0;
        for (key, value) in got.fields() {
            if key == "ms_per_pair" {
                continue;
            }
            let expected = want[key]
                .as_f64()
                .unwrap_or_else(|| panic!("{name}: no `{key}`"));
            assert!(
                (value - expected).abs() <= 1e-9,
                "{name}: {key} = {value}, Python {expected}"
            );
            compared += 1;
        }
        assert_eq!(compared, 12, "{name}");
    }
}

fn expected_arrays() -> Vec<(String, Array)> {
    read_npz(oanet("expected.npz")).expect("expected.npz")
}

fn expected(arrays: &[(String, Array)], key: &str) -> Vec<f64> {
    arrays
        .iter()
        .find(|(k, _)| k == key)
        .unwrap_or_else(|| panic!("expected.npz has no {key}"))
        .1
        .to_f64()
}

#[test]
fn hdf5_reader_returns_what_h5py_wrote_in_both_layouts() {
    let arrays = expected_arrays();
    for file in ["synthetic-default.hdf5", "synthetic-latest.hdf5"] {
        let mut data = OanetFile::open(oanet(file)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(data.len(), 4, "{file}");
        for i in 0..4 {
            let pair = data.read(i).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(pair.name, i.to_string());
            let xs: Vec<f64> = pair.correspondences.iter().flatten().copied().collect();
            assert_eq!(xs, expected(&arrays, &format!("xs_{i}")), "{file} pair {i}");
            let ys = expected(&arrays, &format!("ys_{i}"));
            let labels: Vec<bool> = ys.iter().map(|&d| d < 1e-4).collect();
            assert_eq!(pair.labels, labels, "{file} pair {i}");
            assert!(labels.iter().any(|&l| l) && labels.iter().any(|&l| !l));
            let r: Vec<f64> = pair.gt.r.transpose().iter().copied().collect();
            assert_eq!(r, expected(&arrays, &format!("Rs_{i}")), "{file} pair {i}");
            let t: Vec<f64> = pair.gt.t.iter().copied().collect();
            assert_eq!(t, expected(&arrays, &format!("ts_{i}")), "{file} pair {i}");
            let (ratios, mutuals) = (
                expected(&arrays, &format!("ratios_{i}")),
                expected(&arrays, &format!("mutuals_{i}")),
            );
            assert_eq!(pair.ratios.as_ref(), Some(&ratios), "{file} pair {i}");
            assert_eq!(pair.mutuals.as_ref(), Some(&mutuals), "{file} pair {i}");
            // As a checkpoint with both side channels reads them: ratio, then mutual.
            let sides = pair.side_channels(2).unwrap_or_else(|e| panic!("{e}"));
            let want: Vec<f64> = ratios
                .iter()
                .zip(&mutuals)
                .flat_map(|(&r, &m)| [r, m])
                .collect();
            assert_eq!(sides, want);
            assert!(pair.side_channels(0).unwrap().is_empty());
            let one = pair.side_channels(1).unwrap_err();
            assert_eq!(one.kind, DatasetErrorKind::BadValue, "{one}");
        }
    }
}

/// A checkpoint with side channels is evaluated on the ratios and mutual flags of an
/// OANet-format file; a pair without them is refused, naming the group it lacks.
#[test]
fn eval_gives_a_side_channel_checkpoint_the_pairs_ratios_and_mutual_flags() {
    let weights = common::testdata().join("oanet-model/sides.safetensors");
    let weights = weights.to_str().expect("UTF-8");
    let data = oanet("synthetic-default.hdf5");
    let summary = eval_json(&[data.to_str().unwrap(), "--weights", weights]);
    assert!(
        summary.to_string().contains("\"network+robust\""),
        "{summary}"
    );
    let out = bin()
        .args(["eval", "--weights", weights])
        .arg(common::testdata().join("stereo_pairs"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr(&out).contains("the pair has no `ratios`"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn hdf5_errors_name_file_group_and_pair() {
    let open_err = |file: &str| OanetFile::open(oanet(file)).unwrap_err();
    let e = open_err("missing-group.hdf5");
    assert_eq!(e.kind, DatasetErrorKind::Missing);
    assert_eq!(e.group.as_deref(), Some("ys"));
    assert!(e.to_string().contains("missing-group.hdf5") && e.to_string().contains("`ys`"));

    let e = open_err("missing-pair.hdf5");
    assert_eq!(e.group.as_deref(), Some("Rs"), "{e}");

    let read_err = |file: &str, ok: usize, bad: usize| {
        let mut data = OanetFile::open(oanet(file)).unwrap();
        data.read(ok).unwrap_or_else(|e| panic!("{file}: {e}"));
        data.read(bad).unwrap_err()
    };
    let e = read_err("bad-shape.hdf5", 0, 1);
    assert_eq!(
        (e.kind, e.group.as_deref(), e.pair.as_deref()),
        (DatasetErrorKind::BadShape, Some("xs"), Some("1"))
    );
    assert!(e.to_string().contains("[1, 256, 3]"), "{e}");
    let e = read_err("bad-dtype.hdf5", 0, 2);
    assert_eq!(
        (e.kind, e.group.as_deref(), e.pair.as_deref()),
        (DatasetErrorKind::BadDtype, Some("Rs"), Some("2"))
    );

    // Cut at two thirds: the reader must report it, for the file or for a pair.
    let truncated = oanet("truncated.hdf5");
    let e = match OanetFile::open(&truncated) {
        Err(e) => e,
        Ok(mut data) => (0..data.len())
            .find_map(|i| data.read(i).err())
            .expect("a truncated file must not read as complete"),
    };
    assert!(e.to_string().contains("truncated.hdf5"), "{e}");
}

#[test]
fn npz_directory_reads_the_bundled_real_set() {
    let dir = common::testdata().join("stereo_pairs");
    let mut data = Dataset::open(&dir).unwrap();
    assert_eq!(data.len(), 14);
    let mut labelled = 0;
    for i in 0..data.len() {
        let pair = data.read(i).unwrap();
        assert_eq!(pair.correspondences.len(), 2000, "{}", pair.name);
        // Labels are stored both as a mask and as GT distances: the chessboard labels
        // are the epipolar rule itself, Motorcycle's (from the GT disparity) imply it.
        let arrays = read_npz(&pair.file).unwrap();
        let ys = &arrays.iter().find(|(k, _)| k == "ys").unwrap().1;
        let from_ys: Vec<bool> = ys.to_f64().iter().map(|&d| d < 1e-4).collect();
        if pair.name == "motorcycle" {
            assert!(pair.labels.iter().zip(&from_ys).all(|(&l, &e)| !l || e));
        } else {
            assert_eq!(pair.labels, from_ys, "{}", pair.name);
        }
        let rtr = pair.gt.r.transpose() * pair.gt.r;
        assert!((rtr - gctnet::nalgebra::Matrix3::identity()).norm() < 1e-9);
        assert!((pair.gt.t.norm() - 1.0).abs() < 1e-9);
        labelled += pair.labels.iter().filter(|&&l| l).count();
    }
    assert!(labelled > 14 * 100, "{labelled} labelled inliers");
}

#[test]
fn npz_errors_name_file_and_array() {
    let dir = tmp_dir("npz");
    let f64s = |shape: Vec<usize>, v: Vec<f64>| Array {
        shape,
        data: ArrayData::F64(v),
    };
    let xs = f64s(vec![64, 4], vec![0.1; 256]);
    let r = f64s(
        vec![3, 3],
        vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
    );
    let labels = Array {
        shape: vec![64],
        data: ArrayData::Bool(vec![true; 64]),
    };
    write_npz(
        dir.join("a_no_t.npz"),
        &[
            ("xs".into(), xs.clone()),
            ("R".into(), r.clone()),
            ("labels".into(), labels.clone()),
        ],
    )
    .unwrap();
    write_npz(
        dir.join("b_int_labels.npz"),
        &[
            ("xs".into(), xs.clone()),
            ("R".into(), r.clone()),
            ("t".into(), f64s(vec![3], vec![1.0, 0.0, 0.0])),
            (
                "labels".into(),
                Array {
                    shape: vec![64],
                    data: ArrayData::I64(vec![1; 64]),
                },
            ),
        ],
    )
    .unwrap();
    write_npz(
        dir.join("c_short_labels.npz"),
        &[
            ("xs".into(), xs),
            ("R".into(), r),
            ("t".into(), f64s(vec![3, 1], vec![1.0, 0.0, 0.0])),
            (
                "labels".into(),
                Array {
                    shape: vec![63],
                    data: ArrayData::Bool(vec![true; 63]),
                },
            ),
        ],
    )
    .unwrap();
    let data = NpzDir::open(&dir).unwrap();
    let e = data.read(0).unwrap_err();
    assert_eq!(
        (e.kind, e.group.as_deref()),
        (DatasetErrorKind::Missing, Some("t"))
    );
    assert!(e.to_string().contains("a_no_t.npz"), "{e}");
    let e = data.read(1).unwrap_err();
    assert_eq!(
        (e.kind, e.group.as_deref()),
        (DatasetErrorKind::BadDtype, Some("labels"))
    );
    let e = data.read(2).unwrap_err();
    assert_eq!(
        (e.kind, e.group.as_deref()),
        (DatasetErrorKind::BadShape, Some("labels"))
    );
    assert!(NpzDir::open(tmp_dir("empty")).is_err());
}

fn eval_json(args: &[&str]) -> Value {
    let out = bin().arg("eval").args(args).arg("--json").output().unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

const KEYS: [&str; 13] = [
    "map5",
    "map10",
    "map20",
    "auc5",
    "auc10",
    "auc20",
    "precision",
    "recall",
    "f1",
    "median_err_q",
    "median_err_t",
    "failures",
    "ms_per_pair",
];

#[test]
fn cli_json_has_the_fixed_keys_and_both_layouts_agree() {
    let default = oanet("synthetic-default.hdf5");
    let latest = oanet("synthetic-latest.hdf5");
    let a = eval_json(&[default.to_str().unwrap()]);
    let b = eval_json(&[latest.to_str().unwrap()]);
    assert_eq!(a["pairs"], 4);
    let mut top: Vec<&str> = a.as_object().unwrap().keys().map(String::as_str).collect();
    top.sort_unstable();
    assert_eq!(top, ["methods", "pairs"]);
    let m = a["methods"]["network"].as_object().unwrap();
    let mut keys: Vec<&str> = m.keys().map(String::as_str).collect();
    keys.sort_unstable();
    let mut want = KEYS.to_vec();
    want.sort_unstable();
    assert_eq!(keys, want);
    for k in KEYS {
        let v = m[k].as_f64().unwrap();
        if k.starts_with("map")
            || k.starts_with("auc")
            || ["precision", "recall", "f1"].contains(&k)
        {
            assert!((0.0..=1.0).contains(&v), "{k} = {v}");
        }
        if k != "ms_per_pair" {
            assert_eq!(m[k], b["methods"]["network"][k], "{k}: layouts disagree");
        }
    }
    assert!(m["median_err_q"].as_f64().unwrap() <= 180.0);
    assert!(m["failures"].is_u64());
}

#[test]
fn cli_per_pair_output_matches_the_summary() {
    let dir = tmp_dir("rows");
    let rows_json = dir.join("rows.json");
    let rows_csv = dir.join("rows.csv");
    let data = oanet("synthetic-latest.hdf5");
    let data = data.to_str().unwrap();
    let summary = eval_json(&[
        data,
        "--limit",
        "3",
        "--output",
        rows_json.to_str().unwrap(),
    ]);
    assert_eq!(summary["pairs"], 3);
    let rows: Value = serde_json::from_str(&std::fs::read_to_string(&rows_json).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    // With no --methods: all three, the default pose first, one seed each.
    assert_eq!(rows.len(), 9);
    let mut methods: Vec<&str> = Vec::new();
    for r in rows {
        let m = r["method"].as_str().unwrap();
        if !methods.contains(&m) {
            methods.push(m);
        }
    }
    assert_eq!(methods, ["network+robust", "network", "robust"]);
    let rows: Vec<&Value> = rows.iter().filter(|r| r["method"] == "network").collect();
    assert_eq!(rows.len(), 3);
    let mean_p = rows
        .iter()
        .map(|r| r["precision"].as_f64().unwrap())
        .sum::<f64>()
        / 3.0;
    assert!((mean_p - summary["methods"]["network"]["precision"].as_f64().unwrap()).abs() < 1e-12);
    assert_eq!(rows[1]["pair"], "1");
    assert_eq!(rows[1]["n"], 256);

    let out = bin()
        .args([
            "eval",
            data,
            "--limit",
            "2",
            "--methods",
            "network",
            "--output",
            rows_csv.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("mAP@5") && text.contains("network"), "{text}");
    let csv = std::fs::read_to_string(&rows_csv).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 3);
    assert!(lines[0].starts_with("data,pair,method,seed,n,"));
}

fn eval_fails(args: &[&str]) -> (i32, String) {
    let out = bin().arg("eval").args(args).output().unwrap();
    let err = stderr(&out);
    assert!(!err.contains("panicked"), "{err}");
    (out.status.code().unwrap_or(-1), err)
}

#[test]
fn cli_errors_name_file_group_and_pair_and_skip_bad_counts() {
    for (file, group, pair) in [
        ("too-few.hdf5", "`xs`", Some("pair 1")),
        ("bad-shape.hdf5", "`xs`", Some("pair 1")),
        ("bad-dtype.hdf5", "`Rs`", Some("pair 2")),
        ("missing-group.hdf5", "`ys`", None),
        ("missing-pair.hdf5", "`Rs`", None),
    ] {
        let path = oanet(file);
        let path = path.to_str().unwrap();
        let (code, err) = eval_fails(&[path]);
        assert_eq!(code, 1, "{file}: {err}");
        assert!(err.contains(file) && err.contains(group), "{file}: {err}");
        if let Some(pair) = pair {
            assert!(err.contains(pair), "{file}: {err}");
            let v = eval_json(&[path, "--skip-bad"]);
            assert_eq!(v["pairs"], 3, "{file}");
        }
    }
    let path = oanet("truncated.hdf5");
    let (code, err) = eval_fails(&[path.to_str().unwrap()]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("truncated.hdf5"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

#[test]
fn cli_robust_methods_report_mean_and_spread_over_seeds() {
    let data = oanet("synthetic-default.hdf5");
    let data = data.to_str().unwrap();
    let args = [
        data,
        "--methods",
        "network,network+robust,robust",
        "--seeds",
        "2",
        "--limit",
        "3",
    ];
    let v = eval_json(&args);
    for m in ["network+robust", "robust"] {
        let s = &v["methods"][m];
        assert_eq!(s["seeds"], 2, "{v}");
        for key in ["map5", "map20", "f1"] {
            let (mean, std) = (s[key].as_f64().unwrap(), s["std"][key].as_f64().unwrap());
            assert!((0.0..=1.0).contains(&mean) && std >= 0.0, "{m} {key}: {v}");
        }
    }
    // The network is not randomised: one run, no spread.
    assert!(v["methods"]["network"].get("std").is_none(), "{v}");
    // The same seeds give the same numbers (all but the timings).
    let without_times = |mut s: Value| {
        s.as_object_mut().unwrap().remove("ms_per_pair");
        s["std"].as_object_mut().unwrap().remove("ms_per_pair");
        s
    };
    assert_eq!(
        without_times(v["methods"]["robust"].clone()),
        without_times(eval_json(&args)["methods"]["robust"].clone())
    );
    let (code, err) = eval_fails(&[data, "--methods", "magic"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("network+robust"), "{err}");
    let (code, _) = eval_fails(&[data, "--output", "rows.txt"]);
    assert_eq!(code, 2);
}

/// The bundled evaluation sets load and evaluate end to end (network only).
#[test]
fn cli_evaluates_a_directory_of_npz_pairs() {
    let dir = common::testdata().join("stereo_pairs");
    let v = eval_json(&[dir.to_str().unwrap(), "--limit", "2"]);
    assert_eq!(v["pairs"], 2);
}

fn resident_mib(field: &str) -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with(field)).unwrap();
    let kib: f64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kib / 1024.0
}

/// The memory check (not part of the suite): streams every pair of a large generated
/// file (`convert/make_eval_data.py --large PATH --pairs 20000`) and requires the
/// resident memory to stay flat. Run with
/// `GCTNET_LARGE_HDF5=PATH cargo test --release --test eval -- --ignored --nocapture`.
#[test]
#[ignore]
fn reading_a_large_hdf5_file_keeps_memory_flat() {
    let Ok(path) = std::env::var("GCTNET_LARGE_HDF5") else {
        panic!("set GCTNET_LARGE_HDF5 to a file made by convert/make_eval_data.py --large");
    };
    let mut data = Dataset::open(&path).unwrap();
    let step = (data.len() / 10).max(1);
    let mut after_first_step = None;
    let mut values = 0usize;
    for i in 0..data.len() {
        let pair = data.read(i).unwrap_or_else(|e| panic!("{e}"));
        values += pair.correspondences.len();
        if (i + 1) % step == 0 {
            let (rss, peak) = (resident_mib("VmRSS:"), resident_mib("VmHWM:"));
            println!("{} pairs read: RSS {rss:.1} MiB, peak {peak:.1} MiB", i + 1);
            after_first_step.get_or_insert(peak);
        }
    }
    let peak = resident_mib("VmHWM:");
    let first = after_first_step.unwrap();
    println!(
        "{} pairs, {values} correspondences: peak {first:.1} MiB after the first tenth, {peak:.1} MiB at the end",
        data.len()
    );
    assert!(
        peak - first < 16.0,
        "resident memory grew by {:.1} MiB",
        peak - first
    );
}

#[test]
fn pairs_carry_their_intrinsics_and_the_fundamental_methods_need_them() {
    // The bundled real set: the chessboards' K are the calibration's, Motorcycle's its
    // own file's.
    let cal: Value = serde_json::from_str(
        &std::fs::read_to_string(common::testdata().join("stereo_pairs/calibration.json")).unwrap(),
    )
    .unwrap();
    let k = |v: &Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
            .collect()
    };
    let row_major = |i: &gctnet::Intrinsics| -> Vec<f64> {
        i.to_matrix().transpose().iter().copied().collect()
    };
    let mut data = Dataset::open(common::testdata().join("stereo_pairs")).unwrap();
    for i in 0..data.len() {
        let pair = data.read(i).unwrap();
        let (k1, k2) = pair.intrinsics.expect("the bundled pairs have intrinsics");
        if pair.name.starts_with("chessboard") {
            assert_eq!(
                row_major(&k1),
                k(&cal["calibration"]["K1"]),
                "{}",
                pair.name
            );
            assert_eq!(
                row_major(&k2),
                k(&cal["calibration"]["K2"]),
                "{}",
                pair.name
            );
        } else {
            assert_eq!(k1.fx, 994.978, "{}", pair.name);
        }
    }
    // The HDF5 layouts hold them as cx, cy and f per image: both layouts read alike,
    // and the pixels K [x, y, 1] of the synthetic pairs lie in a camera's image.
    for i in 0..4 {
        let read = |file: &str| {
            OanetFile::open(oanet(file))
                .unwrap()
                .read(i)
                .unwrap()
                .intrinsics
                .expect("the fixture has the camera groups")
        };
        let (a, b) = (
            read("synthetic-default.hdf5"),
            read("synthetic-latest.hdf5"),
        );
        assert_eq!(a, b);
        let pair = OanetFile::open(oanet("synthetic-default.hdf5"))
            .unwrap()
            .read(i)
            .unwrap();
        for c in &pair.correspondences {
            let [u, v] = a.0.denormalize([c[0], c[1]]);
            assert!((-1.0..4000.0).contains(&u) && (-1.0..4000.0).contains(&v));
        }
    }
    // A pair without intrinsics: the E methods run, the F methods name what is missing;
    // one of two K is an error of the reader.
    let dir = tmp_dir("no-k");
    let mut arrays = read_npz(common::testdata().join("stereo_pairs/chessboard_01.npz")).unwrap();
    arrays.retain(|(k, _)| k != "K1" && k != "K2");
    write_npz(dir.join("pair.npz"), &arrays).unwrap();
    let dir = dir.to_str().unwrap();
    eval_json(&[dir, "--methods", "robust"]);
    let (code, err) = eval_fails(&[dir, "--methods", "fundamental"]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("pair.npz") && err.contains("`K1`") && err.contains("intrinsics"),
        "{err}"
    );
    let one = tmp_dir("one-k");
    let mut arrays = read_npz(common::testdata().join("stereo_pairs/chessboard_01.npz")).unwrap();
    arrays.retain(|(k, _)| k != "K2");
    write_npz(one.join("pair.npz"), &arrays).unwrap();
    let e = NpzDir::open(&one).unwrap().read(0).unwrap_err();
    assert_eq!(
        (e.kind, e.group.as_deref()),
        (DatasetErrorKind::Missing, Some("K2"))
    );
    let bad = tmp_dir("bad-k");
    let mut arrays = read_npz(common::testdata().join("stereo_pairs/chessboard_01.npz")).unwrap();
    for (k, a) in &mut arrays {
        if k == "K1" {
            a.data = ArrayData::F64(vec![0.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]);
        }
    }
    write_npz(bad.join("pair.npz"), &arrays).unwrap();
    let e = NpzDir::open(&bad).unwrap().read(0).unwrap_err();
    assert_eq!(
        (e.kind, e.group.as_deref()),
        (DatasetErrorKind::BadValue, Some("K1"))
    );
}

#[test]
fn cli_reports_the_fundamental_methods_beside_the_essential_ones() {
    // Synthetic scenes in depth: the chessboards of the real set are planar, where F is
    // not determined.
    let dir = common::testdata().join("synthetic_heldout");
    let v = eval_json(&[
        dir.to_str().unwrap(),
        "--limit",
        "4",
        "--methods",
        "network+robust,network+fundamental,fundamental",
    ]);
    assert_eq!(v["pairs"], 4);
    let methods = v["methods"].as_object().unwrap();
    let names: Vec<&str> = methods.keys().map(|k| k.as_str()).collect();
    for m in ["network+robust", "network+fundamental", "fundamental"] {
        assert!(names.contains(&m), "{names:?}");
        assert_eq!(methods[m]["failures"], 0, "{m}");
        // The pose from F with the true K: within a few degrees.
        assert!(
            methods[m]["median_err_q"].as_f64().unwrap() < 2.0,
            "{m}: {}",
            methods[m]
        );
    }
}
