//! `gct-infer`: prune putative matches with GCT-Net and estimate E and the relative pose.
//! A thin shell: it parses flags, calls the library, and prints.

mod bench;
mod eval;
mod fields;
mod matching;
mod output;
mod progress;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use gctnet::geometry::{robust_essential, Intrinsics, RobustOptions};
use gctnet::io::{read_correspondences, read_npy};
use gctnet::{Backend, InputError, PoseFrom, Precision, Pruner, PrunerBuilder, Weights};

const EXAMPLE: &str = "Examples:
  gct-infer testdata/motorcycle/pairs.npy
  gct-infer testdata/motorcycle/pairs.npy --no-network --seed 3
  gct-infer testdata/motorcycle/pairs_px.npy --pixels --intrinsics testdata/motorcycle/K1K2.npy --json
  gct-infer matches/ --weights model.safetensors --output results.npz
  gct-infer bench --n 2000 --batch 1 --runs 10";

const OUTPUT_TITLE: &str =
    "Output fields (--json, --output x.json | x.npz; docs/cli.md, \"Output fields\"):";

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

/// Robust estimation's flags, shared by inference, `match` and `eval` (the seed is
/// each command's own).
#[derive(Args, Debug, Clone)]
struct RobustArgs {
    /// Robust estimation's inlier threshold on the Sampson error (camera-normalised
    /// units, compared squared, as OpenCV's findEssentialMat threshold).
    #[arg(long, value_name = "T", default_value_t = RobustOptions::default().sampson_threshold)]
    robust_threshold: f64,
    /// Robust estimation's confidence (stops sampling once reached).
    #[arg(long, value_name = "P", default_value_t = RobustOptions::default().confidence)]
    robust_confidence: f64,
    /// Robust estimation's smallest number of minimal samples.
    #[arg(long, value_name = "N", default_value_t = RobustOptions::default().min_iterations)]
    robust_min_iterations: usize,
    /// Robust estimation's largest number of minimal samples.
    #[arg(long, value_name = "N", default_value_t = RobustOptions::default().max_iterations)]
    robust_max_iterations: usize,
    /// No local optimisation (Levenberg-Marquardt refits of new best models and of the
    /// winner): plain RANSAC with MSAC scoring.
    #[arg(long)]
    no_local_optimisation: bool,
}

/// The two cameras' intrinsics, in pixels: `--k1`/`--k2` or `--intrinsics`.
#[derive(Args, Debug)]
struct CameraArgs {
    /// Intrinsics of image 1 as fx,fy,cx,cy (pixels).
    #[arg(
        long,
        value_name = "FX,FY,CX,CY",
        allow_hyphen_values = true,
        requires = "k2",
        conflicts_with = "intrinsics"
    )]
    k1: Option<String>,
    /// Intrinsics of image 2 as fx,fy,cx,cy.
    #[arg(
        long,
        value_name = "FX,FY,CX,CY",
        allow_hyphen_values = true,
        requires = "k1",
        conflicts_with = "intrinsics"
    )]
    k2: Option<String>,
    /// A .npy of shape [2, 3, 3]: K1 then K2.
    #[arg(long, value_name = "K1K2.npy")]
    intrinsics: Option<PathBuf>,
}

impl CameraArgs {
    /// K1 and K2 as given (`None`: no intrinsics flag), or a usage error naming the flag.
    fn given(&self) -> Result<Option<(Intrinsics, Intrinsics)>> {
        if let Some(path) = &self.intrinsics {
            return Ok(Some(read_intrinsics(path)?));
        }
        match (&self.k1, &self.k2) {
            (Some(k1), Some(k2)) => Ok(Some((
                parse_intrinsics("k1", k1)?,
                parse_intrinsics("k2", k2)?,
            ))),
            _ => Ok(None),
        }
    }
}

impl RobustArgs {
    /// The robust options with `seed`, or a usage error naming the flag at fault.
    fn options(&self, seed: u64) -> Result<RobustOptions> {
        let mut robust = RobustOptions::default();
        robust.sampson_threshold = self.robust_threshold;
        robust.confidence = self.robust_confidence;
        robust.min_iterations = self.robust_min_iterations;
        robust.max_iterations = self.robust_max_iterations;
        robust.local_optimisation = !self.no_local_optimisation;
        robust.seed = seed;
        if !(robust.sampson_threshold > 0.0 && robust.sampson_threshold.is_finite()) {
            usage!(
                "--robust-threshold must be a positive number, got {}",
                robust.sampson_threshold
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
        if robust.min_iterations > robust.max_iterations {
            usage!(
                "--robust-min-iterations ({}) must not exceed --robust-max-iterations ({})",
                robust.min_iterations,
                robust.max_iterations
            );
        }
        Ok(robust)
    }
}

/// Flags shared by inference and the benchmark.
#[derive(Args, Debug, Clone)]
struct ModelArgs {
    /// Converted weights (safetensors from convert/convert.py). Default: the bundled
    /// weights compiled into this binary (docs/data.md).
    #[arg(long, value_name = "FILE")]
    weights: Option<PathBuf>,
    /// Precision of the forward pass; f64 reproduces a float64 PyTorch run to ~1e-9.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    dtype: DtypeArg,
    /// Precision of the matrix products (f32 dtype, fused engine): bf16 rounds their
    /// operands to bf16 and accumulates in f32, on AMX where the CPU has it; bf16x3 splits
    /// each operand into two bf16 parts (three products). Their measured accuracy is in
    /// docs/performance.md.
    #[arg(long, value_enum, default_value_t = PrecisionArg::F32)]
    precision: PrecisionArg,
    /// Worker threads (matrix products and element-wise kernels). Default: all cores; more
    /// than the machine runs at once are capped to that, with a warning.
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
    /// Which implementation runs the network: the fused CPU engine, or the graph in
    /// candle ops on --device (docs/backends.md).
    #[arg(long, value_enum, default_value_t = BackendArg::Fused)]
    backend: BackendArg,
    /// The candle backend's device: cpu, cuda, cuda:N or metal (CUDA and Metal need a
    /// build with `--features cuda` or `--features metal`).
    #[arg(long, value_name = "DEVICE", default_value = "cpu")]
    device: String,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum BackendArg {
    Fused,
    Candle,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum PrecisionArg {
    F32,
    Bf16,
    Bf16x3,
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
    #[command(flatten)]
    cameras: CameraArgs,
    /// Inlier threshold on the symmetric epipolar distance.
    #[arg(long, default_value_t = 1e-4, allow_negative_numbers = true)]
    threshold: f64,
    /// How the essential matrix and pose are estimated.
    #[arg(long, value_enum, default_value_t = PoseArg::Robust)]
    pose: PoseArg,
    #[command(flatten)]
    robust: RobustArgs,
    /// Seed of robust estimation's sampler (the same seed gives the same output).
    #[arg(long, default_value_t = RobustOptions::default().seed)]
    seed: u64,
    /// Skip the network: robust estimation alone on the raw correspondences.
    #[arg(long)]
    no_network: bool,
    /// Write every result to a .json or .npz file (fields: below with --help).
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
        None => infer(&cli.infer),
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

/// Sizes the thread pool. More threads than the machine runs at once only contend (1000
/// threads on 2 cores took 40 s for a pair that takes 0.3 s), so a larger request is
/// capped with a warning.
fn set_threads(threads: Option<usize>) -> Result<()> {
    if let Some(requested) = threads {
        if requested == 0 {
            usage!("--threads must be at least 1");
        }
        let available = std::thread::available_parallelism().map_or(1, |n| n.get());
        let n = requested.min(available);
        if n < requested {
            eprintln!(
                "warning: --threads {requested} is more than the {available} this machine runs at once; using {available}"
            );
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

/// The network the flags name, as a builder for the caller's decision options.
fn load(model: &ModelArgs) -> Result<PrunerBuilder> {
    set_threads(model.threads)?;
    let weights = match &model.weights {
        Some(path) => Weights::open(path)?,
        None => Weights::bundled()?,
    };
    let precision = match (model.dtype, model.precision) {
        (DtypeArg::F32, PrecisionArg::F32) => Precision::F32,
        (DtypeArg::F32, PrecisionArg::Bf16) => Precision::Bf16,
        (DtypeArg::F32, PrecisionArg::Bf16x3) => Precision::Bf16x3,
        (DtypeArg::F64, PrecisionArg::F32) => Precision::F64,
        (DtypeArg::F64, _) => {
            usage!("--precision bf16 and bf16x3 compute in f32: not with --dtype f64")
        }
    };
    let backend = match model.backend {
        BackendArg::Fused => "fused",
        BackendArg::Candle => "candle",
    };
    if backend == "candle" && !matches!(model.precision, PrecisionArg::F32) {
        usage!(
            "--precision bf16 and bf16x3 run on the fused engine only: not with --backend candle"
        )
    }
    let backend = match format!("{backend}:{}", model.device).parse::<Backend>() {
        Ok(b) => b,
        Err(e) => usage!("--backend {backend} --device {}: {e}", model.device),
    };
    Ok(Pruner::builder()
        .weights(weights)
        .precision(precision)
        .backend(backend))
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
    // Positive focal lengths, as `Intrinsics::from_matrix` requires of a K file.
    if !(fx.is_finite() && fy.is_finite() && cx.is_finite() && cy.is_finite())
        || fx <= 0.0
        || fy <= 0.0
    {
        usage!("--{flag} `{s}`: focal lengths must be positive and all values finite");
    }
    Ok(Intrinsics::new(fx, fy, cx, cy))
}

/// K1 and K2 from a `.npy` of shape [2, 3, 3].
fn read_intrinsics(path: &Path) -> Result<(Intrinsics, Intrinsics)> {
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
        Intrinsics::from_matrix(&gctnet::nalgebra::Matrix3::from_row_slice(
            &v[i * 9..i * 9 + 9],
        ))
        .with_context(|| format!("{}: K{}", path.display(), i + 1))
    };
    Ok((k(0)?, k(1)?))
}

fn intrinsics(args: &InferArgs) -> Result<Option<(Intrinsics, Intrinsics)>> {
    let given = args.cameras.given()?;
    match (args.pixels, given) {
        (true, Some(k)) => Ok(Some(k)),
        (true, None) => usage!("--pixels needs --k1 and --k2, or --intrinsics K1K2.npy"),
        (false, None) => Ok(None),
        (false, Some(_)) => {
            usage!("--k1/--k2 and --intrinsics apply to pixel coordinates: add --pixels")
        }
    }
}

/// The files named, and the `.npy` files of named directories (sorted); a directory that
/// cannot be listed or holds no `.npy` file is a failed input.
fn input_files(inputs: &[PathBuf]) -> Vec<(PathBuf, Result<()>)> {
    let mut files = Vec::new();
    for p in inputs {
        if !p.is_dir() {
            files.push((p.clone(), Ok(())));
            continue;
        }
        let listed = std::fs::read_dir(p)
            .with_context(|| format!("{}: cannot list the directory", p.display()))
            .map(|entries| {
                let mut found: Vec<PathBuf> = entries
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|f| f.extension().is_some_and(|x| x == "npy"))
                    .collect();
                found.sort();
                found
            });
        match listed {
            Ok(found) if found.is_empty() => files.push((
                p.clone(),
                Err(anyhow::anyhow!(
                    "{}: no .npy files in this directory",
                    p.display()
                )),
            )),
            Ok(found) => files.extend(found.into_iter().map(|f| (f, Ok(())))),
            Err(e) => files.push((p.clone(), Err(e))),
        }
    }
    files
}

/// A library error on one input, with what to do about it on this command line.
fn with_hint(e: gctnet::Error, args: &InferArgs) -> anyhow::Error {
    let hint = match &e {
        gctnet::Error::Input(InputError::NotNormalised { value, .. }) if value.abs() <= 1e6 => {
            if args.pixels {
                Some("check the intrinsics given with --k1/--k2 or --intrinsics")
            } else {
                Some(
                    "pass --pixels with --k1 FX,FY,CX,CY --k2 FX,FY,CX,CY or --intrinsics K1K2.npy",
                )
            }
        }
        _ => None,
    };
    match hint {
        Some(h) => anyhow::anyhow!("{e}; {h}"),
        None => e.into(),
    }
}

/// Reads, normalises and prunes one input file.
fn infer_file(
    file: &Path,
    args: &InferArgs,
    k: Option<&(Intrinsics, Intrinsics)>,
    pruner: Option<&Pruner>,
    robust: &RobustOptions,
    show_progress: bool,
) -> Result<Vec<output::PairOutput>> {
    let mut pairs = read_correspondences(file)?;
    if let Some((k1, k2)) = k {
        for p in &mut pairs {
            *p = gctnet::geometry::normalize_correspondences(p, k1, k2);
        }
    }
    let ticker = show_progress.then(|| {
        progress::Ticker::on_stderr(format!(
            "{}: {} x {} correspondences",
            file.display(),
            pairs.len(),
            pairs[0].len()
        ))
    });
    let start = Instant::now();
    let outcomes: Result<Vec<output::Outcome>> = match pruner {
        Some(pruner) => pruner
            .prune_batch(&pairs)
            .map(|pruned| {
                pruned
                    .into_iter()
                    .map(|p| output::Outcome::Network(Box::new(p)))
                    .collect()
            })
            .map_err(|e| with_hint(e, args).context(file.display().to_string())),
        None => pairs
            .iter()
            .enumerate()
            .map(|(p, corr)| {
                robust_essential(corr, None, robust)
                    .map(|e| output::Outcome::RobustOnly(Box::new(e)))
                    .with_context(|| format!("{} pair {p}", file.display()))
            })
            .collect(),
    };
    drop(ticker);
    let ms = start.elapsed().as_secs_f64() * 1e3 / pairs.len() as f64;
    Ok(outcomes?
        .into_iter()
        .enumerate()
        .map(|(p, r)| output::PairOutput {
            file: file.to_path_buf(),
            pair: p,
            time_ms: ms,
            pose_from: args.pose.name(),
            robust: matches!(args.pose, PoseArg::Robust | PoseArg::Prefiltered).then_some(*robust),
            result: r,
        })
        .collect())
}

/// Every input in turn: a failed input is reported on stderr at once and the others go on.
/// Returns the results of those that succeeded and the failures.
fn infer_all(
    args: &InferArgs,
    k: Option<&(Intrinsics, Intrinsics)>,
    pruner: Option<&Pruner>,
    robust: &RobustOptions,
) -> (Vec<output::PairOutput>, Vec<output::Failure>) {
    let files = input_files(&args.inputs);
    let total = files.len();
    let terminal = !args.quiet && std::io::stderr().is_terminal();
    let counter = total > 1 && terminal;
    let (mut results, mut failures) = (Vec::new(), Vec::new());
    for (i, (file, listed)) in files.into_iter().enumerate() {
        if counter {
            eprint!("\r[{}/{total}] {}\x1b[K", i + 1, file.display());
        }
        match listed.and_then(|()| infer_file(&file, args, k, pruner, robust, terminal)) {
            Ok(r) => results.extend(r),
            Err(e) => {
                let message = one_line(&e);
                if counter {
                    eprint!("\r\x1b[K");
                }
                eprintln!("error: {message}");
                failures.push(output::Failure {
                    file,
                    error: message,
                });
            }
        }
    }
    if counter {
        eprintln!();
    }
    (results, failures)
}

/// One or more inputs failed; each was reported already (exit code 1).
#[derive(Debug)]
struct InputsFailed {
    failed: usize,
    total: usize,
}

impl std::fmt::Display for InputsFailed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} of {} inputs failed; the results of the others are complete",
            self.failed, self.total
        )
    }
}

impl std::error::Error for InputsFailed {}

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
    let robust = args.robust.options(args.seed)?;
    if args.no_network && args.pose != PoseArg::Robust {
        usage!(
            "--no-network estimates the pose robustly; it cannot be combined with --pose {}",
            args.pose.name()
        );
    }
    let k = intrinsics(args)?;
    let pruner = if args.no_network {
        None
    } else {
        Some(
            load(&args.model)?
                .epipolar_threshold(args.threshold)
                .pose(match args.pose {
                    PoseArg::Robust => PoseFrom::Robust(robust),
                    PoseArg::Prefiltered => PoseFrom::RobustPrefiltered(robust),
                    PoseArg::Evaluation => PoseFrom::Evaluation,
                    PoseArg::Inliers => PoseFrom::Inliers,
                })
                .build()?,
        )
    };
    let (results, failures) = infer_all(args, k.as_ref(), pruner.as_ref(), &robust);
    if !results.is_empty() || failures.is_empty() {
        if let Some(path) = &args.output {
            output::write(path, &results, &failures)?;
        }
        if args.json {
            println!("{}", output::to_json(&results, &failures)?);
        } else if !args.quiet {
            print!(
                "{}",
                output::summary(&results, pruner.as_ref().map(|p| p.weights()))
            );
        }
    }
    if failures.is_empty() {
        return Ok(());
    }
    let total = failures.len() + results.iter().filter(|r| r.pair == 0).count();
    Err(InputsFailed {
        failed: failures.len(),
        total,
    }
    .into())
}
