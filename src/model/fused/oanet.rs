//! OANet (Zhang et al., ICCV 2019; docs/oanet.md) on the fused engine: PointCN, one stage
//! (`OanBlock`), and the network of stages, each pair as row-major matrices. The
//! differentiable pooling and unpooling are the `conv_group`'s cluster and recover, the
//! Order-Aware filter is GCGT's side path ([`super::layers`]); each stage's eight-point
//! step and residual run on the host in f64 (`model::geometric_step`), as GCT-Net's head.

use candle_core::{DType, Result as CandleResult, Tensor};
use candle_nn::VarBuilder;

use super::kernels::{self, Mat, Real};
use super::layers::{expect_channels, ConvGroup, OaFilter};
use super::nn::{dispatch, per_pair, Conv1x1, RecordMat};
use crate::error::Result;
use crate::geometry::Correspondence;
use crate::model::config::{Architecture, OaNetConfig};
use crate::model::geometric_step::{
    oanet_stage_outputs, oanet_step, record_oanet_input, record_oanet_steps, OaNetStep,
};
use crate::model::input::validate_input;
use crate::model::keys;
use crate::model::output::ForwardOutput;
use crate::model::trace::Trace;

/// PointCN(in, out) (docs/oanet.md, "PointCN"): two pre-activation units and a shortcut,
/// a 1x1 convolution where the channel count changes and the identity otherwise; no ReLU
/// after the sum.
#[derive(Debug, Clone)]
pub struct PointCn {
    first: ConvGroup,
    second: ConvGroup,
    shot_cut: Option<Conv1x1>,
}

impl PointCn {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, in_channels: usize, out_channels: usize) -> CandleResult<Self> {
        let k = keys::PointCn::new(&vb);
        let shot_cut = if in_channels == out_channels {
            None
        } else {
            Some(Conv1x1::new(k.shot_cut, in_channels, out_channels)?)
        };
        Ok(Self {
            first: ConvGroup::from_keys(k.first, in_channels, out_channels)?,
            second: ConvGroup::from_keys(k.second, out_channels, out_channels)?,
            shot_cut,
        })
    }

    /// `x [B, in, N]` -> `[B, out, N]`.
    pub fn forward(&self, x: &Tensor) -> CandleResult<Tensor> {
        expect_channels("PointCN", x, self.first.in_channels())?;
        dispatch!(self.first.dtype(), T => per_pair::<T>(x, |m| self.run(m)))
    }

    pub(crate) fn run<T: Real>(&self, x: &Mat<T>) -> Mat<T> {
        let mut y = self.second.run(&self.first.run(x));
        match &self.shot_cut {
            Some(shot_cut) => kernels::add_assign(&mut y, &shot_cut.run(x.view())),
            None => kernels::add_assign(&mut y, x),
        }
        y
    }
}

/// One stage (docs/oanet.md, "Stage"): `conv1`, `l1_1` (PointCN), DiffPool `down1`, `l2`
/// (Order-Aware filters on the clusters), DiffUnpool `up1`, `l1_2` on both point paths,
/// and the logit head `output`.
#[derive(Debug, Clone)]
pub struct OanBlock {
    /// The embedding, `in -> C`.
    pub conv1: Conv1x1,
    /// PointCN(C) blocks before pooling.
    pub l1_1: Vec<PointCn>,
    /// Differentiable pooling to the clusters.
    pub down1: ConvGroup,
    /// Order-Aware filters on the clusters.
    pub l2: Vec<OaFilter>,
    /// Differentiable unpooling, its assignment from `l1_1`'s output.
    pub up1: ConvGroup,
    /// PointCN(2C, C), then PointCN(C) blocks, on `[l1_1 output; up1 output]`.
    pub l1_2: Vec<PointCn>,
    /// The head, `C -> 1`: one logit per correspondence.
    pub output: Conv1x1,
}

impl OanBlock {
    /// Loads stage with `in_channels` inputs from `vb` (rooted at `weights_init` or
    /// `weights_iter.{i}`).
    pub fn new(vb: VarBuilder, config: &OaNetConfig, in_channels: usize) -> CandleResult<Self> {
        let (c, m, blocks) = (config.channels, config.clusters, config.blocks());
        let k = keys::OanBlock::new(&vb);
        let group = |vb: &VarBuilder, i: usize, cin: usize| PointCn::new(vb.pp(i), cin, c);
        Ok(Self {
            conv1: Conv1x1::new(k.conv1, in_channels, c)?,
            l1_1: (0..blocks)
                .map(|i| group(&k.l1_1, i, c))
                .collect::<CandleResult<_>>()?,
            down1: ConvGroup::new(k.down1, c, m)?,
            l2: (0..blocks)
                .map(|i| OaFilter::new(k.l2.pp(i), c, m))
                .collect::<CandleResult<_>>()?,
            up1: ConvGroup::new(k.up1, c, m)?,
            l1_2: (0..blocks)
                .map(|i| group(&k.l1_2, i, if i == 0 { 2 * c } else { c }))
                .collect::<CandleResult<_>>()?,
            output: Conv1x1::new(k.output, c, 1)?,
        })
    }

    /// The stage's logits `[B, N]` of its input `data [B, in, N]`.
    pub fn forward(&self, data: &Tensor, trace: &Trace) -> CandleResult<Tensor> {
        expect_channels("OANet stage", data, self.conv1.in_channels())?;
        dispatch!(self.conv1.dtype(), T => {
            let pairs = kernels::mats::<T>(data)?;
            let logits = trace.per_pair(pairs.len(), |p, tr| self.run(&pairs[p], tr))?;
            kernels::stack(&logits)?.squeeze(1)
        })
    }

    /// One pair: `data [in, N]` -> logits `[1, N]`, recording each block under its key.
    pub(crate) fn run<T: Real>(&self, data: &Mat<T>, trace: &Trace) -> CandleResult<Mat<T>> {
        trace.record_mat("input", data)?;
        let mut x1 = self.conv1.run(data.view());
        trace.record_mat("conv1", &x1)?;
        for (i, block) in self.l1_1.iter().enumerate() {
            x1 = block.run(&x1);
            trace.record_mat(&format!("l1_1.{i}"), &x1)?;
        }
        let mut x2 = self.down1.run_cluster(&x1);
        trace.record_mat("down1", &x2)?;
        for (i, filter) in self.l2.iter().enumerate() {
            x2 = filter.run(&x2);
            trace.record_mat(&format!("l2.{i}"), &x2)?;
        }
        let up = self.up1.run_recover(&x2, &x1);
        trace.record_mat("up1", &up)?;
        let (rows, cols) = (x1.rows + up.rows, x1.cols);
        let mut out = Mat::from_vec(rows, cols, [x1.data, up.data].concat());
        for (i, block) in self.l1_2.iter().enumerate() {
            out = block.run(&out);
            trace.record_mat(&format!("l1_2.{i}"), &out)?;
        }
        let logits = self.output.run(out.view());
        trace.record_mat("logits", &logits)?;
        Ok(logits)
    }
}

/// OANet (docs/oanet.md, "OANet (top level)"): `weights_init`, then `iterations` stages,
/// each reading the correspondences, the side channels, and the previous stage's residual
/// and weights.
#[derive(Debug, Clone)]
pub struct OaNet {
    /// The stages in order: `weights_init`, then `weights_iter.{i}`.
    pub stages: Vec<OanBlock>,
    architecture: Architecture,
    dtype: DType,
}

impl OaNet {
    /// Builds the network from a [`VarBuilder`] rooted at the checkpoint's top level; it
    /// computes in the builder's dtype (F32 or F64).
    pub fn new(vb: VarBuilder, config: &OaNetConfig) -> CandleResult<Self> {
        let stages = (0..=config.iterations)
            .map(|s| OanBlock::new(keys::oanet_stage(&vb, s), config, config.input_channels(s)))
            .collect::<CandleResult<_>>()?;
        Ok(Self {
            stages,
            architecture: Architecture::OaNet(config.clone()),
            dtype: vb.dtype(),
        })
    }

    /// The architecture configuration.
    pub fn config(&self) -> &OaNetConfig {
        match &self.architecture {
            Architecture::OaNet(config) => config,
            _ => unreachable!("built from an OANet configuration"),
        }
    }

    /// The dtype the network computes in.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Checks `x [B, N, 4 + S]` as GCT-Net's input (coordinates camera-normalised, finite,
    /// not degenerate), with the checkpoint's `S` side channels after the coordinates.
    pub fn validate_input(&self, x: &Tensor) -> Result<()> {
        validate_input(&self.architecture, self.dtype, x)
    }

    /// The forward pass on `x [B, N, 4 + S]`: rows `x1, y1, x2, y2` (camera-normalised, or
    /// normalised pixels for a fundamental-matrix checkpoint), then the side channels.
    pub fn forward(&self, x: &Tensor, trace: &Trace) -> Result<ForwardOutput> {
        self.validate_input(x)?;
        let x = x.to_dtype(self.dtype)?;
        record_oanet_input(&x, trace)?;
        // The inner result is the pairs' (geometry errors included), the outer the dtype's.
        let pairs = dispatch!(self.dtype, T => {
            let xs = kernels::mats::<T>(&x)?;
            Ok(trace.per_pair_par(xs.len(), |p, tr| self.run_pair(&xs[p], p, tr)))
        })??;
        oanet_stage_outputs(pairs, self.dtype)
    }

    /// Every stage of one pair `x [N, 4 + S]`: each stage's logits and geometry.
    fn run_pair<T: Real>(
        &self,
        x: &Mat<T>,
        pair: usize,
        trace: &Trace,
    ) -> Result<Vec<(Vec<f64>, OaNetStep)>> {
        let corr: Vec<Correspondence> = (0..x.rows)
            .map(|r| {
                let v = x.row(r);
                [v[0], v[1], v[2], v[3]].map(|c| c.to_f64())
            })
            .collect();
        let base = x.transpose();
        let mut stages: Vec<(Vec<f64>, OaNetStep)> = Vec::with_capacity(self.stages.len());
        for (s, stage) in self.stages.iter().enumerate() {
            let tr = trace.scope(&keys::oanet_stage_name(s));
            let data = match stages.last() {
                None => base.clone(),
                Some((_, previous)) => {
                    let carried = [&previous.residual, &previous.weights]
                        .into_iter()
                        .flat_map(|row| row.iter().map(|&v| T::from_f64(v)));
                    let data = base.data.iter().copied().chain(carried).collect();
                    Mat::from_vec(base.rows + 2, base.cols, data)
                }
            };
            let logits = stage.run(&data, &tr)?;
            let logits: Vec<f64> = logits.data.iter().map(|v| v.to_f64()).collect();
            let step = oanet_step(&corr, &logits, pair)?;
            record_oanet_steps(&[&step], &tr)?;
            stages.push((logits, step));
        }
        Ok(stages)
    }
}
