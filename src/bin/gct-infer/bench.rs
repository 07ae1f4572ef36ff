//! `gct-infer bench`: times the forward pass in-process, the way a PyTorch timing loop
//! does (warm-up runs first, then repeated runs on the same input), and reports the median
//! and spread, plus the process's peak resident memory.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{Device, Tensor};
use clap::Args;
use gctnet::Trace;
use serde_json::json;

use super::{load, read_pairs, ModelArgs};

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Correspondences per pair (ignored with --input).
    #[arg(long, default_value_t = 2000)]
    n: usize,
    /// Pairs per forward pass (ignored with --input).
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Untimed runs first.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Timed runs.
    #[arg(long, default_value_t = 10)]
    runs: usize,
    /// Time this [N, 4] or [B, N, 4] .npy instead of seeded random matches in [-1, 1].
    #[arg(long, value_name = "FILE")]
    input: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// Deterministic uniform values in [-1, 1) (a 64-bit LCG), so runs are repeatable.
fn random_matches(len: usize) -> Vec<f64> {
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    (0..len)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

/// Peak resident set size of this process in MiB (Linux `VmHWM`), if known.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

pub fn run(args: &BenchArgs) -> Result<()> {
    if args.runs == 0 {
        bail!("--runs must be at least 1");
    }
    let pruner = load(&args.model)?;
    let (b, n, values) = match &args.input {
        Some(path) => {
            let pairs = read_pairs(path)?;
            let n = pairs[0].len();
            let flat: Vec<f64> = pairs
                .iter()
                .flat_map(|p| p.iter().flatten().copied())
                .collect();
            (pairs.len(), n, flat)
        }
        None => (args.batch, args.n, random_matches(args.batch * args.n * 4)),
    };
    let x = Tensor::from_vec(values, (b, n, 4), &Device::Cpu)?;
    for _ in 0..args.warmup {
        pruner.forward(&x, &Trace::off())?;
    }
    let mut times = Vec::with_capacity(args.runs);
    for _ in 0..args.runs {
        let start = Instant::now();
        pruner.forward(&x, &Trace::off())?;
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let (median, p25, p75) = (
        quantile(&times, 0.5),
        quantile(&times, 0.25),
        quantile(&times, 0.75),
    );
    let threads = args
        .model
        .threads
        .unwrap_or_else(rayon::current_num_threads);
    let peak = peak_rss_mib();
    if args.json {
        println!(
            "{}",
            json!({
                "n": n, "batch": b, "dtype": format!("{:?}", args.model.dtype).to_lowercase(),
                "threads": threads, "warmup": args.warmup, "runs": args.runs,
                "median_ms": median, "p25_ms": p25, "p75_ms": p75,
                "min_ms": times[0], "max_ms": times[times.len() - 1],
                "times_ms": times, "peak_rss_mib": peak,
            })
        );
    } else {
        println!(
            "forward B={b} N={n} {:?} threads={threads}: median {median:.1} ms (p25 {p25:.1}, p75 {p75:.1}, min {:.1}, max {:.1}) over {} runs after {} warm-up; peak RSS {}",
            args.model.dtype,
            times[0],
            times[times.len() - 1],
            args.runs,
            args.warmup,
            peak.map_or("unknown".to_string(), |m| format!("{m:.0} MiB")),
        );
    }
    Ok(())
}
