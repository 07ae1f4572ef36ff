//! The DS block, one pruning module (docs/architecture.md, "DS block"; keys `ds_0`, `ds_1`): embed the
//! correspondences, ResNet blocks, GCET, ResNet blocks, a first score `w0`, GCGT guided by
//! the top `sample_rate` points by `w0`, a second score `w1`, and keep the top `keep_rate`
//! by `w1`.

use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

use super::gcet::{knn_pair, Gcet};
use super::gcgt::Gcgt;
use super::kernels::{self, Mat, Real, Terms};
use super::layers::ResNetStack;
use super::nn::{dispatch, top_k_row, Conv1x1, ConvBn, RecordMat};
use crate::model::config::Config;
use crate::model::keys;
use crate::model::output::DsOutput;
use crate::model::trace::Trace;

#[derive(Debug, Clone)]
/// One DS block (`ds_0` or `ds_1`).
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
        // With one-term bf16 products, the embedding and the first ResNet stack (the layers
        // from the coordinates to the first kNN graph) stay f32: their bf16 rounding moved
        // the first block's kept set by 30 %, and they cost a few percent of the pass
        // (measured: docs/performance.md, "bf16 matrix products").
        let input_layers = match kernels::bf16_weights_kernel() {
            Some((_, Terms::One)) => None,
            other => other,
        };
        let (conv, res_module1) = kernels::with_bf16_weights(input_layers, || -> Result<_> {
            Ok((
                ConvBn::new(k.conv.conv, k.conv.bn, in_channels, c)?,
                ResNetStack::new(k.res_module1, c, cfg.res_blocks)?,
            ))
        })?;
        Ok(Self {
            conv,
            res_module1,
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

    /// `x [B, N, Cin]` (channels last, as the checkpoint's `[B, 1, N, Cin]`).
    pub fn forward(&self, x: &Tensor, trace: &Trace) -> Result<DsOutput> {
        let (b, n, cin) = x.dims3()?;
        if n < self.gc.k() || Config::count(n, self.sample_rate) == 0 {
            candle_core::bail!(
                "DS block: {n} points, but the kNN needs {} and GCGT at least one sample",
                self.gc.k()
            );
        }
        if cin != self.conv.in_channels() {
            candle_core::bail!(
                "DS block: {cin} input channels, expected {}",
                self.conv.in_channels()
            );
        }
        dispatch!(self.conv.dtype(), T => {
            let x = kernels::mats::<T>(x)?;
            let out = trace.per_pair(b, |p, tr| self.run(&x[p], tr))?;
            DsPair::stack(&out)
        })
    }

    /// One pair, `x [N, Cin]`.
    pub(crate) fn run<T: Real>(&self, x: &Mat<T>, trace: &Trace) -> Result<DsPair<T>> {
        let n = x.rows;
        let mut h = self.conv.run(x.view().t());
        kernels::relu(&mut h);
        trace.record_mat("conv", &h)?;
        let h = self.res_module1.run(h);
        trace.record_mat("res_module1", &h)?;
        let idx = knn_pair(&h, self.gc.k());
        let h = self.gc.run(&h, &idx, &trace.scope("gc"))?;
        trace.record_mat("gc", &h)?;
        let h = self.res_module2.run(h);
        trace.record_mat("res_module2", &h)?;
        let w0 = self.linear_0.run(h.view()).data;
        trace.record_with("w0", || Tensor::from_slice(&w0, (1, n), &Device::Cpu))?;

        let sample = top_k_row(&w0, Config::count(n, self.sample_rate));
        trace.record_with("sample", || {
            Tensor::from_slice(&sample, (1, sample.len()), &Device::Cpu)
        })?;
        let guide = h.gather_cols(&sample);
        let h = self.gsg.run(&h, &guide, &trace.scope("gsg"))?;
        trace.record_mat("gsg", &h)?;
        let w1 = self.linear_1.run(h.view()).data;
        trace.record_with("w1", || Tensor::from_slice(&w1, (1, n), &Device::Cpu))?;

        let keep = top_k_row(&w1, Config::count(n, self.keep_rate));
        trace.record_with("keep", || {
            Tensor::from_slice(&keep, (1, keep.len()), &Device::Cpu)
        })?;
        let x_kept = Mat::from_vec(
            keep.len(),
            4,
            keep.iter()
                .flat_map(|&i| x.row(i as usize)[..4].iter().copied())
                .collect(),
        );
        let pick = |w: &[T]| keep.iter().map(|&i| w[i as usize]).collect();
        Ok(DsPair {
            x_kept,
            w0_kept: pick(&w0),
            w1_kept: pick(&w1),
            features_kept: h.gather_cols(&keep),
            w0,
            w1,
            sample,
            keep,
        })
    }
}

/// One pair's [`DsOutput`].
pub(crate) struct DsPair<T> {
    pub w0: Vec<T>,
    pub w1: Vec<T>,
    pub sample: Vec<u32>,
    pub keep: Vec<u32>,
    pub x_kept: Mat<T>,
    pub w0_kept: Vec<T>,
    pub w1_kept: Vec<T>,
    pub features_kept: Mat<T>,
}

impl<T: Real> DsPair<T> {
    /// `[B, len]` from one row per pair.
    pub(crate) fn rows<V: candle_core::WithDType>(
        rows: impl Iterator<Item = Vec<V>>,
    ) -> Result<Tensor> {
        let rows: Vec<Vec<V>> = rows.collect();
        let len = rows.first().map_or(0, Vec::len);
        Tensor::from_vec(rows.concat(), (rows.len(), len), &Device::Cpu)
    }

    pub(crate) fn stack(pairs: &[Self]) -> Result<DsOutput> {
        Ok(DsOutput {
            w0: Self::rows(pairs.iter().map(|p| p.w0.clone()))?,
            w1: Self::rows(pairs.iter().map(|p| p.w1.clone()))?,
            sample: Self::rows(pairs.iter().map(|p| p.sample.clone()))?,
            keep: Self::rows(pairs.iter().map(|p| p.keep.clone()))?,
            x_kept: kernels::stack(&pairs.iter().map(|p| p.x_kept.clone()).collect::<Vec<_>>())?,
            w0_kept: Self::rows(pairs.iter().map(|p| p.w0_kept.clone()))?,
            w1_kept: Self::rows(pairs.iter().map(|p| p.w1_kept.clone()))?,
            features_kept: kernels::stack(
                &pairs
                    .iter()
                    .map(|p| p.features_kept.clone())
                    .collect::<Vec<_>>(),
            )?,
        })
    }
}
