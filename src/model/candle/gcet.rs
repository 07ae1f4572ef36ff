//! GCET, the Graph Context Enhance Transformer (docs/architecture.md, "kNN graph" and "GCET"; paper
//! section "Graph Context Enhance Transformer"). Key prefix `ds_*.gc`.
//!
//! The kNN graph's edge features `[f_i; f_i - f_j]` are built explicitly, `[B, 2C, N k]`
//! with column `i k + j`, and read by the convolutions of docs/architecture.md as written.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::layers::{Aff, ConvGroup, Interaction, ResNetBlock};
use super::nn::{top_k, Conv1x1};
use crate::model::config::Config;
use crate::model::keys;
use crate::model::trace::Trace;

/// The `k` nearest neighbours of each point of `f [B, C, N]` in feature space, nearest
/// first, `u32 [B, N, k]`, from one matrix product and a top-k per row. Each distance is
/// evaluated in the reference's order, `d[i, j] = (-|f_j|^2 - (-2 f_i.f_j)) - |f_i|^2`, so
/// that near-ties round alike. One pair at a time, so the `N x N` block stays one pair's.
pub fn knn(f: &Tensor, k: usize) -> Result<Tensor> {
    let (b, _, n) = f.dims3()?;
    if k > n {
        candle_core::bail!("kNN: {k} neighbours asked of {n} points");
    }
    let per_pair = (0..b)
        .map(|p| {
            let f = f.narrow(0, p, 1)?.contiguous()?;
            let inner = f.transpose(1, 2)?.matmul(&f)?; // [1, N, N]
            let xx = f.sqr()?.sum_keepdim(1)?; // [1, 1, N]
            let d = xx
                .neg()?
                .broadcast_sub(&(inner * -2.0)?)?
                .broadcast_sub(&xx.transpose(1, 2)?)?;
            top_k(&d, k)
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&per_pair, 0)
}

/// The edge features of the kNN graph of `f [B, C, N]` with neighbours `idx u32 [B, N, k]`:
/// `concat(f_i, f_i - f_{idx[i, j]})` at column `i k + j` of `[B, 2C, N k]`.
pub fn graph(f: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let (b, c, n) = f.dims3()?;
    let k = idx.dim(2)?;
    let flat = idx
        .reshape((b, 1, n * k))?
        .broadcast_as((b, c, n * k))?
        .contiguous()?;
    let neighbour = f.contiguous()?.gather(&flat, 2)?;
    let centre = f
        .unsqueeze(3)?
        .broadcast_as((b, c, n, k))?
        .contiguous()?
        .reshape((b, c, n * k))?;
    let diff = (&centre - neighbour)?;
    Tensor::cat(&[centre, diff], 1)
}

/// GCET(k = 9, C, M).
#[derive(Debug, Clone)]
pub struct Gcet {
    k: usize,
    /// `conv.0`, kernel (1,3) stride (1,3), with `conv.1` folded.
    conv0: Conv1x1,
    /// `conv.3`, kernel (1,3), with `conv.4` folded.
    conv3: Conv1x1,
    /// ResNetBlock(2C, C) after the (1,3) convolutions: gives `an`.
    pub change1: ResNetBlock,
    /// ResNetBlock(2C, 2C) over the edges, before the max over neighbours.
    pub mlp1: ResNetBlock,
    /// ResNetBlock(2C, C) after the max: gives `mx`.
    pub change2: ResNetBlock,
    /// Cluster assignment of `an`.
    pub conv_group1: ConvGroup,
    /// Cluster assignment of `mx`.
    pub conv_group2: ConvGroup,
    /// Recovers `fa` with `mx`'s assignment.
    pub conv_group3: ConvGroup,
    /// Recovers `fm` with `an`'s assignment.
    pub conv_group4: ConvGroup,
    /// Self-attention of the structure clusters.
    pub inter1: Interaction,
    /// Self-attention of the credible clusters.
    pub inter2: Interaction,
    /// Structure clusters attending to the credible ones.
    pub intra1: Interaction,
    /// Credible clusters attending to the structure ones.
    pub intra2: Interaction,
    /// Fuses `a_self` and `a_cross` into `fa`.
    pub aff1: Aff,
    /// Fuses `m_self` and `m_cross` into `fm`.
    pub aff2: Aff,
    /// Fuses `up_m` and `up_a`: GCET's output.
    pub aff3: Aff,
}

impl Gcet {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        let (c, m) = (cfg.channels, cfg.gcet_clusters);
        let keys = keys::Gcet::new(&vb);
        let inter = |vb| Interaction::new(vb, c, cfg.attention_reduction);
        let aff = |vb| Aff::new(vb, c, cfg.aff_reduction);
        let group = |vb| ConvGroup::new(vb, c, m);
        let (conv0, conv3) = (&keys.conv0, &keys.conv3);
        Ok(Self {
            k: cfg.k,
            conv0: Conv1x1::load(&conv0.conv, Some(&conv0.bn), 2 * c, 2 * c, 3)?,
            conv3: Conv1x1::load(&conv3.conv, Some(&conv3.bn), 2 * c, 2 * c, 3)?,
            change1: ResNetBlock::new(keys.change1, 2 * c, c, true)?,
            mlp1: ResNetBlock::new(keys.mlp1, 2 * c, 2 * c, true)?,
            change2: ResNetBlock::new(keys.change2, 2 * c, c, true)?,
            conv_group1: group(keys.conv_group1)?,
            conv_group2: group(keys.conv_group2)?,
            conv_group3: group(keys.conv_group3)?,
            conv_group4: group(keys.conv_group4)?,
            inter1: inter(keys.inter1)?,
            inter2: inter(keys.inter2)?,
            intra1: inter(keys.intra1)?,
            intra2: inter(keys.intra2)?,
            aff1: aff(keys.aff1)?,
            aff2: aff(keys.aff2)?,
            aff3: aff(keys.aff3)?,
        })
    }

    /// Neighbours per point.
    pub fn k(&self) -> usize {
        self.k
    }

    /// `f [B, C, N]` -> `[B, C, N]`, with its own kNN graph.
    pub fn forward(&self, f: &Tensor, trace: &Trace) -> Result<Tensor> {
        let idx = knn(f, self.k)?;
        trace.record("knn", &idx);
        let g = graph(f, &idx)?;
        let an = self.structure_context(&g)?;
        trace.record("an", &an);
        let mx = self.credible_context(&g)?;
        trace.record("mx", &mx);
        self.fuse(&an, &mx, trace)
    }

    /// `an`, the structure graph context, from the edges `[B, 2C, N k]`: the (1,3)/3
    /// convolution over the 9 ordered neighbours, the (1,3) one, then `change1`.
    pub fn structure_context(&self, g: &Tensor) -> Result<Tensor> {
        let (b, c2, nk) = g.dims3()?;
        let n = nk / self.k;
        // Column 3 g' + t of a point's 9 is tap t of output column g'; the weight's rows
        // are (channel, tap), so the taps join the channels: [B, (i, t), (n, g')].
        let x = g
            .reshape((b, c2, n, 3, 3))?
            .permute((0, 1, 4, 2, 3))?
            .reshape((b, c2 * 3, n * 3))?;
        let y = self.conv0.forward(&x)?.relu()?; // [B, O, (n, g')]
        let y = y
            .reshape((b, c2, n, 3))?
            .permute((0, 1, 3, 2))?
            .reshape((b, c2 * 3, n))?;
        let an = self.conv3.forward(&y)?.relu()?;
        self.change1.forward(&an)
    }

    /// `mx`, the credible graph context: `mlp1` on all N k edges, max over each point's
    /// neighbours, then `change2`.
    pub fn credible_context(&self, g: &Tensor) -> Result<Tensor> {
        let (b, c2, nk) = g.dims3()?;
        let mx = self
            .mlp1
            .forward(g)?
            .reshape((b, c2, nk / self.k, self.k))?
            .max(D::Minus1)?;
        self.change2.forward(&mx)
    }

    /// Cluster both contexts, attend within and across them, fuse, and recover.
    pub fn fuse(&self, an: &Tensor, mx: &Tensor, trace: &Trace) -> Result<Tensor> {
        let ca = self.conv_group1.cluster(an)?;
        let cm = self.conv_group2.cluster(mx)?;
        trace.record("ca", &ca);
        trace.record("cm", &cm);
        let a_self = self.inter1.forward(&ca, &ca, &ca)?;
        let m_self = self.inter2.forward(&cm, &cm, &cm)?;
        let a_cross = self.intra1.forward(&ca, &cm, &cm)?;
        let m_cross = self.intra2.forward(&cm, &ca, &ca)?;
        for (name, t) in [
            ("a_self", &a_self),
            ("m_self", &m_self),
            ("a_cross", &a_cross),
            ("m_cross", &m_cross),
        ] {
            trace.record(name, t);
        }
        let fa = self.aff1.forward(&a_self, &a_cross)?;
        let fm = self.aff2.forward(&m_self, &m_cross)?;
        trace.record("fa", &fa);
        trace.record("fm", &fm);
        // Cross wiring (docs/architecture.md): fa is spread with mx's assignment, fm with an's.
        let up_m = self.conv_group3.recover(&fa, mx)?;
        let up_a = self.conv_group4.recover(&fm, an)?;
        trace.record("up_m", &up_m);
        trace.record("up_a", &up_a);
        self.aff3.forward(&up_m, &up_a)
    }
}
