//! GCET, the Graph Context Enhance Transformer (docs/architecture.md, "kNN graph" and "GCET"; paper
//! section "Graph Context Enhance Transformer"). Key prefix `ds_*.gc`.
//!
//! From a kNN graph over the point features it builds two graph contexts, a "structure"
//! one (`an`, the (1,3) convolutions over the ordered neighbours) and a "credible" one
//! (`mx`, max over neighbours of a ResNet block), pools each into clusters, lets them
//! attend to themselves and each other, fuses, and spreads them back over the points.
//!
//! The edge features `[f_i; f_i - f_j]` are never built: every convolution that reads them
//! directly (`conv.0`, and `mlp1`'s `left.0` and `right.0`) is linear in them, so with its
//! weight split as `W = [Wa | Wb]` over the two halves,
//! `W [f_i; f_i - f_j] = (Wa + Wb) f_i - Wb f_j`: both products are taken once per point
//! and combined per edge by a gather (docs/architecture.md, "GCET"; the identity is exact up to rounding).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use super::kernels::{self, matmul_into_with, simd, top_k_of, Mat, Real, Scratch, View};
use super::layers::{expect_channels, Aff, ConvGroup, Edges, Interaction, ResNetBlock};
use super::nn::{dispatch, Conv1x1, EdgeConv, RecordMat};
use crate::model::batch_norm::{bn_affine, fold_rows};
use crate::model::config::Config;
use crate::model::host::values;
use crate::model::keys;
use crate::model::trace::Trace;

/// kNN of the columns of one pair's `f [C, N]`, `N * k` indices. Rows of the distance
/// matrix are computed in blocks and reduced to their top k at once, so memory stays
/// linear in N. Each entry is evaluated in the reference's order,
/// `d[i, j] = (-|f_j|^2 - (-2 f_i.f_j)) - |f_i|^2`, so that near-ties round alike.
pub(crate) fn knn_pair<T: Real>(f: &Mat<T>, k: usize) -> Vec<u32> {
    let (c, n) = (f.rows, f.cols);
    let ft = f.transpose(); // [N, C]: each block's rows are contiguous
    let xx: Vec<T> = ft
        .data
        .chunks(c.max(1))
        .map(|r| T::from_f64(r.iter().map(|&v| (v * v).to_f64()).sum::<f64>()))
        .collect();
    const BLOCK: usize = 256;
    let mut out = vec![0u32; n * k];
    let two = T::from_f64(-2.0);
    out.par_chunks_mut(BLOCK * k)
        .enumerate()
        .for_each(|(bi, out)| {
            let i0 = bi * BLOCK;
            let rows = out.len() / k;
            let mut d = Scratch::<T>::new(rows * n);
            matmul_into_with(
                &mut d,
                View::dense(&ft.data[i0 * c..(i0 + rows) * c], rows, c),
                f.view(),
                false,
                false,
            );
            let mut idx = Vec::with_capacity(n);
            for (r, (drow, orow)) in d.chunks_mut(n).zip(out.chunks_mut(k)).enumerate() {
                let xi = xx[i0 + r];
                simd(
                    #[inline(always)]
                    || {
                        for (v, &xj) in drow.iter_mut().zip(&xx) {
                            *v = (-xj - two * *v) - xi;
                        }
                        top_k_of(drow, k, &mut idx);
                    },
                );
                orow.copy_from_slice(&idx);
            }
        });
    out
}

/// A kNN graph: the point features `[B, C, N]` and the neighbour lists `u32 [B, N, k]`.
/// Its edge features `concat(f_i, f_i - f_{idx[i, j]})` at column `i * k + j` of
/// `[B, 2C, N * k]` are what the convolutions of docs/architecture.md read; the fused engine never builds
/// them (see the module doc).
#[derive(Debug, Clone)]
pub struct Graph {
    features: Tensor,
    neighbours: Tensor,
}

impl Graph {
    /// The point features `[B, C, N]` the graph was built on.
    pub fn features(&self) -> &Tensor {
        &self.features
    }

    /// The neighbour lists, `u32 [B, N, k]`, nearest first.
    pub fn neighbours(&self) -> &Tensor {
        &self.neighbours
    }

    fn pair<T: Real>(&self, b: usize) -> Result<(Mat<T>, Vec<u32>)> {
        let f = Mat::from_tensor(&self.features, b)?;
        let idx = self.neighbours.get(b)?.flatten_all()?.to_vec1::<u32>()?;
        Ok((f, idx))
    }
}

/// The kNN graph of `f [B, C, N]` with neighbours `idx u32 [B, N, k]` (checked).
pub fn graph(f: &Tensor, idx: &Tensor) -> Result<Graph> {
    let (b, _c, n) = f.dims3()?;
    let (bi, ni, _k) = idx.dims3()?;
    if (bi, ni) != (b, n) {
        candle_core::bail!(
            "graph: neighbours {:?} for features {:?}",
            idx.dims(),
            f.dims()
        );
    }
    let neighbours = idx.to_dtype(candle_core::DType::U32)?;
    let max = neighbours.flatten_all()?.max(0)?.to_scalar::<u32>()?;
    if max as usize >= n {
        candle_core::bail!("graph: neighbour index {max} out of range for {n} points");
    }
    Ok(Graph {
        features: f.clone(),
        neighbours,
    })
}

/// Convolution with kernel (1, 3) and stride (1, 3) over `[B, I, N, W]`: output column `g`
/// reads input columns `3g, 3g + 1, 3g + 2` -> `[B, O, N, W / 3]`. With `W = 3` this is
/// also the stride-1 (1, 3) convolution.
///
/// GCET.conv's second (1,3) convolution reads the three columns of the first's output,
/// stored `[(I, g), N]`, i.e. row `i * 3 + g`, so that the checkpoint's `[O, I, 1, 3]`
/// weight is already the `[O, I * 3]` left operand of one matrix product.
fn conv1x3(vb: &VarBuilder, bn: &VarBuilder, channels: usize) -> Result<Conv1x1> {
    let mut w = values(&vb.get((channels, channels, 1, 3), "weight")?)?;
    let mut b = values(&vb.get(channels, "bias")?)?;
    let (s, t) = bn_affine(bn, channels)?;
    fold_rows(&mut w, &mut b, channels * 3, &s, &t);
    Conv1x1::from_f64(&w, &b, channels * 3, vb.dtype())
}

/// GCET(k = 9, C, M).
#[derive(Debug, Clone)]
pub struct Gcet {
    k: usize,
    /// `conv.0` with `conv.1` folded, per point.
    conv0: EdgeConv,
    /// `conv.3` with `conv.4` folded.
    conv3: Conv1x1,
    /// ResNetBlock(2C, C) after the (1,3) convolutions: gives `an`.
    pub change1: ResNetBlock,
    /// ResNetBlock(2C, 2C) over the edges, before the max over neighbours.
    mlp1: ResNetBlock<Edges>,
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
        let c = cfg.channels;
        let m = cfg.gcet_clusters;
        let dtype = vb.dtype();
        let keys = keys::Gcet::new(&vb);
        let c0 = &keys.conv0.conv;
        let w0 = values(&c0.get((2 * c, 2 * c, 1, 3), "weight")?)?;
        let b0 = values(&c0.get(2 * c, "bias")?)?;
        let bn1 = bn_affine(&keys.conv0.bn, 2 * c)?;
        let inter = |vb| Interaction::new(vb, c, cfg.attention_reduction);
        let aff = |vb| Aff::new(vb, c, cfg.aff_reduction);
        let group = |vb| ConvGroup::new(vb, c, m);
        Ok(Self {
            k: cfg.k,
            conv0: EdgeConv::new(&w0, &b0, c, 3, Some(bn1), dtype)?,
            conv3: conv1x3(&keys.conv3.conv, &keys.conv3.bn, 2 * c)?,
            change1: ResNetBlock::new(keys.change1, 2 * c, c, true)?,
            mlp1: ResNetBlock::on_edges(keys.mlp1, c)?,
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

    pub(crate) fn k(&self) -> usize {
        self.k
    }

    fn channels(&self) -> usize {
        self.conv0.in_channels()
    }

    /// `f [B, C, N]` -> `[B, C, N]` with the neighbour lists given (`u32 [B, N, k]`), so
    /// the block can be run alone with the discrete choice fixed (the forward pass finds
    /// them itself).
    pub fn forward_with_neighbours(
        &self,
        f: &Tensor,
        idx: &Tensor,
        trace: &Trace,
    ) -> Result<Tensor> {
        let g = self.checked(f, idx)?;
        dispatch!(self.conv3.dtype(), T => {
            let b = f.dim(0)?;
            let out = trace.per_pair(b, |p, tr| {
                let (f, idx) = g.pair::<T>(p)?;
                self.run(&f, &idx, tr)
            })?;
            kernels::stack(&out)
        })
    }

    fn checked(&self, f: &Tensor, idx: &Tensor) -> Result<Graph> {
        expect_channels("GCET", f, self.channels())?;
        let g = graph(f, idx)?;
        if g.neighbours.dim(2)? != self.k {
            candle_core::bail!("GCET: {} neighbours given, k = {}", idx.dim(2)?, self.k);
        }
        Ok(g)
    }

    /// One pair: `f [C, N]` and its neighbour lists `idx [N * k]`.
    pub(crate) fn run<T: Real>(&self, f: &Mat<T>, idx: &[u32], trace: &Trace) -> Result<Mat<T>> {
        trace.record_with("knn", || {
            Tensor::from_slice(idx, (1, f.cols, self.k), &candle_core::Device::Cpu)
        })?;
        let an = self.structure_pair(f, idx, trace);
        trace.record_mat("an", &an)?;
        let mx = self.credible_pair(f, idx, trace);
        trace.record_mat("mx", &mx)?;
        self.fuse_pair(&an, &mx, trace)
    }

    /// `an`, the structure graph context: (1,3)/3 over the 9 ordered neighbours, (1,3),
    /// then `change1`. `[B, C, N]` -> `[B, C, N]`.
    pub fn structure_context(&self, g: &Graph) -> Result<Tensor> {
        let g = self.checked(&g.features, &g.neighbours)?;
        dispatch!(self.conv3.dtype(), T => {
            let out = (0..g.features.dim(0)?)
                .map(|p| {
                    let (f, idx) = g.pair::<T>(p)?;
                    Ok(self.structure_pair(&f, &idx, &Trace::off()))
                })
                .collect::<Result<Vec<_>>>()?;
            kernels::stack(&out)
        })
    }

    /// `mx`, the credible graph context: `mlp1` on all N * k edges, max over the
    /// neighbours, then `change2`. `[B, C, N]` -> `[B, C, N]`.
    pub fn credible_context(&self, g: &Graph) -> Result<Tensor> {
        let g = self.checked(&g.features, &g.neighbours)?;
        dispatch!(self.conv3.dtype(), T => {
            let out = (0..g.features.dim(0)?)
                .map(|p| {
                    let (f, idx) = g.pair::<T>(p)?;
                    Ok(self.credible_pair(&f, &idx, &Trace::off()))
                })
                .collect::<Result<Vec<_>>>()?;
            kernels::stack(&out)
        })
    }

    /// `trace` only marks the sub-steps' times (their names are not golden names).
    fn structure_pair<T: Real>(&self, f: &Mat<T>, idx: &[u32], trace: &Trace) -> Mat<T> {
        let (n, k) = (f.cols, self.k);
        let (centre, nb) = self.conv0.products(f);
        trace.mark("conv.0");
        let o = centre.rows;
        // y[o * 3 + g, i] = relu(centre[o, i] - sum_t nb[t * O + o, idx[i, 3g + t]]).
        let lists = kernels::Neighbours::new(idx, n, k);
        let mut y = Scratch::<T>::new(o * 3 * n);
        y.par_chunks_mut(3 * n).enumerate().for_each(|(oc, rows)| {
            let p = centre.row(oc);
            let q = [nb.row(oc), nb.row(o + oc), nb.row(2 * o + oc)];
            simd(
                #[inline(always)]
                || {
                    for (g, row) in rows.chunks_mut(n).enumerate() {
                        kernels::relu_centre_minus_taps(row, &lists, p, q, 3 * g);
                    }
                },
            )
        });
        trace.mark("conv.0.edges");
        let mut an = self.conv3.run(View::dense(&y, o * 3, n));
        kernels::relu(&mut an);
        trace.mark("conv.3");
        self.change1.run(&an)
    }

    /// `trace` only marks the sub-steps' times (their names are not golden names).
    fn credible_pair<T: Real>(&self, f: &Mat<T>, idx: &[u32], trace: &Trace) -> Mat<T> {
        let mx = self
            .mlp1
            .run_max_over_neighbours(f, idx, self.k, &trace.scope("mlp1"));
        self.change2.run(&mx)
    }

    /// Cluster both contexts, attend within and across them, fuse, and recover.
    fn fuse_pair<T: Real>(&self, an: &Mat<T>, mx: &Mat<T>, trace: &Trace) -> Result<Mat<T>> {
        let (ca, cm) = rayon::join(
            || self.conv_group1.run_cluster(an),
            || self.conv_group2.run_cluster(mx),
        );
        trace.record_mat("ca", &ca)?;
        trace.record_mat("cm", &cm)?;
        // Four small attentions, independent of one another.
        let ((a_self, m_self), (a_cross, m_cross)) = rayon::join(
            || {
                rayon::join(
                    || self.inter1.run(&ca, &ca, &ca),
                    || self.inter2.run(&cm, &cm, &cm),
                )
            },
            || {
                rayon::join(
                    || self.intra1.run(&ca, &cm, &cm),
                    || self.intra2.run(&cm, &ca, &ca),
                )
            },
        );
        trace.record_mat("a_self", &a_self)?;
        trace.record_mat("m_self", &m_self)?;
        trace.record_mat("a_cross", &a_cross)?;
        trace.record_mat("m_cross", &m_cross)?;
        let (fa, fm) = rayon::join(
            || self.aff1.run(&a_self, &a_cross),
            || self.aff2.run(&m_self, &m_cross),
        );
        trace.record_mat("fa", &fa)?;
        trace.record_mat("fm", &fm)?;
        // Cross wiring (docs/architecture.md): fa is spread with mx's assignment, fm with an's.
        let (up_m, up_a) = rayon::join(
            || self.conv_group3.run_recover(&fa, mx),
            || self.conv_group4.run_recover(&fm, an),
        );
        trace.record_mat("up_m", &up_m)?;
        trace.record_mat("up_a", &up_a)?;
        Ok(self.aff3.run(&up_m, &up_a))
    }
}
