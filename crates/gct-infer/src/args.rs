//! The flag groups the subcommands share (the network, the robust stage, the cameras) and
//! what they build: the pruner, the robust options, the intrinsics.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use gctnet::geometry::{Intrinsics, RobustOptions, SprtPolicy, FUNDAMENTAL_THRESHOLD_PX};
use gctnet::io::read_npy;
use gctnet::{Backend, EpipolarModel, Precision, Pruner, PrunerBuilder, Weights};

/// Robust estimation's flags, shared by inference, `match` and `eval` (the seed is
/// each command's own).
#[derive(Args, Debug, Clone)]
pub(crate) struct RobustArgs {
    /// Robust estimation's inlier threshold on the Sampson error (camera-normalised
    /// units, compared squared, as OpenCV's findEssentialMat threshold).
    #[arg(long, value_name = "T", default_value_t = RobustOptions::default().sampson_threshold)]
    pub(crate) robust_threshold: f64,
    /// Robust estimation's confidence (stops sampling once reached).
    #[arg(long, value_name = "P", default_value_t = RobustOptions::default().confidence)]
    pub(crate) robust_confidence: f64,
    /// Robust estimation's smallest number of minimal samples.
    #[arg(long, value_name = "N", default_value_t = RobustOptions::default().min_iterations)]
    pub(crate) robust_min_iterations: usize,
    /// Robust estimation's largest number of minimal samples.
    #[arg(long, value_name = "N", default_value_t = RobustOptions::default().max_iterations)]
    pub(crate) robust_max_iterations: usize,
    /// The robust fundamental matrix's inlier threshold on the Sampson error, in pixels
    /// (--model fundamental; the other --robust-* flags apply to it as well).
    #[arg(long, value_name = "PX", default_value_t = FUNDAMENTAL_THRESHOLD_PX)]
    pub(crate) fundamental_threshold: f64,
    /// No local optimisation (Levenberg-Marquardt refits of new best models and of the
    /// winner): plain RANSAC with MSAC scoring.
    #[arg(long)]
    pub(crate) no_local_optimisation: bool,
    /// Which robust searches verify candidates with Wald's SPRT, which rejects most
    /// wrong models after a few dozen correspondences: guided ones (the network's order
    /// guides the sampling), always (the fastest), or never (every candidate scored on all
    /// correspondences; docs/geometry.md). Default: guided for the essential matrix,
    /// always for the fundamental matrix.
    #[arg(long, value_enum, value_name = "WHEN")]
    pub(crate) sprt: Option<SprtArg>,
    /// The least weight, in [0, 1], of a correspondence's term in the guided robust
    /// stage's score: each weighs `F + (1 - F) p`, `p` the network's inlier probability
    /// (docs/geometry.md). 1 ignores the network's probabilities (its order still guides
    /// the sampling).
    #[arg(long, value_name = "F", default_value_t = RobustOptions::default().prior_floor)]
    pub(crate) robust_prior_floor: f64,
}

/// `--model`: which epipolar geometry a pair is estimated as.
#[derive(Args, Debug, Clone)]
pub(crate) struct EpipolarArgs {
    /// essential: E from camera-normalised correspondences (the intrinsics are known);
    /// fundamental: F from pixels, then E = K2^T F K1 and the pose where intrinsics are
    /// given. Default: essential with intrinsics, fundamental without.
    #[arg(long = "model", value_enum, value_name = "MODEL")]
    pub(crate) model: Option<ModelArg>,
}

/// `--sprt`: [`SprtPolicy`]'s values.
#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum SprtArg {
    Guided,
    Always,
    Never,
}

impl From<SprtArg> for SprtPolicy {
    fn from(arg: SprtArg) -> Self {
        match arg {
            SprtArg::Guided => SprtPolicy::Guided,
            SprtArg::Always => SprtPolicy::Always,
            SprtArg::Never => SprtPolicy::Never,
        }
    }
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ModelArg {
    Essential,
    Fundamental,
}

impl EpipolarArgs {
    /// The model asked for, or the default for whether intrinsics are known.
    pub(crate) fn model(&self, intrinsics_known: bool) -> EpipolarModel {
        match self.model {
            Some(ModelArg::Essential) => EpipolarModel::Essential,
            Some(ModelArg::Fundamental) => EpipolarModel::Fundamental,
            None if intrinsics_known => EpipolarModel::Essential,
            None => EpipolarModel::Fundamental,
        }
    }
}

/// The two cameras' intrinsics, in pixels: `--k1`/`--k2` or `--intrinsics`.
#[derive(Args, Debug)]
pub(crate) struct CameraArgs {
    /// Intrinsics of image 1 as fx,fy,cx,cy (pixels).
    #[arg(
        long,
        value_name = "FX,FY,CX,CY",
        allow_hyphen_values = true,
        requires = "k2",
        conflicts_with = "intrinsics"
    )]
    pub(crate) k1: Option<String>,
    /// Intrinsics of image 2 as fx,fy,cx,cy.
    #[arg(
        long,
        value_name = "FX,FY,CX,CY",
        allow_hyphen_values = true,
        requires = "k1",
        conflicts_with = "intrinsics"
    )]
    pub(crate) k2: Option<String>,
    /// A .npy of shape [2, 3, 3]: K1 then K2.
    #[arg(long, value_name = "K1K2.npy")]
    pub(crate) intrinsics: Option<PathBuf>,
}

impl CameraArgs {
    /// K1 and K2 as given (`None`: no intrinsics flag), or a usage error naming the flag.
    pub(crate) fn given(&self) -> Result<Option<(Intrinsics, Intrinsics)>> {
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
    /// The robust options of the essential matrix with `seed`, or a usage error naming
    /// the flag at fault.
    pub(crate) fn options(&self, seed: u64) -> Result<RobustOptions> {
        self.with(
            RobustOptions::default(),
            "--robust-threshold",
            self.robust_threshold,
            seed,
        )
    }

    /// The robust options of the fundamental matrix (threshold in pixels) with `seed`.
    pub(crate) fn fundamental_options(&self, seed: u64) -> Result<RobustOptions> {
        self.with(
            RobustOptions::fundamental(),
            "--fundamental-threshold",
            self.fundamental_threshold,
            seed,
        )
    }

    fn with(
        &self,
        mut robust: RobustOptions,
        threshold_flag: &str,
        threshold: f64,
        seed: u64,
    ) -> Result<RobustOptions> {
        robust.sampson_threshold = threshold;
        robust.confidence = self.robust_confidence;
        robust.min_iterations = self.robust_min_iterations;
        robust.max_iterations = self.robust_max_iterations;
        robust.local_optimisation = !self.no_local_optimisation;
        if let Some(sprt) = self.sprt {
            robust.sprt = sprt.into();
        }
        robust.prior_floor = self.robust_prior_floor;
        robust.seed = seed;
        if !(robust.sampson_threshold > 0.0 && robust.sampson_threshold.is_finite()) {
            usage!(
                "{threshold_flag} must be a positive number, got {}",
                robust.sampson_threshold
            );
        }
        if !(robust.confidence > 0.0 && robust.confidence < 1.0) {
            usage!(
                "--robust-confidence must lie strictly between 0 and 1, got {}",
                robust.confidence
            );
        }
        if !(0.0..=1.0).contains(&robust.prior_floor) {
            usage!(
                "--robust-prior-floor must lie between 0 and 1, got {}",
                robust.prior_floor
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
pub(crate) struct ModelArgs {
    /// Converted weights (safetensors from convert/convert.py). Default: the bundled
    /// weights compiled into this binary (docs/data.md).
    #[arg(long, value_name = "FILE")]
    pub(crate) weights: Option<PathBuf>,
    /// Precision of the forward pass; f64 reproduces a float64 PyTorch run to ~1e-9.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    pub(crate) dtype: DtypeArg,
    /// Precision of the matrix products (f32 dtype, fused engine): bf16 rounds their
    /// operands to bf16 and accumulates in f32, on AMX where the CPU has it; bf16x3 splits
    /// each operand into two bf16 parts (three products). Their measured accuracy is in
    /// docs/performance.md.
    #[arg(long, value_enum, default_value_t = PrecisionArg::F32)]
    pub(crate) precision: PrecisionArg,
    /// Worker threads (matrix products and element-wise kernels). Default: all cores; more
    /// than the machine runs at once are capped to that, with a warning.
    #[arg(long, value_name = "N")]
    pub(crate) threads: Option<usize>,
    /// Which implementation runs the network: the fused CPU engine, or the graph in
    /// candle ops on --device (docs/backends.md).
    #[arg(long, value_enum, default_value_t = BackendArg::Fused)]
    pub(crate) backend: BackendArg,
    /// The candle backend's device: cpu, cuda, cuda:N or metal (CUDA and Metal need a
    /// build with `--features cuda` or `--features metal`).
    #[arg(long, value_name = "DEVICE", default_value = "cpu")]
    pub(crate) device: String,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum BackendArg {
    Fused,
    Candle,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum PrecisionArg {
    F32,
    Bf16,
    Bf16x3,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum DtypeArg {
    F32,
    F64,
}

/// Sizes the thread pool. More threads than the machine runs at once only contend (1000
/// threads on 2 cores took 40 s for a pair that takes 0.3 s), so a larger request is
/// capped with a warning.
pub(crate) fn set_threads(threads: Option<usize>) -> Result<()> {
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
pub(crate) fn load(model: &ModelArgs) -> Result<PrunerBuilder> {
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
    // Without AMX or AVX512-BF16 the bf16 products are an emulation: operands rounded to
    // bf16, products in f32. It gives bf16's values, never f32's speed
    // (docs/performance.md).
    if matches!(precision, Precision::Bf16 | Precision::Bf16x3)
        && gctnet::model::Bf16Kernel::best() == gctnet::model::Bf16Kernel::Emulated
    {
        eprintln!(
            "warning: this CPU has neither AMX nor AVX512-BF16: --precision {precision} runs as an emulation (bf16 rounding, f32 products), slower than --precision f32 and less accurate"
        );
    }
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
