//! The architecture hyper-parameters (docs/architecture.md, "Configuration"), as the
//! converter records them in the weights file, and the range each may take.

use serde::{Deserialize, Serialize};

use super::constants::MIN_DISTINCT_POINTS;
use crate::error::ConfigError;

/// The architecture hyper-parameters, as the converter records them in the weights file's
/// `config` metadata entry. The defaults are the paper's (and the released checkpoints').
/// `#[non_exhaustive]`: a new architecture parameter is not a breaking change; build one
/// from [`Config::default`] and set its fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
#[non_exhaustive]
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
    /// Whether the checkpoint was trained in fundamental-matrix mode (the training code's
    /// `use_fundamental`; docs/architecture.md, "Fundamental-matrix mode"): its input is
    /// pixel coordinates moved into each image's normalising frame, and its eight-point
    /// step gives `F_n` in those frames, not E. The network computes the same either way.
    /// A file without the key is E mode (every file converted before the key existed),
    /// and E mode is written without it, so those files stay as they were.
    #[serde(default, skip_serializing_if = "is_false")]
    pub fundamental: bool,
}

/// `skip_serializing_if` for [`Config::fundamental`]: E mode is the key's absence.
fn is_false(value: &bool) -> bool {
    !*value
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
            fundamental: false,
        }
    }
}

/// The largest value accepted for each count in a [`Config`] (channels, clusters, heads,
/// blocks, reductions): far above the paper's (128 channels, 512 clusters), and small
/// enough that no product of two of them overflows.
pub const MAX_CONFIG_COUNT: usize = 1 << 16;

/// The largest `N` [`Config::min_points`] considers; the kept indices are `u32`, so no
/// input can be larger.
pub const MAX_POINTS: usize = u32::MAX as usize;

impl Config {
    /// Checks every value's range, naming the key at fault: the structure the network
    /// depends on (GCET's `k = 9`, divisible channel counts, `[4, 6]` input channels) and
    /// rates for which some input size reaches the eight-point step ([`Config::min_points`]).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let fail = |key: &'static str, value: &dyn std::fmt::Debug, reason: String| {
            Err(ConfigError {
                key,
                value: format!("{value:?}"),
                reason,
            })
        };
        // GCET's two (1,3) convolutions, the first with stride 3, reduce exactly 9
        // neighbour columns to one (docs/architecture.md, "GCET").
        if self.k != 9 {
            return fail(
                "k",
                &self.k,
                "GCET's (1,3)/3 then (1,3) convolutions need k = 9".into(),
            );
        }
        for (key, v) in [
            ("channels", self.channels),
            ("gcet_clusters", self.gcet_clusters),
            ("gcgt_clusters", self.gcgt_clusters),
            ("res_blocks", self.res_blocks),
            ("heads", self.heads),
            ("aff_reduction", self.aff_reduction),
            ("attention_reduction", self.attention_reduction),
        ] {
            if !(1..=MAX_CONFIG_COUNT).contains(&v) {
                return fail(key, &v, format!("must lie in 1..={MAX_CONFIG_COUNT}"));
            }
        }
        for (key, d) in [
            ("heads", self.heads),
            ("aff_reduction", self.aff_reduction),
            ("attention_reduction", self.attention_reduction),
        ] {
            if !self.channels.is_multiple_of(d) {
                return fail(key, &d, format!("must divide channels = {}", self.channels));
            }
        }
        if self.input_channels != [4, 6] {
            return fail(
                "input_channels",
                &self.input_channels,
                "ds_0 reads (x1, y1, x2, y2) and ds_1 adds two scores: [4, 6]".into(),
            );
        }
        for (key, r) in [
            ("keep_rate", self.keep_rate),
            ("sample_rate", self.sample_rate),
        ] {
            if !(r > 0.0 && r <= 1.0) {
                return fail(key, &r, "must lie in (0, 1]".into());
            }
        }
        if self.min_points() == usize::MAX {
            return fail(
                "keep_rate",
                &self.keep_rate,
                format!(
                    "with sample_rate = {}, no input of up to {MAX_POINTS} correspondences keeps 8 for the eight-point step",
                    self.sample_rate
                ),
            );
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

    /// Whether an input of `n` correspondences passes every block: both DS blocks find
    /// `k` neighbours, GCGT has at least one guiding sample, and 8 reach the eight-point
    /// step.
    fn runs_with(&self, n: usize) -> bool {
        let n1 = self.kept_after_first(n);
        n1 >= self.k && self.kept_after_second(n) >= 8 && Self::count(n1, self.sample_rate) >= 1
    }

    /// The smallest N the network accepts: both DS blocks must find `k` neighbours, GCGT
    /// needs at least one guiding sample, and 8 correspondences must reach the eight-point
    /// step. `usize::MAX` when no N up to [`MAX_POINTS`] does (rates too small or not
    /// positive; [`Config::validate`] rejects those). Each condition only grows with N, so
    /// a bisection finds it in at most 32 steps.
    pub fn min_points(&self) -> usize {
        if !self.runs_with(MAX_POINTS) {
            return usize::MAX;
        }
        let (mut lo, mut hi) = (0, MAX_POINTS);
        while hi - lo > 1 {
            let mid = lo + (hi - lo) / 2;
            if self.runs_with(mid) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        hi
    }
}

/// OANet's hyper-parameters (docs/oanet.md, "Configuration"), as the converter records
/// them in the weights file's `config` entry (read from the tensor shapes: OANet's
/// checkpoints store none). The defaults are OANet's published models'.
/// `#[non_exhaustive]`: build one from [`OaNetConfig::default`] and set its fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
#[non_exhaustive]
pub struct OaNetConfig {
    /// Feature channels `C`.
    pub channels: usize,
    /// Twice the blocks in each of a stage's three groups (`l1_1`, `l2`, `l1_2`).
    pub stage_depth: usize,
    /// Clusters `M` of DiffPool, DiffUnpool and the Order-Aware filters.
    pub clusters: usize,
    /// Stages after the first (`weights_iter.0` ...), OANet's `iter_num`.
    pub iterations: usize,
    /// Channels appended to each correspondence: the ratio-test value, then the mutual
    /// check (0, 1 or 2; docs/oanet.md, "Side channels").
    pub side_channels: usize,
    /// Trained in fundamental-matrix mode (OANet's `use_fundamental`): the same network on
    /// pixels normalised per image, its eight-point step giving `F_n` (as
    /// [`Config::fundamental`]).
    #[serde(default, skip_serializing_if = "is_false")]
    pub fundamental: bool,
}

impl Default for OaNetConfig {
    fn default() -> Self {
        Self {
            channels: 128,
            stage_depth: 6,
            clusters: 500,
            iterations: 1,
            side_channels: 0,
            fundamental: false,
        }
    }
}

/// The most side channels an OANet takes: the ratio test and the mutual check.
pub const MAX_SIDE_CHANNELS: usize = 2;

impl OaNetConfig {
    /// Blocks in each group of a stage.
    pub fn blocks(&self) -> usize {
        self.stage_depth / 2
    }

    /// Input channels of stage `stage` (0 is `weights_init`): the coordinates and side
    /// channels, and for every later stage the previous stage's residual and weight.
    pub fn input_channels(&self, stage: usize) -> usize {
        4 + self.side_channels + if stage > 0 { 2 } else { 0 }
    }

    /// The smallest N the network accepts: every correspondence reaches the eight-point
    /// step, which needs 8.
    pub fn min_points(&self) -> usize {
        MIN_DISTINCT_POINTS
    }

    /// Checks every value's range, naming the key at fault.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let fail = |key: &'static str, value: usize, reason: String| {
            Err(ConfigError {
                key,
                value: value.to_string(),
                reason,
            })
        };
        for (key, v) in [("channels", self.channels), ("clusters", self.clusters)] {
            if !(1..=MAX_CONFIG_COUNT).contains(&v) {
                return fail(key, v, format!("must lie in 1..={MAX_CONFIG_COUNT}"));
            }
        }
        let d = self.stage_depth;
        if d < 2 || d % 2 == 1 || d > MAX_CONFIG_COUNT {
            return fail(
                "stage_depth",
                d,
                format!("must be even, in 2..={MAX_CONFIG_COUNT} (twice the blocks per group)"),
            );
        }
        if self.iterations > MAX_CONFIG_COUNT {
            return fail(
                "iterations",
                self.iterations,
                format!("must lie in 0..={MAX_CONFIG_COUNT}"),
            );
        }
        if self.side_channels > MAX_SIDE_CHANNELS {
            return fail(
                "side_channels",
                self.side_channels,
                "must be 0, 1 or 2 (ratio test, mutual check)".into(),
            );
        }
        Ok(())
    }
}

/// Which network of the family a weights file holds, with its hyper-parameters: the
/// converter's `architecture` metadata entry (absent for GCT-Net) and its `config`.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum Architecture {
    /// GCT-Net (Guo et al., AAAI 2024).
    GctNet(Config),
    /// OANet (Zhang et al., ICCV 2019; docs/oanet.md).
    OaNet(OaNetConfig),
}

impl Architecture {
    /// The metadata's name for it: `gctnet`, `oanet`.
    pub fn name(&self) -> &'static str {
        match self {
            Architecture::GctNet(_) => "gctnet",
            Architecture::OaNet(_) => "oanet",
        }
    }

    /// The network's name as its paper writes it: `GCT-Net`, `OANet`.
    pub fn title(&self) -> &'static str {
        match self {
            Architecture::GctNet(_) => "GCT-Net",
            Architecture::OaNet(_) => "OANet",
        }
    }

    /// The smallest number of correspondences the network accepts.
    pub fn min_points(&self) -> usize {
        match self {
            Architecture::GctNet(c) => c.min_points(),
            Architecture::OaNet(c) => c.min_points(),
        }
    }

    /// Whether the checkpoint was trained in fundamental-matrix mode.
    pub fn fundamental(&self) -> bool {
        match self {
            Architecture::GctNet(c) => c.fundamental,
            Architecture::OaNet(c) => c.fundamental,
        }
    }

    /// Channels the network reads after each correspondence's four coordinates.
    pub fn side_channels(&self) -> usize {
        match self {
            Architecture::GctNet(_) => 0,
            Architecture::OaNet(c) => c.side_channels,
        }
    }
}
