//! Per-call time of the five-point solver against kornia-3d's `essential_5pt` on the same
//! random minimal samples, and how often their solution sets agree.
//!
//!     cargo run --release --example five_point_timing [SAMPLES]
//!
//! Samples are five noise-free correspondences of a random scene (points 2-10 units in
//! front of a camera, a random rotation up to ~30 degrees, a unit translation).

use std::hint::black_box;
use std::time::Instant;

use gctnet::geometry::robust::{five_point_essentials, kornia_five_point};
use gctnet::geometry::Correspondence;
use kornia_algebra::Vec2F64;
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

fn random_sample(rng: &mut StdRng) -> ([Correspondence; 5], Matrix3<f64>) {
    let axis = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    );
    let r = Rotation3::new(axis * 0.5).into_inner();
    let t = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    )
    .normalize();
    let pts = std::array::from_fn(|_| {
        let x = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            1.0,
        ) * rng.random_range(2.0..10.0);
        let y = r * x + t;
        [x[0] / x[2], x[1] / x[2], y[0] / y[2], y[1] / y[2]]
    });
    let e = t.cross_matrix() * r;
    (pts, e / e.norm())
}

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20_000);
    let mut rng = StdRng::seed_from_u64(1);
    let samples: Vec<_> = (0..n).map(|_| random_sample(&mut rng)).collect();
    let kornia_in: Vec<_> = samples
        .iter()
        .map(|(p, _)| {
            (
                p.map(|c| Vec2F64::new(c[0], c[1])),
                p.map(|c| Vec2F64::new(c[2], c[3])),
            )
        })
        .collect();

    let start = Instant::now();
    let mut ours_count = 0;
    for (p, _) in &samples {
        ours_count += black_box(five_point_essentials(black_box(p)))
            .as_slice()
            .len();
    }
    let ours = start.elapsed().as_secs_f64() / n as f64;

    let start = Instant::now();
    let mut kornia_count = 0;
    for (x1, x2) in &kornia_in {
        kornia_count +=
            black_box(kornia_3d::pose::essential_5pt(black_box(x1), black_box(x2))).len();
    }
    let kornia = start.elapsed().as_secs_f64() / n as f64;

    let dist = |a: &Matrix3<f64>, b: &Matrix3<f64>| (a - b).amax().min((a + b).amax());
    let (mut true_found, mut kornia_true_found, mut same_set) = (0, 0, 0);
    for (p, truth) in &samples {
        let ours = five_point_essentials(p);
        let ours = ours.as_slice();
        let theirs = kornia_five_point(p);
        true_found += ours.iter().any(|e| dist(e, truth) < 1e-9) as usize;
        kornia_true_found += theirs.iter().any(|e| dist(e, truth) < 1e-9) as usize;
        let covered = |a: &[Matrix3<f64>], b: &[Matrix3<f64>]| {
            a.iter().all(|x| b.iter().any(|y| dist(x, y) < 1e-6))
        };
        if covered(ours, &theirs) && covered(&theirs, ours) {
            same_set += 1;
        }
    }
    println!("{n} samples");
    println!(
        "ours:   {:.2} us/call, {:.2} solutions/call",
        ours * 1e6,
        ours_count as f64 / n as f64
    );
    println!(
        "kornia: {:.2} us/call, {:.2} solutions/call",
        kornia * 1e6,
        kornia_count as f64 / n as f64
    );
    println!("true E among the solutions to 1e-9: ours {true_found} / {n}, kornia {kornia_true_found} / {n}");
    println!("same solution set (1e-6): {same_set} / {n}");
}
