//! Per-call time of the five-point solver on random minimal samples, and how often the
//! true essential matrix is among its solutions.
//!
//!     cargo run --release --example five_point_timing [SAMPLES]
//!
//! Samples are five noise-free correspondences of a random scene (points 2-10 units in
//! front of a camera, a random rotation up to ~30 degrees, a unit translation).

use std::hint::black_box;
use std::time::Instant;

use gctnet::geometry::robust::five_point_essentials;
use gctnet::geometry::Correspondence;
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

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
    let start = Instant::now();
    let mut ours_count = 0;
    for (p, _) in &samples {
        ours_count += black_box(five_point_essentials(black_box(p)))
            .as_slice()
            .len();
    }
    let ours = start.elapsed().as_secs_f64() / n as f64;

    let dist = |a: &Matrix3<f64>, b: &Matrix3<f64>| (a - b).amax().min((a + b).amax());
    let true_found = samples
        .iter()
        .filter(|(p, truth)| {
            five_point_essentials(p)
                .as_slice()
                .iter()
                .any(|e| dist(e, truth) < 1e-9)
        })
        .count();
    println!("{n} samples");
    println!(
        "{:.2} us/call, {:.2} solutions/call",
        ours * 1e6,
        ours_count as f64 / n as f64
    );
    println!("true E among the solutions to 1e-9: {true_found} / {n}");
}
