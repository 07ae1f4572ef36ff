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

/// Everything one forward pass computes, for a batch of `B` pairs of `N` correspondences,
/// in one shape for every architecture of the family: GCT-Net's two pruning blocks and
/// head, or OANet's stages that prune nothing.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct ForwardOutput {
    /// Every stage's logits, in forward order. GCT-Net: `[w0, w1]` of `ds_0` (`[B, N]`,
    /// input order) and of `ds_1` (`[B, N1]`, in the order of `keep[0]`). OANet: one
    /// `[B, N]` per stage (`weights_init`, then each iteration), the last the inlier score.
    pub logits: Vec<Tensor>,
    /// Kept indices of each pruning block, by descending score. GCT-Net: `u32 [B, N1]`
    /// into the input, `u32 [B, N2]` into `ds_0`'s kept set. Empty for OANet, which keeps
    /// every correspondence.
    pub keep: Vec<Tensor>,
    /// GCGT's guiding samples of each GCT-Net DS block (top `sample_rate` by `w0`); empty
    /// for OANet.
    pub sample: Vec<Tensor>,
    /// GCT-Net's eight-point head logits, `[B, 2, N2]`; `None` for OANet, whose
    /// eight-point weights are its last logits.
    pub w2: Option<Tensor>,
    /// The essential matrix of each pair from the last eight-point step, unit Frobenius
    /// norm (its sign is arbitrary); `None` where that step had no non-zero weight.
    pub essential: Vec<Option<Matrix3<f64>>>,
    /// Symmetric epipolar distance of every input correspondence to its pair's E, `[B][N]`
    /// (`None` where the pair has no E).
    pub epipolar_distance: Vec<Option<Vec<f64>>>,
    /// The E of every stage before the last, `[stage][pair]` (OANet's iterations feed
    /// each stage's residual to the next); empty for GCT-Net.
    pub stage_essential: Vec<Vec<Option<Matrix3<f64>>>>,
}
