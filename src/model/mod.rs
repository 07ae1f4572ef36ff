//! The GCT-Net forward graph in candle, block by block as `ARCHITECTURE.md` describes it
//! (Guo et al., "Graph Context Transformation Learning for Progressive Correspondence
//! Pruning", AAAI 2024).
//!
//! Layout: point features are `[B, C, N]` (the checkpoint's `[B, C, N, 1]` without the
//! unit axis), graph features `[B, 2C, N * k]`. Every module is built from a
//! [`candle_nn::VarBuilder`] rooted at its checkpoint prefix, so tensors are looked up by
//! the checkpoint's own key names (`ds_0.gc.mlp1.left.4.weight`).
//!
//! Reading order: [`nn`] (primitive layers), [`layers`] (ResNet block, AFF, Interaction,
//! cluster/recover), [`gcet`], [`gcgt`], [`ds_block`], [`gctnet`].

pub mod ds_block;
pub mod gcet;
pub mod gcgt;
pub mod gctnet;
pub(crate) mod kernels;
pub mod layers;
pub mod nn;
mod trace;

pub use gctnet::{ForwardOutput, GctNet};
pub use trace::Trace;

use serde::{Deserialize, Serialize};

/// The architecture hyper-parameters, as the converter records them in the weights file's
/// `config` metadata entry. The defaults are the paper's (and the released checkpoints').
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Feature channels `C`.
    pub channels: usize,
    /// Neighbours per point in GCET's kNN graph.
    pub k: usize,
    /// Clusters `M` of GCET's differentiable pooling.
    pub gcet_clusters: usize,
    /// Clusters `M` of GCGT's differentiable pooling.
    pub gcgt_clusters: usize,
    /// Share of correspondences each DS block keeps (`sr`).
    pub keep_rate: f64,
    /// Share of correspondences, by `w0`, that guide GCGT.
    pub sample_rate: f64,
    /// ResNet blocks in each of `res_module1` and `res_module2`.
    pub res_blocks: usize,
    /// Attention heads of GCGT's transformer layer.
    pub heads: usize,
    /// Channel reduction inside AFF (`C -> C / r -> C`).
    pub aff_reduction: usize,
    /// Channel reduction of Interaction's queries and keys.
    pub attention_reduction: usize,
    /// Input channels of `ds_0` and `ds_1`: coordinates, then coordinates and two scores.
    pub input_channels: [usize; 2],
}

impl Default for Config {
    fn default() -> Self {
        Self {
            channels: 128,
            k: 9,
            gcet_clusters: 256,
            gcgt_clusters: 512,
            keep_rate: 0.5,
            sample_rate: 0.2,
            res_blocks: 4,
            heads: 4,
            aff_reduction: 4,
            attention_reduction: 4,
            input_channels: [4, 6],
        }
    }
}

impl Config {
    /// Checks the values the network's structure depends on.
    pub fn validate(&self) -> Result<(), String> {
        // GCET's two (1,3) convolutions, the first with stride 3, reduce exactly 9
        // neighbour columns to one (spec, GCET).
        if self.k != 9 {
            return Err(format!(
                "k = {} but GCET's (1,3)/3 then (1,3) convolutions need k = 9",
                self.k
            ));
        }
        for (what, d) in [
            ("heads", self.heads),
            ("aff_reduction", self.aff_reduction),
            ("attention_reduction", self.attention_reduction),
        ] {
            if d == 0 || self.channels == 0 || !self.channels.is_multiple_of(d) {
                return Err(format!(
                    "channels = {} is not a positive multiple of {what} = {d}",
                    self.channels
                ));
            }
        }
        if self.input_channels != [4, 6] {
            return Err(format!(
                "input_channels = {:?}, but ds_0 reads (x1, y1, x2, y2) and ds_1 adds two scores: [4, 6]",
                self.input_channels
            ));
        }
        if self.gcet_clusters == 0 || self.gcgt_clusters == 0 || self.res_blocks == 0 {
            return Err("cluster counts and res_blocks must be positive".into());
        }
        let in_unit = |r: f64| r > 0.0 && r <= 1.0;
        if !(in_unit(self.keep_rate) && in_unit(self.sample_rate)) {
            return Err(format!(
                "keep_rate {} must lie in (0, 1] and sample_rate {} in (0, 1]",
                self.keep_rate, self.sample_rate
            ));
        }
        Ok(())
    }

    /// `floor(rate * n)` as Python's `int(n * rate)` computes it.
    pub(crate) fn count(n: usize, rate: f64) -> usize {
        (n as f64 * rate).floor() as usize
    }

    /// Correspondences after the first DS block.
    pub fn kept_after_first(&self, n: usize) -> usize {
        Self::count(n, self.keep_rate)
    }

    /// Correspondences that reach the eight-point step.
    pub fn kept_after_second(&self, n: usize) -> usize {
        Self::count(self.kept_after_first(n), self.keep_rate)
    }

    /// The smallest N the network accepts: both DS blocks must find `k` neighbours, GCGT
    /// needs at least one guiding sample, and 8 correspondences must reach the eight-point
    /// step.
    pub fn min_points(&self) -> usize {
        (1..)
            .find(|&n| {
                let n1 = self.kept_after_first(n);
                let n2 = self.kept_after_second(n);
                n1 >= self.k && n2 >= 8 && Self::count(n1, self.sample_rate) >= 1
            })
            .expect("some N satisfies the limits")
    }
}
