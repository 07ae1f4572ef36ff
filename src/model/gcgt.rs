//! GCGT, the Graph Context Guidance Transformer (spec, "Transformer layer" and "GCGT";
//! paper section "Graph Context Guidance Transformer"). Key prefix `ds_*.gsg`.
//!
//! The clusters of all points attend, through one transformer layer, to the clusters of
//! the most confident points (the top `sample_rate` by `w0`); a side path mixes clusters
//! with a convolution over the cluster axis; both are fused and spread back over the points.

use candle_core::{Result, Tensor};
use candle_nn::ops::softmax_last_dim;
use candle_nn::VarBuilder;

use super::layers::{Aff, ConvGroup, IN_EPS_GROUP};
use super::nn::{instance_norm, BatchNorm, Conv1x1, LayerNorm, Linear};
use super::{Config, Trace};

/// One transformer layer (4 heads in the released model), no dropout (key prefix `gsg.transformer`): queries from
/// `x`, keys and values from `y`, post-norm residuals.
#[derive(Debug, Clone)]
pub struct TransformerLayer {
    heads: usize,
    proj_q: Linear,
    proj_k: Linear,
    proj_v: Linear,
    linear: Linear,
    norm: LayerNorm,
    expand: Linear,
    squeeze: Linear,
    out_norm: LayerNorm,
}

impl TransformerLayer {
    pub fn new(vb: VarBuilder, d: usize, heads: usize) -> Result<Self> {
        let att = vb.pp("attention");
        let proj = att.pp("attention");
        let out = vb.pp("output");
        Ok(Self {
            heads,
            proj_q: Linear::new(proj.pp("proj_q"), d, d)?,
            proj_k: Linear::new(proj.pp("proj_k"), d, d)?,
            proj_v: Linear::new(proj.pp("proj_v"), d, d)?,
            linear: Linear::new(att.pp("linear"), d, d)?,
            norm: LayerNorm::new(att.pp("norm"), d)?,
            expand: Linear::new(out.pp("expand"), d, 2 * d)?,
            squeeze: Linear::new(out.pp("squeeze"), 2 * d, d)?,
            out_norm: LayerNorm::new(out.pp("norm"), d)?,
        })
    }

    /// `x [B, L, d]`, `y [B, L', d]` -> `[B, L, d]`.
    pub fn forward(&self, x: &Tensor, y: &Tensor) -> Result<Tensor> {
        let (b, l, d) = x.dims3()?;
        let (heads_n, dh) = (self.heads, d / self.heads);
        // Channel `head * dh + c` belongs to head `head`.
        let heads = |t: Tensor| -> Result<Tensor> {
            let len = t.dim(1)?;
            t.reshape((b, len, heads_n, dh))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = heads(self.proj_q.forward(x)?)?;
        let k = heads(self.proj_k.forward(y)?)?;
        let v = heads(self.proj_v.forward(y)?)?;
        let s = (q.matmul(&k.transpose(2, 3)?)? / (dh as f64).sqrt())?;
        let a = softmax_last_dim(&s)?;
        let h = a.matmul(&v)?.transpose(1, 2)?.reshape((b, l, d))?;
        let s = self.norm.forward(&(self.linear.forward(&h)? + x)?)?;
        let ff = self.squeeze.forward(&self.expand.forward(&s)?.relu()?)?;
        self.out_norm.forward(&(s + ff)?)
    }
}

/// GCGT(C, M).
#[derive(Debug, Clone)]
pub struct Gcgt {
    pub transformer: TransformerLayer,
    pub conv_group1: ConvGroup,
    pub conv_group2: ConvGroup,
    pub conv_group3: ConvGroup,
    conv1_bn: BatchNorm,
    conv1_conv: Conv1x1,
    conv2_bn: BatchNorm,
    conv2_conv: Conv1x1,
    conv3_bn: BatchNorm,
    conv3_conv: Conv1x1,
    pub aff1: Aff,
    pub aff2: Aff,
}

impl Gcgt {
    pub fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        let c = cfg.channels;
        let m = cfg.gcgt_clusters;
        Ok(Self {
            transformer: TransformerLayer::new(vb.pp("transformer"), c, cfg.heads)?,
            conv_group1: ConvGroup::new(vb.pp("conv_group1"), c, m)?,
            conv_group2: ConvGroup::new(vb.pp("conv_group2"), c, m)?,
            conv_group3: ConvGroup::new(vb.pp("conv_group3"), c, m)?,
            conv1_bn: BatchNorm::new(vb.pp("conv1").pp(1), c)?,
            conv1_conv: Conv1x1::new(vb.pp("conv1").pp(3), c, c)?,
            conv2_bn: BatchNorm::new(vb.pp("conv2").pp(0), m)?,
            conv2_conv: Conv1x1::new(vb.pp("conv2").pp(2), m, m)?,
            conv3_bn: BatchNorm::new(vb.pp("conv3").pp(2), c)?,
            conv3_conv: Conv1x1::new(vb.pp("conv3").pp(4), c, c)?,
            aff1: Aff::new(vb.pp("aff1"), c, cfg.aff_reduction)?,
            aff2: Aff::new(vb.pp("aff2"), c, cfg.aff_reduction)?,
        })
    }

    /// The "OAFilter" side path on the clusters `cq [B, C, M]`: normalise and convolve over
    /// channels, transpose so that a convolution mixes the clusters, transpose back.
    pub fn side(&self, cq: &Tensor) -> Result<Tensor> {
        let s = instance_norm(cq, IN_EPS_GROUP)?;
        let s = self
            .conv1_conv
            .forward(&self.conv1_bn.forward(&s)?.relu()?)?;
        let s = s.transpose(1, 2)?.contiguous()?; // [B, M, C]: BN over M, conv M -> M
        let s = (&s
            + self
                .conv2_conv
                .forward(&self.conv2_bn.forward(&s)?.relu()?)?)?;
        let s = s.transpose(1, 2)?.contiguous()?; // back to [B, C, M], IN over M
        let s = instance_norm(&s, IN_EPS_GROUP)?;
        let s = self
            .conv3_conv
            .forward(&self.conv3_bn.forward(&s)?.relu()?)?;
        cq + s
    }

    /// `q [B, C, N]` all points, `v [B, C, Ns]` the guiding sample -> `[B, C, N]`.
    pub fn forward(&self, q: &Tensor, v: &Tensor, trace: &Trace) -> Result<Tensor> {
        let cq = self.conv_group1.cluster(q)?;
        let cv = self.conv_group2.cluster(v)?;
        trace.record("cq", &cq);
        trace.record("cv", &cv);
        let s = self.side(&cq)?;
        trace.record("side", &s);
        let x = cq.transpose(1, 2)?.contiguous()?;
        let y = cv.transpose(1, 2)?.contiguous()?;
        let t = self.transformer.forward(&x, &y)?;
        trace.record("transformer", &t);
        let t = (&cq + t.transpose(1, 2)?)?;
        let f = self.aff1.forward(&t, &s)?;
        let f = self.conv_group3.recover(&f, q)?;
        self.aff2.forward(&f, q)
    }
}
