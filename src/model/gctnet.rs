//! GCT-Net, the top level (docs/architecture.md, "GCT-Net (top level)"): two DS blocks, each halving the
//! correspondences, a 2-channel head on the survivors, the weighted eight-point step, and
//! the full-size verification (symmetric epipolar distance of every input correspondence
//! to the estimated E).

use candle_core::{DType, Result as CandleResult, Tensor};
use candle_nn::VarBuilder;
use nalgebra::Matrix3;

use super::cpu::{self, Bf16Kernel, Mat, Real, Terms};
use super::ds_block::{DsBlock, DsOutput, DsPair};
use super::nn::{dispatch, Conv1x1};
use super::{Config, Trace};
use crate::error::{Error, GeometryStage, InputError, Result};
use crate::geometry::{self, Correspondence};

/// The largest coordinate magnitude accepted as camera-normalised. A normalised
/// coordinate is the tangent of the angle between a ray and the optical axis
/// (`(u - cx) / fx`), so `|x| > 100` means a ray 89.4 degrees off the axis: a field of view
/// of about 179 degrees, which no pinhole camera images. Pixel coordinates exceed it for
/// every point more than 100 pixels from the image origin, so a pixel-coordinate input of
/// any image wider than about 100 pixels is caught.
pub const PIXEL_LIKE_MAGNITUDE: f64 = 100.0;

/// The distinct points each image needs: the eight-point step determines E from 8
/// correspondences in general position (docs/architecture.md, "Weighted eight-point").
pub const MIN_DISTINCT_POINTS: usize = 8;

/// Why one pair's rows (`x1, y1, x2, y2`, flat) determine no essential matrix, if they do
/// not: fewer than [`MIN_DISTINCT_POINTS`] distinct points in an image, or all points of an
/// image on one line. For points `x1` on a line `l` (`l^T x1 = 0`), `E + a l^T` satisfies
/// `x2^T E x1 = 0` for every `a`, so E is not determined; a coordinate that never varies is
/// the axis-aligned case. Collinear means the centred second-moment matrix is singular to
/// within 1e-12 of its squared trace (a spread across the line below ~1e-6 of the spread
/// along it).
pub fn degeneracy(rows: &[f64]) -> Option<String> {
    for (image, offset) in [(1, 0), (2, 2)] {
        let points = rows.chunks_exact(4).map(|r| [r[offset], r[offset + 1]]);
        let mut distinct: Vec<[f64; 2]> = Vec::with_capacity(MIN_DISTINCT_POINTS);
        for p in points.clone() {
            if !distinct.contains(&p) {
                distinct.push(p);
                if distinct.len() == MIN_DISTINCT_POINTS {
                    break;
                }
            }
        }
        if distinct.len() == 1 {
            let [x, y] = distinct[0];
            return Some(format!(
                "every point of image {image} is the same point ({x}, {y})"
            ));
        }
        if distinct.len() < MIN_DISTINCT_POINTS {
            return Some(format!(
                "only {} distinct points in image {image}; the eight-point step needs {MIN_DISTINCT_POINTS}",
                distinct.len()
            ));
        }
        let n = (rows.len() / 4) as f64;
        let (mx, my) = points
            .clone()
            .fold((0.0, 0.0), |(a, b), [x, y]| (a + x / n, b + y / n));
        let (sxx, syy, sxy) = points.fold((0.0, 0.0, 0.0), |(a, b, c), [x, y]| {
            let (dx, dy) = (x - mx, y - my);
            (a + dx * dx, b + dy * dy, c + dx * dy)
        });
        let trace = sxx + syy;
        if sxx * syy - sxy * sxy <= 1e-12 * trace * trace {
            return Some(format!(
                "the points of image {image} lie on one line, which leaves E undetermined"
            ));
        }
    }
    None
}

/// Everything one forward pass computes, for a batch of `B` pairs of `N` correspondences.
#[derive(Debug, Clone)]
pub struct ForwardOutput {
    /// The four stage logits `[w0, w1]` of `ds_0` (`[B, N]`, input order) and of `ds_1`
    /// (`[B, N1]`, in the order of `keep[0]`).
    pub logits: [Tensor; 4],
    /// Kept indices of each DS block: `u32 [B, N1]` into the input, `u32 [B, N2]` into
    /// `ds_0`'s kept set, each by descending `w1`.
    pub keep: [Tensor; 2],
    /// GCGT's guiding samples of each DS block (top `sample_rate` by `w0`).
    pub sample: [Tensor; 2],
    /// The eight-point head's logits, `[B, 2, N2]`.
    pub w2: Tensor,
    /// The essential matrix of each pair, unit Frobenius norm (its sign is arbitrary);
    /// `None` where the eight-point step had no non-zero weight.
    pub essential: Vec<Option<Matrix3<f64>>>,
    /// Symmetric epipolar distance of every input correspondence to its pair's E, `[B][N]`
    /// (`None` where the pair has no E).
    pub epipolar_distance: Vec<Option<Vec<f64>>>,
}

#[derive(Debug, Clone)]
/// The whole network.
pub struct GctNet {
    /// The first DS block (4 input channels).
    pub ds_0: DsBlock,
    /// The second DS block (6 input channels).
    pub ds_1: DsBlock,
    /// The eight-point head, conv C -> 2 (mask and weight logits).
    pub linear: Conv1x1,
    config: Config,
    dtype: DType,
    bf16: Option<(Bf16Kernel, Terms)>,
}

impl GctNet {
    /// Builds the network from a [`VarBuilder`] rooted at the checkpoint's top level; it
    /// computes in the builder's dtype (F32 or F64).
    pub fn new(vb: VarBuilder, config: &Config) -> CandleResult<Self> {
        Ok(Self {
            ds_0: DsBlock::new(vb.pp("ds_0"), config, config.input_channels[0])?,
            ds_1: DsBlock::new(vb.pp("ds_1"), config, config.input_channels[1])?,
            linear: Conv1x1::new(vb.pp("linear"), config.channels, 2)?,
            config: config.clone(),
            dtype: vb.dtype(),
            bf16: None,
        })
    }

    /// [`GctNet::new`] with the matrix products of the convolutions and linear layers in
    /// bf16 (operands split into `terms` bf16 products, f32 accumulation) on `kernel`;
    /// everything else (norms, softmax, kNN distances, the eight-point step) stays f32,
    /// and with one term so do each DS block's embedding and first ResNet stack.
    /// The builder must be F32. Measured accuracy: bench/README.md, "bf16 matrix
    /// products".
    pub fn with_bf16_products(
        vb: VarBuilder,
        config: &Config,
        kernel: Bf16Kernel,
        terms: Terms,
    ) -> CandleResult<Self> {
        if vb.dtype() != DType::F32 {
            candle_core::bail!("bf16 products need an F32 network, not {:?}", vb.dtype());
        }
        let bf16 = Some((kernel, terms));
        let mut net = cpu::with_bf16_weights(bf16, || Self::new(vb, config))?;
        net.bf16 = bf16;
        Ok(net)
    }

    /// The kernel and terms of the bf16 matrix products, when the network was built with
    /// them.
    pub fn bf16_products(&self) -> Option<(Bf16Kernel, Terms)> {
        self.bf16
    }

    /// The architecture configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The dtype the network computes in.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Checks `x [B, N, 4]`: at least one pair, float, enough points, all finite and
    /// (when computing in f32) within f32's range, camera-normalised in magnitude
    /// ([`PIXEL_LIKE_MAGNITUDE`]), and not degenerate ([`degeneracy`]).
    pub fn validate_input(&self, x: &Tensor) -> Result<()> {
        validate_input(&self.config, self.dtype, x)
    }

    /// The forward pass on `x [B, N, 4]` (rows `x1, y1, x2, y2`, camera-normalised).
    pub fn forward(&self, x: &Tensor, trace: &Trace) -> Result<ForwardOutput> {
        self.validate_input(x)?;
        let x = x.to_dtype(self.dtype)?;
        trace.record("x", &x);
        let (s0, s1, w2) = dispatch!(self.dtype, T => self.forward_pairs::<T>(&x, trace))?;
        geometric_step(&x, s0, s1, w2, trace)
    }

    /// Both DS blocks and the head, pair by pair.
    fn forward_pairs<T: Real>(
        &self,
        x: &Tensor,
        trace: &Trace,
    ) -> CandleResult<(DsOutput, DsOutput, Tensor)> {
        let xs = cpu::mats::<T>(x)?;
        let pairs = trace.per_pair_par(xs.len(), |p, tr| {
            let s0 = self.ds_0.run(&xs[p], &tr.scope("ds_0"))?;
            let x1 = second_input_pair(&s0.x_kept, &s0.w0_kept, &s0.w1_kept);
            tr.record_mat("ds_1.input", &x1)?;
            let s1 = self.ds_1.run(&x1, &tr.scope("ds_1"))?;
            tr.record_mat("ds_1.x_ds", &s1.x_kept)?;
            let w2 = self.linear.run(s1.features_kept.view());
            tr.record_mat("w2", &w2)?;
            Ok((s0, s1, w2))
        })?;
        let (mut p0, mut p1, mut w2) = (Vec::new(), Vec::new(), Vec::new());
        for (a, b, w) in pairs {
            p0.push(a);
            p1.push(b);
            w2.push(w);
        }
        Ok((DsPair::stack(&p0)?, DsPair::stack(&p1)?, cpu::stack(&w2)?))
    }

    /// `ds_1`'s input `[B, N1, 6]`: the kept coordinates and `relu(tanh(.))` of the kept
    /// `w0` and `w1`, pair by pair as the forward pass computes it.
    pub fn second_input(
        x_kept: &Tensor,
        w0_kept: &Tensor,
        w1_kept: &Tensor,
    ) -> CandleResult<Tensor> {
        dispatch!(x_kept.dtype(), T => {
            let xs = cpu::mats::<T>(x_kept)?;
            let rows = |w: &Tensor| w.to_dtype(<T as candle_core::WithDType>::DTYPE)?.to_vec2::<T>();
            let (w0, w1) = (rows(w0_kept)?, rows(w1_kept)?);
            if w0.len() != xs.len() || w1.len() != xs.len() {
                candle_core::bail!("second input: batch sizes differ");
            }
            let out: Vec<Mat<T>> = (0..xs.len())
                .map(|p| second_input_pair(&xs[p], &w0[p], &w1[p]))
                .collect();
            cpu::stack(&out)
        })
    }

    /// The weighted eight-point step of each pair, from the survivors' coordinates
    /// `[B, N2, 4]` and the head's logits `[B, 2, N2]`, solved in f64. A pair whose
    /// weights are all zero is an error here; [`ForwardOutput::essential`] holds `None`
    /// for it instead.
    pub fn essential(x_kept: &Tensor, w2: &Tensor) -> Result<Vec<Matrix3<f64>>> {
        Self::essential_per_pair(x_kept, w2)?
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

    /// [`GctNet::essential`] with `None` for each pair whose weights are all zero (the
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
}

/// Checks a network input `x [B, N, 4]` against `config`: float, enough points, all
/// finite.
pub(crate) fn validate_input(config: &Config, dtype: DType, x: &Tensor) -> Result<()> {
    let dims = x.dims();
    if dims.len() != 3 || dims[2] != 4 {
        return Err(InputError::BadShape(dims.to_vec()).into());
    }
    if dims[0] == 0 {
        return Err(InputError::EmptyBatch.into());
    }
    if !matches!(x.dtype(), DType::F32 | DType::F64) {
        return Err(InputError::BadDtype(format!("{:?}", x.dtype())).into());
    }
    let min = config.min_points();
    if dims[1] < min {
        return Err(InputError::TooFewPoints { got: dims[1], min }.into());
    }
    let values = x.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let per_pair = dims[1] * 4;
    let at = |i: usize| (i / per_pair, (i % per_pair) / 4, values[i]);
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        let (pair, index, value) = at(i);
        return Err(InputError::NonFinite { pair, index, value }.into());
    }
    if dtype == DType::F32 {
        if let Some(i) = values.iter().position(|v| v.abs() > f32::MAX as f64) {
            let (pair, index, value) = at(i);
            return Err(InputError::OutOfF32Range { pair, index, value }.into());
        }
    }
    for (pair, rows) in values.chunks_exact(per_pair).enumerate() {
        let (i, value) = rows
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .map(|(i, v)| (i, *v))
            .unwrap_or((0, 0.0));
        if value.abs() > PIXEL_LIKE_MAGNITUDE {
            return Err(InputError::NotNormalised {
                pair,
                index: i / 4,
                value,
            }
            .into());
        }
        if let Some(reason) = degeneracy(rows) {
            return Err(InputError::Degenerate { pair, reason }.into());
        }
    }
    Ok(())
}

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
    let essential = GctNet::essential_per_pair(&s1.x_kept, &w2)?;
    trace.mark("eight_point");
    let epipolar_distance = GctNet::verify(x, &essential)?;
    trace.mark("verify");
    if trace.is_on() {
        GctNet::record_eight_point(&s1.x_kept, &w2, trace)?;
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

/// One pair's `ds_1` input `[N1, 6]` from the kept coordinates `[N1, 4]` and the kept
/// `w0`, `w1`.
fn second_input_pair<T: Real>(x_kept: &Mat<T>, w0_kept: &[T], w1_kept: &[T]) -> Mat<T> {
    let squash = |w: T| w.tanh().maxv(T::zero());
    let data = (0..x_kept.rows)
        .flat_map(|r| {
            let x = x_kept.row(r);
            [
                x[0],
                x[1],
                x[2],
                x[3],
                squash(w0_kept[r]),
                squash(w1_kept[r]),
            ]
        })
        .collect();
    Mat::from_vec(x_kept.rows, 6, data)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Weights;

    fn fixture_net() -> GctNet {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/testdata/fixture/gctnet-random.safetensors"
        );
        let weights = Weights::open(path).expect("fixture");
        let cfg = weights.config().clone();
        weights
            .build(DType::F32, |vb| GctNet::new(vb, &cfg))
            .expect("net")
    }

    /// A batch without a trace runs its pairs in parallel; with a trace, one by one. Each
    /// pair must come out bit for bit the same either way, and the same as alone.
    #[test]
    fn parallel_pairs_match_serial_and_single() {
        let net = fixture_net();
        let (b, n) = (3, 300);
        let mut state = 7u64;
        let x: Vec<f32> = (0..b * n * 4)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect();
        let x = Tensor::from_vec(x, (b, n, 4), &candle_core::Device::Cpu).expect("x");
        let vals = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let par = net.forward(&x, &Trace::off()).expect("parallel");
        let ser = net.forward(&x, &Trace::recording()).expect("serial");
        for (p, s) in par.logits.iter().zip(&ser.logits) {
            assert_eq!(vals(p), vals(s));
        }
        assert_eq!(par.essential, ser.essential);
        let one = net
            .forward(&x.narrow(0, 1, 1).expect("pair"), &Trace::off())
            .expect("single");
        assert_eq!(vals(&one.w2), vals(&par.w2.narrow(0, 1, 1).unwrap()));
        assert_eq!(one.essential[0], par.essential[1]);
    }

    /// A timing trace marks every block in forward order, from the input to the
    /// verification, and changes no value.
    #[test]
    fn timing_trace_marks_every_block_in_order() {
        let net = fixture_net();
        let n = 300;
        let x: Vec<f32> = (0..n * 4)
            .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
            .collect();
        let x = Tensor::from_vec(x, (1, n, 4), &candle_core::Device::Cpu).expect("x");
        let start = std::time::Instant::now();
        let trace = Trace::timing();
        let timed = net.forward(&x, &trace).expect("timed");
        let elapsed = start.elapsed();
        let plain = net.forward(&x, &Trace::off()).expect("plain");
        assert_eq!(timed.essential, plain.essential);
        let steps = trace.timings();
        let names: Vec<&str> = steps.iter().map(|(n, _)| n.as_str()).collect();
        let at = |name: &str| {
            names
                .iter()
                .position(|n| *n == name)
                .unwrap_or_else(|| panic!("{name} not marked: {names:?}"))
        };
        let order = [
            "x",
            "ds_0.conv",
            "ds_0.res_module1",
            "ds_0.gc.knn",
            "ds_0.gc.mlp1.left4",
            "ds_0.gc",
            "ds_0.gsg",
            "ds_0.keep",
            "ds_1.gc",
            "ds_1.keep",
            "w2",
            "eight_point",
            "verify",
        ];
        assert!(order.windows(2).all(|w| at(w[0]) < at(w[1])));
        assert_eq!(names.last(), Some(&"verify"));
        let total: std::time::Duration = steps.iter().map(|(_, d)| *d).sum();
        assert!(total <= elapsed);
        assert!(Trace::off().timings().is_empty());
    }

    /// The block-level entry points answer bad shapes with errors, not panics.
    #[test]
    fn blocks_reject_bad_shapes() {
        let net = fixture_net();
        let cfg = net.config().clone();
        let dev = candle_core::Device::Cpu;
        let c = cfg.channels;
        let t = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &dev).expect("zeros");
        assert!(net.linear.forward(&t(&[1, c + 1, 10])).is_err());
        assert!(net.ds_0.res_module1.forward(&t(&[1, c - 1, 10])).is_err());
        let gc = &net.ds_0.gc;
        assert!(gc
            .inter1
            .forward(&t(&[1, c, 8]), &t(&[1, c, 9]), &t(&[1, c, 9]))
            .is_err());
        assert!(gc.aff1.forward(&t(&[1, c, 8]), &t(&[1, c, 9])).is_err());
        assert!(gc
            .conv_group1
            .recover(&t(&[1, c, 7]), &t(&[1, c, 20]))
            .is_err());
        assert!(net.ds_0.forward(&t(&[1, 5, 4]), &Trace::off()).is_err());
        assert!(net.ds_0.forward(&t(&[1, 50, 6]), &Trace::off()).is_err());
        let f = t(&[1, c, 20]);
        let bad = Tensor::from_vec(vec![20u32; 20 * cfg.k], (1, 20, cfg.k), &dev).unwrap();
        assert!(gc.forward_with_neighbours(&f, &bad, &Trace::off()).is_err());
        // And a well-shaped call still works.
        assert!(net.ds_0.res_module1.forward(&t(&[2, c, 10])).is_ok());
    }
}
