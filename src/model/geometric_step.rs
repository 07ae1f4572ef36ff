//! What follows the network in either backend, on the host in f64 (docs/architecture.md,
//! "Weighted eight-point" and "Symmetric epipolar distance"): the weighted eight-point
//! step on the survivors of both DS blocks, and the full-size verification of every input
//! correspondence against the estimated E.

use candle_core::{DType, Result as CandleResult, Tensor};
use nalgebra::Matrix3;

use super::output::{DsOutput, ForwardOutput};
use super::trace::Trace;
use crate::error::{Error, GeometryStage, Result};
use crate::geometry::{self, Correspondence};

/// What follows the network in either backend, on the host in f64: the eight-point step
/// from the survivors' coordinates and `w2`, and the verification of every correspondence
/// of `x` (a host tensor), recorded under the golden names when `trace` records.
pub(crate) fn geometric_step(
    x: &Tensor,
    s0: DsOutput,
    s1: DsOutput,
    w2: Tensor,
    trace: &Trace,
) -> Result<ForwardOutput> {
    let essential = essential_per_pair(&s1.x_kept, &w2)?;
    trace.mark("eight_point");
    let epipolar_distance = verify(x, &essential)?;
    trace.mark("verify");
    if trace.is_on() {
        record_eight_point(&s1.x_kept, &w2, trace)?;
        // E and ed are recorded where every pair has them (the goldens always do).
        let all: Option<Vec<Matrix3<f64>>> = essential.iter().copied().collect();
        let ed: Option<Vec<Vec<f64>>> = epipolar_distance.iter().cloned().collect();
        if let (Some(all), Some(ed)) = (all, ed) {
            let flat: Vec<f64> = all.iter().flat_map(row_major).collect();
            trace.record("E", &Tensor::from_vec(flat, (all.len(), 9), x.device())?);
            let n = x.dim(1)?;
            trace.record(
                "ed",
                &Tensor::from_vec(ed.concat(), (all.len(), n), x.device())?,
            );
        }
    }
    Ok(ForwardOutput {
        logits: vec![s0.w0, s0.w1, s1.w0, s1.w1],
        keep: vec![s0.keep, s1.keep],
        sample: vec![s0.sample, s1.sample],
        w2: Some(w2),
        essential,
        epipolar_distance,
        stage_essential: Vec::new(),
    })
}

/// The weighted eight-point step of each pair, from the survivors' coordinates
/// `[B, N2, 4]` and the head's logits `[B, 2, N2]`, solved in f64. A pair whose
/// weights are all zero is an error here; [`ForwardOutput::essential`] holds `None`
/// for it instead.
pub fn essential(x_kept: &Tensor, w2: &Tensor) -> Result<Vec<Matrix3<f64>>> {
    essential_per_pair(x_kept, w2)?
        .into_iter()
        .enumerate()
        .map(|(pair, e)| {
            e.ok_or_else(|| Error::Geometry {
                pair,
                stage: GeometryStage::EightPoint,
                source: geometry::GeometryError::AllWeightsZero {
                    count: x_kept.dim(1).unwrap_or(0),
                },
            })
        })
        .collect()
}

/// [`essential`] with `None` for each pair whose weights are all zero (the
/// head rejected every survivor): that pair has no network E, while its logits, and
/// so a robust estimate guided by them, are still defined. Any other failure is an
/// error naming the pair.
fn essential_per_pair(x_kept: &Tensor, w2: &Tensor) -> Result<Vec<Option<Matrix3<f64>>>> {
    let corr = rows4(x_kept)?;
    let logits = w2.to_dtype(DType::F64)?.to_vec3::<f64>()?;
    corr.iter()
        .zip(&logits)
        .enumerate()
        .map(|(pair, (c, l))| {
            let l: Vec<[f64; 2]> = l[0].iter().zip(&l[1]).map(|(&a, &b)| [a, b]).collect();
            match geometry::eight_point_from_logits(c, &l) {
                Ok(e) => Ok(Some(e)),
                Err(geometry::GeometryError::AllWeightsZero { .. }) => Ok(None),
                Err(source) => Err(Error::Geometry {
                    pair,
                    stage: GeometryStage::EightPoint,
                    source,
                }),
            }
        })
        .collect()
}

/// Records the eight-point step's weights `[B, N2]` and systems `[B, 9, 9]`.
fn record_eight_point(x_kept: &Tensor, w2: &Tensor, trace: &Trace) -> Result<()> {
    let corr = rows4(x_kept)?;
    let (mut weights, mut systems) = (Vec::new(), Vec::new());
    for (c, l) in corr.iter().zip(w2.to_dtype(DType::F64)?.to_vec3::<f64>()?) {
        let l: Vec<[f64; 2]> = l[0].iter().zip(&l[1]).map(|(&a, &b)| [a, b]).collect();
        let w = geometry::network_weights(&l);
        // nalgebra is column-major; A is symmetric, so either order is row-major.
        systems.extend(geometry::eight_point_system(c, &w).iter().copied());
        weights.extend(w);
    }
    let (b, n2) = (corr.len(), corr.first().map_or(0, Vec::len));
    trace.record(
        "eight_point.weights",
        &Tensor::from_vec(weights, (b, n2), x_kept.device())?,
    );
    trace.record(
        "eight_point.A",
        &Tensor::from_vec(systems, (b, 9, 9), x_kept.device())?,
    );
    Ok(())
}

/// The full-size verification: symmetric epipolar distance of every correspondence of
/// `x [B, N, 4]` to its pair's E (`None` where the pair has none).
pub fn verify(x: &Tensor, essential: &[Option<Matrix3<f64>>]) -> Result<Vec<Option<Vec<f64>>>> {
    Ok(rows4(x)?
        .iter()
        .zip(essential)
        .map(|(c, e)| {
            e.as_ref()
                .map(|e| geometry::symmetric_epipolar_distance(c, e))
        })
        .collect())
}

/// `[B, N, 4 + S]` -> per pair, its correspondences (the first four columns) in f64.
pub(crate) fn rows4(x: &Tensor) -> CandleResult<Vec<Vec<Correspondence>>> {
    let v = x.to_dtype(DType::F64)?.to_vec3::<f64>()?;
    Ok(v.into_iter()
        .map(|pair| pair.into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect())
        .collect())
}

fn row_major(e: &Matrix3<f64>) -> impl Iterator<Item = f64> + '_ {
    (0..3).flat_map(move |i| (0..3).map(move |j| e[(i, j)]))
}

/// One OANet stage's geometry for one pair, on the host in f64 (docs/oanet.md, "Weighted
/// eight-point" and "Residual"): the weights `relu(tanh(logits))`, their system `A`, E
/// from it, and the residual of every correspondence.
pub(crate) struct OaNetStep {
    /// `relu(tanh(logits))`, `[N]`.
    pub weights: Vec<f64>,
    /// `A = X^T (w X)`.
    pub system: nalgebra::SMatrix<f64, 9, 9>,
    /// The eigenvector of A's smallest eigenvalue (unit norm); the next stage's residual
    /// is measured against it even where every weight is zero, as OANet computes it.
    pub essential: Matrix3<f64>,
    /// Whether any weight is non-zero: without one the stage has no E of its own.
    pub any_weight: bool,
    /// The symmetric epipolar distance of every correspondence to `essential`.
    pub residual: Vec<f64>,
}

impl OaNetStep {
    /// The stage's E as the outputs report it: `None` where every weight is zero.
    pub fn reported(&self) -> Option<Matrix3<f64>> {
        self.any_weight.then_some(self.essential)
    }
}

/// [`OaNetStep`] of pair `pair`'s correspondences `corr` and one stage's `logits`.
pub(crate) fn oanet_step(
    corr: &[Correspondence],
    logits: &[f64],
    pair: usize,
) -> Result<OaNetStep> {
    let weights: Vec<f64> = logits.iter().map(|&z| z.tanh().max(0.0)).collect();
    let system = geometry::eight_point_system(corr, &weights);
    let essential =
        geometry::solve_eight_point_system(&system).map_err(|source| Error::Geometry {
            pair,
            stage: GeometryStage::EightPoint,
            source,
        })?;
    let residual = geometry::symmetric_epipolar_distance(corr, &essential);
    Ok(OaNetStep {
        any_weight: weights.iter().any(|&w| w > 0.0),
        weights,
        system,
        essential,
        residual,
    })
}

/// Records one OANet stage's geometry of every pair under the golden names
/// (`eight_point.weights [B, N]`, `eight_point.A [B, 9, 9]`, `E [B, 9]`, `residual
/// [B, N]`), in the trace's scope.
pub(crate) fn record_oanet_steps(steps: &[&OaNetStep], trace: &Trace) -> Result<()> {
    if !trace.is_on() {
        return Ok(());
    }
    let (b, n) = (steps.len(), steps.first().map_or(0, |s| s.weights.len()));
    let cpu = &candle_core::Device::Cpu;
    let flat =
        |f: &dyn Fn(&OaNetStep) -> Vec<f64>| steps.iter().flat_map(|s| f(s)).collect::<Vec<f64>>();
    trace.record(
        "eight_point.weights",
        &Tensor::from_vec(flat(&|s| s.weights.clone()), (b, n), cpu)?,
    );
    // nalgebra is column-major; A is symmetric, so either order is row-major.
    trace.record(
        "eight_point.A",
        &Tensor::from_vec(
            flat(&|s| s.system.iter().copied().collect()),
            (b, 9, 9),
            cpu,
        )?,
    );
    trace.record(
        "E",
        &Tensor::from_vec(flat(&|s| row_major(&s.essential).collect()), (b, 9), cpu)?,
    );
    trace.record(
        "residual",
        &Tensor::from_vec(flat(&|s| s.residual.clone()), (b, n), cpu)?,
    );
    Ok(())
}

/// Records the input under the golden names: `xs [B, 1, N, 4]` and, with side channels,
/// `sides [B, N, S]`.
pub(crate) fn record_oanet_input(x: &Tensor, trace: &Trace) -> CandleResult<()> {
    if trace.is_on() {
        let (b, n, width) = x.dims3()?;
        let x = x.to_dtype(DType::F64)?;
        trace.record("xs", &x.narrow(2, 0, 4)?.reshape((b, 1, n, 4))?);
        if width > 4 {
            trace.record("sides", &x.narrow(2, 4, width - 4)?.contiguous()?);
        }
    }
    Ok(())
}

/// The [`ForwardOutput`] of every pair's stages (`[pair][stage]`), as both backends
/// assemble it: each stage's logits `[B, N]`, the last stage's E and residual as the
/// outputs, the earlier stages' E beside them.
pub(crate) fn oanet_stage_outputs(
    pairs: Vec<Vec<(Vec<f64>, OaNetStep)>>,
    dtype: DType,
) -> Result<ForwardOutput> {
    let device = &candle_core::Device::Cpu;
    let (b, stages) = (pairs.len(), pairs.first().map_or(0, Vec::len));
    let n = pairs
        .first()
        .and_then(|p| p.first())
        .map_or(0, |(l, _)| l.len());
    let logits = (0..stages)
        .map(|s| {
            let flat: Vec<f64> = pairs.iter().flat_map(|p| p[s].0.iter().copied()).collect();
            Tensor::from_vec(flat, (b, n), device)?.to_dtype(dtype)
        })
        .collect::<CandleResult<Vec<_>>>()?;
    let reported = |s: usize| -> Vec<_> { pairs.iter().map(|p| p[s].1.reported()).collect() };
    let last = stages.saturating_sub(1);
    let essential = reported(last);
    let epipolar_distance = pairs
        .iter()
        .map(|p| p[last].1.reported().map(|_| p[last].1.residual.clone()))
        .collect();
    Ok(ForwardOutput {
        logits,
        keep: Vec::new(),
        sample: Vec::new(),
        w2: None,
        essential,
        epipolar_distance,
        stage_essential: (0..last).map(reported).collect(),
    })
}
