//! End-to-end tests of the `gct-infer` binary: its written outputs equal the float64
//! goldens, and every kind of bad input gives a one-line error and the documented exit
//! code (0 success, 1 runtime error, 2 usage error), never a panic.

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{rel_err, rel_err_up_to_sign, Golden};
use gctnet::io::{write_npy, Array, ArrayData};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gct-infer"))
}

/// A temporary directory for one test's files, deleted when dropped.
struct Scratch(tempfile::TempDir);

impl Scratch {
    fn new() -> Self {
        Self(
            tempfile::Builder::new()
                .prefix("gctnet-cli-")
                .tempdir()
                .expect("tmp dir"),
        )
    }

    fn path(&self, name: &str) -> PathBuf {
        self.0.path().join(name)
    }

    fn save(&self, name: &str, shape: Vec<usize>, data: ArrayData) -> PathBuf {
        let path = self.path(name);
        write_npy(&path, &Array { shape, data }).expect("write npy");
        path
    }

    fn str(&self, name: &str) -> String {
        self.path(name).display().to_string()
    }
}

fn fixture_weights() -> String {
    common::fixture("gctnet-random.safetensors")
        .display()
        .to_string()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The b2_n256 golden input as a [B, N, 4] file.
fn golden_input(s: &Scratch, g: &Golden) -> PathBuf {
    let x = g.array("x");
    s.save(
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
    let s = Scratch::new();
    let g = Golden::new("f64", "b2_n256");
    let input = golden_input(&s, &g);
    let out = s.path("out.npz");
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
    let s = Scratch::new();
    let dir = s.path("dir");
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
    let s = Scratch::new();
    let w = fixture_weights();
    fails(
        &["/nonexistent/pairs.npy", "--weights", &w],
        1,
        "/nonexistent/pairs.npy: cannot read",
    );
    let three = s.save("three.npy", vec![40, 3], ArrayData::F64(vec![0.0; 120]));
    fails(
        &[three.to_str().unwrap(), "--weights", &w],
        1,
        "expected shape [N, 4] or [B, N, 4] (rows x1, y1, x2, y2), got [40, 3]",
    );
    let ints = s.save("ints.npy", vec![40, 4], ArrayData::I64(vec![0; 160]));
    fails(
        &[ints.to_str().unwrap(), "--weights", &w],
        1,
        "expected float32 or float64 correspondences, got int64",
    );
    let mut v = vec![0.1f64; 160];
    v[4 * 7 + 2] = f64::NAN;
    let nan = s.save("nan.npy", vec![40, 4], ArrayData::F64(v));
    fails(
        &[nan.to_str().unwrap(), "--weights", &w],
        1,
        "value NaN at row 7 of pair 0 is not finite",
    );
    let few = s.save("few.npy", vec![10, 4], ArrayData::F32(vec![0.1; 40]));
    fails(
        &[few.to_str().unwrap(), "--weights", &w],
        1,
        "10 correspondences given, GCT-Net needs at least 32",
    );
    let pairs = common::testdata().join("motorcycle/pairs.npy");
    let pairs = pairs.to_str().unwrap();
    let corrupt = s.path("corrupt.safetensors");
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
        &[pairs, "--pixels", "--model", "essential"],
        2,
        "--pixels --model essential needs --k1 and --k2, or --intrinsics K1K2.npy",
    );
    fails(
        &[pairs, "--model", "fundamental"],
        2,
        "--model fundamental estimates F from pixel coordinates: add --pixels",
    );
    fails(
        &[pairs, "--pixels", "--pose", "evaluation"],
        2,
        "--model fundamental estimates F robustly; it cannot be combined with --pose evaluation",
    );
    fails(
        &[pairs, "--pixels", "--fundamental-threshold", "0"],
        2,
        "--fundamental-threshold must be a positive number, got 0",
    );
    fails(
        &[pairs, "--k1", "1,1,0,0", "--k2", "1,1,0,0"],
        2,
        "--k1/--k2 and --intrinsics apply to pixel coordinates: add --pixels",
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
        &[pairs, "--robust-prior-floor=1.5"],
        2,
        "--robust-prior-floor must lie between 0 and 1, got 1.5",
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
    let line = s.save("line.npy", vec![40, 4], ArrayData::F64(line));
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

fn motorcycle(name: &str) -> String {
    common::testdata()
        .join("motorcycle")
        .join(name)
        .display()
        .to_string()
}

/// The motorcycle pair's normalised rows, flat.
fn motorcycle_rows() -> Vec<f64> {
    gctnet::io::read_npy(motorcycle("pairs.npy"))
        .expect("pairs")
        .to_f64()
}

/// Runs with a 60 s limit (a hang fails the test).
fn run(args: &[&str]) -> Output {
    common::run_within(bin().args(args), std::time::Duration::from_secs(60))
}

#[test]
fn crafted_npy_headers_are_refused_before_allocating() {
    let s = Scratch::new();
    let w = fixture_weights();
    for (i, (shape, needle)) in [
        // Used to panic with "capacity overflow".
        (
            "(4611686018427387904, 0, 4)",
            "shape [4611686018427387904, 0, 4] holds no correspondences (N = 0)",
        ),
        // The element count wraps in 64 bits; used to abort allocating ~100 GB.
        (
            "(4294967296, 1073741824, 4)",
            "the header's shape [4294967296, 1073741824, 4] has more elements than any file can hold",
        ),
        // Wraps to exactly 0 in 64 bits; the npy parser's own product used to panic in
        // builds with overflow checks.
        (
            "(4294967296, 4294967296, 4)",
            "the header's shape [4294967296, 4294967296, 4] has more elements than any file can hold",
        ),
        (
            "(1000000000, 4)",
            "the header's shape [1000000000, 4] of float64 needs 32000000000 bytes of data, but the file holds 64 after the header (truncated?)",
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let path = s.path(&format!("crafted{i}.npy"));
        let dict = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}");
        let bytes = common::npy_with_header(&dict, &[0u8; 64]);
        std::fs::write(&path, bytes).unwrap();
        let p = path.display().to_string();
        fails(&[&p, "--weights", &w], 1, &format!("{p}: {needle}"));
        fails(&["bench", "--weights", &w, "--input", &p], 1, needle);
    }
}

#[test]
fn empty_batches_are_errors() {
    let s = Scratch::new();
    let w = fixture_weights();
    let empty = s.save("empty.npy", vec![0, 64, 4], ArrayData::F64(vec![]));
    let p = empty.display().to_string();
    let needle = format!("{p}: shape [0, 64, 4] holds no pairs (B = 0)");
    fails(&[&p, "--weights", &w], 1, &needle);
    fails(&["bench", "--weights", &w, "--input", &p], 1, &needle);
}

#[test]
fn weights_with_a_config_out_of_range_fail_at_once() {
    let s = Scratch::new();
    let bytes = common::rewrite_fixture(|_, m| {
        let mut cfg: serde_json::Value = serde_json::from_str(&m["config"]).unwrap();
        cfg["keep_rate"] = serde_json::json!(1e-9);
        m.insert("config".into(), cfg.to_string());
    });
    let path = s.path("keep.safetensors");
    std::fs::write(&path, bytes).unwrap();
    let p = path.display().to_string();
    // Used to loop forever in the first forward pass.
    let o = run(&[&motorcycle("pairs.npy"), "--weights", &p]);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(
        stderr(&o).trim_end(),
        format!("error: {p}: metadata `config`: `keep_rate` = 1e-9: with sample_rate = 0.2, no input of up to 4294967295 correspondences keeps 8 for the eight-point step")
    );
}

#[test]
fn values_beyond_f32_are_named_by_row_and_pair() {
    let s = Scratch::new();
    let w = fixture_weights();
    let mut v = motorcycle_rows();
    v[4 * 5 + 1] = 1e39;
    let big = s.save("big.npy", vec![2000, 4], ArrayData::F64(v));
    let p = big.display().to_string();
    fails(
        &[&p, "--weights", &w],
        1,
        &format!("error: {p}: correspondence 5 of pair 0 holds 1e39, beyond the f32 range (|x| <= 3.4e38) the network computes in"),
    );
    fails(
        &[&p, "--weights", &w, "--dtype", "f64"],
        1,
        "correspondence 5 of pair 0 has coordinate 1e39, far outside the camera-normalised range (|x| <= 100, a 179 degree field of view): larger than even pixel coordinates of any image",
    );
}

#[test]
fn pixel_coordinates_without_pixels_say_so() {
    let w = fixture_weights();
    let px = motorcycle("pairs_px.npy");
    let o = run(&[&px, "--weights", &w]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.starts_with(&format!("error: {px}: correspondence ")),
        "{err}"
    );
    assert!(
        err.trim_end().ends_with(
            "these look like pixel coordinates; normalise them with the intrinsics first (x = K^-1 [u, v, 1]); pass --pixels with --k1 FX,FY,CX,CY --k2 FX,FY,CX,CY or --intrinsics K1K2.npy"
        ),
        "{err}"
    );
    // The coordinate named is the pair's largest, and it is in the file.
    let value: f64 = err
        .split("has coordinate ")
        .nth(1)
        .and_then(|r| r.split(',').next())
        .and_then(|v| v.parse().ok())
        .expect("value in the message");
    let rows = gctnet::io::read_npy(&px).unwrap().to_f64();
    let max = rows.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert_eq!(value.abs(), max);
}

#[test]
fn geometry_errors_name_the_file_and_pair() {
    let s = Scratch::new();
    let input = motorcycle("pairs.npy");
    // A head whose weight logit is the same for every correspondence: -1000 leaves the
    // eight-point step no weight (exp(-1000) = 0 in f64); +1000 overflows exp, so the
    // normalised weights are inf / inf.
    for (logit, message) in [
        (
            -1000f32,
            "the network gave zero weight to all 500 correspondences that reached this step: \
             it sees no consistent motion in this pair",
        ),
        (
            1000f32,
            "the network's output for this pair is not finite (NaN or infinity), so no \
             essential matrix can be solved; the weights file may not suit this input",
        ),
    ] {
        let bytes = common::rewrite_fixture(|t, _| {
            for e in t.iter_mut().filter(|e| e.0.starts_with("linear.")) {
                e.3.iter_mut().for_each(|b| *b = 0);
                if e.0 == "linear.bias" {
                    e.3[4..8].copy_from_slice(&logit.to_le_bytes());
                }
            }
        });
        let weights = s.path(&format!("head-{logit}.safetensors"));
        std::fs::write(&weights, bytes).unwrap();
        // Without a network E only the network's own poses fail; the robust pose (the
        // default) is still estimated, guided by the network's scores.
        let pose = if logit < 0.0 { "evaluation" } else { "robust" };
        fails(
            &[
                &input,
                "--weights",
                weights.to_str().unwrap(),
                "--pose",
                pose,
            ],
            1,
            &format!(
                "error: {input}: pair 0: the network's weighted eight-point step failed: {message}"
            ),
        );
        if logit < 0.0 {
            let o = bin()
                .args([&input, "--weights", weights.to_str().unwrap(), "--json"])
                .output()
                .expect("runs");
            assert!(o.status.success(), "{}", stderr(&o));
            let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON");
            let r = &v["results"][0];
            assert!(r["network_essential"].is_null(), "{r}");
            assert!(r["network_inlier_mask"]
                .as_array()
                .unwrap()
                .iter()
                .all(|b| b == false));
            assert!(
                r["robust"]["num_inliers"].as_u64().unwrap() > 100,
                "{}",
                r["robust"]
            );
        }
    }
}

#[test]
fn degenerate_inputs_are_refused() {
    let s = Scratch::new();
    let w = fixture_weights();
    let good = motorcycle_rows();
    let n = 2000;
    let variant = |name: &str, edit: &dyn Fn(usize, &mut [f64])| {
        let mut v = good.clone();
        for (i, r) in v.chunks_exact_mut(4).enumerate() {
            edit(i, r);
        }
        s.save(name, vec![n, 4], ArrayData::F64(v))
            .display()
            .to_string()
    };
    let cases: Vec<(String, &str)> = vec![
        (
            variant("zeros.npy", &|_, r| r.fill(0.0)),
            "pair 0 is degenerate: every point of image 1 is the same point (0, 0)",
        ),
        (
            variant("same.npy", &|_, r| r.copy_from_slice(&[0.1, 0.2, 0.3, 0.4])),
            "pair 0 is degenerate: every point of image 1 is the same point (0.1, 0.2)",
        ),
        (
            variant("seven.npy", &|i, r| {
                let k = (i % 7) as f64;
                r.copy_from_slice(&[0.1 * k, 0.05 * k * k, 0.2 - 0.1 * k, 0.03 * k])
            }),
            "pair 0 is degenerate: only 7 distinct points in image 1; the eight-point step needs 8",
        ),
        (
            variant("line.npy", &|_, r| r[1] = 0.5 * r[0] - 0.1),
            "pair 0 is degenerate: the points of image 1 lie on one line, which leaves E undetermined",
        ),
        (
            variant("flat2.npy", &|_, r| r[3] = 0.25),
            "pair 0 is degenerate: the points of image 2 lie on one line, which leaves E undetermined",
        ),
    ];
    for (path, needle) in &cases {
        fails(
            &[path, "--weights", &w],
            1,
            &format!("error: {path}: {needle}"),
        );
    }
    // The pair is named within a batch.
    let mut batch = good.clone();
    batch.extend(std::iter::repeat_n(0.5, n * 4));
    let b = s.save("batch.npy", vec![2, n, 4], ArrayData::F64(batch));
    fails(
        &[b.to_str().unwrap(), "--weights", &w],
        1,
        "pair 1 is degenerate: every point of image 1 is the same point (0.5, 0.5)",
    );
}

#[test]
fn one_failed_input_does_not_lose_the_others() {
    let s = Scratch::new();
    let w = fixture_weights();
    let good = motorcycle("pairs.npy");
    let nope = s.str("nope.npy");
    let out = s.path("out.json");
    let o = run(&[
        &good,
        &good,
        &nope,
        "--weights",
        &w,
        "--json",
        "--output",
        out.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    let lines: Vec<&str> = err.trim_end().lines().collect();
    assert_eq!(lines.len(), 2, "{err}");
    assert!(
        lines[0].starts_with(&format!("error: {nope}: cannot read: ")),
        "{err}"
    );
    assert_eq!(
        lines[1],
        "error: 1 of 3 inputs failed; the results of the others are complete"
    );
    for v in [
        serde_json::from_slice::<serde_json::Value>(&o.stdout).expect("stdout JSON"),
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).expect("file JSON"),
    ] {
        let results = v["results"].as_array().unwrap();
        assert_eq!(results.len(), 2);
        assert!(results.iter().all(|r| r["file"] == good.as_str()));
        assert_eq!(v["failed"][0]["file"], nope.as_str());
        assert!(v["failed"][0]["error"]
            .as_str()
            .unwrap()
            .starts_with(&format!("{nope}: cannot read")));
    }

    // The same for a directory holding one bad file, into an NPZ.
    let dir = s.path("dir");
    std::fs::create_dir(&dir).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(dir.join("a.npy"), &bytes).unwrap();
    std::fs::write(dir.join("b.npy"), b"not an array").unwrap();
    std::fs::write(dir.join("c.npy"), &bytes).unwrap();
    let npz = s.path("out.npz");
    let o = run(&[
        dir.to_str().unwrap(),
        "--weights",
        &w,
        "--quiet",
        "--output",
        npz.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.starts_with(&format!(
            "error: {}: not a valid .npy file",
            dir.join("b.npy").display()
        )),
        "{err}"
    );
    assert!(err.contains("1 of 3 inputs failed"), "{err}");
    assert_eq!(read_npz(&npz, "0/essential"), read_npz(&npz, "1/essential"));
    assert_eq!(read_npz(&npz, "1/num_inliers").len(), 1);

    // A directory without .npy files is one failed input among the others.
    let empty = s.path("empty-dir");
    std::fs::create_dir(&empty).unwrap();
    let o = run(&[&good, empty.to_str().unwrap(), "--weights", &w, "--json"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.starts_with(&format!(
            "error: {}: no .npy files in this directory\n",
            empty.display()
        )),
        "{err}"
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["results"].as_array().unwrap().len(), 1);
}

#[test]
fn threads_beyond_the_machine_are_capped_with_a_warning() {
    let available = std::thread::available_parallelism().unwrap().get();
    let o = run(&[
        "bench",
        "--weights",
        &fixture_weights(),
        "--n",
        "64",
        "--warmup",
        "0",
        "--runs",
        "1",
        "--threads",
        "1000",
        "--json",
    ]);
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert_eq!(
        err.trim_end(),
        format!("warning: --threads 1000 is more than the {available} this machine runs at once; using {available}")
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["threads"], available);
}

#[test]
fn usage_errors_exit_2_and_negative_values_reach_validation() {
    let s = Scratch::new();
    let w = fixture_weights();
    for flag in ["--runs", "--batch", "--n"] {
        fails(
            &["bench", "--weights", &w, flag, "0"],
            2,
            &format!("invalid value '0' for '{flag} <"),
        );
        fails(
            &["bench", "--weights", &w, flag, "0"],
            2,
            "': must be at least 1",
        );
    }
    let pairs = motorcycle("pairs.npy");
    fails(
        &[&pairs, "--threshold", "-1"],
        2,
        "--threshold must be a positive number, got -1",
    );
    let px = motorcycle("pairs_px.npy");
    fails(
        &[
            &px,
            "--pixels",
            "--k1",
            "-995,1000,320,240",
            "--k2",
            "1,1,0,0",
        ],
        2,
        "--k1 `-995,1000,320,240`: focal lengths must be positive and all values finite",
    );
    // A negative principal point is legal: the input is normalised with it.
    let k = [800.0, 810.0, -5.0, -7.5];
    let px_rows: Vec<f64> = motorcycle_rows()
        .chunks_exact(2)
        .flat_map(|p| [k[0] * p[0] + k[2], k[1] * p[1] + k[3]])
        .collect();
    let shifted = s.save("shifted.npy", vec![2000, 4], ArrayData::F64(px_rows));
    let result = |args: &[&str]| -> serde_json::Value {
        let o = run(&[&["--weights", &w, "--dtype", "f64", "--json"], args].concat());
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v["results"][0].clone()
    };
    let kk = "800,810,-5,-7.5";
    let px_args = [
        shifted.to_str().unwrap(),
        "--pixels",
        "--k1",
        kk,
        "--k2",
        kk,
    ];
    // The network's E, a smooth function of the normalised input, agrees to rounding.
    let ev = ["--pose", "evaluation"];
    let (a, b) = (
        result(&[&px_args[..], &ev].concat()),
        result(&[pairs.as_str(), ev[0], ev[1]]),
    );
    assert!(rel_err_up_to_sign(&floats(&a["essential"]), &floats(&b["essential"])) < 1e-6);
    // The robust search on inputs that differ by rounding makes the same decisions; its
    // final refinement stops on a flat objective, so the pose agrees to a small angle.
    let (a, b) = (result(&px_args), result(&[pairs.as_str()]));
    assert_eq!(a["inlier_mask"], b["inlier_mask"]);
    assert_eq!(a["robust"]["iterations"], b["robust"]["iterations"]);
    let (ta, tb) = (floats(&a["pose"]["t"]), floats(&b["pose"]["t"]));
    let cos = ta.iter().zip(&tb).map(|(x, y)| x * y).sum::<f64>();
    assert!(
        cos.clamp(-1.0, 1.0).acos().to_degrees() < 0.1,
        "{ta:?} {tb:?}"
    );

    // float16 input: the message lists what correspondences may be, nothing else.
    let f16 = s.path("half.npy");
    let dict = "{'descr': '<f2', 'fortran_order': False, 'shape': (40, 4), }";
    std::fs::write(&f16, common::npy_with_header(dict, &[0u8; 320])).unwrap();
    let o = run(&[f16.to_str().unwrap(), "--weights", &w]);
    assert_eq!(
        stderr(&o).trim_end(),
        format!(
            "error: {}: expected float32 or float64 correspondences, got float16",
            f16.display()
        )
    );
    let dir = s.path("weights-dir");
    std::fs::create_dir(&dir).unwrap();
    fails(
        &[&pairs, "--weights", dir.to_str().unwrap()],
        1,
        &format!(
            "error: {}: is a directory, not a safetensors weights file",
            dir.display()
        ),
    );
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
    assert_eq!(r["robust"]["prior_floor"].as_f64(), Some(0.1));
    let unweighted = json_of(&[args.as_slice(), &["--robust-prior-floor", "1"]].concat());
    assert_eq!(
        unweighted["results"][0]["robust"]["prior_floor"].as_f64(),
        Some(1.0)
    );
    assert_eq!(r["robust"]["sprt"], "guided");
    let unverified = json_of(&[args.as_slice(), &["--sprt", "never"]].concat());
    let u = &unverified["results"][0]["robust"];
    assert_eq!(u["sprt"], "never");
    assert_eq!(
        unverified["results"][0]["num_inliers"].as_u64().unwrap() as usize,
        count_true(&unverified["results"][0]["inlier_mask"])
    );
    // The fundamental matrix (pixels without intrinsics) runs the test in every search
    // unless told otherwise.
    let px = common::testdata().join("motorcycle/pairs_px.npy");
    let f_args = [px.to_str().unwrap(), "--pixels", "--weights", &w];
    let f = json_of(&f_args);
    assert_eq!(f["results"][0]["model"], "fundamental");
    assert_eq!(f["results"][0]["robust"]["sprt"], "always");
    let f = json_of(&[f_args.as_slice(), &["--sprt", "guided"]].concat());
    assert_eq!(f["results"][0]["robust"]["sprt"], "guided");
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
    let s = Scratch::new();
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
    let out = s.path("robust.npz");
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

#[test]
fn bf16_precision_combinations_are_usage_errors() {
    let input = motorcycle("pairs.npy");
    for (extra, needle) in [
        (
            &["--precision", "bf16", "--dtype", "f64"][..],
            "--precision bf16 and bf16x3 compute in f32: not with --dtype f64",
        ),
        (
            &["--precision", "bf16x3", "--backend", "candle"],
            "--precision bf16 and bf16x3 run on the fused engine only: not with --backend candle",
        ),
    ] {
        let mut args = vec![input.as_str()];
        args.extend_from_slice(extra);
        fails(&args, 2, needle);
    }
}

/// bf16 on a CPU without AMX or AVX512-BF16 says on stderr that it is emulated; with
/// either it says nothing.
#[test]
fn emulated_bf16_is_announced() {
    let input = motorcycle("pairs.npy");
    let warning = "runs as an emulation (bf16 rounding, f32 products), slower than --precision f32";
    for precision in ["bf16", "bf16x3"] {
        let o = run(&[input.as_str(), "--precision", precision, "--quiet"]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(
            stderr(&o).contains(warning),
            gctnet::model::Bf16Kernel::best() == gctnet::model::Bf16Kernel::Emulated,
            "{precision}: {}",
            stderr(&o)
        );
    }
    let o = run(&[input.as_str(), "--quiet"]);
    assert!(!stderr(&o).contains("emulation"), "{}", stderr(&o));
}

/// Every pose mode writes exactly the fields docs/cli.md lists for it, in JSON and in NPZ,
/// and `--help` prints that table.
#[test]
fn outputs_are_the_documented_fields() {
    let s = Scratch::new();
    let pairs = common::testdata().join("motorcycle/pairs.npy");
    let pairs = pairs.to_str().unwrap();
    let pixels = common::testdata().join("motorcycle/pairs_px.npy");
    let pixels = pixels.to_str().unwrap();
    let w = fixture_weights();
    let modes: [(&str, &[&str], &[&str]); 5] = [
        (
            "evaluation",
            &[pairs, "--weights", &w, "--pose", "evaluation"],
            &["always", "network"],
        ),
        (
            "robust",
            &[pairs, "--weights", &w],
            &["always", "network", "robust", "robust + network"],
        ),
        (
            "no-network",
            &[pairs, "--no-network"],
            &["always", "robust", "no network"],
        ),
        (
            "fundamental",
            &[pixels, "--pixels", "--weights", &w],
            &[
                "always",
                "network",
                "robust",
                "robust + network",
                "fundamental",
            ],
        ),
        (
            "fundamental-no-network",
            &[pixels, "--pixels", "--no-network"],
            &["always", "robust", "no network", "fundamental"],
        ),
    ];
    for (mode, args, present) in modes {
        let (json, npz) = common::expected_fields("output-fields", present, &[]);
        let npz_file = s.path(&format!("{mode}.npz"));
        let v = json_of(&[&["--output", npz_file.to_str().unwrap()][..], args].concat());
        let r = &v["results"][0];
        assert!(r["pose"].is_object(), "{mode}: the test needs a pose");
        assert_eq!(common::json_field_names(r), json, "{mode}: JSON fields");
        assert_eq!(common::npz_names(&npz_file), npz, "{mode}: NPZ fields");
    }
    let o = bin().arg("--help").output().expect("runs");
    let help = String::from_utf8_lossy(&o.stdout);
    for f in common::documented_fields("output-fields") {
        for name in f.json.iter().chain(&f.npz) {
            assert!(help.contains(name.as_str()), "--help lacks {name}");
        }
    }
}

/// An OANet checkpoint runs through `gct-infer` as GCT-Net's does, on both backends: its
/// stage logits are the library's forward pass, it has no DS-block fields (`w0`, `w1`,
/// `keep`), and `eval` reports every method on it.
#[test]
fn an_oanet_checkpoint_runs_through_the_cli() {
    let weights = common::testdata().join("oanet-model/plain.safetensors");
    let weights = weights.to_str().expect("a UTF-8 path");
    let pairs = motorcycle("pairs.npy");
    let rows = motorcycle_rows();
    let n = rows.len() / 4;
    let x =
        gctnet::candle_core::Tensor::from_vec(rows, (1, n, 4), &gctnet::candle_core::Device::Cpu)
            .expect("x");
    let want = common::load_network_from(
        weights,
        gctnet::candle_core::DType::F64,
        &gctnet::Backend::Fused,
    )
    .forward(&x)
    .unwrap_or_else(|e| panic!("{e}"));
    for backend in ["fused", "candle"] {
        let out = json_of(&[
            &pairs,
            "--weights",
            weights,
            "--dtype",
            "f64",
            "--backend",
            backend,
        ]);
        let r = &out["results"][0];
        let stages = r["stage_logits"].as_array().expect("stage logits");
        assert_eq!(stages.len(), 2, "{backend}");
        for (s, logits) in stages.iter().enumerate() {
            let err = rel_err(&floats(logits), &common::values(&want.logits[s]));
            assert!(err < 1e-9, "{backend}: stage {s} differs by {err:e}");
        }
        assert!(
            r["w0"].is_null() && r["w1"].is_null(),
            "{backend}: {}",
            r["w0"]
        );
        assert_eq!(r["keep"], serde_json::json!([]), "{backend}");
        assert_eq!(floats(&r["probability"]).len(), n);
    }
    let o = bin()
        .args(["eval", "--limit", "2", "--json", "--weights", weights])
        .arg(common::testdata().join("stereo_pairs"))
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON");
    let text = summary.to_string();
    for method in ["network+robust", "network", "robust"] {
        assert!(
            text.contains(&format!("\"{method}\"")),
            "{method} missing: {text}"
        );
    }
}

/// A checkpoint with side channels reads them as the columns after each row's
/// coordinates: the `sides` fixture's `[B, N, 6]` input gives OANet's own recorded
/// logits of every stage; a file without the side channels is refused, naming the shape
/// it needs.
#[test]
fn side_channels_are_read_after_the_coordinates() {
    let model = common::testdata().join("oanet-model");
    let weights = model.join("sides.safetensors").display().to_string();
    let input: std::collections::BTreeMap<_, _> =
        gctnet::io::read_npz(model.join("sides-input.npz"))
            .expect("input")
            .into_iter()
            .collect();
    let oanet: std::collections::BTreeMap<_, _> =
        gctnet::io::read_npz(model.join("sides-oanet.npz"))
            .expect("OANet's outputs")
            .into_iter()
            .collect();
    let (xs, sides) = (input["xs"].to_f64(), input["sides"].to_f64());
    let (b, n) = (input["xs"].shape[0], input["xs"].shape[2]);
    let rows: Vec<f64> = (0..b * n)
        .flat_map(|r| {
            xs[4 * r..4 * r + 4]
                .iter()
                .chain(&sides[2 * r..2 * r + 2])
                .copied()
        })
        .collect();
    let s = Scratch::new();
    let file = s.save("sides.npy", vec![b, n, 6], ArrayData::F64(rows));
    let out = json_of(&[
        file.to_str().unwrap(),
        "--weights",
        &weights,
        "--dtype",
        "f64",
    ]);
    for (p, result) in out["results"]
        .as_array()
        .expect("results")
        .iter()
        .enumerate()
    {
        let stages = result["stage_logits"].as_array().expect("stage logits");
        let names = ["weights_init", "weights_iter.0", "weights_iter.1"];
        assert_eq!(stages.len(), names.len());
        for (logits, stage) in stages.iter().zip(names) {
            let want = &oanet[&format!("{stage}.logits")].to_f64()[p * n..(p + 1) * n];
            let err = rel_err(&floats(logits), want);
            assert!(err < 1e-9, "pair {p}, {stage}: {err:e}");
        }
    }
    let plain = s.save(
        "plain.npy",
        vec![n, 4],
        ArrayData::F64(xs[..4 * n].to_vec()),
    );
    fails(
        &[plain.to_str().unwrap(), "--weights", &weights],
        1,
        "expected shape [N, 6] or [B, N, 6] (rows x1, y1, x2, y2, then the checkpoint's 2 side channel(s)",
    );
}
