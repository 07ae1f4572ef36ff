//! GCGT, the Graph Context Guidance Transformer (docs/architecture.md, "Transformer layer" and "GCGT";
//! paper section "Graph Context Guidance Transformer"). Key prefix `ds_*.gsg`.

use candle_core::{Module, Result, Tensor};
use candle_nn::ops::softmax_last_dim;
use candle_nn::{Linear, VarBuilder};

use super::layers::{Aff, ConvGroup, OaFilter};
use super::nn::{linear, LayerNorm};
use crate::model::config::Config;
use crate::model::keys;
use crate::model::trace::Trace;

/// One transformer layer (4 heads in the released model), no dropout (key prefix
/// `gsg.transformer`): queries from `x`, keys and values from `y`, post-norm residuals.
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
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, d: usize, heads: usize) -> Result<Self> {
        let k = keys::TransformerLayer::new(&vb);
        Ok(Self {
            heads,
            proj_q: linear(k.proj_q, d, d)?,
            proj_k: linear(k.proj_k, d, d)?,
            proj_v: linear(k.proj_v, d, d)?,
            linear: linear(k.linear, d, d)?,
            norm: LayerNorm::new(k.norm, d)?,
            expand: linear(k.expand, d, 2 * d)?,
            squeeze: linear(k.squeeze, 2 * d, d)?,
            out_norm: LayerNorm::new(k.out_norm, d)?,
        })
    }

    /// `[B, L, d]` -> `[B, heads, L, d / heads]`: channel `head * (d / heads) + c`.
    fn split_heads(&self, t: &Tensor) -> Result<Tensor> {
        let (b, l, d) = t.dims3()?;
        t.reshape((b, l, self.heads, d / self.heads))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// `x [B, L, d]`, `y [B, L', d]` -> `[B, L, d]`.
    pub fn forward(&self, x: &Tensor, y: &Tensor) -> Result<Tensor> {
        let (b, l, d) = x.dims3()?;
        let q = self.split_heads(&self.proj_q.forward(x)?)?;
        let k = self.split_heads(&self.proj_k.forward(y)?)?;
        let v = self.split_heads(&self.proj_v.forward(y)?)?;
        let scale = ((d / self.heads) as f64).sqrt();
        let a = softmax_last_dim(&(q.matmul(&k.transpose(2, 3)?)? / scale)?)?;
        let h = a
            .matmul(&v)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, l, d))?;
        let s = self.norm.forward(&(self.linear.forward(&h)? + x)?)?;
        let ff = self.squeeze.forward(&self.expand.forward(&s)?.relu()?)?;
        self.out_norm.forward(&(s + ff)?)
    }
}

/// GCGT(C, M).
#[derive(Debug, Clone)]
pub struct Gcgt {
    /// The transformer layer: all points' clusters attend to the sample's.
    pub transformer: TransformerLayer,
    /// Cluster assignment of all points (`cq`).
    pub conv_group1: ConvGroup,
    /// Cluster assignment of the guiding sample (`cv`).
    pub conv_group2: ConvGroup,
    /// Recover assignment over all points.
    pub conv_group3: ConvGroup,
    /// The side path on all points' clusters.
    pub side: OaFilter,
    /// Fuses the transformer output with the side path.
    pub aff1: Aff,
    /// Fuses the recovered features with the input.
    pub aff2: Aff,
}

impl Gcgt {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        let (c, m) = (cfg.channels, cfg.gcgt_clusters);
        let k = keys::Gcgt::new(&vb);
        let group = |vb| ConvGroup::new(vb, c, m);
        Ok(Self {
            transformer: TransformerLayer::new(k.transformer, c, cfg.heads)?,
            conv_group1: group(k.conv_group1)?,
            conv_group2: group(k.conv_group2)?,
            conv_group3: group(k.conv_group3)?,
            side: OaFilter::new(k.side, c, m)?,
            aff1: Aff::new(k.aff1, c, cfg.aff_reduction)?,
            aff2: Aff::new(k.aff2, c, cfg.aff_reduction)?,
        })
    }

    /// `q [B, C, N]` all points, `v [B, C, Ns]` the guiding sample -> `[B, C, N]`.
    pub fn forward(&self, q: &Tensor, v: &Tensor, trace: &Trace) -> Result<Tensor> {
        let cq = self.conv_group1.cluster(q)?;
        let cv = self.conv_group2.cluster(v)?;
        trace.record("cq", &cq);
        trace.record("cv", &cv);
        let s = self.side.forward(&cq)?;
        trace.record("side", &s);
        // [B, M, C]: a transpose, not a reshape (docs/architecture.md).
        let rows = |t: &Tensor| t.transpose(1, 2)?.contiguous();
        let t = self.transformer.forward(&rows(&cq)?, &rows(&cv)?)?;
        trace.record("transformer", &t);
        let t = (&cq + t.transpose(1, 2)?)?;
        let f = self.aff1.forward(&t, &s)?;
        let f = self.conv_group3.recover(&f, q)?;
        self.aff2.forward(&f, q)
    }
}
