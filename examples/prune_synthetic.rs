//! A matcher's view of gctnet: synthesise keypoints seen by two cameras, match them the
//! way a nearest-neighbour matcher would (most matches right, many wrong), prune with
//! GCT-Net, and score the result against the ground truth.
//!
//! ```text
//! cargo run --release --example prune_synthetic [-- path/to/weights.safetensors]
//! ```
//! Without an argument it uses the bundled weights.

use gctnet::geometry::{self, Intrinsics, Pose};
use gctnet::nalgebra::{Matrix3, Point2, Rotation3, Vector3};
use gctnet::{Pruner, Weights};

/// A small deterministic generator, so the example needs no extra crate.
struct Lcg(u64);

impl Lcg {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let weights = match std::env::args().nth(1) {
        Some(path) => Weights::open(path)?,
        None => Weights::bundled()?,
    };
    // The defaults: the fused engine in f32, the robust pose guided by the network.
    let pruner = Pruner::builder().weights(weights).build()?;

    // Two 1000 px-focal cameras; the second turned by 10 degrees and moved sideways.
    let k = Intrinsics::new(1000.0, 1000.0, 640.0, 480.0);
    let gt = Pose {
        r: *Rotation3::from_euler_angles(0.02, 0.17, -0.03).matrix(),
        t: Vector3::new(-1.0, 0.1, 0.15).normalize(),
    };
    let mut rng = Lcg(7);
    let (mut kp1, mut kp2, mut truth) = (Vec::new(), Vec::new(), Vec::new());
    while kp1.len() < 2000 {
        let p = Vector3::new(
            rng.uniform(-4.0, 4.0),
            rng.uniform(-3.0, 3.0),
            rng.uniform(4.0, 12.0),
        );
        let q = gt.r * p + gt.t;
        if q.z <= 0.1 {
            continue;
        }
        let px1 = [k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy];
        let px2 = [k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy];
        let inlier = rng.uniform(0.0, 1.0) < 0.3;
        let px2 = if inlier {
            // Keypoint detection noise of about half a pixel.
            [
                px2[0] + rng.uniform(-0.5, 0.5),
                px2[1] + rng.uniform(-0.5, 0.5),
            ]
        } else {
            // A wrong match: some other keypoint of image 2.
            [rng.uniform(0.0, 1280.0), rng.uniform(0.0, 960.0)]
        };
        kp1.push(Point2::new(px1[0], px1[1]));
        kp2.push(Point2::new(px2[0], px2[1]));
        truth.push(inlier);
    }

    // Matchers hold pixel keypoints; the pruner normalises them with the intrinsics.
    let px: Vec<[f64; 4]> = kp1
        .iter()
        .zip(&kp2)
        .map(|(a, b)| [a.x, a.y, b.x, b.y])
        .collect();
    let pruned = pruner.prune_pixels(&px, &k, &k)?;

    let prf = geometry::precision_recall_f1(&pruned.inlier_mask(), &truth);
    println!(
        "{} matches, {} true; kept {} as inliers: precision {:.3}, recall {:.3}, F1 {:.3}",
        px.len(),
        truth.iter().filter(|&&t| t).count(),
        pruned.num_inliers(),
        prf.precision,
        prf.recall,
        prf.f1
    );
    let e_gt: Matrix3<f64> = gt.essential();
    if let Some(e) = pruned.essential() {
        println!(
            "E estimated:\n{:.4}E true (up to scale and sign):\n{:.4}",
            e,
            e_gt / e_gt.norm()
        );
    }
    match pruned.pose() {
        Some(rec) => {
            let (err_q, err_t) = geometry::pose_error(&rec.pose, &gt);
            println!(
                "pose error: rotation {:.2} deg, translation direction {:.2} deg",
                err_q.to_degrees(),
                err_t.to_degrees()
            );
        }
        None => println!("no pose: too few supporting correspondences"),
    }
    Ok(())
}
