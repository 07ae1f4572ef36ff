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
        logits: [s0.w0, s0.w1, s1.w0, s1.w1],
        keep: [s0.keep, s1.keep],
        sample: [s0.sample, s1.sample],
        w2,
        essential,
        epipolar_distance,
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

/// `[B, N, 4]` -> per pair, its correspondences in f64.
fn rows4(x: &Tensor) -> CandleResult<Vec<Vec<Correspondence>>> {
    let v = x.to_dtype(DType::F64)?.to_vec3::<f64>()?;
    Ok(v.into_iter()
        .map(|pair| pair.into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect())
        .collect())
}

fn row_major(e: &Matrix3<f64>) -> impl Iterator<Item = f64> + '_ {
    (0..3).flat_map(move |i| (0..3).map(move |j| e[(i, j)]))
}
