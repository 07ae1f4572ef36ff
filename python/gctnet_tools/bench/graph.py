"""The reference as the exported engines run it (OpenVINO, export_openvino; ONNX Runtime,
export_onnx): the one graph both exports trace, the numpy tail after it, the export cache
and the timing loop their timing programs share.

The exported graph is the network from the input [B, 1, N, 4] to the weighted eight-point
system A [B, 9, 9]; its outputs are ds_0's logits w0 and w1 [B, N], ds_0's kept indices
[B, N/2] and A. Two parts of the reference are changed while tracing, neither changing a
value (`export_rewrites`):

- OpenVINO's PyTorch frontend turns the `torch.gather` of the sliced coordinates in ds_1
  (`_gather_points(x[:, :, :, 0:4], keep)`) into a GatherElements on the unsliced
  [B, 1, N1, 6] tensor (the slice is dropped) and then rejects it: "data and indices must
  have equal or intersecting dimensions". Every `_gather_points` is traced as
  `gather_points_by_index`, one `index_select` per pair (a Gather): it picks the same
  elements, so its output equals the reference's bit for bit.
- `torch.linalg.eigh` has no OpenVINO or ONNX operation. The graph ends at A (the
  reference's "eight_point.A"); the 9x9 eigen-solve and the distances run in numpy after
  it (`essential_and_distances`).

The discrete choices (`torch.sort`, `torch.topk`) become TopK operations whose counts
(floor(0.5 N), floor(0.2 N), ...) are fixed by the traced shape, hence one exported graph
per (B, N).

Nothing here imports an engine or, at module level, torch: the timing processes import
it, and the tests run without OpenVINO or ONNX Runtime.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np

# reference.py's EPISYM_EPS, copied so that the timing processes need not import torch
# (python/tests/test_bench_agreement.py checks that they are equal).
EPISYM_EPS = 1e-15


def essential_and_distances(a: np.ndarray, x: np.ndarray) -> tuple:
    """A [B,9,9] and x [B,N,4] -> (E [B,9] unit norm, ed [B,N]), in A's dtype: the end of
    reference.py's weighted_eight_point (eigenvector of the smallest eigenvalue) and its
    symmetric_epipolar_distance, which have no exported operation (eigh) or follow it.
    """
    _, vecs = np.linalg.eigh(a)
    e = vecs[:, :, 0]
    e = e / np.linalg.norm(e, axis=1, keepdims=True)
    m = e.reshape(-1, 1, 3, 3)
    ones = np.ones(x.shape[:2] + (1,), x.dtype)
    p1 = np.concatenate([x[..., 0:2], ones], axis=-1)[..., None]  # [B, N, 3, 1]
    p2 = np.concatenate([x[..., 2:4], ones], axis=-1)[..., None]
    ex1 = (m @ p1)[..., 0]  # [B, N, 3]
    etx2 = (np.swapaxes(m, 2, 3) @ p2)[..., 0]
    x2ex1 = np.sum(p2[..., 0] * ex1, axis=-1)
    ed = x2ex1**2 * (
        1.0 / (ex1[..., 0] ** 2 + ex1[..., 1] ** 2 + EPISYM_EPS)
        + 1.0 / (etx2[..., 0] ** 2 + etx2[..., 1] ** 2 + EPISYM_EPS)
    )
    return e, ed.astype(a.dtype)


def gather_points_by_index(t, idx):
    """t [B,C,N,W], idx [B,K] -> [B,C,K,W]: the reference's `_gather_points`, as one
    `index_select` along the point axis per pair instead of a `torch.gather`."""
    import torch

    return torch.stack([t[i].index_select(1, idx[i]) for i in range(t.shape[0])])


def _system_only_eigh(a):
    # Stands in for torch.linalg.eigh while tracing: the graph's last output is A itself,
    # so what the reference computes from the eigenvectors is dead code and dropped.
    return a[:, :, 0], a


@contextmanager
def export_rewrites(*extra):
    """Within this block, the reference gathers points with `gather_points_by_index` and
    `torch.linalg.eigh` is a placeholder (module docstring); `extra` are further
    (module, name, replacement) patches of one exporter."""
    from unittest import mock

    import torch

    from gctnet_tools import reference

    patches = [
        (reference, "_gather_points", gather_points_by_index),
        (torch.linalg, "eigh", _system_only_eigh),
        *extra,
    ]
    with ExitStack() as stack:
        for owner, name, new in patches:
            stack.enter_context(mock.patch.object(owner, name, new))
        yield


def network_to_system(model):
    """The reference as a module x -> (ds_0.w0, ds_0.w1, ds_0.keep, eight_point.A)."""
    import torch

    class ToSystem(torch.nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, x):
            trace = {}
            out = self.model(x, trace=trace)
            return out.logits[0], out.logits[1], out.keep[0], trace["eight_point.A"]

    return ToSystem(model).eval()


def traced_model(weights: Path, batch: int, n: int) -> tuple:
    """(the network_to_system module on `weights`, a seeded example input
    [batch, 1, n, 4] float32 tensor): what both exports trace."""
    import torch

    from gctnet_tools.bench.torch_forward import load

    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.uniform(-1, 1, (batch, 1, n, 4)).astype(np.float32))
    return network_to_system(load(weights)), x


def cache_key(weights: Path, batch: int, n: int, exporter: Path, versions: str) -> str:
    """Names an exported graph by everything it depends on: weights, shape, this file,
    the exporter's file, the reference and the `versions` of the tools that export it.
    """
    h = hashlib.sha256()
    h.update(weights.read_bytes())
    for f in (Path(__file__), exporter, Path(__file__).parents[1] / "reference.py"):
        h.update(f.read_bytes())
    h.update(f"{versions} {batch} {n}".encode())
    return f"gctnet-b{batch}-n{n}-{h.hexdigest()[:16]}"


def exported(
    exporter: str, weights: Path, batch: int, n: int, path: Path, companions=()
) -> Path:
    """`path`, exported first if absent by `python -m gctnet_tools.bench.<exporter>`
    (flags --weights --batch --n --out) in its own process, so that the export's memory
    does not count in the caller's peak; `companions` are the suffixes of the files the
    exporter writes beside `path` (OpenVINO's .bin)."""
    if path.exists():
        return path
    tmp = path.with_suffix(".partial" + path.suffix)
    res = subprocess.run(
        [sys.executable, "-m", f"gctnet_tools.bench.{exporter}"]
        + ["--weights", str(weights)]
        + ["--batch", str(batch), "--n", str(n), "--out", str(tmp)],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        raise SystemExit(f"{exporter} of B={batch}, N={n} failed:\n{res.stderr}")
    for suffix in companions:
        tmp.with_suffix(suffix).rename(path.with_suffix(suffix))
    tmp.rename(path)
    return path


def time_graph(infer, x: np.ndarray, warmup: int, runs: int) -> tuple:
    """Runs `infer` ([B, 1, N, 4] float32 -> w0, w1, keep, A) and the numpy tail on
    x [B, N, 4] `warmup` + `runs` times; (the timed runs' ms, pair 0's outputs of the last
    run in common.save_outputs's order). One timed run is the graph plus the tail in
    float32, as the reference computes it."""
    b, n, _ = x.shape
    xin = np.ascontiguousarray(x.reshape(b, 1, n, 4))
    times = []
    for i in range(warmup + runs):
        t0 = time.perf_counter()
        w0, w1, keep, a = infer(xin)
        e, ed = essential_and_distances(np.asarray(a, np.float32), x)
        dt = (time.perf_counter() - t0) * 1e3
        if i >= warmup:
            times.append(dt)
    return times, (w0[0], w1[0], keep[0], e[0], ed[0])


def export_main(export, description: str, argv=None) -> int:
    """The command line of an exporter: `export(weights, batch, n, out)`."""
    import argparse

    p = argparse.ArgumentParser(description=description)
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    export(args.weights, args.batch, args.n, args.out)
    return 0
