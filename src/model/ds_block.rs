//! The DS block, one pruning module (spec, "DS block"; keys `ds_0`, `ds_1`): embed the
//! correspondences, ResNet blocks, GCET, ResNet blocks, a first score `w0`, GCGT guided by
//! the top `sample_rate` points by `w0`, a second score `w1`, and keep the top `keep_rate`
//! by `w1`.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::gcet::Gcet;
use super::gcgt::Gcgt;
use super::layers::ResNetStack;
use super::nn::{gather_columns, gather_rows, top_k, Conv1x1, ConvBn};
use super::{Config, Trace};

/// What a DS block hands on.
#[derive(Debug, Clone)]
pub struct DsOutput {
    /// First score, `[B, N]`, in input order.
    pub w0: Tensor,
    /// Second score, `[B, N]`, in input order.
    pub w1: Tensor,
    /// Indices of the guiding sample, `u32 [B, floor(sample_rate N)]`, by descending `w0`.
    pub sample: Tensor,
    /// Indices kept, `u32 [B, floor(keep_rate N)]`, by descending `w1`.
    pub keep: Tensor,
    /// The kept rows of the input's coordinates, `[B, N', 4]`.
    pub x_kept: Tensor,
    /// `w0` and `w1` of the kept points, in `keep` order, `[B, N']`.
    pub w0_kept: Tensor,
    pub w1_kept: Tensor,
    /// GCGT's output features of the kept points, `[B, C, N']`.
    pub features_kept: Tensor,
}

#[derive(Debug, Clone)]
pub struct DsBlock {
    pub conv: ConvBn,
    pub res_module1: ResNetStack,
    pub gc: Gcet,
    pub res_module2: ResNetStack,
    pub gsg: Gcgt,
    pub linear_0: Conv1x1,
    pub linear_1: Conv1x1,
    keep_rate: f64,
    sample_rate: f64,
}

impl DsBlock {
    /// `in_channels` is 4 for `ds_0` and 6 for `ds_1` (`Config::input_channels`).
    pub fn new(vb: VarBuilder, cfg: &Config, in_channels: usize) -> Result<Self> {
        let c = cfg.channels;
        Ok(Self {
            conv: ConvBn::new(vb.pp("conv").pp(0), vb.pp("conv").pp(1), in_channels, c)?,
            res_module1: ResNetStack::new(vb.pp("res_module1"), c, cfg.res_blocks)?,
            gc: Gcet::new(vb.pp("gc"), cfg)?,
            res_module2: ResNetStack::new(vb.pp("res_module2"), c, cfg.res_blocks)?,
            gsg: Gcgt::new(vb.pp("gsg"), cfg)?,
            linear_0: Conv1x1::new(vb.pp("linear_0"), c, 1)?,
            linear_1: Conv1x1::new(vb.pp("linear_1"), c, 1)?,
            keep_rate: cfg.keep_rate,
            sample_rate: cfg.sample_rate,
        })
    }

    /// A score head: `[B, C, N]` -> `[B, N]`.
    pub fn score(head: &Conv1x1, h: &Tensor) -> Result<Tensor> {
        head.forward(h)?.squeeze(1)
    }

    /// `x [B, N, Cin]` (channels last, as the checkpoint's `[B, 1, N, Cin]`).
    pub fn forward(&self, x: &Tensor, trace: &Trace) -> Result<DsOutput> {
        let n = x.dim(1)?;
        let h = self
            .conv
            .forward(&x.transpose(1, 2)?.contiguous()?)?
            .relu()?;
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
        let h = self
            .gsg
            .forward(&h, &gather_columns(&h, &sample)?, &trace.scope("gsg"))?;
        trace.record("gsg", &h);
        let w1 = Self::score(&self.linear_1, &h)?;
        trace.record("w1", &w1);

        let keep = top_k(&w1, Config::count(n, self.keep_rate))?;
        trace.record("keep", &keep);
        let coords = x.narrow(2, 0, 4)?;
        let pick =
            |s: &Tensor| -> Result<Tensor> { gather_rows(&s.unsqueeze(2)?, &keep)?.squeeze(2) };
        Ok(DsOutput {
            x_kept: gather_rows(&coords, &keep)?,
            w0_kept: pick(&w0)?,
            w1_kept: pick(&w1)?,
            features_kept: gather_columns(&h, &keep)?,
            w0,
            w1,
            sample,
            keep,
        })
    }
}
