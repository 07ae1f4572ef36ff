//! Minimal-sample generators: uniform (RANSAC) and ordered by per-match scores (PROSAC,
//! Chum & Matas, CVPR 2005).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Correspondences per minimal sample of the essential matrix (the five-point solver's).
pub const SAMPLE_SIZE: usize = 5;

/// Draws minimal samples: `out.len()` distinct indices into the correspondences (the
/// sample size the sampler was made for).
pub trait Sampler {
    /// Writes the next sample into `out`.
    fn draw(&mut self, out: &mut [usize]);
}

/// `out[from..]` filled with distinct indices below `k`, distinct from `out[..from]` too.
fn fill_distinct(rng: &mut StdRng, k: usize, out: &mut [usize], from: usize) {
    for i in from..out.len() {
        out[i] = loop {
            let c = rng.random_range(0..k);
            if !out[..i].contains(&c) {
                break c;
            }
        };
    }
}

/// Every set of `out.len()` correspondences equally likely (RANSAC).
#[derive(Debug)]
pub struct UniformSampler {
    n: usize,
    rng: StdRng,
}

impl UniformSampler {
    /// Samples from `n` correspondences (at least the sample size) with a seeded
    /// generator.
    pub fn new(n: usize, seed: u64) -> Self {
        Self {
            n,
            rng: StdRng::seed_from_u64(seed),
        }
    }
}

impl Sampler for UniformSampler {
    fn draw(&mut self, out: &mut [usize]) {
        assert!(
            self.n >= out.len(),
            "a sample of {} from {} points",
            out.len(),
            self.n
        );
        fill_distinct(&mut self.rng, self.n, out, 0);
    }
}

/// PROSAC's progressive sampler: correspondences sorted by descending score, samples
/// drawn from the `n` most confident, `n` growing from the sample size `m` to all of them.
///
/// The growth schedule is the paper's: `T_n` is the expected number of samples, out of
/// `T_N = growth_samples`, drawn from the top `n` alone by uniform sampling, and the
/// pool grows to `n + 1` after `T'_n = T'_{n-1} + ceil(T_n - T_{n-1})` samples; each
/// sample before that holds the `n`-th correspondence. After `T_N` samples (`n = N`) it
/// draws uniformly, so what an exhaustive search finds does not depend on the scores.
#[derive(Debug)]
pub struct OrderedSampler {
    /// The sample size `m`.
    size: usize,
    order: Vec<usize>,
    rng: StdRng,
    /// Samples drawn so far.
    t: usize,
    /// Size of the current pool (the top `n`).
    n: usize,
    /// `T_n`, real-valued.
    t_n: f64,
    /// `T'_n`, the sample count at which the pool grows.
    t_n_prime: usize,
}

impl OrderedSampler {
    /// Sorts by `scores` (highest first, ties by index; NaN counts as lowest) and
    /// prepares the schedule of samples of `size` for `growth_samples` samples. Needs
    /// `scores.len() >= size`.
    pub fn new(scores: &[f64], size: usize, growth_samples: usize, seed: u64) -> Self {
        let n_all = scores.len();
        assert!(
            size > 0 && n_all >= size,
            "a sample of {size} from {n_all} points"
        );
        let mut order: Vec<usize> = (0..n_all).collect();
        let key = |i: usize| {
            if scores[i].is_nan() {
                f64::NEG_INFINITY
            } else {
                scores[i]
            }
        };
        order.sort_by(|&a, &b| key(b).total_cmp(&key(a)).then(a.cmp(&b)));
        // T_m = T_N * prod_{i<m} (m - i) / (N - i)
        let m = size;
        let t_m = (0..m).fold(growth_samples.max(1) as f64, |acc, i| {
            acc * (m - i) as f64 / (n_all - i) as f64
        });
        Self {
            size,
            order,
            rng: StdRng::seed_from_u64(seed),
            t: 0,
            n: m,
            t_n: t_m,
            t_n_prime: 1,
        }
    }

    /// The current pool size (for tests and diagnostics).
    #[cfg(test)]
    pub fn pool(&self) -> usize {
        self.n
    }
}

impl Sampler for OrderedSampler {
    fn draw(&mut self, out: &mut [usize]) {
        assert_eq!(out.len(), self.size, "the sampler's sample size");
        self.t += 1;
        let m = self.size;
        if self.t > self.t_n_prime && self.n < self.order.len() {
            self.n += 1;
            let t_next = self.t_n * self.n as f64 / (self.n - m) as f64;
            self.t_n_prime += (t_next - self.t_n).ceil() as usize;
            self.t_n = t_next;
        }
        if self.t_n_prime < self.t {
            fill_distinct(&mut self.rng, self.n, out, 0);
        } else {
            out[0] = self.n - 1;
            fill_distinct(&mut self.rng, self.n - 1, out, 1);
        }
        for i in out.iter_mut() {
            *i = self.order[*i];
        }
    }
}
