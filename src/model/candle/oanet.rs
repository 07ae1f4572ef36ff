//! OANet (Zhang et al., ICCV 2019; docs/oanet.md) in candle ops, on any candle device:
//! PointCN, one stage (`OanBlock`), and the network of stages. The differentiable pooling
//! and unpooling are the `conv_group`'s cluster and recover, the Order-Aware filter is
//! GCGT's side path ([`super::layers`]). Between stages only the logits come back to the
//! host, for the eight-point step and the residual in f64 (`model::geometric_step`); the
//! residual and weights go back up as the next stage's input channels.

use candle_core::{DType, Device, Module, Result as CandleResult, Tensor};
use candle_nn::VarBuilder;

use super::layers::{ConvGroup, OaFilter};
use super::nn::Conv1x1;
use crate::error::Result;
use crate::model::config::{Architecture, OaNetConfig};
use crate::model::geometric_step::{
    oanet_stage_outputs, oanet_step, record_oanet_input, record_oanet_steps, rows4, OaNetStep,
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
}

impl Module for PointCn {
    fn forward(&self, x: &Tensor) -> CandleResult<Tensor> {
        let y = self.second.forward(&self.first.forward(x)?)?;
        match &self.shot_cut {
            Some(shot_cut) => y + shot_cut.forward(x)?,
            None => y + x,
        }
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

    /// The stage's logits `[B, N]` of its input `data [B, in, N]`, recording each block
    /// under its key.
    pub fn forward(&self, data: &Tensor, trace: &Trace) -> CandleResult<Tensor> {
        trace.record("input", data);
        let mut x1 = self.conv1.forward(data)?;
        trace.record("conv1", &x1);
        for (i, block) in self.l1_1.iter().enumerate() {
            x1 = block.forward(&x1)?;
            trace.record(&format!("l1_1.{i}"), &x1);
        }
        let mut x2 = self.down1.cluster(&x1)?;
        trace.record("down1", &x2);
        for (i, filter) in self.l2.iter().enumerate() {
            x2 = filter.forward(&x2)?;
            trace.record(&format!("l2.{i}"), &x2);
        }
        let up = self.up1.recover(&x2, &x1)?;
        trace.record("up1", &up);
        let mut out = Tensor::cat(&[&x1, &up], 1)?;
        for (i, block) in self.l1_2.iter().enumerate() {
            out = block.forward(&out)?;
            trace.record(&format!("l1_2.{i}"), &out);
        }
        let logits = self.output.forward(&out)?.squeeze(1)?;
        trace.record("logits", &logits);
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
    device: Device,
}

impl OaNet {
    /// Builds the network from a [`VarBuilder`] rooted at the checkpoint's top level; it
    /// computes in the builder's dtype on the builder's device.
    pub fn new(vb: VarBuilder, config: &OaNetConfig) -> CandleResult<Self> {
        let stages = (0..=config.iterations)
            .map(|s| OanBlock::new(keys::oanet_stage(&vb, s), config, config.input_channels(s)))
            .collect::<CandleResult<_>>()?;
        Ok(Self {
            stages,
            architecture: Architecture::OaNet(config.clone()),
            dtype: vb.dtype(),
            device: vb.device().clone(),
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

    /// The device the network computes on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The forward pass on `x [B, N, 4 + S]`: rows `x1, y1, x2, y2` (camera-normalised, or
    /// normalised pixels for a fundamental-matrix checkpoint), then the side channels.
    pub fn forward(&self, x: &Tensor, trace: &Trace) -> Result<ForwardOutput> {
        validate_input(&self.architecture, self.dtype, x)?;
        let host = x.to_device(&Device::Cpu)?.to_dtype(self.dtype)?;
        record_oanet_input(&host, trace)?;
        let corr = rows4(&host)?;
        // [B, 4 + S, N]
        let base = host
            .transpose(1, 2)?
            .contiguous()?
            .to_device(&self.device)?;
        let (b, n) = (corr.len(), host.dim(1)?);
        let mut pairs: Vec<Vec<(Vec<f64>, OaNetStep)>> = (0..b).map(|_| Vec::new()).collect();
        for (s, stage) in self.stages.iter().enumerate() {
            let tr = trace.scope(&keys::oanet_stage_name(s));
            let data = match s {
                0 => base.clone(),
                _ => {
                    let carried: Vec<f64> = pairs
                        .iter()
                        .flat_map(|p| {
                            let (_, previous) = &p[s - 1];
                            previous.residual.iter().chain(&previous.weights).copied()
                        })
                        .collect();
                    let carried = Tensor::from_vec(carried, (b, 2, n), &Device::Cpu)?
                        .to_dtype(self.dtype)?
                        .to_device(&self.device)?;
                    Tensor::cat(&[&base, &carried], 1)?
                }
            };
            let logits = stage
                .forward(&data, &tr)?
                .to_device(&Device::Cpu)?
                .to_dtype(DType::F64)?
                .to_vec2::<f64>()?;
            let mut steps = Vec::with_capacity(b);
            for (pair, (c, l)) in corr.iter().zip(logits).enumerate() {
                steps.push((oanet_step(c, &l, pair)?, l));
            }
            record_oanet_steps(&steps.iter().map(|(s, _)| s).collect::<Vec<_>>(), &tr)?;
            for (p, (step, l)) in pairs.iter_mut().zip(steps) {
                p.push((l, step));
            }
        }
        oanet_stage_outputs(pairs, self.dtype)
    }
}
