//! What `gct-infer` prints and writes. The fields are those of docs/cli.md's table
//! ("Output fields", also printed by `--help`); a test holds both writers to it.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use gctnet::geometry::{RecoveredPose, RobustEstimate, RobustOptions};
use gctnet::io::{write_file, write_npz, Array, ArrayData};
use gctnet::nalgebra::Matrix3;
use gctnet::{FundamentalOutcome, Pruned, Weights};
use serde_json::{json, Value};

/// What was computed for one pair.
pub enum Outcome {
    /// The network's decisions (and, under a robust pose, the robust estimate in them).
    Network(Box<Pruned>),
    /// Robust estimation alone (`--no-network`).
    RobustOnly(Box<RobustEstimate>),
    /// The robust fundamental matrix alone (`--no-network --model fundamental`), with E
    /// and the pose from the intrinsics used.
    FundamentalOnly(Box<FundamentalOutcome>),
}

/// One pair's result with where it came from.
pub struct PairOutput {
    pub file: PathBuf,
    pub pair: usize,
    pub time_ms: f64,
    pub pose_from: &'static str,
    /// The robust options, when the pose is robust (of F, in pixels, in F mode).
    pub robust: Option<RobustOptions>,
    /// The intrinsics were guessed, not given: E and the pose from F are not shown in
    /// the summary (they are in the output files, with the intrinsics marked guessed).
    pub guessed_intrinsics: bool,
    pub result: Outcome,
}

/// What the summary and the files say of a robust estimate: iterations, inliers, score.
struct RobustStats {
    iterations: usize,
    num_inliers: usize,
    score: f64,
}

impl PairOutput {
    /// The robust estimate's statistics (E's or F's), when there is one.
    fn robust_stats(&self) -> Option<RobustStats> {
        let e = |e: &RobustEstimate| RobustStats {
            iterations: e.iterations,
            num_inliers: e.num_inliers,
            score: e.score,
        };
        let f = |f: &FundamentalOutcome| RobustStats {
            iterations: f.estimate.iterations,
            num_inliers: f.estimate.num_inliers,
            score: f.estimate.score,
        };
        match &self.result {
            Outcome::Network(r) => r.fundamental.as_ref().map(f).or(r.robust.as_ref().map(e)),
            Outcome::RobustOnly(r) => Some(e(r)),
            Outcome::FundamentalOnly(r) => Some(f(r)),
        }
    }

    /// The fundamental matrix and what follows from it, in F mode.
    fn fundamental(&self) -> Option<&FundamentalOutcome> {
        match &self.result {
            Outcome::Network(r) => r.fundamental.as_ref(),
            Outcome::RobustOnly(_) => None,
            Outcome::FundamentalOnly(f) => Some(f),
        }
    }

    /// `essential` or `fundamental`.
    fn model(&self) -> &'static str {
        match self.fundamental() {
            Some(_) => "fundamental",
            None => "essential",
        }
    }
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

fn pose_json(pose: &RecoveredPose) -> Value {
    json!({
        "R": rows(&pose.pose.r),
        "t": [pose.pose.t[0], pose.pose.t[1], pose.pose.t[2]],
        "points_in_front": pose.inliers,
        "mask": pose.mask,
    })
}

/// The robust search's own fields (`robust` in JSON).
fn robust_json(opts: &RobustOptions, stats: Option<RobustStats>) -> Value {
    json!({
        "threshold": opts.sampson_threshold,
        "confidence": opts.confidence,
        "min_iterations": opts.min_iterations,
        "max_iterations": opts.max_iterations,
        "local_optimisation": opts.local_optimisation,
        "sprt": opts.sprt.name(),
        "prior_floor": opts.prior_floor,
        "seed": opts.seed,
        "iterations": stats.as_ref().map(|e| e.iterations),
        "num_inliers": stats.as_ref().map(|e| e.num_inliers),
        "score": stats.as_ref().map(|e| e.score),
    })
}

/// F mode's own fields, added to `v`.
fn fundamental_json(f: &FundamentalOutcome, v: &mut Value) {
    if let Value::Object(m) = v {
        m.insert("fundamental".into(), rows(&f.estimate.fundamental));
        m.insert("planar".into(), json!(f.estimate.planar));
        m.insert("plane_inliers".into(), json!(f.estimate.plane_inliers));
    }
}

/// The fields of a result without the network (`--no-network`), E's or F's.
fn alone_json(
    p: &PairOutput,
    (inlier_mask, num_inliers): (&[bool], usize),
    essential: &Matrix3<f64>,
    pose: &RecoveredPose,
    robust: Option<Value>,
) -> Value {
    json!({
        "file": p.file.display().to_string(),
        "pair": p.pair,
        "n": inlier_mask.len(),
        "num_inliers": num_inliers,
        "inlier_mask": inlier_mask,
        "model": p.model(),
        "essential": rows(essential),
        "pose_from": p.pose_from,
        "network": false,
        "pose": pose_json(pose),
        "robust": robust,
        "time_ms": p.time_ms,
    })
}

pub fn pair_json(p: &PairOutput) -> Value {
    let robust = p.robust.as_ref().map(|o| robust_json(o, p.robust_stats()));
    let r = match &p.result {
        Outcome::Network(r) => r,
        Outcome::RobustOnly(est) => {
            return alone_json(
                p,
                (&est.inlier_mask, est.num_inliers),
                &est.essential,
                &est.pose,
                robust,
            );
        }
        Outcome::FundamentalOnly(f) => {
            let mut v = alone_json(
                p,
                (&f.estimate.inlier_mask, f.estimate.num_inliers),
                &f.essential,
                &f.pose,
                robust,
            );
            fundamental_json(f, &mut v);
            return v;
        }
    };
    let net = &r.network;
    let inlier_mask = r.inlier_mask();
    let mut v = json!({
        "file": p.file.display().to_string(),
        "pair": p.pair,
        "n": inlier_mask.len(),
        "num_inliers": inlier_mask.iter().filter(|&&b| b).count(),
        "inlier_mask": inlier_mask,
        "epipolar_distance": net.epipolar_distance,
        "w0": net.w0(),
        "w1": net.w1(),
        "probability": net.probability,
        "model": p.model(),
        "essential": essential(r).as_ref().map_or(Value::Null, rows),
        "pose_from": p.pose_from,
        "pose": r.pose().map(pose_json),
        "stage_logits": net.logits,
        "keep": net.keep,
        "time_ms": p.time_ms,
    });
    // Fields that exist only under a robust pose, so that the other pose modes print
    // exactly what they always have.
    if let (Some(opts), Value::Object(m)) = (&p.robust, &mut v) {
        m.insert(
            "network_essential".into(),
            net.essential.as_ref().map_or(Value::Null, rows),
        );
        m.insert("network_inlier_mask".into(), json!(net.inlier_mask));
        m.insert(
            "network_num_inliers".into(),
            json!(net.inlier_mask.iter().filter(|&&b| b).count()),
        );
        m.insert("robust".into(), robust_json(opts, p.robust_stats()));
    }
    if let Some(f) = &r.fundamental {
        fundamental_json(f, &mut v);
    }
    v
}

/// The `essential` field: the pose method's E, or the network's where a prefiltered
/// robust search found none (docs/cli.md, "Output fields").
fn essential(r: &Pruned) -> Option<Matrix3<f64>> {
    r.essential().or(r.network.essential)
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

fn bools(v: &[bool]) -> Array {
    Array {
        shape: vec![v.len()],
        data: ArrayData::Bool(v.to_vec()),
    }
}

fn pose_arrays(pose: &RecoveredPose, put: &mut impl FnMut(&str, Array)) {
    put("R", f64s(vec![3, 3], flat(&pose.pose.r)));
    put("t", f64s(vec![3], pose.pose.t.iter().copied().collect()));
    put("points_in_front", i64s(&[pose.inliers]));
    put("pose_mask", bools(&pose.mask));
}

/// NPZ arrays of one pair, named `{prefix}{field}`.
/// The arrays of a result without the network, E's or F's.
fn alone_arrays(
    p: &PairOutput,
    (inlier_mask, num_inliers): (&[bool], usize),
    essential: &Matrix3<f64>,
    pose: &RecoveredPose,
    put: &mut impl FnMut(&str, Array),
) {
    put("inlier_mask", bools(inlier_mask));
    put("essential", f64s(vec![3, 3], flat(essential)));
    put("num_inliers", i64s(&[num_inliers]));
    put("time_ms", f64s(vec![1], vec![p.time_ms]));
    pose_arrays(pose, put);
}

pub fn pair_arrays(prefix: &str, p: &PairOutput, out: &mut Vec<(String, Array)>) {
    let mut put = |name: &str, a: Array| out.push((format!("{prefix}{name}"), a));
    if let Some(est) = p.robust_stats() {
        put("robust_iterations", i64s(&[est.iterations]));
        put("robust_num_inliers", i64s(&[est.num_inliers]));
        put("robust_score", f64s(vec![1], vec![est.score]));
    }
    if let Some(f) = p.fundamental() {
        put(
            "fundamental",
            f64s(vec![3, 3], flat(&f.estimate.fundamental)),
        );
        put("planar", bools(&[f.estimate.planar]));
        put("plane_inliers", i64s(&[f.estimate.plane_inliers]));
    }
    let r = match &p.result {
        Outcome::Network(r) => r,
        Outcome::RobustOnly(est) => {
            let (mask, e, pose) = (&est.inlier_mask, &est.essential, &est.pose);
            return alone_arrays(p, (mask, est.num_inliers), e, pose, &mut put);
        }
        Outcome::FundamentalOnly(f) => {
            let (mask, e, pose) = (&f.estimate.inlier_mask, &f.essential, &f.pose);
            return alone_arrays(p, (mask, f.estimate.num_inliers), e, pose, &mut put);
        }
    };
    let net = &r.network;
    if p.robust.is_some() {
        // Absent where the network has no E (its head gave every survivor zero weight).
        if let Some(e) = &net.essential {
            put("network_essential", f64s(vec![3, 3], flat(e)));
        }
        put("network_inlier_mask", bools(&net.inlier_mask));
    }
    let inlier_mask = r.inlier_mask();
    let n = inlier_mask.len();
    put("inlier_mask", bools(&inlier_mask));
    if let Some(ed) = &net.epipolar_distance {
        put("epipolar_distance", f64s(vec![n], ed.clone()));
    }
    for (name, w) in [("w0", net.w0()), ("w1", net.w1())] {
        if let Some(w) = w {
            put(name, f64s(vec![n], w.to_vec()));
        }
    }
    put("probability", f64s(vec![n], net.probability.clone()));
    if let Some(e) = essential(r) {
        put("essential", f64s(vec![3, 3], flat(&e)));
    }
    for (i, l) in net.logits.iter().enumerate() {
        put(&format!("stage_logits_{i}"), f64s(vec![l.len()], l.clone()));
    }
    for (i, k) in net.keep.iter().enumerate() {
        put(&format!("keep_{i}"), i64s(k));
    }
    put("num_inliers", i64s(&[r.num_inliers()]));
    put("time_ms", f64s(vec![1], vec![p.time_ms]));
    if let Some(pose) = r.pose() {
        pose_arrays(pose, &mut put);
    }
}

/// Writes every result to `.json` or `.npz` (chosen by the extension). JSON lists the
/// failed inputs too; NPZ holds results only (failures are on stderr and in the exit code).
pub fn write(path: &Path, results: &[PairOutput], failures: &[Failure]) -> Result<()> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("json") => write_file(path, to_json(results, failures)?.as_bytes())?,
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

fn essential_lines(s: &mut String, label: &str, e: &Matrix3<f64>) {
    let pad = " ".repeat(label.len());
    for i in 0..3 {
        let label = if i == 0 { label } else { &pad };
        let _ = writeln!(
            s,
            "{label} [{:+.6} {:+.6} {:+.6}]",
            e[(i, 0)],
            e[(i, 1)],
            e[(i, 2)]
        );
    }
}

fn pose_line(s: &mut String, pose_from: &str, pose: Option<&RecoveredPose>) {
    match pose {
        Some(pose) => {
            let rot = gctnet::nalgebra::Rotation3::from_matrix_unchecked(pose.pose.r);
            let t = pose.pose.t;
            let _ = writeln!(
                s,
                "  pose ({}): rotation {:.3} deg, t = [{:+.4} {:+.4} {:+.4}], {} points in front",
                pose_from,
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
                "  pose ({pose_from}): none (fewer than 5 supporting correspondences)"
            );
        }
    }
}

/// F mode's lines of the summary: F, the planar warning, then E and the pose where the
/// intrinsics were given.
fn fundamental_lines(s: &mut String, p: &PairOutput, f: &FundamentalOutcome) {
    let fm = &f.estimate.fundamental;
    let pad = " ".repeat("  F =".len());
    for i in 0..3 {
        // F's entries in pixels span orders of magnitude: scientific notation.
        let _ = writeln!(
            s,
            "{} [{:+.6e} {:+.6e} {:+.6e}]",
            if i == 0 { "  F =" } else { &pad },
            fm[(i, 0)],
            fm[(i, 1)],
            fm[(i, 2)]
        );
    }
    if f.estimate.planar {
        let _ = writeln!(
            s,
            "  warning: {} of the {} inliers lie on one plane: F is not determined by them, \
             and neither is a pose from it",
            f.estimate.plane_inliers, f.estimate.num_inliers
        );
    }
    if p.guessed_intrinsics {
        let _ = writeln!(
            s,
            "  E, pose: not estimated, the intrinsics are unknown (give --k1/--k2 or \
             --intrinsics; --output holds E and the pose of the guessed focal, marked guessed)"
        );
    } else {
        essential_lines(s, "  E = K2^T F K1 =", &f.essential);
        pose_line(s, p.pose_from, Some(&f.pose));
    }
}

/// The human-readable summary.
pub fn summary(results: &[PairOutput], weights: Option<&Weights>) -> String {
    let mut s = String::new();
    match weights {
        Some(w) => {
            let _ = writeln!(s, "weights: {}", w.file().display());
        }
        None => {
            let _ = writeln!(
                s,
                "no network: robust estimation on the raw correspondences"
            );
        }
    }
    for p in results {
        let (mask, essential, pose) = match &p.result {
            Outcome::Network(r) => (r.inlier_mask(), essential(r), r.pose()),
            Outcome::RobustOnly(e) => (e.inlier_mask.clone(), Some(e.essential), Some(&e.pose)),
            Outcome::FundamentalOnly(f) => (
                f.estimate.inlier_mask.clone(),
                Some(f.essential),
                Some(&f.pose),
            ),
        };
        let n = mask.len();
        let inliers = mask.iter().filter(|&&m| m).count();
        let _ = writeln!(
            s,
            "{} [pair {}]: {} of {} correspondences are inliers ({:.1} %), {:.1} ms",
            p.file.display(),
            p.pair,
            inliers,
            n,
            100.0 * inliers as f64 / n.max(1) as f64,
            p.time_ms
        );
        if let Some(f) = p.fundamental() {
            fundamental_lines(&mut s, p, f);
        } else {
            match &essential {
                Some(e) => essential_lines(&mut s, "  E =", e),
                None => {
                    let _ = writeln!(s, "  E: none");
                }
            }
            pose_line(&mut s, p.pose_from, pose);
        }
        if let Some(opts) = &p.robust {
            match p.robust_stats() {
                Some(est) => {
                    let _ = writeln!(
                        s,
                        "  robust: {} iterations, {} inliers (Sampson error within {}{})",
                        est.iterations,
                        est.num_inliers,
                        opts.sampson_threshold,
                        if p.fundamental().is_some() { " px" } else { "" }
                    );
                }
                None => {
                    let _ = writeln!(
                        s,
                        "  robust: no estimate (fewer than 5 usable correspondences)"
                    );
                }
            }
            if let Outcome::Network(r) = &p.result {
                let _ = writeln!(
                    s,
                    "  network: {} inliers (epipolar distance below the threshold)",
                    r.network.inlier_mask.iter().filter(|&&b| b).count()
                );
                match &r.network.essential {
                    Some(e) => essential_lines(&mut s, "  network E =", e),
                    None => {
                        let _ = writeln!(
                            s,
                            "  network E: none (the eight-point step had no non-zero weight)"
                        );
                    }
                }
            }
        }
    }
    s
}
