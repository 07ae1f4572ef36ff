//! What `gct-infer` prints and writes. Field names are documented in README.md
//! ("Output fields"); JSON and NPZ carry the same fields.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use gctnet::io::{write_npz, Array, ArrayData};
use gctnet::{Pruned, Weights};
use nalgebra::Matrix3;
use serde_json::{json, Value};

/// One pair's result with where it came from.
pub struct PairOutput {
    pub file: PathBuf,
    pub pair: usize,
    pub time_ms: f64,
    pub pose_from: &'static str,
    pub result: Pruned,
}

/// An input that produced no result, and why.
pub struct Failure {
    pub file: PathBuf,
    pub error: String,
}

pub fn rows(m: &Matrix3<f64>) -> Value {
    json!((0..3)
        .map(|i| (0..3).map(|j| m[(i, j)]).collect::<Vec<_>>())
        .collect::<Vec<_>>())
}

pub fn pair_json(p: &PairOutput) -> Value {
    let r = &p.result;
    let pose = r.pose.as_ref().map(|pose| {
        json!({
            "R": rows(&pose.pose.r),
            "t": [pose.pose.t[0], pose.pose.t[1], pose.pose.t[2]],
            "points_in_front": pose.inliers,
            "mask": pose.mask,
        })
    });
    json!({
        "file": p.file.display().to_string(),
        "pair": p.pair,
        "n": r.inlier_mask.len(),
        "num_inliers": r.num_inliers(),
        "inlier_mask": r.inlier_mask,
        "epipolar_distance": r.epipolar_distance,
        "w0": r.w0,
        "w1": r.w1,
        "probability": r.probability,
        "essential": rows(&r.essential),
        "pose_from": p.pose_from,
        "pose": pose,
        "stage_logits": r.stage_logits,
        "keep": r.keep,
        "time_ms": p.time_ms,
    })
}

/// `results` for the inputs that succeeded, `failed` (file and error) for the others.
pub fn to_json(results: &[PairOutput], failures: &[Failure]) -> Result<String> {
    let failed: Vec<Value> = failures
        .iter()
        .map(|f| json!({ "file": f.file.display().to_string(), "error": f.error }))
        .collect();
    let v = json!({
        "results": results.iter().map(pair_json).collect::<Vec<_>>(),
        "failed": failed,
    });
    Ok(serde_json::to_string(&v)?)
}

pub fn f64s(shape: Vec<usize>, v: Vec<f64>) -> Array {
    Array {
        shape,
        data: ArrayData::F64(v),
    }
}

pub fn i64s(v: &[usize]) -> Array {
    Array {
        shape: vec![v.len()],
        data: ArrayData::I64(v.iter().map(|&i| i as i64).collect()),
    }
}

pub fn flat(m: &Matrix3<f64>) -> Vec<f64> {
    (0..3)
        .flat_map(|i| (0..3).map(move |j| m[(i, j)]))
        .collect()
}

/// NPZ arrays of one pair, named `{prefix}{field}`.
pub fn pair_arrays(prefix: &str, p: &PairOutput, out: &mut Vec<(String, Array)>) {
    let r = &p.result;
    let n = r.inlier_mask.len();
    let mut put = |name: &str, a: Array| out.push((format!("{prefix}{name}"), a));
    put(
        "inlier_mask",
        Array {
            shape: vec![n],
            data: ArrayData::Bool(r.inlier_mask.clone()),
        },
    );
    put(
        "epipolar_distance",
        f64s(vec![n], r.epipolar_distance.clone()),
    );
    put("w0", f64s(vec![n], r.w0.clone()));
    put("w1", f64s(vec![n], r.w1.clone()));
    put("probability", f64s(vec![n], r.probability.clone()));
    put("essential", f64s(vec![3, 3], flat(&r.essential)));
    for (i, l) in r.stage_logits.iter().enumerate() {
        put(&format!("stage_logits_{i}"), f64s(vec![l.len()], l.clone()));
    }
    put("keep_0", i64s(&r.keep[0]));
    put("keep_1", i64s(&r.keep[1]));
    put("num_inliers", i64s(&[r.num_inliers()]));
    put("time_ms", f64s(vec![1], vec![p.time_ms]));
    if let Some(pose) = &r.pose {
        put("R", f64s(vec![3, 3], flat(&pose.pose.r)));
        put("t", f64s(vec![3], pose.pose.t.iter().copied().collect()));
        put("points_in_front", i64s(&[pose.inliers]));
        put(
            "pose_mask",
            Array {
                shape: vec![pose.mask.len()],
                data: ArrayData::Bool(pose.mask.clone()),
            },
        );
    }
}

/// Writes every result to `.json` or `.npz` (chosen by the extension). JSON lists the
/// failed inputs too; NPZ holds results only (failures are on stderr and in the exit code).
pub fn write(path: &Path, results: &[PairOutput], failures: &[Failure]) -> Result<()> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("json") => std::fs::write(path, to_json(results, failures)?)
            .with_context(|| format!("{}: cannot write", path.display()))?,
        Some("npz") => {
            let mut arrays = Vec::new();
            for (i, p) in results.iter().enumerate() {
                // A single pair's fields keep their plain names; several get `{i}/` in front.
                let prefix = if results.len() == 1 {
                    String::new()
                } else {
                    format!("{i}/")
                };
                pair_arrays(&prefix, p, &mut arrays);
            }
            write_npz(path, &arrays)?;
        }
        _ => bail!("{}: --output must end in .json or .npz", path.display()),
    }
    Ok(())
}

/// The human-readable summary.
pub fn summary(results: &[PairOutput], weights: &Weights) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "weights: {}", weights.file().display());
    for p in results {
        let r = &p.result;
        let n = r.inlier_mask.len();
        let _ = writeln!(
            s,
            "{} [pair {}]: {} of {} correspondences are inliers ({:.1} %), {:.1} ms",
            p.file.display(),
            p.pair,
            r.num_inliers(),
            n,
            100.0 * r.num_inliers() as f64 / n.max(1) as f64,
            p.time_ms
        );
        let e = &r.essential;
        for i in 0..3 {
            let label = if i == 0 { "  E =" } else { "     " };
            let _ = writeln!(
                s,
                "{label} [{:+.6} {:+.6} {:+.6}]",
                e[(i, 0)],
                e[(i, 1)],
                e[(i, 2)]
            );
        }
        match &r.pose {
            Some(pose) => {
                let rot = nalgebra::Rotation3::from_matrix_unchecked(pose.pose.r);
                let t = pose.pose.t;
                let _ = writeln!(
                    s,
                    "  pose ({}): rotation {:.3} deg, t = [{:+.4} {:+.4} {:+.4}], {} points in front",
                    p.pose_from,
                    rot.angle().to_degrees(),
                    t[0],
                    t[1],
                    t[2],
                    pose.inliers
                );
            }
            None => {
                let _ = writeln!(
                    s,
                    "  pose ({}): none (fewer than 5 supporting correspondences)",
                    p.pose_from
                );
            }
        }
    }
    s
}
