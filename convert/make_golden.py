"""Regenerate the test fixtures under testdata/ from one seed.

    python convert/make_golden.py            # default seed, writes testdata/fixture and testdata/golden

1. A full-size GCT-Net (default configuration) with every parameter and buffer
   drawn at random, batch-norm running statistics included, and every
   Interaction ``gamma`` non-zero, so that no path of the network is an
   identity or switched off. Running statistics are calibrated on a synthetic
   scene (float64, then rounded to 4 significant digits so that BLAS rounding
   differences between machines cannot change a bit of the weights) and
   perturbed, which keeps every block's activations well scaled.
2. The model is saved as a .pth in the authors' checkpoint format and turned
   into testdata/fixture/gctnet-random{,-f16}.safetensors by convert.py, so the
   fixture goes through the real converter. The goldens are computed from the
   converted float32 file.
3. Inputs are synthetic two-view scenes: random 3-D points seen by two
   calibrated cameras, camera-normalised coordinates, pixel noise and 60-85 %
   outliers.
4. Goldens (docs/architecture.md; names in GOLDEN_MEANINGS) for two
   sets, B=2 N=256 (every block's inputs and outputs and the discrete choices)
   and B=1 N=2000 (end to end), each in float64 (the tight truth) and float32.
5. The reference's own float32 sensitivity to 1e-7 input noise, which the Rust
   float32 end-to-end tests take their thresholds from, and the same in float64
   under 1e-13 noise, recorded in testdata/golden/manifest.json.

Random draws use numpy's PCG64 generator (platform independent); the forward
passes run on one CPU thread.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file
from torch import nn

from reference import GCTNet, GCTNetConfig, Interaction

CONVERT_DIR = Path(__file__).resolve().parent
REPO_ROOT = CONVERT_DIR.parent
DEFAULT_SEED = 2024
FIXTURE_F32 = "testdata/fixture/gctnet-random.safetensors"
FIXTURE_F16 = "testdata/fixture/gctnet-random-f16.safetensors"
PTH_NAME = "gctnet-random.pth"
INLIER_THRESHOLD = 1e-4  # docs/architecture.md, "Geometry": inlier iff ed < 1e-4

# Weight draw (see randomize()).
BN_WEIGHT_RANGE = (0.6, 1.4)
BN_BIAS_STD = 0.2
BN_MEAN_JITTER = 0.2  # running_mean = batch mean + jitter * batch std * N(0,1)
BN_VAR_RANGE = (0.6, 1.6)  # running_var = batch var * U(range)
GAMMA_RANGE = (0.5, 1.5)  # |gamma|, random sign
BIAS_STD = 0.1
# Weight scale multipliers by module-name suffix; 1 means std 1/sqrt(fan_in).
# Cluster/recover assignment logits need a spread of a few units, otherwise the
# softmax over N (or M) is almost uniform and every cluster holds the same mean.
CONV_SCALES = {
    "conv_group1.3": 2.0,
    "conv_group2.3": 2.0,
    "conv_group3.3": 2.0,
    "conv_group4.3": 2.0,
    # GCGT's transformer sees the clustered features un-normalised (RMS ~6):
    # smaller q/k projections keep q.k/sqrt(d/4) at a few units.
    "proj_q": 0.5,
    "proj_k": 0.5,
}
# Interaction logits q^T k are not scaled by 1/sqrt(d) (docs/architecture.md); q, k are ReLU
# outputs, so their BN gains set how peaked the softmax over M is.
BN_WEIGHT_SCALES = {"attq.1": 0.8, "attk.1": 0.8}
# Output heads: each output channel is rescaled on the calibration scene to
# this (mean, std), mean jittered by N(0, 0.3^2), like a trained model whose
# logits straddle the sigmoid's decision point instead of saturating it.
HEAD_TARGETS = {
    "linear_0": [(-0.5, 2.0)],
    "linear_1": [(-0.5, 2.0)],
    "linear": [(0.0, 2.0), (0.0, 1.0)],  # w2: mask logit, weight logit (exp'd)
}
HEAD_MEAN_JITTER = 0.3
ROUND_DIGITS = 4

SETS = {
    "b2_n256": {"batch": 2, "n": 256, "outlier_ratios": [0.6, 0.85]},
    "b1_n2000": {"batch": 1, "n": 2000, "outlier_ratios": [0.75]},
}
CALIBRATION = {"batch": 4, "n": 1000, "outlier_ratios": [0.5, 0.65, 0.8, 0.9]}
# The reference's own float32 noise is heavy-tailed (one flipped kNN slot can move E and
# the distances a lot), so its maximum needs many draws: with 8 seeds the Rust f32 test's
# thresholds sat near the median of the distribution (max ed 2.5 of 8 draws, 22.9 of 32).
SENSITIVITY_SEEDS = 32
F32_NOISE = 1e-7
# What the float32 sensitivity keeps of each of its reruns (save_sensitivity_runs).
SENSITIVITY_RUN_SET = "b1_n2000_noise"
SENSITIVITY_RUN_NAMES = (
    "x",
    "ds_0.w0",
    "ds_0.w1",
    "ds_1.w0",
    "ds_1.w1",
    "ds_0.keep",
    "ds_1.keep",
    "E",
    "ed",
)
# The network's discrete choices, by trace name: what "frozen" reruns force.
DISCRETE_CHOICES = (
    "ds_0.gc.knn",
    "ds_0.sample",
    "ds_0.keep",
    "ds_1.gc.knn",
    "ds_1.sample",
    "ds_1.keep",
)
F64_NOISE = 1e-13

# Meaning of every golden name; "{s}" is ds_0 or ds_1. Shapes are PyTorch's.
GOLDEN_MEANINGS = {
    "x": "network input [B,1,N,4] = (x1, y1, x2, y2), camera-normalised",
    "ds_1.input": "ds_1 input [B,1,N1,6] = (x_ds of ds_0, relu(tanh(w0_ds)), relu(tanh(w1_ds)))",
    "{s}.conv": "DS conv (conv+BN+ReLU) output [B,C,N,1]",
    "{s}.res_module1": "res_module1 output [B,C,N,1]; GCET input",
    "{s}.gc.knn": "kNN indices [B,N,9] of res_module1 output, nearest first (order used by "
    "the (1,3) convs); d = (-|fj|^2 - (-2 fi.fj)) - |fi|^2, torch.topk largest",
    "{s}.gc.an": "GCET change1(conv(graph)) [B,C,N,1]",
    "{s}.gc.mx": "GCET change2(max_k mlp1(graph)) [B,C,N,1]",
    "{s}.gc.ca": "Cluster(an, conv_group1) [B,C,256,1]",
    "{s}.gc.cm": "Cluster(mx, conv_group2) [B,C,256,1]",
    "{s}.gc.a_self": "inter1(ca, ca, ca) [B,C,256,1]",
    "{s}.gc.m_self": "inter2(cm, cm, cm) [B,C,256,1]",
    "{s}.gc.a_cross": "intra1(ca, cm, cm) [B,C,256,1]",
    "{s}.gc.m_cross": "intra2(cm, ca, ca) [B,C,256,1]",
    "{s}.gc.fa": "aff1(a_self, a_cross) [B,C,256,1]",
    "{s}.gc.fm": "aff2(m_self, m_cross) [B,C,256,1]",
    "{s}.gc.up_m": "Recover(fa, mx, conv_group3) [B,C,N,1]",
    "{s}.gc.up_a": "Recover(fm, an, conv_group4) [B,C,N,1]",
    "{s}.gc": "GCET output aff3(up_m, up_a) [B,C,N,1]; res_module2 input",
    "{s}.res_module2": "res_module2 output [B,C,N,1]; input of linear_0 and of GCGT (Q)",
    "{s}.w0": "linear_0 logits [B,N]",
    "{s}.sample": "indices [B,floor(0.2N)] of the largest w0, descending; GCGT's V = "
    "res_module2[:, :, sample]",
    "{s}.gsg.cq": "Cluster(Q, conv_group1) [B,C,512,1]",
    "{s}.gsg.cv": "Cluster(V, conv_group2) [B,C,512,1]",
    "{s}.gsg.side": "OAFilter side path s after s = cq + conv3(...) [B,C,512,1]",
    "{s}.gsg.transformer": "transformer output t [B,512,C] (before transposing back)",
    "{s}.gsg": "GCGT output aff2(Recover(aff1(t, s), Q, conv_group3), Q) [B,C,N,1]",
    "{s}.w1": "linear_1 logits [B,N]",
    "{s}.keep": "indices [B,floor(N/2)] of the largest w1, in descending order of w1 "
    "(stable sort: exact ties lower index first)",
    "ds_1.x_ds": "coordinates kept by ds_1 [B,1,N2,4]: the eight-point input",
    "w2": "linear(feat of ds_1) as the module outputs it, [B,2,N2,1]; channel 0 mask "
    "logit, channel 1 weight logit",
    "eight_point.weights": "normalised eight-point weights [B,N2]: exp(w2[:,1]) * "
    "sigmoid(w2[:,0]) / (sum + 1e-5)",
    "eight_point.A": "eight-point system A = sum_p w_p row(p)^T row(p) [B,9,9] in the set's "
    "precision",
    "E": "essential matrix [B,9], row-major, unit Frobenius norm; eigenvector of A's "
    "smallest eigenvalue from torch.linalg.eigh in the set's precision; sign arbitrary",
    "ed": "symmetric epipolar distance [B,N] of every input correspondence under E",
}
END_TO_END = [
    "x",
    "ds_0.w0",
    "ds_0.w1",
    "ds_1.w0",
    "ds_1.w1",
    "ds_0.gc.knn",
    "ds_1.gc.knn",
    "ds_0.sample",
    "ds_1.sample",
    "ds_0.keep",
    "ds_1.keep",
    "ds_1.x_ds",
    "w2",
    "E",
    "ed",
]
SENSITIVITY_DESCRIPTION = {
    "noise": "std of the standard-normal noise added to the float32 input x (in float64, "
    "then rounded to float32)",
    "seeds": "numpy PCG64 seeds of the noise draws, one rerun each",
    "per_seed": "one entry per seed with the keys below",
    "max": "maximum of each key over the seeds",
    "median, p75": "median and 75th percentile (numpy's linear interpolation) of each "
    "key over the seeds",
    "use": "the Rust float32 end-to-end test runs the engine on the same perturbed "
    "inputs (golden/f32/b1_n2000_noise), measures each key against the reference's "
    "output on that input, and requires the median over the seeds to stay at or below "
    "max",
    "frozen": "the same measurement with the unperturbed run's discrete choices (kNN "
    "lists, samples, keeps) forced: what block-level float32 tests may expect",
    "ds_0.w0, ds_0.w1, ds_1.w0, ds_1.w1": "relative error max|a-b| / max|b| of that "
    "logit vector, perturbed a vs golden b (ds_1's logits compared position by "
    "position, in whatever order ds_0 kept the points)",
    "E": "relative error of E up to sign: min over s in {+1,-1} of max|s a - b| / max|b|",
    "ed": "relative error max|a-b| / max|b| of the epipolar distances",
    "inlier_flip": "fraction of the N correspondences whose inlier decision (ed < 1e-4) "
    "differs",
    "ds_0.keep, ds_1.keep": "1 - |A intersect B| / |B| for the kept index sets (as "
    "stored: ds_1's index ds_0's keep order)",
    "ds_1.keep_input_order": "the same for ds_1's kept points mapped back to input "
    "indices (ds_0.keep[ds_1.keep])",
    "ds_0.sample, ds_1.sample": "1 - |A intersect B| / |B| for the sampled index sets",
    "ds_0.gc.knn, ds_1.gc.knn": "fraction of the N*9 neighbour slots (ordered) whose "
    "index differs",
    "ds_0.keep_ordered, ds_1.keep_ordered": "fraction of keep positions whose index "
    "differs (order-sensitive)",
    "ds_1.w0_input_order, ds_1.w1_input_order": "relative error of ds_1's logits matched "
    "by input index (via ds_0.keep) over the points both runs kept; insensitive to a "
    "reordering of ds_0's keep list",
    "ds_1.gc.knn_input_order": "fraction of ds_1 neighbour slots that differ when "
    "neighbours and points are mapped to input indices (points both runs kept)",
}


def _round_sig(a: np.ndarray, digits: int = ROUND_DIGITS) -> np.ndarray:
    """Round to ``digits`` significant digits (removes last-bit BLAS differences)."""
    a = np.asarray(a, dtype=np.float64)
    out = np.zeros_like(a)
    nz = a != 0
    exp = np.floor(np.log10(np.abs(a[nz])))
    scale = 10.0 ** (digits - 1 - exp)
    out[nz] = np.round(a[nz] * scale) / scale
    return out


def _uniform(rng: np.random.Generator, lo: float, hi: float, shape) -> torch.Tensor:
    return torch.from_numpy(rng.uniform(lo, hi, size=shape))


def _normal(rng: np.random.Generator, std: float, shape) -> torch.Tensor:
    return torch.from_numpy(rng.standard_normal(size=shape) * std)


def _suffix_scale(name: str, table: dict) -> float:
    for suffix, scale in table.items():
        if name.endswith(suffix):
            return scale
    return 1.0


def synthetic_scene(rng: np.random.Generator, n: int, outlier_ratio: float) -> dict:
    """A two-view scene: (x1, y1, x2, y2) [n,4] camera-normalised, float64.

    Points 3-8 units in front of camera 1 inside a ~55 degree field of view;
    camera 2 rotated 5-20 degrees about a random axis and moved by a unit
    baseline; Gaussian noise of 1 px at focal length 500; a random
    ``outlier_ratio`` of the points get a second-view position drawn uniformly
    from the inliers' bounding box.
    """
    depth = rng.uniform(3.0, 8.0, size=n)
    xy = rng.uniform(-0.5, 0.5, size=(n, 2)) * depth[:, None]
    pts = np.column_stack([xy, depth])
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(5.0, 20.0))
    kx = np.array(
        [[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]
    )
    rot = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
    t = rng.standard_normal(3)
    t /= np.linalg.norm(t)
    cam2 = pts @ rot.T + t
    cam2[:, 2] = np.maximum(cam2[:, 2], 0.5)  # keep every point in front of camera 2
    x1 = pts[:, :2] / pts[:, 2:3]
    x2 = cam2[:, :2] / cam2[:, 2:3]
    noise = 1.0 / 500.0
    x1 = x1 + rng.standard_normal((n, 2)) * noise
    x2 = x2 + rng.standard_normal((n, 2)) * noise
    n_out = int(round(outlier_ratio * n))
    outliers = rng.permutation(n)[:n_out]
    lo, hi = x2.min(axis=0), x2.max(axis=0)
    x2[outliers] = rng.uniform(lo, hi, size=(n_out, 2))
    inlier = np.ones(n, dtype=bool)
    inlier[outliers] = False
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    e = tx @ rot
    return {
        "x": np.column_stack([x1, x2]),
        "inlier": inlier,
        "E": (e / np.linalg.norm(e)).reshape(9),
    }


def make_inputs(rng: np.random.Generator, spec: dict) -> tuple[np.ndarray, list]:
    """float32 input [B,1,N,4] and the scenes' ground truth (for the manifest)."""
    scenes = [synthetic_scene(rng, spec["n"], r) for r in spec["outlier_ratios"]]
    x = np.stack([s["x"] for s in scenes])[:, None].astype(np.float32)
    truth = [
        {
            "outlier_ratio": r,
            "inliers": int(s["inlier"].sum()),
            "E_gt": [round(float(v), 6) for v in s["E"]],
        }
        for r, s in zip(spec["outlier_ratios"], scenes)
    ]
    return x, truth


def randomize(model: GCTNet, rng: np.random.Generator, calib_x: torch.Tensor) -> None:
    """Draw every parameter and buffer of ``model`` (in place, float32 result).

    Conv/Linear weights N(0, (scale/sqrt(fan_in))^2), biases N(0, 0.1^2);
    BN/LayerNorm gains U(0.6, 1.4) (times BN_WEIGHT_SCALES), biases N(0, 0.2^2)
    resp. N(0, 0.1^2); Interaction gamma +-U(0.5, 1.5). BN running statistics
    are the statistics of the layer's input on ``calib_x`` (float64 pass),
    mean jittered by 0.2 std and variance scaled by U(0.6, 1.6), rounded to 4
    significant digits. The output heads (linear_0, linear_1, linear) are then
    rescaled per channel to HEAD_TARGETS on the same pass. num_batches_tracked
    gets a random count.
    """
    model.double()
    jitter = {}
    with torch.no_grad():
        for name, module in model.named_modules():
            if isinstance(module, (nn.Conv2d, nn.Linear)):
                w = module.weight
                fan_in = w[0].numel()
                scale = _suffix_scale(name, CONV_SCALES) / np.sqrt(fan_in)
                w.copy_(_normal(rng, scale, w.shape))
                module.bias.copy_(_normal(rng, BIAS_STD, module.bias.shape))
            elif isinstance(module, nn.BatchNorm2d):
                c = module.num_features
                gain = _suffix_scale(name, BN_WEIGHT_SCALES)
                module.weight.copy_(_uniform(rng, *BN_WEIGHT_RANGE, c) * gain)
                module.bias.copy_(_normal(rng, BN_BIAS_STD, c))
                jitter[name] = (
                    rng.standard_normal(c) * BN_MEAN_JITTER,
                    rng.uniform(*BN_VAR_RANGE, size=c),
                )
                module.num_batches_tracked.fill_(int(rng.integers(1000, 100000)))
            elif isinstance(module, nn.LayerNorm):
                module.weight.copy_(
                    _uniform(rng, *BN_WEIGHT_RANGE, module.weight.shape)
                )
                module.bias.copy_(_normal(rng, BIAS_STD, module.bias.shape))
            elif isinstance(module, Interaction):
                sign = np.where(rng.uniform(size=1) < 0.5, -1.0, 1.0)
                module.gamma.copy_(
                    torch.from_numpy(sign * rng.uniform(*GAMMA_RANGE, 1))
                )

    def calibrate(name):
        def hook(module, args):
            x = args[0].detach()
            mean = x.mean(dim=(0, 2, 3))
            if x.shape[0] * x.shape[2] * x.shape[3] >= 32:
                var = x.var(dim=(0, 2, 3), unbiased=False)
            else:
                # AFF's global branch sees one value per sample: use the spread over
                # all channels and samples, one variance for every channel.
                var = torch.full_like(mean, float(x.var(unbiased=False)))
            dm, fv = jitter[name]
            std = var.clamp_min(1e-6).sqrt().numpy()
            rm = _round_sig(mean.numpy() + dm * std)
            rv = _round_sig(np.maximum(var.numpy(), 1e-6) * fv)
            module.running_mean.copy_(torch.from_numpy(rm))
            module.running_var.copy_(torch.from_numpy(rv))

        return hook

    def calibrate_head(name, targets):
        def hook(module, args, out):
            y = out.detach()
            mean = y.mean(dim=(0, 2, 3)).numpy()
            std = y.std(dim=(0, 2, 3)).numpy()
            t_mean = np.array([t[0] for t in targets]) + head_jitter[name]
            t_std = np.array([t[1] for t in targets])
            a = _round_sig(t_std / std)
            bias = _round_sig((module.bias.numpy() - mean) * a + t_mean)
            module.weight.mul_(torch.from_numpy(a).view(-1, 1, 1, 1))
            module.bias.copy_(torch.from_numpy(bias))
            return module._conv_forward(args[0], module.weight, module.bias)

        return hook

    head_jitter = {}
    heads = []
    for name, module in model.named_modules():
        targets = HEAD_TARGETS.get(name.split(".")[-1])
        if targets is not None and isinstance(module, nn.Conv2d):
            head_jitter[name] = rng.standard_normal(len(targets)) * HEAD_MEAN_JITTER
            heads.append((name, module, targets))

    handles = [
        m.register_forward_pre_hook(calibrate(n))
        for n, m in model.named_modules()
        if isinstance(m, nn.BatchNorm2d)
    ] + [m.register_forward_hook(calibrate_head(n, t)) for n, m, t in heads]
    model.eval()
    try:
        with torch.no_grad():
            model(calib_x.double())
    finally:
        for h in handles:
            h.remove()
    model.float()


def golden_names(set_name: str) -> list:
    if set_name == "b1_n2000":
        return list(END_TO_END)
    names = []
    for name in GOLDEN_MEANINGS:
        if "{s}" in name:
            names += [name.format(s=s) for s in ("ds_0", "ds_1")]
        else:
            names.append(name)
    return names


def meaning_of(name: str) -> str:
    if name in GOLDEN_MEANINGS:
        return GOLDEN_MEANINGS[name]
    generic = "{s}" + name[len("ds_0") :]
    return f"{name[:4]}: " + GOLDEN_MEANINGS[generic]


def run_traced(model: GCTNet, x: torch.Tensor, forced=None) -> dict:
    trace = {}
    with torch.no_grad():
        model(x, trace=trace, forced=forced)
    return trace


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def _set_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    total, differ = 0, 0
    for ra, rb in zip(a.tolist(), b.tolist()):
        sb = set(rb)
        total += len(sb)
        differ += len(sb) - len(sb & set(ra))
    return differ / total


def compare(a: dict, b: dict) -> dict:
    """Sensitivity metrics of run ``a`` against the reference run ``b`` (keys documented)."""
    out = {k: _rel(a[k], b[k]) for k in ("ds_0.w0", "ds_0.w1", "ds_1.w0", "ds_1.w1")}
    out["E"] = min(_rel(a["E"], b["E"]), _rel(-a["E"], b["E"]))
    out["ed"] = _rel(a["ed"], b["ed"])
    flips = (a["ed"] < INLIER_THRESHOLD) != (b["ed"] < INLIER_THRESHOLD)
    out["inlier_flip"] = float(flips.double().mean())
    for k in ("ds_0.keep", "ds_1.keep", "ds_0.sample", "ds_1.sample"):
        out[k] = _set_diff(a[k], b[k])
    out["ds_1.keep_input_order"] = _set_diff(
        torch.gather(a["ds_0.keep"], 1, a["ds_1.keep"]),
        torch.gather(b["ds_0.keep"], 1, b["ds_1.keep"]),
    )
    for k in ("ds_0.keep", "ds_1.keep"):
        out[f"{k}_ordered"] = float((a[k] != b[k]).double().mean())
    for k in ("ds_0.gc.knn", "ds_1.gc.knn"):
        out[k] = float((a[k] != b[k]).double().mean())
    # ds_1 works on ds_0's kept points in ds_0's keep order, so one swap of two
    # near-equal w1 values permutes all of ds_1. Compare by input index instead,
    # on the points that both runs kept.
    ia, ib = a["ds_0.keep"], b["ds_0.keep"]
    for k in ("ds_1.w0", "ds_1.w1"):
        out[f"{k}_input_order"] = _rel_by_index(a[k], ia, b[k], ib)
    na = torch.gather(ia.unsqueeze(1).expand(-1, ia.shape[1], -1), 2, a["ds_1.gc.knn"])
    nb = torch.gather(ib.unsqueeze(1).expand(-1, ib.shape[1], -1), 2, b["ds_1.gc.knn"])
    differ, total = 0, 0
    for r in range(ia.shape[0]):
        pos_a = {int(p): i for i, p in enumerate(ia[r])}
        for j, p in enumerate(ib[r].tolist()):
            if p in pos_a:
                total += nb.shape[2]
                differ += int((na[r, pos_a[p]] != nb[r, j]).sum())
    out["ds_1.gc.knn_input_order"] = differ / max(total, 1)
    return out


def _rel_by_index(
    va: torch.Tensor, ia: torch.Tensor, vb: torch.Tensor, ib: torch.Tensor
) -> float:
    """max|a-b| / max|b| over the input indices present in both ia and ib."""
    worst, scale = 0.0, 0.0
    for r in range(ia.shape[0]):
        pos_a = {int(p): i for i, p in enumerate(ia[r])}
        for j, p in enumerate(ib[r].tolist()):
            scale = max(scale, abs(float(vb[r, j])))
            if p in pos_a:
                worst = max(worst, abs(float(va[r, pos_a[p]]) - float(vb[r, j])))
    return worst / scale


def sensitivity(
    model: GCTNet, x: torch.Tensor, base: dict, noise: float, seeds: list, runs=None
) -> dict:
    """Rerun ``model`` on x + noise * N(0,1) per seed, free and with choices frozen.

    If ``runs`` is a list, each free run's (perturbed input, trace) is appended to it.
    """
    forced = {k: base[k] for k in DISCRETE_CHOICES}
    free, frozen = [], []
    x64 = x.double().numpy()
    for seed in seeds:
        z = np.random.default_rng(seed).standard_normal(x64.shape)
        xp = torch.from_numpy((x64 + noise * z).astype(x.numpy().dtype))
        trace = run_traced(model, xp)
        if runs is not None:
            runs.append((xp, trace))
        free.append({"seed": seed, **compare(trace, base)})
        frozen.append({"seed": seed, **compare(run_traced(model, xp, forced), base)})

    def summary(rows):
        keys = [k for k in rows[0] if k != "seed"]
        column = {k: np.array([r[k] for r in rows]) for k in keys}
        return {
            "per_seed": rows,
            "max": {k: float(v.max()) for k, v in column.items()},
            "median": {k: float(np.percentile(v, 50)) for k, v in column.items()},
            "p75": {k: float(np.percentile(v, 75)) for k, v in column.items()},
        }

    return {
        "noise": noise,
        "seeds": list(seeds),
        **summary(free),
        "frozen": summary(frozen),
    }


def save_sensitivity_runs(out_dir: Path, runs: list) -> list:
    """The perturbed inputs of the float32 sensitivity and the reference's outputs on
    them, stacked over seeds, so that an engine can be run on the same inputs and its
    distance to the reference compared with the reference's own noise sensitivity."""
    entries = []
    for name in SENSITIVITY_RUN_NAMES:
        parts = [(xp if name == "x" else trace[name]).detach() for xp, trace in runs]
        arr = np.ascontiguousarray(torch.cat(parts, 0).numpy())
        rel = Path("testdata/golden/f32") / SENSITIVITY_RUN_SET / f"{name}.npy"
        path = out_dir / "f32" / SENSITIVITY_RUN_SET / f"{name}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, arr, allow_pickle=False)
        entries.append(
            {
                "path": rel.as_posix(),
                "set": SENSITIVITY_RUN_SET,
                "precision": "f32",
                "name": name,
                "shape": list(arr.shape),
                "dtype": str(arr.dtype),
                "meaning": "one row per f32_sensitivity seed (in seed order): "
                + (
                    "the perturbed b1_n2000 input [S,1,N,4]"
                    if name == "x"
                    else "the reference's output on that row's perturbed input; "
                    + meaning_of(name)
                ),
            }
        )
    return entries


def _stat_row(name: str, t: torch.Tensor) -> dict:
    t = t.double()
    return {
        "name": name,
        "shape": list(t.shape),
        "mean": float(t.mean()),
        "std": float(t.std()),
        "min": float(t.min()),
        "max": float(t.max()),
    }


def _softmax_row(name: str, p: torch.Tensor) -> dict:
    """Saturation of a probability tensor (last axis sums to 1, or axis 1 for recover)."""
    p = p.double()
    axis = 1 if name.endswith((".up_m.assign", ".up_a.assign", ".up.assign")) else -1
    size = p.shape[axis]
    ent = -(p * p.clamp_min(1e-300).log()).sum(dim=axis) / np.log(size)
    pmax = p.max(dim=axis)[0]
    return {
        "name": name,
        "size": size,
        "entropy_mean": float(ent.mean()),
        "entropy_min": float(ent.min()),
        "max_prob_mean": float(pmax.mean()),
        "max_prob_max": float(pmax.max()),
        "saturated_frac": float((pmax > 0.99).double().mean()),
    }


def activation_stats(trace: dict) -> dict:
    """Per-block activation statistics and softmax/sigmoid saturation of one traced run."""
    blocks, probs = [], []
    for name, t in trace.items():
        if t.dtype == torch.int64:
            continue
        if name.endswith((".assign", ".attention")):
            probs.append(_softmax_row(name, t))
        elif name.endswith(".sigmoid"):
            t = t.double()
            probs.append(
                {
                    "name": name,
                    "size": 2,
                    "sigmoid_mean": float(t.mean()),
                    "saturated_frac": float(((t < 0.01) | (t > 0.99)).double().mean()),
                }
            )
        else:
            blocks.append(_stat_row(name, t))
    for k in ("ds_0.w0", "ds_0.w1", "ds_1.w0", "ds_1.w1"):
        s = torch.sigmoid(trace[k].double())
        probs.append(
            {
                "name": f"sigmoid({k})",
                "size": 2,
                "sigmoid_mean": float(s.mean()),
                "saturated_frac": float(((s < 0.01) | (s > 0.99)).double().mean()),
            }
        )
    return {"blocks": blocks, "probabilities": probs}


def print_stats(stats: dict) -> None:
    print(f"{'activation':32s} {'mean':>9s} {'std':>9s} {'min':>9s} {'max':>9s}")
    for r in stats["blocks"]:
        print(
            f"{r['name']:32s} {r['mean']:9.3f} {r['std']:9.3f} {r['min']:9.3f} {r['max']:9.3f}"
        )
    print(
        f"{'probabilities':32s} {'size':>5s} {'H/logn':>7s} {'Hmin':>6s} {'pmax':>6s} "
        f"{'pmaxmax':>7s} {'sat':>6s}"
    )
    for r in stats["probabilities"]:
        if "entropy_mean" in r:
            print(
                f"{r['name']:32s} {r['size']:5d} {r['entropy_mean']:7.3f} {r['entropy_min']:6.3f} "
                f"{r['max_prob_mean']:6.3f} {r['max_prob_max']:7.3f} {r['saturated_frac']:6.3f}"
            )
        else:
            print(
                f"{r['name']:32s} sigmoid mean {r['sigmoid_mean']:.3f}, saturated (<.01 or >.99) "
                f"{r['saturated_frac']:.4f}"
            )


def convert_fixture(pth: Path, out: Path, dtype: str) -> None:
    cmd = [
        sys.executable,
        str(CONVERT_DIR / "convert.py"),
        str(pth),
        "-o",
        str(out),
        "--dtype",
        dtype,
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"convert.py failed ({res.returncode}):\n{res.stderr}")
    print(res.stdout.strip())


def load_fixture_model(path: Path) -> GCTNet:
    """GCTNet with the converted weights (num_batches_tracked is not in the file)."""
    model = GCTNet()
    missing, unexpected = model.load_state_dict(load_file(str(path)), strict=False)
    bad = [k for k in missing if not k.endswith("num_batches_tracked")] + list(
        unexpected
    )
    if bad:
        raise SystemExit(f"{path}: keys do not match the reference: {bad[:10]}")
    return model.eval()


def save_goldens(out_dir: Path, precision: str, set_name: str, trace: dict) -> list:
    entries = []
    for name in golden_names(set_name):
        t = trace[name].detach()
        arr = np.ascontiguousarray(t.numpy())
        rel = Path("testdata/golden") / precision / set_name / f"{name}.npy"
        path = out_dir / precision / set_name / f"{name}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, arr, allow_pickle=False)
        entries.append(
            {
                "path": rel.as_posix(),
                "set": set_name,
                "precision": precision,
                "name": name,
                "shape": list(arr.shape),
                "dtype": str(arr.dtype),
                "meaning": meaning_of(name),
            }
        )
    return entries


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--seed",
        type=int,
        default=DEFAULT_SEED,
        help="master seed (default %(default)s)",
    )
    p.add_argument(
        "--testdata",
        type=Path,
        default=REPO_ROOT / "testdata",
        help="testdata directory to write (default: the repository's)",
    )
    p.add_argument(
        "--keep-pth",
        type=Path,
        default=None,
        help="directory to keep the intermediate authors'-format .pth in",
    )
    p.add_argument(
        "--sensitivity-seeds",
        type=int,
        default=SENSITIVITY_SEEDS,
        help="number of noise seeds for the sensitivity runs (default %(default)s)",
    )
    args = p.parse_args(argv)
    if args.sensitivity_seeds < 1:
        p.error("--sensitivity-seeds must be at least 1")

    torch.set_num_threads(1)
    started = time.time()
    rng = np.random.default_rng(args.seed)
    calib_x, _ = make_inputs(rng, CALIBRATION)
    inputs = {name: make_inputs(rng, spec) for name, spec in SETS.items()}

    model = GCTNet()
    randomize(model, rng, torch.from_numpy(calib_x))
    state = model.state_dict()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    checkpoint = {
        "epoch": 0,
        "state_dict": state,
        "best_acc": 0.0,
        "optimizer": optimizer.state_dict(),
    }

    fixture_dir = args.testdata / "fixture"
    golden_dir = args.testdata / "golden"
    fixture_dir.mkdir(parents=True, exist_ok=True)
    if golden_dir.exists():
        shutil.rmtree(golden_dir)
    golden_dir.mkdir(parents=True)
    with tempfile.TemporaryDirectory() as tmp:
        pth_dir = args.keep_pth if args.keep_pth is not None else Path(tmp)
        pth_dir.mkdir(parents=True, exist_ok=True)
        pth = pth_dir / PTH_NAME
        torch.save(checkpoint, pth)
        convert_fixture(pth, fixture_dir / Path(FIXTURE_F32).name, "f32")
        convert_fixture(pth, fixture_dir / Path(FIXTURE_F16).name, "f16")

    model32 = load_fixture_model(fixture_dir / Path(FIXTURE_F32).name)
    model64 = load_fixture_model(fixture_dir / Path(FIXTURE_F32).name).double()
    files, truths, stats, traces = [], {}, None, {}
    for set_name, (x32, truth) in inputs.items():
        truths[set_name] = truth
        x = torch.from_numpy(x32)
        for precision, model_p, xp in (
            ("f64", model64, x.double()),
            ("f32", model32, x),
        ):
            trace = run_traced(model_p, xp)
            traces[(precision, set_name)] = trace
            files += save_goldens(golden_dir, precision, set_name, trace)
            if precision == "f32" and set_name == "b1_n2000":
                stats = activation_stats(trace)
    print_stats(stats)

    x2000 = torch.from_numpy(inputs["b1_n2000"][0])
    seeds = [args.seed * 1000 + i for i in range(1, args.sensitivity_seeds + 1)]
    f32_runs = []
    f32_sens = sensitivity(
        model32, x2000, traces[("f32", "b1_n2000")], F32_NOISE, seeds, f32_runs
    )
    files += save_sensitivity_runs(golden_dir, f32_runs)
    f64_sens = sensitivity(
        model64, x2000.double(), traces[("f64", "b1_n2000")], F64_NOISE, seeds
    )
    description = dict(SENSITIVITY_DESCRIPTION)
    f32_sens = {
        "description": description,
        "precision": "f32",
        "set": "b1_n2000",
        **f32_sens,
    }
    f64_sens = {
        "description": "as f32_sensitivity, in float64 with 1e-13 noise",
        "precision": "f64",
        "set": "b1_n2000",
        **f64_sens,
    }
    f32_vs_f64 = {
        set_name: compare(
            traces[("f32", set_name)],
            {
                k: v.float() if v.is_floating_point() else v
                for k, v in traces[("f64", set_name)].items()
            },
        )
        for set_name in SETS
    }

    extra = (
        f" --sensitivity-seeds {args.sensitivity_seeds}"
        if args.sensitivity_seeds != SENSITIVITY_SEEDS
        else ""
    )
    manifest = {
        "seed": args.seed,
        "generator": f"python convert/make_golden.py --seed {args.seed}{extra}",
        "torch_version": torch.__version__,
        "numpy_version": np.__version__,
        "config": GCTNetConfig().to_dict(),
        "weights": {"f32": FIXTURE_F32, "f16": FIXTURE_F16},
        "weights_note": "random full-size model (see make_golden.randomize); goldens were "
        "computed with the f32 file, cast to float64 for the f64 sets; the f16 file is "
        "the same checkpoint converted with --dtype f16",
        "sets": {
            name: {
                **SETS[name],
                "scenes": truths[name],
                "description": "synthetic two-view scenes (make_golden.synthetic_scene); "
                "the same float32 x is used, cast to float64, for the f64 set",
            }
            for name in SETS
        },
        "index_dtype": "int64",
        "files": files,
        "f32_sensitivity": f32_sens,
        "f64_sensitivity": f64_sens,
        "f32_vs_f64": {
            "description": "the f32 goldens compared with the f64 goldens by the "
            "f32_sensitivity metrics (a = f32 run, b = f64 run)",
            **f32_vs_f64,
        },
        "fixture_stats": {
            "description": "activation statistics of the f32 b1_n2000 run: per traced "
            "tensor mean/std/min/max; per softmax normalised entropy H/log(n), mean and "
            "max of the largest probability, fraction of rows with max prob > 0.99; per "
            "sigmoid the fraction outside [0.01, 0.99]",
            **stats,
        },
    }
    (golden_dir / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print("f32 sensitivity (max over seeds):")
    print(json.dumps(f32_sens["max"], indent=1))
    print("f32 sensitivity, discrete choices frozen (max):")
    print(json.dumps(f32_sens["frozen"]["max"], indent=1))
    print("f64 sensitivity (max):")
    print(json.dumps(f64_sens["max"], indent=1))
    size = sum(f.stat().st_size for f in args.testdata.rglob("*") if f.is_file())
    print(
        f"testdata: {size} bytes; {len(files)} golden files; {time.time() - started:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
