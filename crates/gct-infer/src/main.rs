//! `gct-infer`: prune putative matches with GCT-Net and estimate E and the relative pose.
//! A thin shell: it parses flags, calls the library, and prints. `args` holds the flag
//! groups every subcommand shares, `infer` the default command, one file each the others.

/// A mistake in the flags that clap cannot see (exit code 2, like clap's own).
#[derive(Debug)]
struct Usage(String);

impl std::fmt::Display for Usage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Usage {}

macro_rules! usage {
    ($($arg:tt)*) => {
        return Err(anyhow::Error::new($crate::Usage(format!($($arg)*))))
    };
}

mod args;
mod bench;
mod eval;
mod fields;
mod infer;
mod matching;
mod output;
mod progress;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use args::{load, CameraArgs, ModelArgs, RobustArgs};
use infer::{InferArgs, InputsFailed};

const EXAMPLE: &str = "Examples:
  gct-infer testdata/motorcycle/pairs.npy
  gct-infer testdata/motorcycle/pairs.npy --no-network --seed 3
  gct-infer testdata/motorcycle/pairs_px.npy --pixels --intrinsics testdata/motorcycle/K1K2.npy --json
  gct-infer matches/ --weights model.safetensors --output results.npz
  gct-infer bench --n 2000 --batch 1 --runs 10";

const OUTPUT_TITLE: &str =
    "Output fields (--json, --output x.json | x.npz; docs/cli.md, \"Output fields\"):";

/// Prune putative two-view correspondences with GCT-Net (Guo et al., AAAI 2024): per
/// correspondence an inlier decision, its epipolar distance and the network's scores; per
/// pair the essential matrix and the relative pose.
#[derive(Parser, Debug)]
#[command(
    name = "gct-infer",
    version,
    after_help = EXAMPLE,
    after_long_help = format!("{EXAMPLE}\n\n{}", fields::help(fields::OUTPUT, OUTPUT_TITLE)),
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    infer: InferArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Time the forward pass in-process (warm-up, repeated runs, median and spread).
    Bench(bench::BenchArgs),
    /// Two images in: SIFT keypoints, nearest-neighbour matches, pruning, the pose, and
    /// optionally a drawing of the accepted and rejected matches.
    #[command(after_long_help = format!(
        "{}\n{}",
        fields::help(fields::OUTPUT, OUTPUT_TITLE),
        fields::help(fields::MATCH, "And the fields of the images, keypoints and matches:")
    ))]
    Match(matching::MatchArgs),
    /// Evaluate pose and inlier metrics on data sets with ground truth (OANet HDF5, .npz pairs).
    Eval(eval::EvalArgs),
}

fn main() -> ExitCode {
    gctnet::keep_freed_memory();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            // clap prints help/version to stdout (exit 0) and usage errors to stderr (2).
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    let result = match cli.command {
        Some(Command::Bench(args)) => bench::run(&args),
        Some(Command::Match(args)) => matching::run(&args),
        Some(Command::Eval(args)) => eval::run(&args),
        None => infer::run(&cli.infer),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // With one input its failure, reported already, says it all.
            match e.downcast_ref::<InputsFailed>() {
                Some(f) if f.total == 1 => {}
                _ => eprintln!("error: {}", one_line(&e)),
            }
            ExitCode::from(if e.is::<Usage>() { 2 } else { 1 })
        }
    }
}

/// The error and its causes on one line, each cause once.
fn one_line(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for cause in e.chain() {
        let s = cause.to_string();
        if !parts.iter().any(|p| p.contains(&s)) {
            parts.push(s);
        }
    }
    parts.join(": ")
}
