//! `gct-infer`: prune putative matches with GCT-Net and estimate E and the relative pose.
//! A thin shell: it parses flags, calls the library, and prints.

mod bench;
mod output;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use gctnet::geometry::{robust_essential, Intrinsics, RobustOptions};
use gctnet::io::read_npy;
use gctnet::{Options, PoseFrom, Precision, Pruner, Weights};

const EXAMPLE: &str = "Examples:
  gct-infer testdata/motorcycle/pairs.npy
  gct-infer testdata/motorcycle/pairs.npy --no-network --seed 3
  gct-infer testdata/motorcycle/pairs_px.npy --pixels --intrinsics testdata/motorcycle/K1K2.npy --json
  gct-infer matches/ --weights model.safetensors --output results.npz
  gct-infer bench --n 2000 --batch 1 --runs 10";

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
        return Err(anyhow::Error::new(Usage(format!($($arg)*))))
    };
}

/// Prune putative two-view correspondences with GCT-Net (Guo et al., AAAI 2024): per
/// correspondence an inlier decision, its epipolar distance and the network's scores; per
/// pair the essential matrix and the relative pose.
#[derive(Parser, Debug)]
#[command(name = "gct-infer", version, after_help = EXAMPLE, args_conflicts_with_subcommands = true)]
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
}

/// Flags shared by inference and the benchmark.
#[derive(Args, Debug, Clone)]
struct ModelArgs {
    /// Converted weights (safetensors from convert/convert.py). Default: the bundled
    /// weights compiled into this binary (see README.md).
    #[arg(long, value_name = "FILE")]
    weights: Option<PathBuf>,
    /// Precision of the forward pass; f64 reproduces a float64 PyTorch run to ~1e-9.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    dtype: DtypeArg,
    /// Worker threads (matrix products and element-wise kernels). Default: all cores.
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum DtypeArg {
    F32,
    F64,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum PoseArg {
    /// Robust five-point estimation on all correspondences, sampled in the order of the
    /// network's confidence (with --no-network: uniformly).
    Robust,
    /// The authors' "with RANSAC" protocol: robust estimation on the correspondences
    /// below --threshold.
    Prefiltered,
    /// The authors' protocol: the network's E on the ~10 % smallest epipolar distances
    /// (at least 5).
    Evaluation,
    /// The network's E on every correspondence below --threshold.
    Inliers,
}

impl PoseArg {
    fn name(self) -> &'static str {
        match self {
            PoseArg::Robust => "robust",
            PoseArg::Prefiltered => "prefiltered",
            PoseArg::Evaluation => "evaluation",
            PoseArg::Inliers => "inliers",
        }
    }
}

#[derive(Args, Debug)]
struct InferArgs {
    /// .npy files of shape [N, 4] or [B, N, 4] (f32 or f64, rows x1, y1, x2, y2), or
    /// directories of them.
    #[arg(value_name = "PAIRS", required = true)]
    inputs: Vec<PathBuf>,
    #[command(flatten)]
    model: ModelArgs,
    /// Inputs are pixel coordinates; normalise them with --k1/--k2 or --intrinsics.
    #[arg(long)]
    pixels: bool,
    /// Intrinsics of image 1 as fx,fy,cx,cy.
    #[arg(
        long,
        value_name = "FX,FY,CX,CY",
        requires = "pixels",
        conflicts_with = "intrinsics"
    )]
    k1: Option<String>,
    /// Intrinsics of image 2 as fx,fy,cx,cy.
    #[arg(
        long,
        value_name = "FX,FY,CX,CY",
        requires = "pixels",
        conflicts_with = "intrinsics"
    )]
    k2: Option<String>,
    /// A .npy of shape [2, 3, 3]: K1 then K2.
    #[arg(long, value_name = "K1K2.npy", requires = "pixels")]
    intrinsics: Option<PathBuf>,
    /// Inlier threshold on the symmetric epipolar distance.
    #[arg(long, default_value_t = 1e-4)]
    threshold: f64,
    /// How the essential matrix and pose are estimated.
    #[arg(long, value_enum, default_value_t = PoseArg::Robust)]
    pose: PoseArg,
    /// Robust estimation's inlier threshold on the Sampson error (camera-normalised
    /// units, compared squared, as OpenCV's findEssentialMat threshold).
    #[arg(long, value_name = "T", default_value_t = RobustOptions::default().threshold)]
    robust_threshold: f64,
    /// Robust estimation's confidence (stops sampling once reached).
    #[arg(long, value_name = "P", default_value_t = RobustOptions::default().confidence)]
    robust_confidence: f64,
    /// Robust estimation's largest number of minimal samples.
    #[arg(long, value_name = "N", default_value_t = RobustOptions::default().max_iterations)]
    robust_max_iterations: usize,
    /// Seed of robust estimation's sampler (the same seed gives the same output).
    #[arg(long, default_value_t = RobustOptions::default().seed)]
    seed: u64,
    /// Skip the network: robust estimation alone on the raw correspondences.
    #[arg(long)]
    no_network: bool,
    /// Write every result to a .json or .npz file (field names in README.md).
    #[arg(long, short, value_name = "FILE")]
    output: Option<PathBuf>,
    /// Print machine-readable JSON on stdout instead of the summary.
    #[arg(long)]
    json: bool,
    /// No summary and no progress on the terminal.
    #[arg(long, short)]
    quiet: bool,
}

fn main() -> ExitCode {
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
        None => infer(&cli.infer),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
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

fn set_threads(threads: Option<usize>) -> Result<()> {
    if let Some(n) = threads {
        if n == 0 {
            usage!("--threads must be at least 1");
        }
        // gemm runs on rayon's global pool; candle's element-wise kernels read this.
        std::env::set_var("CANDLE_NUM_THREADS", n.to_string());
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("cannot size the thread pool")?;
    }
    Ok(())
}

fn load(model: &ModelArgs) -> Result<Pruner> {
    set_threads(model.threads)?;
    let weights = match &model.weights {
        Some(path) => Weights::open(path)?,
        #[cfg(feature = "bundled-weights")]
        None => Weights::bundled()?,
        #[cfg(not(feature = "bundled-weights"))]
        None => bail!(
            "no --weights given, and this build has no bundled weights (feature `bundled-weights`)"
        ),
    };
    let precision = match model.dtype {
        DtypeArg::F32 => Precision::F32,
        DtypeArg::F64 => Precision::F64,
    };
    Ok(Pruner::from_weights(weights, precision)?)
}

fn parse_intrinsics(flag: &str, s: &str) -> Result<Intrinsics> {
    let parsed: std::result::Result<Vec<f64>, _> =
        s.split(',').map(|p| p.trim().parse::<f64>()).collect();
    let Ok(v) = parsed else {
        usage!("--{flag} `{s}`: expected four numbers fx,fy,cx,cy");
    };
    let [fx, fy, cx, cy] = v[..] else {
        usage!(
            "--{flag} `{s}`: expected four numbers fx,fy,cx,cy, got {}",
            v.len()
        );
    };
    if !(fx.is_finite() && fy.is_finite() && cx.is_finite() && cy.is_finite())
        || fx == 0.0
        || fy == 0.0
    {
        usage!("--{flag} `{s}`: focal lengths must be non-zero and all values finite");
    }
    Ok(Intrinsics { fx, fy, cx, cy })
}

fn intrinsics(args: &InferArgs) -> Result<Option<(Intrinsics, Intrinsics)>> {
    if !args.pixels {
        return Ok(None);
    }
    if let Some(path) = &args.intrinsics {
        let a = read_npy(path)?;
        if a.shape != [2, 3, 3] || !a.is_float() {
            bail!(
                "{}: expected a float array of shape [2, 3, 3] (K1, K2), got {} {:?}",
                path.display(),
                a.dtype_name(),
                a.shape
            );
        }
        let v = a.to_f64();
        let k = |i: usize| {
            Intrinsics::from_matrix(&nalgebra::Matrix3::from_row_slice(&v[i * 9..i * 9 + 9]))
                .with_context(|| format!("{}: K{}", path.display(), i + 1))
        };
        return Ok(Some((k(0)?, k(1)?)));
    }
    match (&args.k1, &args.k2) {
        (Some(k1), Some(k2)) => Ok(Some((
            parse_intrinsics("k1", k1)?,
            parse_intrinsics("k2", k2)?,
        ))),
        _ => usage!("--pixels needs --k1 and --k2, or --intrinsics K1K2.npy"),
    }
}

/// Every input file: the named files, and the `.npy` files of named directories (sorted).
fn input_files(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("{}: cannot list the directory", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "npy"))
                .collect();
            if found.is_empty() {
                bail!("{}: no .npy files in this directory", p.display());
            }
            found.sort();
            files.extend(found);
        } else {
            files.push(p.clone());
        }
    }
    Ok(files)
}

/// Reads `[N, 4]` or `[B, N, 4]` correspondences as pairs.
fn read_pairs(path: &Path) -> Result<Vec<Vec<[f64; 4]>>> {
    let a = read_npy(path)?;
    if !a.is_float() {
        bail!(
            "{}: expected float32 or float64 correspondences, got {}",
            path.display(),
            a.dtype_name()
        );
    }
    let (b, n) = match a.shape[..] {
        [n, 4] => (1, n),
        [b, n, 4] => (b, n),
        _ => bail!(
            "{}: expected shape [N, 4] or [B, N, 4] (rows x1, y1, x2, y2), got {:?}",
            path.display(),
            a.shape
        ),
    };
    let v = a.to_f64();
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        bail!(
            "{}: value {} at row {} of pair {} is not finite",
            path.display(),
            v[i],
            (i / 4) % n.max(1),
            i / (4 * n.max(1))
        );
    }
    Ok((0..b)
        .map(|p| {
            v[p * n * 4..(p + 1) * n * 4]
                .chunks_exact(4)
                .map(|r| [r[0], r[1], r[2], r[3]])
                .collect()
        })
        .collect())
}

fn infer(args: &InferArgs) -> Result<()> {
    if !(args.threshold > 0.0 && args.threshold.is_finite()) {
        usage!(
            "--threshold must be a positive number, got {}",
            args.threshold
        );
    }
    if let Some(path) = &args.output {
        if !matches!(
            path.extension().and_then(|e| e.to_str()),
            Some("json" | "npz")
        ) {
            usage!(
                "--output {}: the file name must end in .json or .npz",
                path.display()
            );
        }
    }
    let robust = RobustOptions {
        threshold: args.robust_threshold,
        confidence: args.robust_confidence,
        max_iterations: args.robust_max_iterations,
        seed: args.seed,
        ..RobustOptions::default()
    };
    if !(robust.threshold > 0.0 && robust.threshold.is_finite()) {
        usage!(
            "--robust-threshold must be a positive number, got {}",
            robust.threshold
        );
    }
    if !(robust.confidence > 0.0 && robust.confidence < 1.0) {
        usage!(
            "--robust-confidence must lie strictly between 0 and 1, got {}",
            robust.confidence
        );
    }
    if robust.max_iterations == 0 {
        usage!("--robust-max-iterations must be at least 1");
    }
    if args.no_network && args.pose != PoseArg::Robust {
        usage!(
            "--no-network estimates the pose robustly; it cannot be combined with --pose {}",
            args.pose.name()
        );
    }
    let files = input_files(&args.inputs)?;
    let k = intrinsics(args)?;
    let pruner = if args.no_network {
        None
    } else {
        Some(load(&args.model)?.with_options(Options {
            threshold: args.threshold,
            pose_from: match args.pose {
                PoseArg::Robust => PoseFrom::Robust(robust),
                PoseArg::Prefiltered => PoseFrom::RobustPrefiltered(robust),
                PoseArg::Evaluation => PoseFrom::Evaluation,
                PoseArg::Inliers => PoseFrom::Inliers,
            },
        }))
    };
    let progress = files.len() > 1 && !args.quiet && std::io::stderr().is_terminal();
    let mut results = Vec::new();
    for (i, file) in files.iter().enumerate() {
        if progress {
            eprint!("\r[{}/{}] {}\x1b[K", i + 1, files.len(), file.display());
        }
        let mut pairs = read_pairs(file)?;
        if let Some((k1, k2)) = &k {
            for p in &mut pairs {
                *p = gctnet::geometry::normalize_correspondences(p, k1, k2);
            }
        }
        let start = Instant::now();
        let outcomes: Vec<output::Outcome> = match &pruner {
            Some(pruner) => pruner
                .prune_batch(&pairs)
                .with_context(|| file.display().to_string())?
                .into_iter()
                .map(|p| output::Outcome::Network(Box::new(p)))
                .collect(),
            None => pairs
                .iter()
                .enumerate()
                .map(|(p, corr)| {
                    robust_essential(corr, None, &robust)
                        .map(|e| output::Outcome::RobustOnly(Box::new(e)))
                        .with_context(|| format!("{} pair {p}", file.display()))
                })
                .collect::<Result<_>>()?,
        };
        let ms = start.elapsed().as_secs_f64() * 1e3 / pairs.len() as f64;
        for (p, r) in outcomes.into_iter().enumerate() {
            results.push(output::PairOutput {
                file: file.clone(),
                pair: p,
                time_ms: ms,
                pose_from: args.pose.name(),
                robust: matches!(args.pose, PoseArg::Robust | PoseArg::Prefiltered)
                    .then_some(robust),
                result: r,
            });
        }
    }
    if progress {
        eprintln!();
    }
    if let Some(path) = &args.output {
        output::write(path, &results)?;
    }
    if args.json {
        println!("{}", output::to_json(&results)?);
    } else if !args.quiet {
        print!(
            "{}",
            output::summary(&results, pruner.as_ref().map(|p| p.weights()))
        );
    }
    Ok(())
}
