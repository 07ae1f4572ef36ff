//! The default command: `.npy` files of correspondences in, decisions, E and the pose
//! out.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use gctnet::geometry::{
    robust_essential, robust_fundamental, Correspondence, Guidance, Intrinsics, RobustOptions,
};
use gctnet::io::read_correspondences_with_sides;
use gctnet::{EpipolarModel, FundamentalOutcome, InputError, PoseFrom, Pruner};

use crate::args::{load, CameraArgs, EpipolarArgs, ModelArgs, RobustArgs};
use crate::{one_line, output, progress};

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum PoseArg {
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
    pub(crate) fn name(self) -> &'static str {
        match self {
            PoseArg::Robust => "robust",
            PoseArg::Prefiltered => "prefiltered",
            PoseArg::Evaluation => "evaluation",
            PoseArg::Inliers => "inliers",
        }
    }
}

#[derive(Args, Debug)]
pub(crate) struct InferArgs {
    /// .npy files of shape [N, 4] or [B, N, 4] (f32 or f64, rows x1, y1, x2, y2; a
    /// checkpoint with S side channels reads [.., 4 + S], those after the coordinates), or
    /// directories of them.
    #[arg(value_name = "PAIRS", required = true)]
    pub(crate) inputs: Vec<PathBuf>,
    #[command(flatten)]
    pub(crate) model: ModelArgs,
    /// Inputs are pixel coordinates: normalised with --k1/--k2 or --intrinsics, or,
    /// without them, the fundamental matrix of uncalibrated images (--model).
    #[arg(long)]
    pub(crate) pixels: bool,
    #[command(flatten)]
    pub(crate) cameras: CameraArgs,
    #[command(flatten)]
    pub(crate) epipolar: EpipolarArgs,
    /// Inlier threshold on the symmetric epipolar distance.
    #[arg(long, default_value_t = 1e-4, allow_negative_numbers = true)]
    pub(crate) threshold: f64,
    /// How the essential matrix and pose are estimated.
    #[arg(long, value_enum, default_value_t = PoseArg::Robust)]
    pub(crate) pose: PoseArg,
    #[command(flatten)]
    pub(crate) robust: RobustArgs,
    /// Seed of robust estimation's sampler (the same seed gives the same output).
    #[arg(long, default_value_t = RobustOptions::default().seed)]
    pub(crate) seed: u64,
    /// Skip the network: robust estimation alone on the raw correspondences.
    #[arg(long)]
    pub(crate) no_network: bool,
    /// Write every result to a .json or .npz file (fields: below with --help).
    #[arg(long, short, value_name = "FILE")]
    pub(crate) output: Option<PathBuf>,
    /// Print machine-readable JSON on stdout instead of the summary.
    #[arg(long)]
    pub(crate) json: bool,
    /// No summary and no progress on the terminal.
    #[arg(long, short)]
    pub(crate) quiet: bool,
}

/// The intrinsics given and the model they and `--model` ask for, or a usage error.
pub(crate) fn intrinsics(
    args: &InferArgs,
) -> Result<(Option<(Intrinsics, Intrinsics)>, EpipolarModel)> {
    let given = args.cameras.given()?;
    let model = args.epipolar.model(given.is_some() || !args.pixels);
    match (args.pixels, given, model) {
        (false, Some(_), _) => {
            usage!("--k1/--k2 and --intrinsics apply to pixel coordinates: add --pixels")
        }
        (false, None, EpipolarModel::Fundamental) => {
            usage!("--model fundamental estimates F from pixel coordinates: add --pixels")
        }
        (true, None, EpipolarModel::Essential) => usage!(
            "--pixels --model essential needs --k1 and --k2, or --intrinsics K1K2.npy \
             (without them: --model fundamental)"
        ),
        (_, k, model) => Ok((k, model)),
    }
}

/// The intrinsics a pair of pixel correspondences is taken with in F mode: the given
/// ones, or guessed per image from the points' extent (the image is at least as large as
/// the farthest point), with whether they were guessed.
fn fundamental_intrinsics(
    px: &[Correspondence],
    given: Option<&(Intrinsics, Intrinsics)>,
) -> ((Intrinsics, Intrinsics), bool) {
    if let Some(k) = given {
        return (*k, false);
    }
    let image =
        |offset: usize| Intrinsics::guess_for_points(px.iter().map(|p| [p[offset], p[offset + 1]]));
    ((image(0), image(2)), true)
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

/// The fundamental matrix of each pixel pair of a file, with the network or without.
fn fundamental_outcomes(
    file: &Path,
    pairs: &[Vec<Correspondence>],
    given: Option<&(Intrinsics, Intrinsics)>,
    pruner: Option<&Pruner>,
    robust: &RobustOptions,
) -> Result<Vec<(output::Outcome, bool)>> {
    pairs
        .iter()
        .enumerate()
        .map(|(p, px)| {
            let ((k1, k2), guessed) = fundamental_intrinsics(px, given);
            let context = || format!("{} pair {p}", file.display());
            let outcome = match pruner {
                Some(pruner) => output::Outcome::Network(Box::new(
                    pruner
                        .prune_fundamental(px, &k1, &k2, None)
                        .with_context(context)?,
                )),
                None => {
                    let estimate = robust_fundamental(px, Guidance::default(), robust)
                        .with_context(context)?;
                    output::Outcome::FundamentalOnly(Box::new(
                        FundamentalOutcome::new(estimate, px, &k1, &k2).with_context(context)?,
                    ))
                }
            };
            Ok((outcome, guessed))
        })
        .collect()
}

/// Reads, normalises and prunes one input file.
fn infer_file(
    file: &Path,
    args: &InferArgs,
    (k, model): (Option<&(Intrinsics, Intrinsics)>, EpipolarModel),
    pruner: Option<&Pruner>,
    robust: &RobustOptions,
    show_progress: bool,
) -> Result<Vec<output::PairOutput>> {
    // A checkpoint with side channels (OANet's ratio test and mutual check) reads them
    // as the columns after each row's coordinates.
    let side_channels = pruner.map_or(0, |p| p.network().architecture().side_channels());
    let (mut pairs, sides): (Vec<_>, Vec<_>) =
        read_correspondences_with_sides(file, side_channels)?
            .into_iter()
            .unzip();
    let sides = if side_channels == 0 {
        Vec::new()
    } else {
        sides
    };
    if model == EpipolarModel::Fundamental {
        let start = Instant::now();
        let outcomes = fundamental_outcomes(file, &pairs, k, pruner, robust)?;
        let ms = start.elapsed().as_secs_f64() * 1e3 / pairs.len() as f64;
        return Ok(outcomes
            .into_iter()
            .enumerate()
            .map(|(p, (r, guessed))| output::PairOutput {
                file: file.to_path_buf(),
                pair: p,
                time_ms: ms,
                pose_from: "fundamental",
                robust: Some(*robust),
                guessed_intrinsics: guessed,
                result: r,
            })
            .collect());
    }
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
            .prune_batch_with_sides(&pairs, &sides)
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
                robust_essential(corr, Guidance::default(), robust)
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
            guessed_intrinsics: false,
            result: r,
        })
        .collect())
}

/// Every input in turn: a failed input is reported on stderr at once and the others go on.
/// Returns the results of those that succeeded and the failures.
fn infer_all(
    args: &InferArgs,
    k: (Option<&(Intrinsics, Intrinsics)>, EpipolarModel),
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
pub(crate) struct InputsFailed {
    pub(crate) failed: usize,
    pub(crate) total: usize,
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

/// Runs the default command.
pub(crate) fn run(args: &InferArgs) -> Result<()> {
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
    let (k, model) = intrinsics(args)?;
    if model == EpipolarModel::Fundamental && args.pose != PoseArg::Robust {
        usage!(
            "--model fundamental estimates F robustly; it cannot be combined with --pose {}",
            args.pose.name()
        );
    }
    let essential_robust = args.robust.options(args.seed)?;
    let fundamental_robust = args.robust.fundamental_options(args.seed)?;
    // The settings of the model estimated, as the outputs report them.
    let robust = match model {
        EpipolarModel::Fundamental => fundamental_robust,
        _ => essential_robust,
    };
    if args.no_network && args.pose != PoseArg::Robust {
        usage!(
            "--no-network estimates the pose robustly; it cannot be combined with --pose {}",
            args.pose.name()
        );
    }
    let pruner = if args.no_network {
        None
    } else {
        Some(
            load(&args.model)?
                .epipolar_threshold(args.threshold)
                .pose(match args.pose {
                    PoseArg::Robust => PoseFrom::Robust(essential_robust),
                    PoseArg::Prefiltered => PoseFrom::RobustPrefiltered(essential_robust),
                    PoseArg::Evaluation => PoseFrom::Evaluation,
                    PoseArg::Inliers => PoseFrom::Inliers,
                })
                .fundamental_options(fundamental_robust)
                .build()?,
        )
    };
    let (results, failures) = infer_all(args, (k.as_ref(), model), pruner.as_ref(), &robust);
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
