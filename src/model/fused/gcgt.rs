//! GCGT, the Graph Context Guidance Transformer (docs/architecture.md, "Transformer layer" and "GCGT";
//! paper section "Graph Context Guidance Transformer"). Key prefix `ds_*.gsg`.
//!
//! The clusters of all points attend, through one transformer layer, to the clusters of
//! the most confident points (the top `sample_rate` by `w0`); a side path mixes clusters
//! with a convolution over the cluster axis; both are fused and spread back over the points.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use super::kernels::{self, matmul_into_with, Mat, Real, View};
use super::layers::{expect_channels, Aff, ConvGroup, OaFilter};
use super::nn::{dispatch, per_pair2, LayerNorm, Linear, RecordMat};
use crate::model::config::Config;
use crate::model::keys;
use crate::model::trace::Trace;

/// One transformer layer (4 heads in the released model), no dropout (key prefix `gsg.transformer`): queries from
/// `x`, keys and values from `y`, post-norm residuals.
#[derive(Debug, Clone)]
pub struct TransformerLayer {
    heads: usize,
    dim: usize,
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
            dim: d,
            proj_q: Linear::new(k.proj_q, d, d)?,
            proj_k: Linear::new(k.proj_k, d, d)?,
            proj_v: Linear::new(k.proj_v, d, d)?,
            linear: Linear::new(k.linear, d, d)?,
            norm: LayerNorm::new(k.norm, d)?,
            expand: Linear::new(k.expand, d, 2 * d)?,
            squeeze: Linear::new(k.squeeze, 2 * d, d)?,
            out_norm: LayerNorm::new(k.out_norm, d)?,
        })
    }

    /// `x [B, L, d]`, `y [B, L', d]` -> `[B, L, d]`.
    pub fn forward(&self, x: &Tensor, y: &Tensor) -> Result<Tensor> {
        for t in [x, y] {
            let (_, _, d) = t.dims3()?;
            if d != self.dim {
                candle_core::bail!("transformer: width {d}, expected {}", self.dim);
            }
        }
        dispatch!(self.proj_q.dtype(), T => per_pair2::<T>(x, y, |x, y| self.run(x, y)))
    }

    pub(crate) fn run<T: Real>(&self, x: &Mat<T>, y: &Mat<T>) -> Mat<T> {
        let (l, d) = (x.rows, x.cols);
        let lk = y.rows;
        let dh = d / self.heads;
        let q = self.proj_q.run(x);
        let k = self.proj_k.run(y);
        let v = self.proj_v.run(y);
        let scale = T::from_f64((dh as f64).sqrt());
        // Channel `head * dh + c` belongs to head `head`: each head reads strided column
        // blocks of q, k, v and writes its block of h.
        let head = |hd: usize| -> Vec<T> {
            fn cols<T>(m: &Mat<T>, rows: usize, at: usize, dh: usize, d: usize) -> View<'_, T> {
                View {
                    data: &m.data[at..],
                    rows,
                    cols: dh,
                    rs: d as isize,
                    cs: 1,
                }
            }
            let at = hd * dh;
            let mut s = vec![T::zero(); l * lk];
            matmul_into_with(
                &mut s,
                cols(&q, l, at, dh, d),
                cols(&k, lk, at, dh, d).t(),
                false,
                false,
            );
            kernels::simd(
                #[inline(always)]
                || s.iter_mut().for_each(|v| *v /= scale),
            );
            let mut s = Mat::from_vec(l, lk, s);
            kernels::softmax_rows(&mut s);
            let mut o = vec![T::zero(); l * dh];
            matmul_into_with(&mut o, s.view(), cols(&v, lk, at, dh, d), false, false);
            o
        };
        let per_head: Vec<Vec<T>> = (0..self.heads).into_par_iter().map(head).collect();
        let mut h = Mat::zeros(l, d);
        for (hd, o) in per_head.iter().enumerate() {
            for (r, row) in o.chunks(dh).enumerate() {
                h.data[r * d + hd * dh..r * d + (hd + 1) * dh].copy_from_slice(row);
            }
        }
        let mut s = self.linear.run(&h);
        kernels::add_assign(&mut s, x);
        self.norm.apply(&mut s);
        let mut e = self.expand.run(&s);
        kernels::relu(&mut e);
        let mut ff = self.squeeze.run(&e);
        kernels::add_assign(&mut ff, &s);
        self.out_norm.apply(&mut ff);
        ff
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
        let c = self.conv_group1.in_channels();
        expect_channels("GCGT", q, c)?;
        expect_channels("GCGT", v, c)?;
        dispatch!(self.conv_group1.dtype(), T => {
            let (q, v) = (kernels::mats::<T>(q)?, kernels::mats::<T>(v)?);
            if q.len() != v.len() {
                candle_core::bail!("GCGT: batch sizes {} and {} differ", q.len(), v.len());
            }
            let out = trace.per_pair(q.len(), |p, tr| self.run(&q[p], &v[p], tr))?;
            kernels::stack(&out)
        })
    }

    pub(crate) fn run<T: Real>(&self, q: &Mat<T>, v: &Mat<T>, trace: &Trace) -> Result<Mat<T>> {
        let (cq, cv) = rayon::join(
            || self.conv_group1.run_cluster(q),
            || self.conv_group2.run_cluster(v),
        );
        trace.record_mat("cq", &cq)?;
        trace.record_mat("cv", &cv)?;
        let (s, t) = rayon::join(
            || self.side.run(&cq),
            || self.transformer.run(&cq.transpose(), &cv.transpose()),
        );
        trace.record_mat("side", &s)?;
        trace.record_mat("transformer", &t)?;
        let mut t = t.transpose();
        kernels::add_assign(&mut t, &cq);
        let f = self.aff1.run(&t, &s);
        let f = self.conv_group3.run_recover(&f, q);
        Ok(self.aff2.run(&f, q))
    }
}
