//! The blocks that more than one module uses, each defined once (docs/architecture.md,
//! "Blocks"): the ResNet block, attentional feature fusion (AFF), the Interaction attention
//! between clustered contexts, the `conv_group` of differentiable pooling (cluster) and
//! unpooling (recover), and the Order-Aware filter (GCGT's side path, OANet's `l2`;
//! docs/oanet.md, "OAFilter"). Features are `[B, C, L]`.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::ops::{sigmoid, softmax_last_dim};
use candle_nn::VarBuilder;

use super::nn::{instance_norm, BatchNorm, Conv1x1, ConvBn};
use crate::model::constants::{IN_EPS, IN_EPS_GROUP};
use crate::model::keys;

/// ResNetBlock(in, out, pre): keys `right.0`, `left.0` conv, `left.1` IN, `left.2` BN,
/// `left.3` ReLU, `left.4` conv, `left.5` IN, `left.6` BN. The instance norms run over all
/// of `L` (for GCET's `mlp1`, all `N * k` edges).
#[derive(Debug, Clone)]
pub struct ResNetBlock {
    right: Option<Conv1x1>,
    conv0: Conv1x1,
    bn2: BatchNorm,
    conv4: Conv1x1,
    bn6: BatchNorm,
}

impl ResNetBlock {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, in_channels: usize, out_channels: usize, pre: bool) -> Result<Self> {
        let k = keys::ResNetBlock::new(&vb);
        let right = if pre {
            Some(Conv1x1::new(k.right, in_channels, out_channels)?)
        } else {
            // Present in the checkpoint even when the shortcut is the identity: read (so
            // its shape is checked) and dropped.
            if k.right.contains_tensor("weight") || k.right.contains_tensor("bias") {
                Conv1x1::new(k.right, in_channels, out_channels)?;
            }
            None
        };
        Ok(Self {
            right,
            conv0: Conv1x1::new(k.conv0, in_channels, out_channels)?,
            bn2: BatchNorm::new(k.bn2, out_channels)?,
            conv4: Conv1x1::new(k.conv4, out_channels, out_channels)?,
            bn6: BatchNorm::new(k.bn6, out_channels)?,
        })
    }
}

impl Module for ResNetBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv0.forward(x)?;
        let y = self.bn2.forward(&instance_norm(&y, IN_EPS)?)?.relu()?;
        let y = self.conv4.forward(&y)?;
        let y = self.bn6.forward(&instance_norm(&y, IN_EPS)?)?;
        let shortcut = match &self.right {
            Some(right) => right.forward(x)?,
            None => x.clone(),
        };
        (y + shortcut)?.relu()
    }
}

/// A sequence of ResNet blocks under keys `0..n` (`res_module1`, `res_module2`).
#[derive(Debug, Clone)]
pub struct ResNetStack {
    blocks: Vec<ResNetBlock>,
}

impl ResNetStack {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, channels: usize, blocks: usize) -> Result<Self> {
        let blocks = (0..blocks)
            .map(|i| ResNetBlock::new(keys::resnet_stack_block(&vb, i), channels, channels, false))
            .collect::<Result<_>>()?;
        Ok(Self { blocks })
    }
}

impl Module for ResNetStack {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.blocks.iter().try_fold(x.clone(), |h, b| b.forward(&h))
    }
}

/// AFF(C, r), attentional feature fusion: `a = x + r`,
/// `w = sigmoid(local(a) + global(a))`, output `2 x w + 2 r (1 - w)`; `global` averages
/// over the point axis first.
#[derive(Debug, Clone)]
pub struct Aff {
    local0: ConvBn,
    local3: ConvBn,
    global1: ConvBn,
    global4: ConvBn,
}

impl Aff {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, channels: usize, reduction: usize) -> Result<Self> {
        let inner = channels / reduction;
        let k = keys::Aff::new(&vb);
        Ok(Self {
            local0: ConvBn::new(k.local0.conv, k.local0.bn, channels, inner)?,
            local3: ConvBn::new(k.local3.conv, k.local3.bn, inner, channels)?,
            global1: ConvBn::new(k.global1.conv, k.global1.bn, channels, inner)?,
            global4: ConvBn::new(k.global4.conv, k.global4.bn, inner, channels)?,
        })
    }

    /// `x, r [B, C, L]` -> `[B, C, L]`.
    pub fn forward(&self, x: &Tensor, r: &Tensor) -> Result<Tensor> {
        let a = (x + r)?;
        let local = self.local3.forward(&self.local0.forward(&a)?.relu()?)?;
        let pooled = a.mean_keepdim(D::Minus1)?;
        let global = self
            .global4
            .forward(&self.global1.forward(&pooled)?.relu()?)?;
        let w = sigmoid(&local.broadcast_add(&global)?)?;
        let one_minus = w.affine(-1.0, 1.0)?;
        ((x * &w)? + (r * one_minus)?)? * 2.0
    }
}

/// Interaction(C) (`Interation` in the original code): attention from the queries of one
/// clustered context to the keys and values of another, with the residual on the value
/// source: `n3 + gamma * conv(v softmax(q^T k)^T)`.
#[derive(Debug, Clone)]
pub struct Interaction {
    attq: ConvBn,
    attk: ConvBn,
    attv: ConvBn,
    conv: ConvBn,
    gamma: Tensor,
}

impl Interaction {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, channels: usize, reduction: usize) -> Result<Self> {
        let inner = channels / reduction;
        let k = keys::Interaction::new(&vb);
        let seq = |s: keys::ConvBn, out: usize| ConvBn::new(s.conv, s.bn, channels, out);
        Ok(Self {
            attq: seq(k.attq, inner)?,
            attk: seq(k.attk, inner)?,
            attv: seq(k.attv, channels)?,
            conv: seq(k.conv, channels)?,
            gamma: k.gamma.get(1)?,
        })
    }

    /// `n1` gives queries, `n2` keys, `n3` values; each `[B, C, M]`.
    pub fn forward(&self, n1: &Tensor, n2: &Tensor, n3: &Tensor) -> Result<Tensor> {
        let q = self.attq.forward(n1)?.relu()?;
        let k = self.attk.forward(n2)?.relu()?;
        let v = self.attv.forward(n3)?.relu()?;
        // s[m, m'] = q[:, m] . k[:, m'], unscaled (docs/architecture.md).
        let s = q.transpose(1, 2)?.matmul(&k)?;
        let a = softmax_last_dim(&s)?;
        let o = v.matmul(&a.transpose(1, 2)?)?;
        let o = self.conv.forward(&o)?.relu()?;
        n3 + o.broadcast_mul(&self.gamma)?
    }
}

/// A pre-activation unit: IN (eps 1e-3), BN, ReLU, 1x1 conv. As GCT-Net's `conv_group`
/// (C -> M) its output assigns points to the M clusters of differentiable pooling
/// (cluster, recover; OANet's DiffPool and DiffUnpool); OANet's PointCN is two of them.
#[derive(Debug, Clone)]
pub struct ConvGroup {
    bn: BatchNorm,
    conv: Conv1x1,
}

impl ConvGroup {
    /// Loads a `conv_group` (entries `1` BN, `3` conv) from `vb`.
    pub fn new(vb: VarBuilder, channels: usize, clusters: usize) -> Result<Self> {
        Self::from_keys(keys::ConvGroup::new(&vb), channels, clusters)
    }

    /// Loads the unit at `k`, `in_channels -> out_channels`.
    pub(crate) fn from_keys(
        k: keys::ConvGroup,
        in_channels: usize,
        out_channels: usize,
    ) -> Result<Self> {
        Ok(Self {
            bn: BatchNorm::new(k.bn, in_channels)?,
            conv: Conv1x1::new(k.conv, in_channels, out_channels)?,
        })
    }

    /// The unit on `f [B, in, L]` -> `[B, out, L]`.
    pub fn forward(&self, f: &Tensor) -> Result<Tensor> {
        let h = self.bn.forward(&instance_norm(f, IN_EPS_GROUP)?)?.relu()?;
        self.conv.forward(&h)
    }

    /// Cluster: `F softmax_N(g(F))^T`, `[B, C, N]` -> `[B, C, M]`.
    pub fn cluster(&self, f: &Tensor) -> Result<Tensor> {
        let s = softmax_last_dim(&self.forward(f)?)?;
        f.matmul(&s.transpose(1, 2)?)
    }

    /// Recover: `G softmax_M(g(F_ref))`, spreading `g [B, C, M]` back over the points of
    /// `f_ref [B, C, N]` -> `[B, C, N]`.
    pub fn recover(&self, g: &Tensor, f_ref: &Tensor) -> Result<Tensor> {
        // Laid out [B, N, M], so that the softmax over M runs along the last axis.
        let s_t = softmax_last_dim(&self.forward(f_ref)?.transpose(1, 2)?.contiguous()?)?;
        g.matmul(&s_t.transpose(1, 2)?)
    }
}

/// The Order-Aware filter (OANet's `OAFilter`, docs/oanet.md, "OAFilter"; GCGT's side
/// path) on clusters `x [B, C, M]`: a pre-activation unit over the channels, then, transposed
/// to `[B, M, C]`, a residual BN, ReLU and conv that mixes the clusters (the same for every
/// channel), transposed back, another pre-activation unit, and the residual `+ x`.
#[derive(Debug, Clone)]
pub struct OaFilter {
    conv1: ConvGroup,
    conv2_bn: BatchNorm,
    conv2_conv: Conv1x1,
    conv3: ConvGroup,
}

impl OaFilter {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, channels: usize, clusters: usize) -> Result<Self> {
        let k = keys::OaFilter::new(&vb);
        Ok(Self {
            conv1: ConvGroup::from_keys(k.conv1, channels, channels)?,
            conv2_bn: BatchNorm::new(k.conv2_bn, clusters)?,
            conv2_conv: Conv1x1::new(k.conv2_conv, clusters, clusters)?,
            conv3: ConvGroup::from_keys(k.conv3, channels, channels)?,
        })
    }
}

impl Module for OaFilter {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // [B, M, C]: BN over M, conv M -> M.
        let st = self.conv1.forward(x)?.transpose(1, 2)?.contiguous()?;
        let u = self.conv2_bn.forward(&st)?.relu()?;
        let st = (&st + self.conv2_conv.forward(&u)?)?;
        // Back to [B, C, M], IN over M.
        self.conv3.forward(&st.transpose(1, 2)?.contiguous()?)? + x
    }
}
