//! `gct-infer bench`: times the forward pass in-process, the way a PyTorch timing loop
//! does (warm-up runs first, then repeated runs on the same input), and reports the median
//! and spread, plus the process's peak resident memory.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use gctnet::candle_core::{Device, Tensor};
use gctnet::io::read_correspondences_with_sides;
use gctnet::Trace;
use serde_json::json;

use super::{load, progress::Ticker, ModelArgs};

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Correspondences per pair (ignored with --input).
    #[arg(long, default_value_t = 2000, value_parser = at_least_one)]
    n: usize,
    /// Pairs per forward pass (ignored with --input).
    #[arg(long, default_value_t = 1, value_parser = at_least_one)]
    batch: usize,
    /// Untimed runs first.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Timed runs.
    #[arg(long, default_value_t = 10, value_parser = at_least_one)]
    runs: usize,
    /// Time this [N, 4] or [B, N, 4] .npy instead of seeded random matches in [-1, 1]
    /// ([.., 4 + S] for a checkpoint with S side channels, whose random ones lie in [0, 1]).
    #[arg(long, value_name = "FILE")]
    input: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Also time each block (the golden manifest's names) over as many extra runs, and
    /// print their medians in forward order.
    #[arg(long)]
    profile: bool,
}

/// A count of at least 1: 0 is a usage error (exit code 2) caught by clap.
fn at_least_one(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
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
    let pruner = load(&args.model)?.build()?;
    // A checkpoint with side channels reads them after each row's coordinates: from the
    // file, or (random input) uniform in [0, 1] beside the random matches.
    let side_channels = pruner.network().architecture().side_channels();
    let width = 4 + side_channels;
    let (b, n, values) = match &args.input {
        Some(path) => {
            // At least one pair: an empty batch is refused when read.
            let pairs = read_correspondences_with_sides(path, side_channels)?;
            let n = pairs[0].0.len();
            let flat: Vec<f64> = pairs
                .iter()
                .flat_map(|(corr, sides)| {
                    corr.iter().enumerate().flat_map(move |(i, c)| {
                        let own = &sides[i * side_channels..(i + 1) * side_channels];
                        c.iter().chain(own).copied()
                    })
                })
                .collect();
            (pairs.len(), n, flat)
        }
        None => {
            let mut values = random_matches(args.batch * args.n * width);
            for (i, v) in values.iter_mut().enumerate() {
                if i % width >= 4 {
                    *v = (*v + 1.0) / 2.0;
                }
            }
            (args.batch, args.n, values)
        }
    };
    let x = Tensor::from_vec(values, (b, n, width), &Device::Cpu)?;
    let terminal = std::io::stderr().is_terminal();
    let ticker = |what: String| terminal.then(|| Ticker::on_stderr(format!("B={b} N={n} {what}")));
    for i in 0..args.warmup {
        let _t = ticker(format!("warm-up {} of {}", i + 1, args.warmup));
        pruner.forward(&x)?;
    }
    let mut times = Vec::with_capacity(args.runs);
    for i in 0..args.runs {
        let _t = ticker(format!("run {} of {}", i + 1, args.runs));
        let start = Instant::now();
        pruner.forward(&x)?;
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let (median, p25, p75) = (
        quantile(&times, 0.5),
        quantile(&times, 0.25),
        quantile(&times, 0.75),
    );
    let profile = if args.profile {
        block_profile(&pruner, &x, args.runs)?
    } else {
        Vec::new()
    };
    // After any cap of --threads (see `set_threads`).
    let threads = rayon::current_num_threads();
    let peak = peak_rss_mib();
    if args.json {
        println!(
            "{}",
            json!({
                "n": n, "batch": b, "dtype": format!("{:?}", args.model.dtype).to_lowercase(),
                "precision": format!("{:?}", args.model.precision).to_lowercase(),
                "bf16_kernel": pruner.bf16_kernel().map(|k| k.name()),
                "threads": threads, "warmup": args.warmup, "runs": args.runs,
                "median_ms": median, "p25_ms": p25, "p75_ms": p75,
                "min_ms": times[0], "max_ms": times[times.len() - 1],
                "times_ms": times, "peak_rss_mib": peak,
                "kernels": gctnet::model::Kernels::detect().to_string(),
                "profile": profile.iter().map(|(name, ms)| json!({"name": name, "median_ms": ms})).collect::<Vec<_>>(),
            })
        );
    } else {
        println!(
            "forward B={b} N={n} {:?} products {:?}{} threads={threads}: median {median:.1} ms (p25 {p25:.1}, p75 {p75:.1}, min {:.1}, max {:.1}) over {} runs after {} warm-up; peak RSS {}",
            args.model.dtype,
            args.model.precision,
            pruner
                .bf16_kernel()
                .map_or(String::new(), |k| format!(" ({})", k.name())),
            times[0],
            times[times.len() - 1],
            args.runs,
            args.warmup,
            peak.map_or("unknown".to_string(), |m| format!("{m:.0} MiB")),
        );
        println!("kernels: {}", gctnet::model::Kernels::detect());
        let total: f64 = profile.iter().map(|(_, ms)| ms).sum();
        // Steps finished together with the one before them (after a join) show ~0.
        for (name, ms) in profile.iter().filter(|(_, ms)| *ms >= 0.005) {
            println!("  {name:<24} {ms:>8.2} ms  {:>5.1} %", 100.0 * ms / total);
        }
    }
    Ok(())
}

/// Median time of each traced step over `runs` forward passes with a timing trace, in the
/// order the forward pass reaches them. A step's time is from the previous step's end, so
/// `ds_0.gc.knn` is the kNN and `ds_0.gc.an` the structure context.
fn block_profile(pruner: &gctnet::Pruner, x: &Tensor, runs: usize) -> Result<Vec<(String, f64)>> {
    let mut order: Vec<String> = Vec::new();
    let mut samples: std::collections::HashMap<String, Vec<f64>> = Default::default();
    for _ in 0..runs {
        let trace = Trace::timing();
        pruner.forward_traced(x, &trace)?;
        for (name, d) in trace.timings() {
            if !samples.contains_key(&name) {
                order.push(name.clone());
            }
            samples.entry(name).or_default().push(d.as_secs_f64() * 1e3);
        }
    }
    Ok(order
        .into_iter()
        .map(|name| {
            let mut v = samples.remove(&name).unwrap_or_default();
            v.sort_by(f64::total_cmp);
            (name, quantile(&v, 0.5))
        })
        .collect())
}
