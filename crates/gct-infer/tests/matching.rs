//! Images in, matches and pose out (feature `images`): the matches follow the known
//! motion of a rendered pair, the crate's SIFT reproduces OpenCV's (its matches on the
//! bundled Motorcycle pair, its keypoints and descriptors on the chessboard image), and
//! bad images give errors that name the file, never a panic.

#[path = "../../../tests/common/mod.rs"]
mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use gctnet::geometry::{sampson_distance, Intrinsics, Pose};
use gctnet::io::read_npy;
use gctnet::matching::{self, Features, GrayImage, ImageError, MatchOptions};
use gctnet::nalgebra::{Matrix3, Vector3};
use gctnet::{Error, Pruner};

fn data(dir: &str, name: &str) -> PathBuf {
    common::testdata().join(dir).join(name)
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gctnet-matching-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    dir.join(name)
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gct-infer"))
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn intrinsics(dir: &str) -> (Intrinsics, Intrinsics) {
    let v = read_npy(data(dir, "K1K2.npy")).expect("K1K2.npy").to_f64();
    let k = |i: usize| Intrinsics::from_matrix(&Matrix3::from_row_slice(&v[i * 9..i * 9 + 9]));
    (k(0).expect("K1"), k(1).expect("K2"))
}

/// A bundled pair's ground-truth pose from its `gt.json` (`X2 = R X1 + t`, t unit length).
fn gt_pose(dir: &str) -> Pose {
    let gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data(dir, "gt.json")).unwrap()).unwrap();
    let num = |v: &serde_json::Value| v.as_f64().expect("number");
    let r = Matrix3::from_fn(|i, j| num(&gt["R"][i][j]));
    let t = Vector3::from_fn(|i, _| num(&gt["t"][i]));
    Pose { r, t }
}

fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    (a.dot(b) / (a.norm() * b.norm()))
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

fn rotation_error_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    (((a * b.transpose()).trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// Share of matches whose Sampson error to `e` is under `px` pixels (focal `f`).
fn share_consistent(corr: &[[f64; 4]], e: &Matrix3<f64>, f: f64, px: f64) -> f64 {
    let d = sampson_distance(corr, e);
    d.iter().filter(|&&d| d.sqrt() * f < px).count() as f64 / corr.len() as f64
}

/// The rendered pair's SIFT features, detected once for every test that needs them.
fn rendered_features() -> &'static (Features, Features) {
    static FEATURES: OnceLock<(Features, Features)> = OnceLock::new();
    FEATURES.get_or_init(|| {
        let opts = MatchOptions::default();
        let f = |name| matching::detect(&GrayImage::open(data("rendered", name)).unwrap(), &opts);
        (f("left.png").unwrap(), f("right.png").unwrap())
    })
}

#[test]
fn rendered_pair_matches_follow_the_known_motion() {
    let (f1, f2) = rendered_features();
    let m = matching::match_features(f1, f2, &MatchOptions::default()).unwrap();
    assert_eq!(
        m.len(),
        m.keypoints1.len(),
        "one match per keypoint of image 1"
    );
    assert!(m.len() > 500, "only {} matches", m.len());
    let (k1, k2) = intrinsics("rendered");
    let corr = gctnet::geometry::normalize_correspondences(&m.pixels(), &k1, &k2);
    let gt = gt_pose("rendered");
    let share = share_consistent(&corr, &gt.essential(), k1.fx, 1.0);
    // A motion with the translation turned by 90 degrees: the same matches must fit it far
    // worse, or the test above says nothing about the motion.
    let wrong = Pose {
        r: gt.r,
        t: Vector3::new(-gt.t[2], gt.t[1], gt.t[0]),
    };
    let share_wrong = share_consistent(&corr, &wrong.essential(), k1.fx, 1.0);
    assert!(
        share > 0.5 && share > 3.0 * share_wrong,
        "{share:.3} of matches within 1 px of the true epipolar lines, {share_wrong:.3} of a wrong motion's"
    );

    // Nearest neighbours with the ratio test are a subset, and a cleaner one.
    let ratio = MatchOptions {
        ratio: Some(0.8),
        ..MatchOptions::default()
    };
    let r = matching::match_features(f1, f2, &ratio).unwrap();
    assert!(r.len() < m.len());
    assert!(r.matches.iter().all(|p| m.matches.contains(p)));
    let corr_r = gctnet::geometry::normalize_correspondences(&r.pixels(), &k1, &k2);
    assert!(share_consistent(&corr_r, &gt.essential(), k1.fx, 1.0) > share);
}

#[test]
fn rendered_pair_pose_through_the_network() {
    let img1 = GrayImage::open(data("rendered", "left.png")).unwrap();
    let img2 = GrayImage::open(data("rendered", "right.png")).unwrap();
    let (k1, k2) = intrinsics("rendered");
    // The default options: the authors' evaluation pose, as `gct-infer match` prints.
    let pruner = Pruner::builder().build().unwrap();
    let (m, pruned) = pruner
        .prune_images(&img1, &img2, &k1, &k2, &MatchOptions::default())
        .unwrap();
    let (f1, f2) = rendered_features();
    let same = matching::match_features(f1, f2, &MatchOptions::default()).unwrap();
    assert_eq!(
        m.pixels(),
        same.pixels(),
        "prune_images matches as the steps do"
    );
    assert_eq!(pruned.inlier_mask().len(), m.len());
    let gt = gt_pose("rendered");
    let pose = pruned.pose().expect("a pose").pose;
    let (er, et) = (
        rotation_error_deg(&pose.r, &gt.r),
        angle_deg(&pose.t, &gt.t),
    );
    assert!(
        er < 2.0 && et < 3.0,
        "rotation {er:.2} deg, translation {et:.2} deg off"
    );
}

/// A checkpoint with side channels (the OANet fixture with ratio and mutual check) gets
/// each match's ratio and mutual flag after its coordinates: `prune_images` equals the
/// network run on those rows, the side channels change the scores, and `gct-infer match`
/// runs it.
#[test]
fn a_side_channel_checkpoint_reads_the_matchers_ratio_and_mutual_check() {
    let weights = common::testdata().join("oanet-model/sides.safetensors");
    let left = data("rendered", "left.png");
    let (img1, img2) = (
        GrayImage::open(&left).unwrap(),
        GrayImage::open(data("rendered", "right.png")).unwrap(),
    );
    let (k1, k2) = intrinsics("rendered");
    let pruner = Pruner::builder()
        .weights_file(&weights)
        .precision(gctnet::Precision::F64)
        .build()
        .unwrap_or_else(|e| panic!("{e}"));
    let (m, pruned) = pruner
        .prune_images(&img1, &img2, &k1, &k2, &MatchOptions::default())
        .unwrap_or_else(|e| panic!("{e}"));
    let corr = gctnet::geometry::normalize_correspondences(&m.pixels(), &k1, &k2);
    let sides = m.side_channels(2).expect("ratio and mutual");
    let net = common::load_network_from(
        &weights,
        gctnet::candle_core::DType::F64,
        &gctnet::Backend::Fused,
    );
    let last = |sides: &[f64]| {
        let rows: Vec<f64> = corr
            .iter()
            .zip(sides.chunks(2))
            .flat_map(|(c, s)| c.iter().chain(s).copied())
            .collect();
        let x = gctnet::candle_core::Tensor::from_vec(
            rows,
            (1, corr.len(), 6),
            &gctnet::candle_core::Device::Cpu,
        )
        .unwrap();
        let out = net.forward(&x).unwrap_or_else(|e| panic!("{e}"));
        common::values(out.logits.last().expect("a stage"))
    };
    let want = last(&sides);
    assert_eq!(pruned.network.logits.last(), Some(&want));
    let zeros = vec![0.0; sides.len()];
    assert!(
        common::rel_err(&last(&zeros), &want) > 1e-3,
        "the side channels change nothing"
    );
    let right = data("rendered", "right.png");
    let o = bin()
        .args([
            "match".as_ref(),
            left.as_os_str(),
            right.as_os_str(),
            "--weights".as_ref(),
            weights.as_os_str(),
        ])
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn sift_matches_reproduce_opencv_on_motorcycle() {
    // testdata/motorcycle/pairs_px.npy holds OpenCV's SIFT nearest-neighbour matches on
    // these images, made by convert/make_motorcycle.py with the same options.
    let m = matching::detect_and_match(
        &GrayImage::open(data("motorcycle", "left.png")).unwrap(),
        &GrayImage::open(data("motorcycle", "right.png")).unwrap(),
        &MatchOptions::default(),
    )
    .unwrap();
    let ours = m.pixels();
    let cv = read_npy(data("motorcycle", "pairs_px.npy"))
        .unwrap()
        .to_f64();
    let cv: Vec<&[f64]> = cv.chunks_exact(4).collect();
    assert_eq!(ours.len(), cv.len());
    let near = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 0.01);
    let same = ours
        .iter()
        .filter(|o| cv.iter().any(|c| near(&o[..], c)))
        .count();
    assert!(
        same as f64 > 0.99 * cv.len() as f64,
        "{same} of {} matches equal OpenCV's",
        cv.len()
    );
}

/// The keypoints and descriptors of OpenCV's SIFT on the chessboard image
/// (testdata/chessboard/sift_left.npz, made by convert/make_sift_golden.py with OpenCV
/// 5.1.0 and the options of `MatchOptions::default()`).
#[test]
fn sift_keypoints_and_descriptors_reproduce_opencv_on_chessboard() {
    let ours = matching::detect(
        &GrayImage::open(data("chessboard", "left.png")).unwrap(),
        &MatchOptions::default(),
    )
    .unwrap();
    let golden = gctnet::io::read_npz(data("chessboard", "sift_left.npz")).unwrap();
    let array = |name: &str| {
        let (_, a) = golden.iter().find(|(n, _)| n == name).expect(name);
        a.to_f64()
    };
    let (cv_kp, cv_desc) = (array("keypoints"), array("descriptors"));
    let cv_kp: Vec<&[f64]> = cv_kp.chunks_exact(6).collect();
    let cv_desc: Vec<&[f64]> = cv_desc.chunks_exact(128).collect();
    assert_eq!(cv_kp.len(), 2000);
    assert_eq!(ours.len(), cv_kp.len());

    // Repeatability: OpenCV's keypoint and one of ours at the same place (0.01 px), the
    // same scale (0.1 %, far finer than the factor 2^(1/3) between layers) and the same
    // orientation (0.1 degree).
    let angle_gap = |a: f64, b: f64| ((a - b + 540.0) % 360.0 - 180.0).abs();
    let mut l1 = Vec::new();
    for (k, d) in cv_kp.iter().zip(&cv_desc) {
        let same = ours.keypoints.iter().position(|o| {
            (o.x - k[0]).abs() < 0.01
                && (o.y - k[1]).abs() < 0.01
                && (o.size / k[2] - 1.0).abs() < 1e-3
                && angle_gap(o.angle, k[3]) < 0.1
        });
        if let Some(i) = same {
            let ours = &ours.descriptors[i];
            l1.push(
                ours.iter()
                    .zip(*d)
                    .map(|(&a, &b)| (f64::from(a) - b).abs())
                    .sum::<f64>(),
            );
        }
    }
    let repeated = l1.len() as f64 / cv_kp.len() as f64;
    assert!(
        repeated > 0.99,
        "{:.4} of OpenCV's keypoints repeated",
        repeated
    );

    // Descriptors: integers 0..=255 like OpenCV's, nearly all equal to OpenCV's, every
    // one far closer to it than to other keypoints' (typically hundreds apart in L1).
    assert!(ours
        .descriptors
        .iter()
        .flatten()
        .all(|&v| v == v.round() && (0.0..=255.0).contains(&v)));
    let equal = l1.iter().filter(|&&d| d == 0.0).count() as f64 / l1.len() as f64;
    let close = l1.iter().filter(|&&d| d <= 8.0).count() as f64 / l1.len() as f64;
    let worst = l1.iter().copied().fold(0.0, f64::max);
    assert!(
        equal > 0.98 && close > 0.995 && worst <= 64.0,
        "descriptors: {equal:.4} equal to OpenCV's, {close:.4} within L1 8, worst L1 {worst}"
    );

    // Ordered as documented: by descending response.
    assert!(ours
        .keypoints
        .windows(2)
        .all(|p| p[0].response >= p[1].response));
}

/// Images at the smallest size and at extreme shapes, doubled or not, detect without a
/// panic (every octave of the pyramid, down to a few pixels, is built), and so do
/// extreme intensities.
#[test]
fn sift_runs_on_small_and_narrow_images() {
    let checker = |w: usize, h: usize| {
        let px = (0..w * h)
            .map(|i| {
                if ((i % w) / 3 + (i / w) / 3).is_multiple_of(2) {
                    40.0
                } else {
                    200.0
                }
            })
            .collect();
        GrayImage::new("checker", w, h, px).unwrap()
    };
    for (w, h) in [(16, 16), (16, 400), (400, 16), (17, 33)] {
        for upsample in [true, false] {
            let opts = MatchOptions {
                upsample,
                ..MatchOptions::default()
            };
            match matching::detect(&checker(w, h), &opts) {
                Ok(f) => {
                    assert!(f.len() <= 2000 && f.len() == f.descriptors.len());
                    assert!(f
                        .keypoints
                        .iter()
                        .all(|k| k.x >= 0.0 && k.y >= 0.0 && k.x < w as f64 && k.y < h as f64));
                }
                Err(e) => assert!(matches!(e, ImageError::NoKeypoints { .. }), "{e:?}"),
            }
        }
    }
    let e = matching::detect(&checker(15, 40), &MatchOptions::default()).unwrap_err();
    assert!(matches!(e, ImageError::TooSmall { .. }), "{e:?}");

    // Intensities that are not numbers are refused; finite ones near f32's limit, whose
    // blurred sums overflow, detect or fail with an error, never a panic.
    let mut px = vec![10.0f32; 32 * 32];
    px[100] = f32::NAN;
    let e = GrayImage::new("nan", 32, 32, px).unwrap_err();
    assert!(matches!(e, ImageError::Invalid { .. }), "{e:?}");
    let huge = checker(64, 64);
    let px = huge.pixels().iter().map(|v| v * 1.3e36).collect();
    let huge = GrayImage::new("huge", 64, 64, px).unwrap();
    let _ = matching::detect(&huge, &MatchOptions::default());
}

#[test]
fn nearest_neighbours_equal_brute_force() {
    // Integer descriptors like SIFT's, from a fixed linear congruential sequence, with a
    // few exact duplicates in image 2 so that ties occur (the first index must win).
    let mut state = 12345u64;
    let mut next = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 33) % 8) as f32
    };
    let mut features = |n: usize| Features {
        keypoints: (0..n)
            .map(|i| matching::Keypoint {
                x: i as f64,
                y: 0.0,
                size: 1.0,
                angle: 0.0,
                response: 1.0,
            })
            .collect(),
        descriptors: (0..n).map(|_| std::array::from_fn(|_| next())).collect(),
    };
    let f1 = features(300);
    let mut f2 = features(700);
    for i in 0..50 {
        f2.descriptors[600 + i] = f2.descriptors[i];
        f2.descriptors[i * 3] = f1.descriptors[i];
    }
    let sq = |a: &[f32], b: &[f32]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(x - y) * f64::from(x - y))
            .sum()
    };
    for ratio in [None, Some(0.9f32)] {
        let opts = MatchOptions {
            ratio,
            ..MatchOptions::default()
        };
        let m = matching::match_features(&f1, &f2, &opts).unwrap();
        // Each descriptor of image 2's nearest in image 1, the first on ties: the mutual
        // check (image 1's 300 rows span two of the matcher's blocks of 256).
        let reverse: Vec<usize> = f2
            .descriptors
            .iter()
            .map(|b| {
                let d: Vec<f64> = f1.descriptors.iter().map(|a| sq(a, b)).collect();
                (0..d.len()).fold(0, |i, k| if d[k] < d[i] { k } else { i })
            })
            .collect();
        let (mut expected, mut ratios, mut mutual) = (Vec::new(), Vec::new(), Vec::new());
        for (i, a) in f1.descriptors.iter().enumerate() {
            let d: Vec<f64> = f2.descriptors.iter().map(|b| sq(a, b)).collect();
            let j = (0..d.len()).fold(0, |j, k| if d[k] < d[j] { k } else { j });
            let second = (0..d.len())
                .filter(|&k| k != j)
                .map(|k| d[k])
                .fold(f64::INFINITY, f64::min);
            let keep = ratio.is_none_or(|r| d[j] < f64::from(r) * f64::from(r) * second);
            if keep {
                expected.push([i, j]);
                ratios.push((d[j] / second).sqrt());
                mutual.push(reverse[j] == i);
            }
        }
        assert_eq!(m.matches, expected, "ratio {ratio:?}");
        let got: Vec<f64> = m.ratios.iter().map(|&r| f64::from(r)).collect();
        assert!(
            common::rel_err(&got, &ratios) < 1e-6,
            "ratios, ratio test {ratio:?}"
        );
        assert_eq!(m.mutual, mutual, "mutual checks, ratio test {ratio:?}");
        if ratio.is_none() {
            assert!(mutual.iter().any(|&m| m) && !mutual.iter().all(|&m| m));
        }
        // As a checkpoint with two side channels reads them: ratio, then mutual.
        let sides = m.side_channels(2).expect("two side channels");
        assert_eq!(sides.len(), 2 * m.len());
        assert!(sides
            .chunks(2)
            .zip(&m.mutual)
            .all(|(s, &mu)| s[1] == f64::from(u8::from(mu))));
        assert!(m.side_channels(1).is_err() && m.side_channels(0).expect("none").is_empty());
        // Without the test every descriptor is matched; with it, the exact copies are among
        // the survivors but most random ones are not.
        let n = m.matches.len();
        match ratio {
            None => assert_eq!(n, f1.len()),
            Some(_) => assert!(n > 20 && n < f1.len() / 2, "{n} pass the ratio test"),
        }
    }
}

#[test]
fn grey_conversion_is_opencvs() {
    // cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) of these RGB values, printed by OpenCV 5.1.
    let rgb: Vec<u8> = vec![
        255, 0, 0, 0, 255, 0, 10, 200, 37, 1, 2, 3, 250, 251, 252, 128, 64, 32, 7, 77, 177,
    ];
    let rgb = gctnet::matching::image::RgbImage::from_raw(7, 1, rgb).unwrap();
    let g = GrayImage::from_image(
        "rgb",
        &gctnet::matching::image::DynamicImage::ImageRgb8(rgb),
    );
    assert_eq!(g.pixels(), &[76.0, 150.0, 125.0, 2.0, 251.0, 79.0, 67.0]);
}

fn save(img: &gctnet::matching::image::DynamicImage, name: &str) -> PathBuf {
    let path = tmp(name);
    img.save(&path).expect("save test image");
    path
}

/// A corner of each rendered view (small, so that detection is quick).
fn left() -> gctnet::matching::image::DynamicImage {
    matching::open_image(data("rendered", "left.png"))
        .unwrap()
        .crop_imm(0, 0, 200, 160)
}

fn right() -> gctnet::matching::image::DynamicImage {
    matching::open_image(data("rendered", "right.png"))
        .unwrap()
        .crop_imm(0, 0, 200, 160)
}

fn run_match(a: &Path, b: &Path, extra: &[&str]) -> Output {
    bin()
        .arg("match")
        .arg(a)
        .arg(b)
        .args(extra)
        .output()
        .expect("run gct-infer")
}

fn assert_fails_naming(o: &Output, file: &Path, what: &str) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(1), "stderr: {err}");
    assert!(
        err.contains(&file.display().to_string()) && err.contains(what),
        "stderr: {err}"
    );
    assert!(!err.contains("panicked"), "stderr: {err}");
    assert_eq!(err.lines().count(), 1, "one line: {err}");
}

#[test]
fn bad_images_are_clear_errors() {
    let good = data("rendered", "left.png");
    let missing = tmp("missing.png");
    assert_fails_naming(&run_match(&missing, &good, &[]), &missing, "cannot read");

    let text = tmp("not-an-image.png");
    std::fs::write(&text, "these are not pixels\n").unwrap();
    assert_fails_naming(&run_match(&good, &text, &[]), &text, "cannot read");

    let tiny = save(
        &gctnet::matching::image::DynamicImage::new_luma8(1, 1),
        "one-pixel.png",
    );
    assert_fails_naming(&run_match(&tiny, &good, &[]), &tiny, "too small");

    let blank = save(
        &gctnet::matching::image::DynamicImage::ImageLuma8(
            gctnet::matching::image::GrayImage::from_pixel(
                96,
                64,
                gctnet::matching::image::Luma([128]),
            ),
        ),
        "blank.png",
    );
    assert_fails_naming(&run_match(&blank, &good, &[]), &blank, "no SIFT keypoints");

    // The library gives the same errors typed.
    let e = GrayImage::open(&missing).unwrap_err();
    assert!(matches!(e, ImageError::Read { .. }), "{e:?}");
    let e =
        matching::detect(&GrayImage::open(&blank).unwrap(), &MatchOptions::default()).unwrap_err();
    assert!(matches!(e, ImageError::NoKeypoints { .. }), "{e:?}");
    let e: Error = e.into();
    assert!(e.to_string().contains("blank.png"), "{e}");
}

#[test]
fn other_sizes_depths_and_channels_run() {
    let opts = MatchOptions::default();
    let base = matching::detect(&GrayImage::from_image("left", &left()), &opts).unwrap();

    // 16-bit grey and RGBA give the same keypoints as the 8-bit grey image.
    let deep = gctnet::matching::image::DynamicImage::ImageLuma16(left().to_luma16());
    let deep = GrayImage::open(save(&deep, "left16.png")).unwrap();
    let rgba = gctnet::matching::image::DynamicImage::ImageRgba8(left().to_rgba8());
    let rgba = GrayImage::open(save(&rgba, "left-rgba.png")).unwrap();
    for g in [&deep, &rgba] {
        let f = matching::detect(g, &opts).unwrap();
        assert_eq!(f.keypoints, base.keypoints, "{}", g.name());
    }

    // Images of different sizes (a crop of image 2) through the command line, with every
    // output asked for.
    let crop = save(&right().crop_imm(10, 5, 180, 150), "right-crop.png");
    let json = tmp("crop.json");
    let npz = tmp("crop.npz");
    let png = tmp("crop-draw.png");
    let left16 = tmp("left16.png");
    let o = run_match(
        &left16,
        &crop,
        &[
            "--model",
            "essential",
            "--output",
            json.to_str().unwrap(),
            "--draw",
            png.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "stderr: {}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("GUESSED"), "stdout: {out}");
    for stage in ["decode", "detect", "match", "network", "pose", "draw"] {
        assert!(out.contains(stage), "no {stage} time in: {out}");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let r = &v["results"][0];
    assert_eq!(r["intrinsics"], "guessed");
    assert_eq!(r["image_size2"], serde_json::json!([180, 150]));
    // Guessed K2: focal 1.2 x 180, principal point at the centre.
    assert_eq!(r["K2"][0][0].as_f64(), Some(216.0));
    assert_eq!(r["K2"][1][2].as_f64(), Some(75.0));
    let n = r["n"].as_u64().unwrap() as usize;
    assert_eq!(r["matches"].as_array().unwrap().len(), n);
    assert_eq!(r["correspondences_px"].as_array().unwrap().len(), n);
    for field in [
        "inlier_mask",
        "essential",
        "pose",
        "keypoints1",
        "keypoints2",
    ] {
        assert!(!r[field].is_null(), "{field} missing");
    }
    // Every field docs/cli.md lists for `match`, and no other (the robust pose with the
    // network, as `match` always runs).
    let present = ["always", "network", "robust", "robust + network"];
    let stages = ["decode", "detect", "match", "network", "pose", "draw"];
    assert_eq!(
        common::json_field_names(r),
        match_fields(&present, &stages).0,
        "match JSON fields"
    );
    let drawn = gctnet::matching::image::open(&png).unwrap();
    assert_eq!(drawn.width(), 200 + 180);
    assert!(drawn.height() > 160);

    let o = run_match(
        &left16,
        &crop,
        &[
            "--model",
            "essential",
            "--output",
            npz.to_str().unwrap(),
            "-q",
        ],
    );
    assert!(o.status.success(), "stderr: {}", stderr(&o));
    assert_eq!(
        common::npz_names(&npz),
        match_fields(&present, &stages[..5]).1,
        "match NPZ fields"
    );

    // Without intrinsics the default is the fundamental matrix: the summary says so and
    // prints no pose; the files hold F, and E and the pose of the guess, marked guessed.
    let f_json = tmp("crop-f.json");
    let f_npz = tmp("crop-f.npz");
    let o = run_match(&left16, &crop, &["--output", f_json.to_str().unwrap()]);
    assert!(o.status.success(), "stderr: {}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("intrinsics: none given, so the fundamental matrix") && out.contains("F ="),
        "stdout: {out}"
    );
    assert!(
        !out.contains("pose ("),
        "a pose printed without intrinsics: {out}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&f_json).unwrap()).unwrap();
    let r = &v["results"][0];
    assert_eq!(r["model"], "fundamental");
    assert_eq!(r["intrinsics"], "guessed");
    let present = [
        "always",
        "network",
        "robust",
        "robust + network",
        "fundamental",
    ];
    let stages = ["decode", "detect", "match", "network+fundamental"];
    let (want_json, want_npz) = match_fields(&present, &stages);
    assert_eq!(
        common::json_field_names(r),
        want_json,
        "match JSON fields, F mode"
    );
    let o = run_match(&left16, &crop, &["--output", f_npz.to_str().unwrap(), "-q"]);
    assert!(o.status.success(), "stderr: {}", stderr(&o));
    assert_eq!(
        common::npz_names(&f_npz),
        want_npz,
        "match NPZ fields, F mode"
    );
    let mut archive = npyz::npz::NpzArchive::open(&npz).unwrap();
    let shape = archive
        .by_name("matches")
        .unwrap()
        .unwrap()
        .shape()
        .to_vec();
    assert_eq!(shape, vec![n as u64, 2]);
}

/// The JSON and NPZ names docs/cli.md lists for a `match` result: the output fields
/// `present` in its mode and the match fields with the timing of `stages`.
fn match_fields(present: &[&str], stages: &[&str]) -> (BTreeSet<String>, BTreeSet<String>) {
    let (mut json, mut npz) = common::expected_fields("output-fields", present, &[]);
    let (match_json, match_npz) = common::expected_fields("match-fields", &["always"], stages);
    json.extend(match_json);
    npz.extend(match_npz);
    (json, npz)
}

#[test]
fn flags_are_checked() {
    let good = data("rendered", "left.png");
    for flags in [
        &["--ratio", "1.5"][..],
        &["--max-keypoints", "0"],
        &["--draw", "out.bmp"],
        &["--output", "out.txt"],
        &["--k1", "1,1,1,1"],
    ] {
        let o = run_match(&good, &good, flags);
        assert_eq!(o.status.code(), Some(2), "{flags:?}: {}", stderr(&o));
    }
}

/// A real pair: OpenCV's stereo chessboard sample 01, undistorted with the rig's
/// calibration, whose pose is the calibrated one (testdata/chessboard/README.md). The
/// command a user runs, with its default robust pose.
#[test]
fn chessboard_pair_pose_against_the_calibration() {
    let o = run_match(
        &data("chessboard", "left.png"),
        &data("chessboard", "right.png"),
        &[
            "--intrinsics",
            data("chessboard", "K1K2.npy").to_str().unwrap(),
            "--json",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let out: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let pose = &out["results"][0]["pose"];
    let num = |v: &serde_json::Value| v.as_f64().expect("number");
    let r = Matrix3::from_fn(|i, j| num(&pose["R"][i][j]));
    let t = Vector3::from_fn(|i, _| num(&pose["t"][i]));
    let gt = gt_pose("chessboard");
    let (er, et) = (rotation_error_deg(&r, &gt.r), angle_deg(&t, &gt.t));
    assert!(
        er < 1.0 && et < 3.0,
        "rotation {er:.2} deg, translation {et:.2} deg off"
    );
}
