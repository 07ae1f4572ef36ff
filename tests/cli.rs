//! End-to-end tests of the `gct-infer` binary: its written outputs equal the float64
//! goldens, and every kind of bad input gives a one-line error and the documented exit
//! code (0 success, 1 runtime error, 2 usage error), never a panic.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{rel_err, rel_err_up_to_sign, Golden};
use gctnet::io::{write_npy, Array, ArrayData};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gct-infer"))
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gctnet-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    dir.join(name)
}

fn fixture_weights() -> String {
    common::fixture("gctnet-random.safetensors")
        .display()
        .to_string()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn save(name: &str, shape: Vec<usize>, data: ArrayData) -> PathBuf {
    let path = tmp(name);
    write_npy(&path, &Array { shape, data }).expect("write npy");
    path
}

/// The b2_n256 golden input as a [B, N, 4] file.
fn golden_input(g: &Golden) -> PathBuf {
    let x = g.array("x");
    save(
        &format!("x_{}.npy", g.precision),
        vec![x.shape[0], x.shape[2], 4],
        ArrayData::F64(x.to_f64()),
    )
}

fn read_npz(path: &Path, name: &str) -> Vec<f64> {
    let mut npz = npyz::npz::NpzArchive::open(path).expect("npz opens");
    let arr = npz
        .by_name(name)
        .expect("read")
        .unwrap_or_else(|| panic!("{name} in npz"));
    match arr.dtype() {
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Int => arr
            .into_vec::<i64>()
            .expect("ints")
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Bool => arr
            .into_vec::<bool>()
            .expect("bools")
            .into_iter()
            .map(|v| v as u8 as f64)
            .collect(),
        _ => arr.into_vec::<f64>().expect("floats"),
    }
}

#[test]
fn npz_output_equals_the_f64_goldens() {
    let g = Golden::new("f64", "b2_n256");
    let input = golden_input(&g);
    let out = tmp("out.npz");
    let o = bin()
        .args([
            input.to_str().unwrap(),
            "--weights",
            &fixture_weights(),
            "--dtype",
            "f64",
            "--pose",
            "evaluation",
            "--quiet",
        ])
        .args(["--output", out.to_str().unwrap()])
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
    let n = 256;
    let rows = |name: &str, len: usize, b: usize| -> Vec<f64> {
        g.array(name).to_f64()[b * len..(b + 1) * len].to_vec()
    };
    for b in 0..2 {
        let f = |field: &str| read_npz(&out, &format!("{b}/{field}"));
        for (i, (name, len)) in [
            ("ds_0.w0", n),
            ("ds_0.w1", n),
            ("ds_1.w0", n / 2),
            ("ds_1.w1", n / 2),
        ]
        .into_iter()
        .enumerate()
        {
            let err = rel_err(&f(&format!("stage_logits_{i}")), &rows(name, len, b));
            assert!(err <= 1e-9, "pair {b} {name}: {err:e}");
        }
        assert_eq!(f("keep_0"), rows("ds_0.keep", n / 2, b), "pair {b} keep_0");
        assert_eq!(f("keep_1"), rows("ds_1.keep", n / 4, b), "pair {b} keep_1");
        let e = rel_err_up_to_sign(&f("essential"), &rows("E", 9, b));
        assert!(e <= 1e-9, "pair {b} E: {e:e}");
        let ed = rows("ed", n, b);
        let err = rel_err(&f("epipolar_distance"), &ed);
        assert!(err <= 1e-9, "pair {b} ed: {err:e}");
        let mask: Vec<f64> = f("inlier_mask");
        let want: Vec<f64> = f("epipolar_distance")
            .iter()
            .map(|&d| (d < 1e-4) as u8 as f64)
            .collect();
        assert_eq!(mask, want, "pair {b}: inlier mask is ed < threshold");
        let p: Vec<f64> = f("w1").iter().map(|w| 1.0 / (1.0 + (-w).exp())).collect();
        assert!(rel_err(&f("probability"), &p) < 1e-15);
    }
}

#[test]
fn json_stdout_and_directory_input() {
    let dir = tmp("dir");
    std::fs::create_dir_all(&dir).unwrap();
    let pairs = std::fs::read(common::testdata().join("motorcycle/pairs.npy")).unwrap();
    std::fs::write(dir.join("a.npy"), &pairs).unwrap();
    std::fs::write(dir.join("b.npy"), &pairs).unwrap();
    let o = bin()
        .args([
            dir.to_str().unwrap(),
            "--weights",
            &fixture_weights(),
            "--json",
            "--pose",
            "inliers",
        ])
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("stdout is JSON");
    let results = v["results"].as_array().expect("results");
    assert_eq!(results.len(), 2);
    for r in results {
        assert_eq!(r["n"], 2000);
        let mask = r["inlier_mask"].as_array().unwrap();
        let count = mask.iter().filter(|m| m.as_bool().unwrap()).count();
        assert_eq!(r["num_inliers"].as_u64().unwrap() as usize, count);
        assert_eq!(r["pose_from"], "inliers");
        assert_eq!(r["essential"].as_array().unwrap().len(), 3);
        assert_eq!(r["stage_logits"].as_array().unwrap().len(), 4);
    }
    assert_eq!(
        results[0]["essential"], results[1]["essential"],
        "same input, same E"
    );
}

#[test]
fn pixel_input_is_normalised_with_the_intrinsics() {
    let md = common::testdata().join("motorcycle");
    let run = |extra: &[&str]| -> serde_json::Value {
        let o = bin()
            .args(["--weights", &fixture_weights(), "--dtype", "f64", "--json"])
            .args(["--pose", "evaluation"])
            .args(extra)
            .output()
            .expect("runs");
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_slice(&o.stdout).expect("JSON")
    };
    let norm = run(&[md.join("pairs.npy").to_str().unwrap()]);
    let px = run(&[
        md.join("pairs_px.npy").to_str().unwrap(),
        "--pixels",
        "--intrinsics",
        md.join("K1K2.npy").to_str().unwrap(),
    ]);
    let e = |v: &serde_json::Value| -> Vec<f64> {
        v["results"][0]["essential"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
            .collect()
    };
    assert!(rel_err_up_to_sign(&e(&px), &e(&norm)) < 1e-6);
}

fn fails(args: &[&str], code: i32, needle: &str) {
    let o = bin().args(args).output().expect("runs");
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(code), "{args:?}: {err}");
    assert!(
        err.contains(needle),
        "{args:?}: stderr {err:?} lacks {needle:?}"
    );
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    if code == 1 {
        assert_eq!(
            err.trim_end().lines().count(),
            1,
            "{args:?}: one line: {err}"
        );
    }
}

#[test]
fn bad_inputs_give_one_line_errors_and_exit_codes() {
    let w = fixture_weights();
    fails(
        &["/nonexistent/pairs.npy", "--weights", &w],
        1,
        "/nonexistent/pairs.npy: cannot read",
    );
    let three = save("three.npy", vec![40, 3], ArrayData::F64(vec![0.0; 120]));
    fails(
        &[three.to_str().unwrap(), "--weights", &w],
        1,
        "expected shape [N, 4] or [B, N, 4] (rows x1, y1, x2, y2), got [40, 3]",
    );
    let ints = save("ints.npy", vec![40, 4], ArrayData::I64(vec![0; 160]));
    fails(
        &[ints.to_str().unwrap(), "--weights", &w],
        1,
        "expected float32 or float64 correspondences, got int64",
    );
    let mut v = vec![0.1f64; 160];
    v[4 * 7 + 2] = f64::NAN;
    let nan = save("nan.npy", vec![40, 4], ArrayData::F64(v));
    fails(
        &[nan.to_str().unwrap(), "--weights", &w],
        1,
        "value NaN at row 7 of pair 0 is not finite",
    );
    let few = save("few.npy", vec![10, 4], ArrayData::F32(vec![0.1; 40]));
    fails(
        &[few.to_str().unwrap(), "--weights", &w],
        1,
        "10 correspondences given, GCT-Net needs at least 32",
    );
    let pairs = common::testdata().join("motorcycle/pairs.npy");
    let pairs = pairs.to_str().unwrap();
    let corrupt = tmp("corrupt.safetensors");
    std::fs::write(&corrupt, b"not a safetensors file at all").unwrap();
    fails(
        &[pairs, "--weights", corrupt.to_str().unwrap()],
        1,
        "not a valid safetensors file",
    );
    fails(
        &[pairs, "--weights", "/nonexistent/w.safetensors"],
        1,
        "/nonexistent/w.safetensors: cannot read the file",
    );
    // Usage errors: exit code 2.
    fails(&[pairs, "--bogus"], 2, "unexpected argument '--bogus'");
    fails(
        &[pairs, "--pixels"],
        2,
        "--pixels needs --k1 and --k2, or --intrinsics K1K2.npy",
    );
    fails(
        &[pairs, "--pixels", "--k1", "1,2,3", "--k2", "1,1,0,0"],
        2,
        "expected four numbers fx,fy,cx,cy, got 3",
    );
    fails(
        &[pairs, "--threshold=0"],
        2,
        "--threshold must be a positive number",
    );
    fails(
        &[pairs, "--output", "out.txt"],
        2,
        "must end in .json or .npz",
    );
    fails(&[pairs, "--dtype", "f16"], 2, "invalid value 'f16'");
    fails(
        &[pairs, "--robust-threshold=0"],
        2,
        "--robust-threshold must be a positive number",
    );
    fails(
        &[pairs, "--robust-confidence=1"],
        2,
        "--robust-confidence must lie strictly between 0 and 1",
    );
    fails(
        &[pairs, "--no-network", "--pose", "evaluation"],
        2,
        "--no-network estimates the pose robustly",
    );
    let line: Vec<f64> = (0..40)
        .flat_map(|i| {
            let s = i as f64 / 40.0;
            [s, 2.0 * s, s + 0.1, 2.0 * s]
        })
        .collect();
    let line = save("line.npy", vec![40, 4], ArrayData::F64(line));
    fails(
        &[line.to_str().unwrap(), "--no-network"],
        1,
        "all points of image 1 lie on one line",
    );
}

#[test]
fn version_and_help() {
    let o = bin().arg("--version").output().unwrap();
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains(env!("CARGO_PKG_VERSION")));
    let o = bin().arg("--help").output().unwrap();
    let help = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && help.contains("Examples:") && help.contains("--pixels"),
        "{help}"
    );
}

#[test]
fn bench_reports_median_and_spread() {
    let o = bin()
        .args([
            "bench",
            "--weights",
            &fixture_weights(),
            "--n",
            "64",
            "--batch",
            "2",
            "--warmup",
            "1",
            "--runs",
            "3",
            "--json",
        ])
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON");
    assert_eq!(v["n"], 64);
    assert_eq!(v["batch"], 2);
    assert_eq!(v["times_ms"].as_array().unwrap().len(), 3);
    assert!(v["median_ms"].as_f64().unwrap() > 0.0);
}

fn json_of(args: &[&str]) -> serde_json::Value {
    let o = bin().args(args).arg("--json").output().expect("runs");
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
    serde_json::from_slice(&o.stdout).expect("stdout is JSON")
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    match v {
        serde_json::Value::Array(a) => a.iter().flat_map(floats).collect(),
        x => vec![x.as_f64().expect("a number")],
    }
}

fn bools(v: &serde_json::Value) -> Vec<bool> {
    v.as_array()
        .expect("a mask")
        .iter()
        .map(|m| m.as_bool().expect("bool"))
        .collect()
}

fn count_true(v: &serde_json::Value) -> usize {
    bools(v).into_iter().filter(|&b| b).count()
}

/// Rotation angle of R and angle between t and (-1, 0, 0), in degrees.
fn motorcycle_errors(pose: &serde_json::Value) -> (f64, f64) {
    let r = floats(&pose["R"]);
    let t = floats(&pose["t"]);
    let rot = ((r[0] + r[4] + r[8] - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
    let tn = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
    (
        rot.to_degrees(),
        (-t[0] / tn).clamp(-1.0, 1.0).acos().to_degrees(),
    )
}

#[test]
fn robust_is_the_default_and_keeps_the_network_fields() {
    let pairs = common::testdata().join("motorcycle/pairs.npy");
    let w = fixture_weights();
    let args = [pairs.to_str().unwrap(), "--weights", &w];
    let v = json_of(&args);
    let r = &v["results"][0];
    assert_eq!(r["pose_from"], "robust");
    assert_eq!(
        r["num_inliers"].as_u64().unwrap() as usize,
        count_true(&r["inlier_mask"])
    );
    assert_eq!(r["robust"]["num_inliers"], r["num_inliers"]);
    assert!(r["robust"]["iterations"].as_u64().unwrap() >= 1);
    assert_eq!(r["robust"]["threshold"].as_f64(), Some(1e-3));
    // The network's own decision is still there, under its own name: ed < 1e-4.
    let ed = floats(&r["epipolar_distance"]);
    let net = bools(&r["network_inlier_mask"]);
    assert_eq!(net, ed.iter().map(|&d| d < 1e-4).collect::<Vec<_>>());
    assert_eq!(
        r["network_num_inliers"].as_u64().unwrap() as usize,
        count_true(&r["network_inlier_mask"])
    );
    // Under --pose evaluation the top-level E is the network's, and no robust field exists.
    let ev = json_of(&[args.as_slice(), &["--pose", "evaluation"]].concat());
    let ev = &ev["results"][0];
    assert_eq!(ev["essential"], r["network_essential"]);
    assert!(ev.get("robust").is_none() && ev.get("network_essential").is_none());
    // The same seed gives the same output; the robust E is not the network's.
    let again = json_of(&args);
    assert_eq!(again["results"][0]["essential"], r["essential"]);
    assert_ne!(r["essential"], r["network_essential"]);
    // The random-weight fixture ranks matches poorly; robust search still finds the pose.
    let (rot, t) = motorcycle_errors(&r["pose"]);
    assert!(
        rot < 3.0 && t < 5.0,
        "rotation {rot} deg, translation {t} deg off"
    );
}

#[test]
fn no_network_finds_the_motorcycle_pose_and_writes_npz() {
    let pairs = common::testdata().join("motorcycle/pairs.npy");
    let pairs = pairs.to_str().unwrap();
    let v = json_of(&[pairs, "--no-network", "--seed", "3"]);
    let r = &v["results"][0];
    assert_eq!(r["network"], false);
    assert!(r.get("network_essential").is_none() && r.get("w0").is_none());
    let (rot, t) = motorcycle_errors(&r["pose"]);
    assert!(
        rot < 3.0 && t < 5.0,
        "rotation {rot} deg, translation {t} deg off"
    );
    let labels =
        gctnet::io::read_npy(common::testdata().join("motorcycle/labels.npy")).expect("labels");
    let ArrayData::Bool(labels) = labels.data else {
        panic!("labels.npy is bool")
    };
    let mask = bools(&r["inlier_mask"]);
    let tp = mask.iter().zip(&labels).filter(|(&a, &b)| a && b).count();
    assert!(
        tp as f64 > 0.7 * mask.iter().filter(|&&m| m).count() as f64,
        "precision below 0.7"
    );
    let out = tmp("robust.npz");
    let o = bin()
        .args([
            pairs,
            "--weights",
            &fixture_weights(),
            "--quiet",
            "--output",
        ])
        .arg(&out)
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        read_npz(&out, "robust_num_inliers"),
        read_npz(&out, "num_inliers")
    );
    assert!(read_npz(&out, "robust_iterations")[0] >= 1.0);
    assert_eq!(read_npz(&out, "network_essential").len(), 9);
    assert_eq!(read_npz(&out, "network_inlier_mask").len(), 2000);
}
