//! The blocks that more than one module uses, each defined once (docs/architecture.md,
//! "Blocks"): the ResNet block, attentional feature fusion (AFF), the Interaction attention
//! between clustered contexts, the `conv_group` that drives differentiable pooling
//! (cluster) and unpooling (recover), and the Order-Aware filter (GCGT's side path,
//! OANet's `l2`; docs/oanet.md, "OAFilter").
//!
//! Each block has a tensor-level entry (`[B, C, L]`, looping over the batch) and a
//! per-pair `run` on `[C, L]` matrices that the forward pass chains without tensors.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use super::kernels::{self, matmul, Buf, Mat, Real, Scratch};
use super::nn::{dispatch, per_pair, per_pair2, BatchNorm, Conv1x1, ConvBn, EdgeConv};
use crate::model::constants::{IN_EPS, IN_EPS_GROUP};
use crate::model::host::values;
use crate::model::keys;
use crate::model::trace::Trace;

/// Checks that `x [B, C, L]` has `c` channels, so the kernels see the shapes they expect.
pub(crate) fn expect_channels(what: &str, x: &Tensor, c: usize) -> Result<()> {
    let (_, got, _) = x.dims3()?;
    if got != c {
        candle_core::bail!("{what}: expected {c} channels, got {got} ({:?})", x.dims());
    }
    Ok(())
}

/// ResNetBlock(in, out, pre): keys `right.0`, `left.0` conv, `left.1` IN, `left.2` BN,
/// `left.3` ReLU, `left.4` conv, `left.5` IN, `left.6` BN.
///
/// `I` is what the two input convolutions (`left.0` and the shortcut `right.0`) read:
/// point features ([`Points`], every block but one), or the edges of a kNN graph
/// ([`Edges`], GCET's `mlp1`), which are never built (see the GCET module doc).
#[derive(Debug, Clone)]
pub struct ResNetBlock<I = Points> {
    input: I,
    bn2: BatchNorm,
    conv4: Conv1x1,
    bn6: BatchNorm,
}

/// The input convolutions of a ResNet block over point features `[C_in, L]`.
#[derive(Debug, Clone)]
pub struct Points {
    conv0: Conv1x1,
    right: Option<Conv1x1>,
}

/// The input convolutions of a ResNet block over the edge features `[f_i; f_i - f_j]` of
/// a kNN graph of `C`-channel points (input `2C`), each as its two per-point products.
#[derive(Debug, Clone)]
pub struct Edges {
    left0: EdgeConv,
    right0: EdgeConv,
}

impl<I> ResNetBlock<I> {
    /// `left.2`, `left.4`, `left.6`: what follows the first convolution in either form.
    fn with_input(k: keys::ResNetBlock, input: I, out_channels: usize) -> Result<Self> {
        Ok(Self {
            input,
            bn2: BatchNorm::new(k.bn2, out_channels)?,
            conv4: Conv1x1::new(k.conv4, out_channels, out_channels)?,
            bn6: BatchNorm::new(k.bn6, out_channels)?,
        })
    }
}

impl ResNetBlock<Points> {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, in_channels: usize, out_channels: usize, pre: bool) -> Result<Self> {
        let k = keys::ResNetBlock::new(&vb);
        let right = if pre {
            Some(Conv1x1::new(k.right.clone(), in_channels, out_channels)?)
        } else {
            // The checkpoint carries `right.0` even when the shortcut is the identity; it is
            // read (so its shape is checked and the file has no unexplained tensor) and
            // dropped.
            if k.right.contains_tensor("weight") || k.right.contains_tensor("bias") {
                Conv1x1::new(k.right.clone(), in_channels, out_channels)?;
            }
            None
        };
        let conv0 = Conv1x1::new(k.conv0.clone(), in_channels, out_channels)?;
        Self::with_input(k, Points { conv0, right }, out_channels)
    }

    /// `x [B, in, L]` -> `[B, out, L]`; the instance norms run over all of `L`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        expect_channels("ResNet block", x, self.input.conv0.in_channels())?;
        dispatch!(self.input.conv0.dtype(), T => per_pair::<T>(x, |m| self.run(m)))
    }

    pub(crate) fn run<T: Real>(&self, x: &Mat<T>) -> Mat<T> {
        let mut y = self.input.conv0.run(x.view());
        self.bn2.after_instance_norm(&mut y, IN_EPS, true);
        let mut y = self.conv4.run(y.view());
        self.bn6.after_instance_norm(&mut y, IN_EPS, false);
        match &self.input.right {
            Some(right) => kernels::add_relu(&mut y, &right.run(x.view())),
            None => kernels::add_relu(&mut y, x),
        }
        y
    }
}

impl ResNetBlock<Edges> {
    /// ResNetBlock(2C, 2C, pre) over the edges of a kNN graph of `channels`-channel points
    /// (GCET's `mlp1`), loaded from `vb`.
    pub fn on_edges(vb: VarBuilder, channels: usize) -> Result<Self> {
        let c2 = 2 * channels;
        let dtype = vb.dtype();
        let k = keys::ResNetBlock::new(&vb);
        let edge = |conv: &VarBuilder| {
            let (w, b) = Conv1x1::read(conv, c2, c2)?;
            EdgeConv::new(&w, &b, channels, 1, None, dtype)
        };
        let input = Edges {
            left0: edge(&k.conv0)?,
            right0: edge(&k.right)?,
        };
        Self::with_input(k, input, c2)
    }

    /// The block on all `N * k` edges of the graph of `f [C, N]` with neighbour lists `idx
    /// [N * k]`, then the maximum over each point's `k` edges: `[2C, N]`. The instance norms
    /// run over all `N * k` edges. Each step is fused with the gather that reads the
    /// per-point products, so no `[2C, N k]` edge matrix is built except `left.0`'s output
    /// (normalised in place) and `left.4`'s. `trace` marks the sub-steps' times.
    pub(crate) fn run_max_over_neighbours<T: Real>(
        &self,
        f: &Mat<T>,
        idx: &[u32],
        k: usize,
        trace: &Trace,
    ) -> Mat<T> {
        let n = f.cols;
        let nk = n * k;
        let (p, q) = self.input.left0.products(f);
        trace.mark("left0");
        let o = p.rows;
        let (s2, t2) = (self.bn2.scale::<T>(), self.bn2.shift::<T>());
        let eps = T::from_f64(IN_EPS);
        // left.0 per edge, then IN + BN + ReLU of each channel over all N * k edges, each
        // row produced where left.4 reads it (in bf16, straight into its operand).
        let nb = kernels::Neighbours::new(idx, n, k);
        let in1_row = |oc: usize, row: &mut [T]| {
            kernels::simd(
                #[inline(always)]
                || {
                    kernels::edge_differences(row, &nb, p.row(oc), q.row(oc));
                    let (mean, var) = kernels::moments(row);
                    let (a, t) = (s2[oc] / (var + eps).sqrt(), t2[oc]);
                    for v in row.iter_mut() {
                        *v = ((*v - mean) * a + t).maxv(T::zero());
                    }
                },
            )
        };
        let mut z = Scratch::<T>::new(o * nk);
        self.conv4.run_rows_into(nk, in1_row, &mut z);
        // One step: in1 is computed inside left.4 (the profile's `mlp1.left4` holds both).
        trace.mark("left4");
        let (r, s) = self.input.right0.products(f);
        trace.mark("right0");
        let (s6, t6) = (self.bn6.scale::<T>(), self.bn6.shift::<T>());
        // IN + BN of left.4, plus the shortcut right.0 per edge, ReLU, max over neighbours.
        let mut mx = Mat::zeros(o, n);
        mx.data.par_chunks_mut(n).enumerate().for_each(|(oc, out)| {
            let zr = &z[oc * nk..(oc + 1) * nk];
            kernels::simd(
                #[inline(always)]
                || {
                    let (mean, var) = kernels::moments(zr);
                    let a = s6[oc] / (var + eps).sqrt();
                    kernels::max_over_neighbours(
                        out,
                        zr,
                        &nb,
                        r.row(oc),
                        s.row(oc),
                        mean,
                        a,
                        t6[oc],
                    );
                },
            )
        });
        trace.mark("max");
        mx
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

    /// Applies the module.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.blocks.iter().try_fold(x.clone(), |h, b| b.forward(&h))
    }

    pub(crate) fn run<T: Real>(&self, x: Mat<T>) -> Mat<T> {
        self.blocks.iter().fold(x, |h, b| b.run(&h))
    }
}

/// AFF(C, r) (r = 4 in the released model), attentional feature fusion: `w = sigmoid(local(x + r) + global(x + r))`,
/// output `2 x w + 2 r (1 - w)`. `global` averages over the point axis first.
#[derive(Debug, Clone)]
pub struct Aff {
    local0: ConvBn,
    local3: ConvBn,
    global1: ConvBn,
    global4: ConvBn,
    channels: usize,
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
            channels,
        })
    }

    /// `x, r [B, C, L]` -> `[B, C, L]`.
    pub fn forward(&self, x: &Tensor, r: &Tensor) -> Result<Tensor> {
        expect_channels("AFF", x, self.channels)?;
        expect_channels("AFF", r, self.channels)?;
        if x.dims() != r.dims() {
            candle_core::bail!("AFF: inputs {:?} and {:?} differ", x.dims(), r.dims());
        }
        dispatch!(self.local0.dtype(), T => per_pair2::<T>(x, r, |x, r| self.run(x, r)))
    }

    pub(crate) fn run<T: Real>(&self, x: &Mat<T>, r: &Mat<T>) -> Mat<T> {
        let mut a = x.clone();
        kernels::add_assign(&mut a, r);
        let mut h = self.local0.run(a.view());
        kernels::relu(&mut h);
        let mut local = self.local3.run(h.view());
        let pooled = kernels::row_means(&a);
        let mut g = self.global1.run(pooled.view());
        kernels::relu(&mut g);
        let global = self.global4.run(g.view());
        let cols = local.cols;
        let two = T::from_f64(2.0);
        local
            .data
            .par_chunks_mut(cols.max(1))
            .zip(x.data.par_chunks(cols.max(1)))
            .zip(r.data.par_chunks(cols.max(1)))
            .zip(global.data.par_iter())
            .for_each(|(((o, x), r), &g)| {
                kernels::simd(
                    #[inline(always)]
                    || {
                        for ((o, &x), &r) in o.iter_mut().zip(x).zip(r) {
                            let w = T::one() / (T::one() + (-(*o + g)).exp());
                            *o = (x * w + r * (T::one() - w)) * two;
                        }
                    },
                )
            });
        local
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
    gamma: Buf,
    channels: usize,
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
            gamma: Buf::new(&values(&k.gamma.get(1)?)?, vb.dtype())?,
            channels,
        })
    }

    /// `n1` gives queries, `n2` keys, `n3` values; each `[B, C, M]`.
    pub fn forward(&self, n1: &Tensor, n2: &Tensor, n3: &Tensor) -> Result<Tensor> {
        for t in [n1, n2, n3] {
            expect_channels("Interaction", t, self.channels)?;
        }
        // The residual adds the output (one column per query) to the values (one per key).
        if n1.dims() != n2.dims() || n2.dims() != n3.dims() {
            candle_core::bail!(
                "Interaction: queries {:?}, keys {:?} and values {:?} must have one shape",
                n1.dims(),
                n2.dims(),
                n3.dims()
            );
        }
        dispatch!(self.gamma.dtype(), T => {
            let (a, b, c) = (kernels::mats::<T>(n1)?, kernels::mats::<T>(n2)?, kernels::mats::<T>(n3)?);
            let out: Vec<Mat<T>> = (0..a.len()).map(|i| self.run(&a[i], &b[i], &c[i])).collect();
            kernels::stack(&out)
        })
    }

    pub(crate) fn run<T: Real>(&self, n1: &Mat<T>, n2: &Mat<T>, n3: &Mat<T>) -> Mat<T> {
        let relu = |mut m: Mat<T>| {
            kernels::relu(&mut m);
            m
        };
        let q = relu(self.attq.run(n1.view()));
        let k = relu(self.attk.run(n2.view()));
        let v = relu(self.attv.run(n3.view()));
        // s[m, m'] = q[:, m] . k[:, m'], unscaled (docs/architecture.md).
        let mut a = matmul(q.view().t(), k.view());
        kernels::softmax_rows(&mut a);
        let o = matmul(v.view(), a.view().t());
        let mut o = self.conv.run(o.view());
        let gamma = T::slice(&self.gamma)[0];
        kernels::zip_apply(&mut o.data, &n3.data, |o, n| n + o.maxv(T::zero()) * gamma);
        o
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
        expect_channels("pre-activation unit", f, self.conv.in_channels())?;
        dispatch!(self.conv.dtype(), T => per_pair::<T>(f, |m| self.run(m)))
    }

    pub(crate) fn run<T: Real>(&self, f: &Mat<T>) -> Mat<T> {
        self.conv.run(self.normed(f).view())
    }

    pub(crate) fn in_channels(&self) -> usize {
        self.conv.in_channels()
    }

    pub(crate) fn dtype(&self) -> candle_core::DType {
        self.conv.dtype()
    }

    fn normed<T: Real>(&self, f: &Mat<T>) -> Mat<T> {
        let mut h = f.clone();
        self.bn.after_instance_norm(&mut h, IN_EPS_GROUP, true);
        h
    }

    /// Cluster: `F softmax_N(g(F))^T`, `[B, C, N]` -> `[B, C, M]`.
    pub fn cluster(&self, f: &Tensor) -> Result<Tensor> {
        expect_channels("conv_group", f, self.conv.in_channels())?;
        dispatch!(self.conv.dtype(), T => per_pair::<T>(f, |m| self.run_cluster(m)))
    }

    pub(crate) fn run_cluster<T: Real>(&self, f: &Mat<T>) -> Mat<T> {
        let mut s = self.run(f);
        kernels::softmax_rows(&mut s);
        matmul(f.view(), s.view().t())
    }

    /// Recover: `G softmax_M(g(F_ref))`, spreading `g [B, C, M]` back over the points of
    /// `f_ref [B, C, N]` -> `[B, C, N]`.
    pub fn recover(&self, g: &Tensor, f_ref: &Tensor) -> Result<Tensor> {
        expect_channels("conv_group", f_ref, self.conv.in_channels())?;
        let (_, _, m) = g.dims3()?;
        if m != self.conv.out_channels() {
            candle_core::bail!(
                "conv_group: {m} clusters given, the group has {}",
                self.conv.out_channels()
            );
        }
        dispatch!(self.conv.dtype(), T => per_pair2::<T>(g, f_ref, |g, f| self.run_recover(g, f)))
    }

    pub(crate) fn run_recover<T: Real>(&self, g: &Mat<T>, f_ref: &Mat<T>) -> Mat<T> {
        // The logits laid out [N, M], so that the softmax over M runs along rows.
        let mut s_t = self.conv.run_t(self.normed(f_ref).view());
        kernels::softmax_rows(&mut s_t);
        matmul(g.view(), s_t.view().t())
    }
}

/// The Order-Aware filter (OANet's `OAFilter`, docs/oanet.md, "OAFilter"; GCGT's side
/// path) on clusters `x [C, M]`: a pre-activation unit over the channels, then, transposed
/// to `[M, C]`, a residual BN, ReLU and conv that mixes the clusters (the same for every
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

    /// `x [B, C, M]` -> `[B, C, M]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        expect_channels("Order-Aware filter", x, self.conv1.conv.in_channels())?;
        let (_, _, m) = x.dims3()?;
        if m != self.conv2_conv.in_channels() {
            candle_core::bail!(
                "Order-Aware filter: {m} clusters given, the filter has {}",
                self.conv2_conv.in_channels()
            );
        }
        dispatch!(self.conv2_conv.dtype(), T => per_pair::<T>(x, |m| self.run(m)))
    }

    pub(crate) fn run<T: Real>(&self, x: &Mat<T>) -> Mat<T> {
        // [M, C]: BN over M, conv M -> M.
        let mut st = self.conv1.run(x).transpose();
        let mut u = st.clone();
        self.conv2_bn.apply(&mut u, true);
        kernels::add_assign(&mut st, &self.conv2_conv.run(u.view()));
        // Back to [C, M], IN over M.
        let mut s = self.conv3.run(&st.transpose());
        kernels::add_assign(&mut s, x);
        s
    }
}
