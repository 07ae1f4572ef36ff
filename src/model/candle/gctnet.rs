//! GCT-Net, the top level (docs/architecture.md, "GCT-Net (top level)"): two DS blocks, each halving the
//! correspondences, a 2-channel head on the survivors; then, on the host in f64, the
//! weighted eight-point step and the full-size verification.

use candle_core::{DType, Device, Module, Result as CandleResult, Tensor};
use candle_nn::VarBuilder;

use super::ds_block::DsBlock;
use super::nn::Conv1x1;
use crate::error::Result;
use crate::model::config::{Architecture, Config};
use crate::model::geometric_step::geometric_step;
use crate::model::input::validate_input;
use crate::model::keys;
use crate::model::output::ForwardOutput;
use crate::model::trace::Trace;

/// The whole network on one candle device.
#[derive(Debug, Clone)]
pub struct GctNet {
    /// The first DS block (4 input channels).
    pub ds_0: DsBlock,
    /// The second DS block (6 input channels).
    pub ds_1: DsBlock,
    /// The eight-point head, conv C -> 2 (mask and weight logits).
    pub linear: Conv1x1,
    config: Config,
    dtype: DType,
    device: Device,
}

impl GctNet {
    /// Builds the network from a [`VarBuilder`] rooted at the checkpoint's top level; it
    /// computes in the builder's dtype on the builder's device.
    pub fn new(vb: VarBuilder, config: &Config) -> CandleResult<Self> {
        let k = keys::GctNet::new(&vb);
        Ok(Self {
            ds_0: DsBlock::new(k.ds_0, config, config.input_channels[0])?,
            ds_1: DsBlock::new(k.ds_1, config, config.input_channels[1])?,
            linear: Conv1x1::new(k.linear, config.channels, 2)?,
            config: config.clone(),
            dtype: vb.dtype(),
            device: vb.device().clone(),
        })
    }

    /// The architecture configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The dtype the network computes in.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device the network computes on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// `ds_1`'s input `[B, N1, 6]`: the kept coordinates and `relu(tanh(.))` of the kept
    /// `w0` and `w1`.
    pub fn second_input(
        x_kept: &Tensor,
        w0_kept: &Tensor,
        w1_kept: &Tensor,
    ) -> CandleResult<Tensor> {
        let squash = |w: &Tensor| w.tanh()?.relu()?.unsqueeze(2);
        Tensor::cat(&[x_kept.clone(), squash(w0_kept)?, squash(w1_kept)?], 2)
    }

    /// The forward pass on `x [B, N, 4]` (rows `x1, y1, x2, y2`, camera-normalised), on
    /// any device. Only `w2` and the survivors' coordinates come back to the host, for the
    /// eight-point step.
    pub fn forward(&self, x: &Tensor, trace: &Trace) -> Result<ForwardOutput> {
        validate_input(&Architecture::GctNet(self.config.clone()), self.dtype, x)?;
        let host = x.to_device(&Device::Cpu)?.to_dtype(self.dtype)?;
        let x = host.to_device(&self.device)?;
        trace.record("x", &x);
        let s0 = self.ds_0.forward(&x, &trace.scope("ds_0"))?;
        let x1 = Self::second_input(&s0.x_kept, &s0.w0_kept, &s0.w1_kept)?;
        trace.record("ds_1.input", &x1);
        let s1 = self.ds_1.forward(&x1, &trace.scope("ds_1"))?;
        trace.record("ds_1.x_ds", &s1.x_kept);
        let w2 = self.linear.forward(&s1.features_kept)?;
        trace.record("w2", &w2);
        geometric_step(&host, s0, s1, w2, trace)
    }
}
