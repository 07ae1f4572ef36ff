//! GCT-Net, the top level (docs/architecture.md, "GCT-Net (top level)"): two DS blocks,
//! each halving the correspondences, a 2-channel head on the survivors; then the
//! geometric step both backends share (`model::geometric_step`): the weighted eight-point
//! step and the full-size verification.

use candle_core::{DType, Result as CandleResult, Tensor};
use candle_nn::VarBuilder;
use nalgebra::Matrix3;

use super::ds_block::{DsBlock, DsPair};
use super::kernels::{self, Bf16Kernel, Mat, Real, Terms};
use super::nn::{dispatch, Conv1x1, RecordMat};
use crate::error::Result;
use crate::model::config::{Architecture, Config};
use crate::model::geometric_step::{self, geometric_step};
use crate::model::input::validate_input;
use crate::model::keys;
use crate::model::output::{DsOutput, ForwardOutput};
use crate::model::trace::Trace;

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
        let k = keys::GctNet::new(&vb);
        Ok(Self {
            ds_0: DsBlock::new(k.ds_0, config, config.input_channels[0])?,
            ds_1: DsBlock::new(k.ds_1, config, config.input_channels[1])?,
            linear: Conv1x1::new(k.linear, config.channels, 2)?,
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
        // The AMX and AVX512-BF16 kernels fault on a CPU without them: refused here, at
        // load, rather than at the first forward pass.
        if !kernel.is_available() {
            candle_core::bail!(
                "the {} bf16 kernel does not run on this machine (its CPU or operating system lacks the instructions); use Bf16Kernel::best()",
                kernel.name()
            );
        }
        let bf16 = Some((kernel, terms));
        let mut net = kernels::with_bf16_weights(bf16, || Self::new(vb, config))?;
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
    /// ([`crate::model::PIXEL_LIKE_MAGNITUDE`]), and not degenerate
    /// ([`crate::model::degeneracy`]).
    pub fn validate_input(&self, x: &Tensor) -> Result<()> {
        validate_input(&Architecture::GctNet(self.config.clone()), self.dtype, x)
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
        let xs = kernels::mats::<T>(x)?;
        let pairs = trace.per_pair_par(xs.len(), |p, tr| {
            let s0 = self.ds_0.run(&xs[p], &tr.scope("ds_0"))?;
            let x1 = second_input_pair(&s0.x_kept, &s0.w0_kept, &s0.w1_kept);
            tr.record_mat("ds_1.input", &x1)?;
            let s1 = self.ds_1.run(&x1, &tr.scope("ds_1"))?;
            tr.record_mat("ds_1.x_ds", &s1.x_kept)?;
            let w2 = self.linear.run(s1.features_kept.view());
            tr.record_mat("w2", &w2)?;
            Ok::<_, candle_core::Error>((s0, s1, w2))
        })?;
        let (mut p0, mut p1, mut w2) = (Vec::new(), Vec::new(), Vec::new());
        for (a, b, w) in pairs {
            p0.push(a);
            p1.push(b);
            w2.push(w);
        }
        Ok((
            DsPair::stack(&p0)?,
            DsPair::stack(&p1)?,
            kernels::stack(&w2)?,
        ))
    }

    /// `ds_1`'s input `[B, N1, 6]`: the kept coordinates and `relu(tanh(.))` of the kept
    /// `w0` and `w1`, pair by pair as the forward pass computes it.
    pub fn second_input(
        x_kept: &Tensor,
        w0_kept: &Tensor,
        w1_kept: &Tensor,
    ) -> CandleResult<Tensor> {
        dispatch!(x_kept.dtype(), T => {
            let xs = kernels::mats::<T>(x_kept)?;
            let rows = |w: &Tensor| w.to_dtype(<T as candle_core::WithDType>::DTYPE)?.to_vec2::<T>();
            let (w0, w1) = (rows(w0_kept)?, rows(w1_kept)?);
            if w0.len() != xs.len() || w1.len() != xs.len() {
                candle_core::bail!("second input: batch sizes differ");
            }
            let out: Vec<Mat<T>> = (0..xs.len())
                .map(|p| second_input_pair(&xs[p], &w0[p], &w1[p]))
                .collect();
            kernels::stack(&out)
        })
    }

    /// The weighted eight-point step of each pair, from the survivors' coordinates
    /// `[B, N2, 4]` and the head's logits `[B, 2, N2]`, solved in f64 (the step both
    /// backends share). A pair whose weights are all zero is an error here;
    /// [`ForwardOutput::essential`] holds `None` for it instead.
    pub fn essential(x_kept: &Tensor, w2: &Tensor) -> Result<Vec<Matrix3<f64>>> {
        geometric_step::essential(x_kept, w2)
    }

    /// The full-size verification: symmetric epipolar distance of every correspondence of
    /// `x [B, N, 4]` to its pair's E (`None` where the pair has none).
    pub fn verify(x: &Tensor, essential: &[Option<Matrix3<f64>>]) -> Result<Vec<Option<Vec<f64>>>> {
        geometric_step::verify(x, essential)
    }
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
        let cfg = weights.config().expect("a GCT-Net checkpoint").clone();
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
        let w2 = |o: &ForwardOutput| o.w2.clone().expect("GCT-Net has a head");
        assert_eq!(vals(&w2(&one)), vals(&w2(&par).narrow(0, 1, 1).unwrap()));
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
