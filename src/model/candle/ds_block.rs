//! The DS block, one pruning module (docs/architecture.md, "DS block"; keys `ds_0`, `ds_1`).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::gcet::Gcet;
use super::gcgt::Gcgt;
use super::layers::ResNetStack;
use super::nn::{gather_columns, gather_rows, top_k, Conv1x1, ConvBn};
use crate::model::config::Config;
use crate::model::keys;
use crate::model::output::DsOutput;
use crate::model::trace::Trace;

/// One DS block (`ds_0` or `ds_1`).
#[derive(Debug, Clone)]
pub struct DsBlock {
    /// The embedding: conv Cin -> C, BN (ReLU applied by `forward`).
    pub conv: ConvBn,
    /// The ResNet blocks before GCET.
    pub res_module1: ResNetStack,
    /// GCET.
    pub gc: Gcet,
    /// The ResNet blocks after GCET.
    pub res_module2: ResNetStack,
    /// GCGT.
    pub gsg: Gcgt,
    /// The `w0` head, conv C -> 1.
    pub linear_0: Conv1x1,
    /// The `w1` head, conv C -> 1.
    pub linear_1: Conv1x1,
    keep_rate: f64,
    sample_rate: f64,
}

impl DsBlock {
    /// `in_channels` is 4 for `ds_0` and 6 for `ds_1` (`Config::input_channels`).
    pub fn new(vb: VarBuilder, cfg: &Config, in_channels: usize) -> Result<Self> {
        let c = cfg.channels;
        let k = keys::DsBlock::new(&vb);
        Ok(Self {
            conv: ConvBn::new(k.conv.conv, k.conv.bn, in_channels, c)?,
            res_module1: ResNetStack::new(k.res_module1, c, cfg.res_blocks)?,
            gc: Gcet::new(k.gc, cfg)?,
            res_module2: ResNetStack::new(k.res_module2, c, cfg.res_blocks)?,
            gsg: Gcgt::new(k.gsg, cfg)?,
            linear_0: Conv1x1::new(k.linear_0, c, 1)?,
            linear_1: Conv1x1::new(k.linear_1, c, 1)?,
            keep_rate: cfg.keep_rate,
            sample_rate: cfg.sample_rate,
        })
    }

    /// A score head: `[B, C, N]` -> `[B, N]`.
    pub fn score(head: &Conv1x1, h: &Tensor) -> Result<Tensor> {
        head.forward(h)?.squeeze(1)
    }

    /// The embedding of `x [B, N, Cin]` (channels last, as the checkpoint's
    /// `[B, 1, N, Cin]`): `[B, C, N]`.
    pub fn embed(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(&x.transpose(1, 2)?)?.relu()
    }

    /// `x [B, N, Cin]`.
    pub fn forward(&self, x: &Tensor, trace: &Trace) -> Result<DsOutput> {
        let n = x.dim(1)?;
        let h = self.embed(x)?;
        trace.record("conv", &h);
        let h = self.res_module1.forward(&h)?;
        trace.record("res_module1", &h);
        let h = self.gc.forward(&h, &trace.scope("gc"))?;
        trace.record("gc", &h);
        let h = self.res_module2.forward(&h)?;
        trace.record("res_module2", &h);
        let w0 = Self::score(&self.linear_0, &h)?;
        trace.record("w0", &w0);
        let sample = top_k(&w0, Config::count(n, self.sample_rate))?;
        trace.record("sample", &sample);
        let guide = gather_columns(&h, &sample)?;
        let h = self.gsg.forward(&h, &guide, &trace.scope("gsg"))?;
        trace.record("gsg", &h);
        let w1 = Self::score(&self.linear_1, &h)?;
        trace.record("w1", &w1);
        let keep = top_k(&w1, Config::count(n, self.keep_rate))?;
        trace.record("keep", &keep);
        let x_kept = gather_rows(&x.narrow(2, 0, 4)?, &keep)?;
        Ok(DsOutput {
            w0_kept: w0.gather(&keep, 1)?,
            w1_kept: w1.gather(&keep, 1)?,
            features_kept: gather_columns(&h, &keep)?,
            x_kept,
            w0,
            w1,
            sample,
            keep,
        })
    }
}
