"""Exports the PyTorch reference (gctnet_tools.reference, on converted weights) to an
OpenVINO IR for one fixed input shape [B, 1, N, 4], for openvino_forward.

    python -m gctnet_tools.bench.export_openvino --weights W.safetensors \
        --batch 1 --n 2000 --out m.xml

The IR is the network from the input to the weighted eight-point system A [B, 9, 9]; its
outputs are ds_0's logits w0 and w1 [B, N], ds_0's kept indices [B, N/2] and A. Two parts
of the reference are changed for the export only, both without changing a value:

- OpenVINO's PyTorch frontend turns the `torch.gather` of the sliced coordinates in ds_1
  (`_gather_points(x[:, :, :, 0:4], keep)`) into a GatherElements on the unsliced
  [B, 1, N1, 6] tensor (the slice is dropped) and then rejects it: "data and indices must
  have equal or intersecting dimensions". Every `_gather_points` is exported as
  `gather_points_by_index`, one `index_select` per pair (an OpenVINO Gather): it picks the
  same elements, so its output equals the reference's bit for bit.
- `torch.linalg.eigh` has no OpenVINO operation. The IR ends at A (the reference's
  "eight_point.A"); the 9x9 eigen-solve and the distances run in numpy after it
  (openvino_forward.py, `essential_and_distances`).

The discrete choices (`torch.sort`, `torch.topk`) become OpenVINO TopK; their counts
(floor(0.5 N), floor(0.2 N), ...) are fixed by the traced shape, hence one IR per (B, N).
Weights are stored in f32 (`compress_to_fp16=False`; OpenVINO would store f16 by default).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

# reference.py's EPISYM_EPS, copied so that the timing process need not import torch
# (python/tests/test_bench_agreement.py checks that they are equal).
EPISYM_EPS = 1e-15


def essential_and_distances(a: np.ndarray, x: np.ndarray) -> tuple:
    """A [B,9,9] and x [B,N,4] -> (E [B,9] unit norm, ed [B,N]), in A's dtype: the end of
    reference.py's weighted_eight_point (eigenvector of the smallest eigenvalue) and its
    symmetric_epipolar_distance, which have no OpenVINO operation (eigh) or follow it.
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
    # Stands in for torch.linalg.eigh while tracing: the IR's last output is A itself, so
    # what the reference computes from the eigenvectors is dead code and dropped.
    return a[:, :, 0], a


@contextmanager
def export_rewrites():
    """Within this block, the reference gathers points with `gather_points_by_index` and
    `torch.linalg.eigh` is a placeholder (module docstring)."""
    from unittest import mock

    import torch

    from gctnet_tools import reference

    with mock.patch.object(
        reference, "_gather_points", gather_points_by_index
    ), mock.patch.object(torch.linalg, "eigh", _system_only_eigh):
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


def cache_key(weights: Path, batch: int, n: int) -> str:
    """Names an IR by everything it depends on: weights, shape, this file, the reference
    and the OpenVINO version."""
    import openvino

    h = hashlib.sha256()
    h.update(weights.read_bytes())
    for f in (Path(__file__), Path(__file__).parents[1] / "reference.py"):
        h.update(f.read_bytes())
    h.update(f"{openvino.__version__} {batch} {n}".encode())
    return f"gctnet-b{batch}-n{n}-{h.hexdigest()[:16]}"


def export(weights: Path, batch: int, n: int, out: Path) -> None:
    import openvino
    import torch

    from gctnet_tools.bench.torch_forward import load

    model = network_to_system(load(weights))
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.uniform(-1, 1, (batch, 1, n, 4)).astype(np.float32))
    with export_rewrites(), torch.no_grad():
        traced = torch.jit.trace(model, x, check_trace=False)
        ov_model = openvino.convert_model(
            traced, example_input=x, input=[(batch, 1, n, 4)]
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    openvino.save_model(ov_model, str(out), compress_to_fp16=False)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--batch", type=int, required=True)
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--out", type=Path, required=True, help="IR .xml (and .bin beside)")
    args = p.parse_args(argv)
    export(args.weights, args.batch, args.n, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
