//! Synthetic two-view scenes for the geometry tests (tests/refine.rs, tests/geometry.rs).

use gctnet::geometry::{Correspondence, Pose};
use nalgebra::Vector3;
use rand::rngs::StdRng;
use rand::Rng;

/// `n` points 2-10 units in front of camera 1, seen by both cameras of `pose`, with
/// Gaussian-like noise of `noise` (normalised units) on each coordinate.
pub fn scene(rng: &mut StdRng, pose: &Pose, n: usize, noise: f64) -> Vec<Correspondence> {
    let jitter = |rng: &mut StdRng| {
        // Sum of uniforms: close enough to Gaussian, no extra crate.
        (0..4).map(|_| rng.random_range(-1.0..1.0)).sum::<f64>() * noise * 0.866
    };
    (0..n)
        .map(|_| loop {
            let x = Vector3::new(
                rng.random_range(-0.6..0.6),
                rng.random_range(-0.6..0.6),
                1.0,
            ) * rng.random_range(2.0..10.0);
            let y = pose.r * x + pose.t;
            if y[2] > 0.5 {
                break [
                    x[0] / x[2] + jitter(rng),
                    x[1] / x[2] + jitter(rng),
                    y[0] / y[2] + jitter(rng),
                    y[1] / y[2] + jitter(rng),
                ];
            }
        })
        .collect()
}
