//! What the network hands back, the same from either backend: one DS block's scores,
//! choices and survivors ([`DsOutput`], docs/architecture.md, "DS block"), and a whole
//! forward pass ([`ForwardOutput`], "GCT-Net (top level)").

use candle_core::Tensor;
use nalgebra::Matrix3;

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
    /// `w0` of the kept points, in `keep` order, `[B, N']`.
    pub w0_kept: Tensor,
    /// `w1` of the kept points, in `keep` order (the sorted top values), `[B, N']`.
    pub w1_kept: Tensor,
    /// GCGT's output features of the kept points, `[B, C, N']`.
    pub features_kept: Tensor,
}

/// Everything one forward pass computes, for a batch of `B` pairs of `N` correspondences.
#[derive(Debug, Clone)]
pub struct ForwardOutput {
    /// The four stage logits `[w0, w1]` of `ds_0` (`[B, N]`, input order) and of `ds_1`
    /// (`[B, N1]`, in the order of `keep[0]`).
    pub logits: [Tensor; 4],
    /// Kept indices of each DS block: `u32 [B, N1]` into the input, `u32 [B, N2]` into
    /// `ds_0`'s kept set, each by descending `w1`.
    pub keep: [Tensor; 2],
    /// GCGT's guiding samples of each DS block (top `sample_rate` by `w0`).
    pub sample: [Tensor; 2],
    /// The eight-point head's logits, `[B, 2, N2]`.
    pub w2: Tensor,
    /// The essential matrix of each pair, unit Frobenius norm (its sign is arbitrary);
    /// `None` where the eight-point step had no non-zero weight.
    pub essential: Vec<Option<Matrix3<f64>>>,
    /// Symmetric epipolar distance of every input correspondence to its pair's E, `[B][N]`
    /// (`None` where the pair has no E).
    pub epipolar_distance: Vec<Option<Vec<f64>>>,
}
