//! The blocks that GCET and GCGT both use, each defined once (spec, "Blocks"): the ResNet
//! block, attentional feature fusion (AFF), the Interaction attention between clustered
//! contexts, and the `conv_group` that drives differentiable pooling (cluster) and
//! unpooling (recover).
//!
//! Each block has a tensor-level entry (`[B, C, L]`, looping over the batch) and a
//! per-pair `run` on `[C, L]` matrices that the forward pass chains without tensors.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use super::kernels::{self, matmul, Buf, Mat, Real};
use super::nn::{dispatch, per_pair, per_pair2, BatchNorm, Conv1x1, ConvBn};

/// InstanceNorm eps of the ResNet blocks; `conv_group`s and GCGT's side path use 1e-3.
pub(crate) const IN_EPS: f64 = 1e-5;
pub(crate) const IN_EPS_GROUP: f64 = 1e-3;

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
#[derive(Debug, Clone)]
pub struct ResNetBlock {
    pub(crate) right: Option<Conv1x1>,
    pub(crate) conv0: Conv1x1,
    pub(crate) bn2: BatchNorm,
    pub(crate) conv4: Conv1x1,
    pub(crate) bn6: BatchNorm,
}

impl ResNetBlock {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, in_channels: usize, out_channels: usize, pre: bool) -> Result<Self> {
        let right = if pre {
            Some(Conv1x1::new(
                vb.pp("right").pp(0),
                in_channels,
                out_channels,
            )?)
        } else {
            // The checkpoint carries `right.0` even when the shortcut is the identity; it is
            // read (so its shape is checked and the file has no unexplained tensor) and
            // dropped.
            let r = vb.pp("right").pp(0);
            if r.contains_tensor("weight") || r.contains_tensor("bias") {
                Conv1x1::new(r, in_channels, out_channels)?;
            }
            None
        };
        let left = vb.pp("left");
        Ok(Self {
            right,
            conv0: Conv1x1::new(left.pp(0), in_channels, out_channels)?,
            bn2: BatchNorm::new(left.pp(2), out_channels)?,
            conv4: Conv1x1::new(left.pp(4), out_channels, out_channels)?,
            bn6: BatchNorm::new(left.pp(6), out_channels)?,
        })
    }

    /// `x [B, in, L]` -> `[B, out, L]`; the instance norms run over all of `L` (for GCET's
    /// `mlp1`, `L = N * k`).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        expect_channels("ResNet block", x, self.conv0.in_channels())?;
        dispatch!(self.conv0.dtype(), T => per_pair::<T>(x, |m| self.run(m)))
    }

    pub(crate) fn run<T: Real>(&self, x: &Mat<T>) -> Mat<T> {
        let mut y = self.conv0.run(x.view());
        self.bn2.after_instance_norm(&mut y, IN_EPS, true);
        let mut y = self.conv4.run(y.view());
        self.bn6.after_instance_norm(&mut y, IN_EPS, false);
        match &self.right {
            Some(right) => kernels::add_relu(&mut y, &right.run(x.view())),
            None => kernels::add_relu(&mut y, x),
        }
        y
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
            .map(|i| ResNetBlock::new(vb.pp(i), channels, channels, false))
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
        let l = vb.pp("local_att");
        let g = vb.pp("global_att");
        Ok(Self {
            local0: ConvBn::new(l.pp(0), l.pp(1), channels, inner)?,
            local3: ConvBn::new(l.pp(3), l.pp(4), inner, channels)?,
            global1: ConvBn::new(g.pp(1), g.pp(2), channels, inner)?,
            global4: ConvBn::new(g.pp(4), g.pp(5), inner, channels)?,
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
        let seq = |name: &str, out: usize| {
            ConvBn::new(vb.pp(name).pp(0), vb.pp(name).pp(1), channels, out)
        };
        Ok(Self {
            attq: seq("attq", inner)?,
            attk: seq("attk", inner)?,
            attv: seq("attv", channels)?,
            conv: seq("conv", channels)?,
            gamma: Buf::new(&kernels::values(&vb.get(1, "gamma")?)?, vb.dtype())?,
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
        // s[m, m'] = q[:, m] . k[:, m'], unscaled (spec).
        let mut a = matmul(q.view().t(), k.view());
        kernels::softmax_rows(&mut a);
        let o = matmul(v.view(), a.view().t());
        let mut o = self.conv.run(o.view());
        let gamma = T::slice(&self.gamma)[0];
        kernels::zip_apply(&mut o.data, &n3.data, |o, n| n + o.maxv(T::zero()) * gamma);
        o
    }
}

/// A `conv_group`: IN (eps 1e-3), BN, ReLU, conv C -> M. Its output assigns points to the
/// M clusters of differentiable pooling.
#[derive(Debug, Clone)]
pub struct ConvGroup {
    bn: BatchNorm,
    conv: Conv1x1,
}

impl ConvGroup {
    /// Loads the module's tensors from `vb` (rooted at its checkpoint prefix).
    pub fn new(vb: VarBuilder, channels: usize, clusters: usize) -> Result<Self> {
        Ok(Self {
            bn: BatchNorm::new(vb.pp(1), channels)?,
            conv: Conv1x1::new(vb.pp(3), channels, clusters)?,
        })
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
        let mut s = self.conv.run(self.normed(f).view());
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
