//! GCET, the Graph Context Enhance Transformer (spec, "kNN graph" and "GCET"; paper
//! section "Graph Context Enhance Transformer"). Key prefix `ds_*.gc`.
//!
//! From a kNN graph over the point features it builds two graph contexts, a "structure"
//! one (`an`, the (1,3) convolutions over the ordered neighbours) and a "credible" one
//! (`mx`, max over neighbours of a ResNet block), pools each into clusters, lets them
//! attend to themselves and each other, fuses, and spreads them back over the points.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

use super::layers::{Aff, ConvGroup, Interaction, ResNetBlock};
use super::nn::{gather_columns, top_k_row, BatchNorm};
use super::{Config, Trace};

/// The `k` nearest neighbours of each point in feature space, nearest first, `u32 [B, N, k]`.
/// Distances as the spec writes them, `-|f_i|^2 + 2 f_i.f_j - |f_j|^2`, largest first; the
/// point itself comes first.
pub fn knn(f: &Tensor, k: usize) -> Result<Tensor> {
    let (b, _c, n) = f.dims3()?;
    let inner = (f.transpose(1, 2)?.matmul(f)? * -2.0)?;
    let xx = f.sqr()?.sum_keepdim(1)?;
    let d = xx
        .neg()?
        .broadcast_sub(&inner)?
        .broadcast_sub(&xx.transpose(1, 2)?)?;
    let d = d
        .to_dtype(candle_core::DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?;
    let mut idx = Vec::with_capacity(b * n * k);
    for row in d.chunks_exact(n) {
        idx.extend(top_k_row(row, k));
    }
    Tensor::from_vec(idx, (b, n, k), f.device())
}

/// The graph features `[B, 2C, N * k]`: for point `i` and neighbour slot `j`, column
/// `i * k + j` holds `concat(f_i, f_i - f_{idx[i, j]})`.
pub fn graph(f: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let (b, c, n) = f.dims3()?;
    let k = idx.dim(2)?;
    let neighbours = gather_columns(f, &idx.reshape((b, n * k))?)?;
    let centre = f
        .unsqueeze(3)?
        .broadcast_as((b, c, n, k))?
        .reshape((b, c, n * k))?;
    let diff = (&centre - neighbours)?;
    Tensor::cat(&[centre, diff], 1)
}

/// Convolution with kernel (1, 3) and stride (1, 3) over `[B, I, N, W]`: output column `g`
/// reads input columns `3g, 3g + 1, 3g + 2` -> `[B, O, N, W / 3]`. With `W = 3` this is
/// also the stride-1 (1, 3) convolution.
#[derive(Debug, Clone)]
struct Conv1x3 {
    weight: Tensor,
    bias: Tensor,
}

impl Conv1x3 {
    fn new(vb: VarBuilder, in_channels: usize, out_channels: usize) -> Result<Self> {
        // [out, in, 1, 3] row-major is [out, in * 3] with column `i * 3 + t`.
        let weight = vb
            .get((out_channels, in_channels, 1, 3), "weight")?
            .reshape((out_channels, in_channels * 3))?;
        let bias = vb
            .get(out_channels, "bias")?
            .reshape((1, out_channels, 1))?;
        Ok(Self { weight, bias })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, i, n, w) = x.dims4()?;
        let g = w / 3;
        // x[b, i, n, 3g + t] -> columns (i, t), rows (n, g) of one matrix product.
        let cols = x
            .reshape((b, i, n, g, 3))?
            .permute((0, 1, 4, 2, 3))?
            .contiguous()?
            .reshape((b, i * 3, n * g))?;
        let y = self.weight.broadcast_left(b)?.matmul(&cols)?;
        let o = y.dim(1)?;
        y.broadcast_add(&self.bias)?.reshape((b, o, n, g))
    }
}

/// GCET(k = 9, C, M).
#[derive(Debug, Clone)]
pub struct Gcet {
    k: usize,
    conv0: Conv1x3,
    bn1: BatchNorm,
    conv3: Conv1x3,
    bn4: BatchNorm,
    pub change1: ResNetBlock,
    pub mlp1: ResNetBlock,
    pub change2: ResNetBlock,
    pub conv_group1: ConvGroup,
    pub conv_group2: ConvGroup,
    pub conv_group3: ConvGroup,
    pub conv_group4: ConvGroup,
    pub inter1: Interaction,
    pub inter2: Interaction,
    pub intra1: Interaction,
    pub intra2: Interaction,
    pub aff1: Aff,
    pub aff2: Aff,
    pub aff3: Aff,
}

impl Gcet {
    pub fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        let c = cfg.channels;
        let m = cfg.gcet_clusters;
        let conv = vb.pp("conv");
        Ok(Self {
            k: cfg.k,
            conv0: Conv1x3::new(conv.pp(0), 2 * c, 2 * c)?,
            bn1: BatchNorm::new(conv.pp(1), 2 * c)?,
            conv3: Conv1x3::new(conv.pp(3), 2 * c, 2 * c)?,
            bn4: BatchNorm::new(conv.pp(4), 2 * c)?,
            change1: ResNetBlock::new(vb.pp("change1"), 2 * c, c, true)?,
            mlp1: ResNetBlock::new(vb.pp("mlp1"), 2 * c, 2 * c, true)?,
            change2: ResNetBlock::new(vb.pp("change2"), 2 * c, c, true)?,
            conv_group1: ConvGroup::new(vb.pp("conv_group1"), c, m)?,
            conv_group2: ConvGroup::new(vb.pp("conv_group2"), c, m)?,
            conv_group3: ConvGroup::new(vb.pp("conv_group3"), c, m)?,
            conv_group4: ConvGroup::new(vb.pp("conv_group4"), c, m)?,
            inter1: Interaction::new(vb.pp("inter1"), c, cfg.attention_reduction)?,
            inter2: Interaction::new(vb.pp("inter2"), c, cfg.attention_reduction)?,
            intra1: Interaction::new(vb.pp("intra1"), c, cfg.attention_reduction)?,
            intra2: Interaction::new(vb.pp("intra2"), c, cfg.attention_reduction)?,
            aff1: Aff::new(vb.pp("aff1"), c, cfg.aff_reduction)?,
            aff2: Aff::new(vb.pp("aff2"), c, cfg.aff_reduction)?,
            aff3: Aff::new(vb.pp("aff3"), c, cfg.aff_reduction)?,
        })
    }

    /// `f [B, C, N]` -> `[B, C, N]`, computing its own kNN graph.
    pub fn forward(&self, f: &Tensor, trace: &Trace) -> Result<Tensor> {
        let idx = knn(f, self.k)?;
        self.forward_with_neighbours(f, &idx, trace)
    }

    /// The same with the neighbour lists given (`u32 [B, N, k]`), so the block can be
    /// checked alone with the discrete choice fixed.
    pub fn forward_with_neighbours(
        &self,
        f: &Tensor,
        idx: &Tensor,
        trace: &Trace,
    ) -> Result<Tensor> {
        trace.record("knn", idx);
        let g = graph(f, idx)?;
        let an = self.structure_context(&g)?;
        trace.record("an", &an);
        let mx = self.credible_context(&g)?;
        trace.record("mx", &mx);
        self.fuse(&an, &mx, trace)
    }

    /// `an`, the structure graph context: (1,3)/3 over the 9 ordered neighbours, (1,3),
    /// then `change1`. `g [B, 2C, N * k]` -> `[B, C, N]`.
    pub fn structure_context(&self, g: &Tensor) -> Result<Tensor> {
        let (b, c2, nk) = g.dims3()?;
        let n = nk / self.k;
        let an = g.reshape((b, c2, n, self.k))?;
        let an = self
            .bn1
            .forward(&flat(&self.conv0.forward(&an)?)?)?
            .relu()?;
        let an = an.reshape((b, c2, n, 3))?;
        let an = self
            .bn4
            .forward(&flat(&self.conv3.forward(&an)?)?)?
            .relu()?;
        self.change1.forward(&an)
    }

    /// `mx`, the credible graph context: `mlp1` on all N * k edges, max over the
    /// neighbours, then `change2`. `g [B, 2C, N * k]` -> `[B, C, N]`.
    pub fn credible_context(&self, g: &Tensor) -> Result<Tensor> {
        let (b, c2, nk) = g.dims3()?;
        let mx = self.mlp1.forward(g)?;
        let mx = mx.reshape((b, c2, nk / self.k, self.k))?.max(D::Minus1)?;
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
        trace.record("a_self", &a_self);
        trace.record("m_self", &m_self);
        trace.record("a_cross", &a_cross);
        trace.record("m_cross", &m_cross);
        let fa = self.aff1.forward(&a_self, &a_cross)?;
        let fm = self.aff2.forward(&m_self, &m_cross)?;
        trace.record("fa", &fa);
        trace.record("fm", &fm);
        // Cross wiring (spec): fa is spread with mx's assignment, fm with an's.
        let up_m = self.conv_group3.recover(&fa, mx)?;
        let up_a = self.conv_group4.recover(&fm, an)?;
        trace.record("up_m", &up_m);
        trace.record("up_a", &up_a);
        self.aff3.forward(&up_m, &up_a)
    }
}

/// `[B, C, N, W]` -> `[B, C, N * W]`.
fn flat(x: &Tensor) -> Result<Tensor> {
    let (b, c, n, w) = x.dims4()?;
    x.reshape((b, c, n * w))
}
