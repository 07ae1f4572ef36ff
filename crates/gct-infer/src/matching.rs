//! `gct-infer match IMG1 IMG2`: SIFT keypoints and nearest-neighbour matches from two
//! images (`gctnet::matching`), then the network and the pose, as for correspondence
//! files; optionally a drawing of the result.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use gctnet::candle_core::{Device, Tensor};
use gctnet::geometry::{normalize_correspondences, Intrinsics, RobustOptions};
use gctnet::io::{write_file, write_npz, Array, ArrayData};
use gctnet::matching::{self, draw, image, GrayImage, ImageMatches, Keypoint, MatchOptions};
use gctnet::{EpipolarModel, PoseFrom, Pruned, WithSideChannels};
use serde_json::{json, Value};

use crate::args::EpipolarArgs;
use crate::output::{self, PairOutput};
use crate::{load, CameraArgs, ModelArgs, Usage};

const EXAMPLE: &str = "Examples:
  gct-infer match testdata/motorcycle/left.png testdata/motorcycle/right.png --intrinsics testdata/motorcycle/K1K2.npy --draw matches.png
  gct-infer match a.jpg b.jpg --k1 1200,1200,640,360 --k2 1200,1200,640,360 --output result.json
  gct-infer match a.jpg b.jpg --ratio 0.8 --draw matches.png   (no intrinsics: the fundamental matrix)
  gct-infer match a.jpg b.jpg --model essential   (E and the pose from a guessed focal)";

/// Flags of `gct-infer match`.
#[derive(Args, Debug)]
#[command(after_help = EXAMPLE)]
pub struct MatchArgs {
    /// Image 1 (PNG or JPEG; grey, RGB or RGBA; 8 or 16 bits).
    #[arg(value_name = "IMG1")]
    image1: PathBuf,
    /// Image 2.
    #[arg(value_name = "IMG2")]
    image2: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
    /// The cameras. Without intrinsics the default model is the fundamental matrix, and
    /// the network's input is normalised with a guess (focal 1.2 x the larger image side,
    /// principal point at the centre); --model essential estimates E with that guess.
    #[command(flatten)]
    cameras: CameraArgs,
    #[command(flatten)]
    epipolar: EpipolarArgs,
    /// Keypoints kept per image, the strongest by SIFT response.
    #[arg(long, value_name = "N", default_value_t = 2000)]
    max_keypoints: usize,
    /// Lowe's ratio test (e.g. 0.8). Default: none, the plain nearest neighbour, which
    /// is what GCT-Net was trained on.
    #[arg(long, value_name = "R")]
    ratio: Option<f32>,
    /// Detect at the images' own resolution instead of upsampling 2x first (about 3x
    /// faster, fewer small-scale keypoints).
    #[arg(long)]
    no_upsample: bool,
    /// Inlier threshold on the symmetric epipolar distance.
    #[arg(long, default_value_t = 1e-4)]
    threshold: f64,
    /// Draw both images with the accepted (green) and rejected (red) matches (.png or
    /// .jpg).
    #[arg(long, value_name = "FILE")]
    draw: Option<PathBuf>,
    /// Write every result, the keypoints and the matches in pixels to a .json or .npz
    /// file (fields: below with --help).
    #[arg(long, short, value_name = "FILE")]
    output: Option<PathBuf>,
    /// Print machine-readable JSON on stdout instead of the summary.
    #[arg(long)]
    json: bool,
    /// No summary on the terminal.
    #[arg(long, short)]
    quiet: bool,
}

/// The pose the command reports. The one place that names it: a new kind of pose for
/// `match` is a change of this line.
fn pose_from() -> (PoseFrom, &'static str) {
    (PoseFrom::Robust(RobustOptions::default()), "robust")
}

/// Milliseconds spent in each stage, in pipeline order.
struct Timing {
    stages: Vec<(&'static str, f64)>,
}

impl Timing {
    fn time<T>(&mut self, stage: &'static str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let start = Instant::now();
        let out = f();
        self.stages
            .push((stage, start.elapsed().as_secs_f64() * 1e3));
        out
    }

    fn ms(&self, stage: &str) -> f64 {
        self.stages
            .iter()
            .filter(|(s, _)| *s == stage)
            .map(|(_, ms)| ms)
            .sum()
    }
}

fn usage(msg: String) -> anyhow::Error {
    anyhow::Error::new(Usage(msg))
}

fn has_extension(path: &Path, allowed: &[&str]) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| allowed.iter().any(|a| e.eq_ignore_ascii_case(a)))
}

fn check_flags(args: &MatchArgs) -> Result<MatchOptions> {
    if !(args.threshold > 0.0 && args.threshold.is_finite()) {
        return Err(usage(format!(
            "--threshold must be a positive number, got {}",
            args.threshold
        )));
    }
    if let Some(path) = &args.output {
        if !has_extension(path, &["json", "npz"]) {
            return Err(usage(format!(
                "--output {}: the file name must end in .json or .npz",
                path.display()
            )));
        }
    }
    if let Some(path) = &args.draw {
        if !has_extension(path, &["png", "jpg", "jpeg"]) {
            return Err(usage(format!(
                "--draw {}: the file name must end in .png or .jpg",
                path.display()
            )));
        }
    }
    if args.max_keypoints == 0 {
        return Err(usage("--max-keypoints must be at least 1".into()));
    }
    if let Some(r) = args.ratio {
        if !(r > 0.0 && r <= 1.0) {
            return Err(usage(format!("--ratio must be in (0, 1], got {r}")));
        }
    }
    Ok(MatchOptions {
        max_keypoints: args.max_keypoints,
        ratio: args.ratio,
        upsample: !args.no_upsample,
        ..MatchOptions::default()
    })
}

/// The intrinsics given on the command line, or `None` to guess them.
fn keypoint_rows(kps: &[Keypoint]) -> Vec<[f64; 5]> {
    kps.iter()
        .map(|k| [k.x, k.y, k.size, k.angle, k.response])
        .collect()
}

fn k_rows(k: &Intrinsics) -> Value {
    output::rows(&k.to_matrix())
}

/// What `match` adds to the fields every `gct-infer` result has.
struct MatchExtras<'a> {
    args: &'a MatchArgs,
    sizes: [[usize; 2]; 2],
    matches: &'a ImageMatches,
    pixels: &'a [[f64; 4]],
    corr: &'a [[f64; 4]],
    k: (Intrinsics, Intrinsics),
    guessed: bool,
    timing: &'a Timing,
}

fn result_json(p: &PairOutput, x: &MatchExtras) -> Value {
    let mut v = output::pair_json(p);
    let extra = json!({
        "image1": x.args.image1.display().to_string(),
        "image2": x.args.image2.display().to_string(),
        "image_size1": x.sizes[0],
        "image_size2": x.sizes[1],
        "intrinsics": if x.guessed { "guessed" } else { "given" },
        "K1": k_rows(&x.k.0),
        "K2": k_rows(&x.k.1),
        "keypoints1": keypoint_rows(&x.matches.keypoints1),
        "keypoints2": keypoint_rows(&x.matches.keypoints2),
        "matches": x.matches.matches,
        "descriptor_distance": x.matches.distances,
        "correspondences_px": x.pixels,
        "correspondences": x.corr,
        "timing_ms": x.timing.stages.iter().map(|(s, ms)| (s.to_string(), json!(ms))).collect::<serde_json::Map<_, _>>(),
    });
    if let (Value::Object(base), Value::Object(extra)) = (&mut v, extra) {
        base.extend(extra);
    }
    v
}

fn f64_rows<const C: usize>(rows: &[[f64; C]]) -> Array {
    output::f64s(
        vec![rows.len(), C],
        rows.iter().flatten().copied().collect(),
    )
}

fn write_result(path: &Path, p: &PairOutput, x: &MatchExtras) -> Result<()> {
    if has_extension(path, &["json"]) {
        let v = json!({ "results": [result_json(p, x)] });
        return Ok(write_file(path, serde_json::to_string(&v)?.as_bytes())?);
    }
    let mut arrays = Vec::new();
    output::pair_arrays("", p, &mut arrays);
    let mut put = |name: &str, a: Array| arrays.push((name.to_string(), a));
    put("image_size1", output::i64s(&x.sizes[0]));
    put("image_size2", output::i64s(&x.sizes[1]));
    put(
        "intrinsics_guessed",
        Array {
            shape: vec![1],
            data: ArrayData::Bool(vec![x.guessed]),
        },
    );
    put(
        "K1",
        output::f64s(vec![3, 3], output::flat(&x.k.0.to_matrix())),
    );
    put(
        "K2",
        output::f64s(vec![3, 3], output::flat(&x.k.1.to_matrix())),
    );
    put(
        "keypoints1",
        f64_rows(&keypoint_rows(&x.matches.keypoints1)),
    );
    put(
        "keypoints2",
        f64_rows(&keypoint_rows(&x.matches.keypoints2)),
    );
    let flat_matches: Vec<usize> = x.matches.matches.iter().flatten().copied().collect();
    let mut m = output::i64s(&flat_matches);
    m.shape = vec![x.matches.len(), 2];
    put("matches", m);
    put(
        "descriptor_distance",
        output::f64s(
            vec![x.matches.len()],
            x.matches.distances.iter().map(|&d| f64::from(d)).collect(),
        ),
    );
    put("correspondences_px", f64_rows(x.pixels));
    put("correspondences", f64_rows(x.corr));
    for (stage, ms) in &x.timing.stages {
        put(
            &format!("timing_ms_{stage}"),
            output::f64s(vec![1], vec![*ms]),
        );
    }
    Ok(write_npz(path, &arrays)?)
}

fn pose_caption(p: &PairOutput, pruned: &Pruned) -> String {
    if p.guessed_intrinsics {
        let planar = match &pruned.fundamental {
            Some(f) if f.estimate.planar => " (planar: F not determined)",
            _ => "",
        };
        return format!("fundamental matrix{planar}; no intrinsics, so no pose");
    }
    match pruned.pose() {
        Some(pose) => {
            let rot = gctnet::nalgebra::Rotation3::from_matrix_unchecked(pose.pose.r);
            let t = pose.pose.t;
            format!(
                "pose ({}): rotation {:.2} deg, t = [{:+.3} {:+.3} {:+.3}]",
                p.pose_from,
                rot.angle().to_degrees(),
                t[0],
                t[1],
                t[2]
            )
        }
        None => format!("pose ({}): none", p.pose_from),
    }
}

/// Runs `gct-infer match`.
pub fn run(args: &MatchArgs) -> Result<()> {
    let options = check_flags(args)?;
    let given = args.cameras.given()?;
    let model = args.epipolar.model(given.is_some());
    let (pose_from, pose_name) = match model {
        EpipolarModel::Fundamental => (pose_from().0, "fundamental"),
        _ => pose_from(),
    };
    let pruner = load(&args.model)?
        .epipolar_threshold(args.threshold)
        .pose(pose_from)
        .build()?;
    let mut timing = Timing { stages: Vec::new() };
    let (img1, img2, grey1, grey2) = timing.time("decode", || {
        let img1 = matching::open_image(&args.image1)?;
        let img2 = matching::open_image(&args.image2)?;
        let grey1 = GrayImage::from_image(args.image1.display().to_string(), &img1);
        let grey2 = GrayImage::from_image(args.image2.display().to_string(), &img2);
        Ok((img1, img2, grey1, grey2))
    })?;
    let (f1, f2) = timing.time("detect", || {
        // The two images in parallel where `--threads` allows.
        let (f1, f2) = rayon::join(
            || matching::detect(&grey1, &options),
            || matching::detect(&grey2, &options),
        );
        Ok((f1?, f2?))
    })?;
    let matches = timing.time("match", || {
        Ok(matching::match_features(&f1, &f2, &options)?)
    })?;
    let pixels = matches.pixels();
    let sizes = [
        [grey1.width(), grey1.height()],
        [grey2.width(), grey2.height()],
    ];
    let guessed = given.is_none();
    let k = given.unwrap_or_else(|| {
        (
            matching::guess_intrinsics(sizes[0][0], sizes[0][1]),
            matching::guess_intrinsics(sizes[1][0], sizes[1][1]),
        )
    });
    let corr = normalize_correspondences(&pixels, &k.0, &k.1);
    let pair_name = format!("{} + {}", args.image1.display(), args.image2.display());
    if corr.len() < pruner.min_points() {
        anyhow::bail!(
            "{pair_name}: {} matches, {} needs at least {} (more texture, a larger \
             --max-keypoints or no --ratio gives more)",
            corr.len(),
            pruner.network().architecture().title(),
            pruner.min_points()
        );
    }
    // A checkpoint with side channels reads each match's ratio and mutual check after
    // its coordinates.
    let side_channels = pruner.network().architecture().side_channels();
    let sides = matches
        .side_channels(side_channels)
        .with_context(|| pair_name.clone())?;
    let result = match model {
        EpipolarModel::Fundamental => timing
            .time("network+fundamental", || {
                let matches = WithSideChannels::new(&pixels[..], &sides);
                Ok(pruner.prune_fundamental(&matches, &k.0, &k.1, None)?)
            })
            .with_context(|| pair_name.clone())?,
        _ => {
            let out = timing.time("network", || {
                let rows: Vec<f64> = corr
                    .iter()
                    .enumerate()
                    .flat_map(|(i, c)| {
                        let own = &sides[i * side_channels..(i + 1) * side_channels];
                        c.iter().chain(own).copied()
                    })
                    .collect();
                let x = Tensor::from_vec(rows, (1, corr.len(), 4 + side_channels), &Device::Cpu)?;
                Ok(pruner.forward(&x)?)
            })?;
            timing
                .time("pose", || Ok(pruner.decide(&out, 0, &corr)?))
                .with_context(|| pair_name.clone())?
        }
    };
    let p = PairOutput {
        file: PathBuf::from(&pair_name),
        pair: 0,
        time_ms: timing.ms("network") + timing.ms("pose") + timing.ms("network+fundamental"),
        pose_from: pose_name,
        robust: match (model, pose_from) {
            (EpipolarModel::Fundamental, _) => Some(pruner.options().fundamental),
            (_, PoseFrom::Robust(o) | PoseFrom::RobustPrefiltered(o)) => Some(o),
            _ => None,
        },
        guessed_intrinsics: guessed && model == EpipolarModel::Fundamental,
        result: output::Outcome::Network(Box::new(result.clone())),
    };
    if let Some(path) = &args.draw {
        let mask = &result.inlier_mask();
        let density = draw::DrawOptions::for_images(&img1, &img2);
        let shown = |want: bool, max: usize| {
            let all = mask.iter().filter(|&&m| m == want).count();
            let drawn = draw::subsample(mask, want, max).len();
            if drawn < all {
                format!("{all} ({drawn} drawn)")
            } else {
                all.to_string()
            }
        };
        let caption = vec![
            format!(
                "{} matches: {} accepted (green), {} rejected (red){}",
                mask.len(),
                shown(true, density.max_accepted),
                shown(false, density.max_rejected),
                if guessed && !p.guessed_intrinsics {
                    ", intrinsics GUESSED"
                } else {
                    ""
                }
            ),
            pose_caption(&p, &result),
        ];
        timing.time("draw", || {
            let picture = draw::draw_matches(
                &img1,
                &img2,
                &pixels,
                &result.inlier_mask(),
                &caption,
                &density,
            );
            // Encoded in memory, then written atomically like every output.
            let format = image::ImageFormat::from_path(path)
                .with_context(|| format!("{}: cannot write the drawing", path.display()))?;
            let mut bytes = std::io::Cursor::new(Vec::new());
            picture
                .write_to(&mut bytes, format)
                .with_context(|| format!("{}: cannot write the drawing", path.display()))?;
            Ok(write_file(path, bytes.get_ref())?)
        })?;
    }
    let extras = MatchExtras {
        args,
        sizes,
        matches: &matches,
        pixels: &pixels,
        corr: &corr,
        k,
        guessed,
        timing: &timing,
    };
    if let Some(path) = &args.output {
        write_result(path, &p, &extras)?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string(&json!({ "results": [result_json(&p, &extras)] }))?
        );
    } else if !args.quiet {
        print!("{}", summary(&p, &extras, &pruner));
    }
    Ok(())
}

fn summary(p: &PairOutput, x: &MatchExtras, pruner: &gctnet::Pruner) -> String {
    let mut s = String::new();
    for (i, (path, kps)) in [
        (&x.args.image1, &x.matches.keypoints1),
        (&x.args.image2, &x.matches.keypoints2),
    ]
    .into_iter()
    .enumerate()
    {
        let _ = writeln!(
            s,
            "image {}: {} ({} x {} px), {} SIFT keypoints",
            i + 1,
            path.display(),
            x.sizes[i][0],
            x.sizes[i][1],
            kps.len()
        );
    }
    let _ = writeln!(
        s,
        "{} putative matches ({})",
        x.matches.len(),
        match x.args.ratio {
            Some(r) => format!("nearest neighbour, ratio test {r}"),
            None => "nearest neighbour, no ratio test".into(),
        }
    );
    if p.guessed_intrinsics {
        let _ = writeln!(
            s,
            "intrinsics: none given, so the fundamental matrix (pixels) and no pose; give \
             --k1/--k2 or --intrinsics for E = K2^T F K1 and the pose"
        );
    } else if x.guessed {
        let _ = writeln!(
            s,
            "intrinsics: GUESSED (focal 1.2 x the larger image side, principal point at the \
             centre); the pose is only as good as this guess: give --k1/--k2 or --intrinsics"
        );
    } else {
        let _ = writeln!(s, "intrinsics: given");
    }
    s.push_str(&output::summary(
        std::slice::from_ref(p),
        Some(pruner.weights()),
    ));
    let _ = writeln!(
        s,
        "time (ms): {}",
        x.timing
            .stages
            .iter()
            .map(|(stage, ms)| format!("{stage} {ms:.1}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    if let Some(path) = &x.args.draw {
        let _ = writeln!(s, "drawing: {}", path.display());
    }
    s
}
