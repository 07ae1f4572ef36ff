//! When to stop: RANSAC's bound on the number of samples (Fischler & Bolles, 1981), with
//! OpenCV's `RANSACUpdateNumIters` conventions at the edges.

/// Samples of `sample_size` needed so that, with probability `confidence`, at least one
/// was all inliers, when `inliers` of `n` correspondences are:
/// `log(1 - p) / log(1 - w^m)` rounded, capped at `max_iterations`.
#[cfg(test)]
pub fn iterations_needed(
    confidence: f64,
    inliers: usize,
    n: usize,
    sample_size: usize,
    max_iterations: usize,
) -> usize {
    iterations_needed_sprt(
        confidence,
        inliers,
        n,
        sample_size,
        max_iterations,
        f64::INFINITY,
    )
}

/// [`iterations_needed`] when verification rejects a good model with probability up to
/// `1 / sprt_threshold` (the SPRT's `A`): an all-inlier sample then counts only when it
/// also passes, `w^m (1 - 1 / A)`.
pub fn iterations_needed_sprt(
    confidence: f64,
    inliers: usize,
    n: usize,
    sample_size: usize,
    max_iterations: usize,
    sprt_threshold: f64,
) -> usize {
    let w = inliers as f64 / n.max(1) as f64;
    let pass = 1.0 - 1.0 / sprt_threshold;
    let num = (1.0 - confidence).max(f64::MIN_POSITIVE).ln();
    let denom = 1.0 - w.powi(sample_size as i32) * pass;
    if denom < f64::MIN_POSITIVE {
        return 0;
    }
    let denom = denom.ln();
    if denom >= 0.0 || -num >= max_iterations as f64 * -denom {
        max_iterations
    } else {
        (num / denom).round() as usize
    }
}
