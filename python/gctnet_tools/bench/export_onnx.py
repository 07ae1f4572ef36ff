"""Exports the PyTorch reference (gctnet_tools.reference, on converted weights) to ONNX
for one fixed input shape [B, 1, N, 4], for onnxruntime_forward.

    python -m gctnet_tools.bench.export_onnx --weights W.safetensors \
        --batch 1 --n 2000 --out m.onnx

The model is graph.py's exported graph, the one the OpenVINO IR holds (input to the
eight-point system A, the same two rewrites), traced by torch's TorchScript-based ONNX
exporter (`torch.onnx.export(..., dynamo=False)`, the `torch.jit.trace` path the OpenVINO
export takes too) at opset OPSET, weights in f32 inside the file. One more rewrite, for
this exporter only and again without changing a value: the reference's `_top_indices`
is a stable descending `torch.sort` sliced to the count, whose stable variant the
exporter refuses ("Sort, Out parameter is not supported"); it is traced as
`top_indices_by_topk`, a `torch.topk` of the count, largest first, sorted, which becomes
ONNX TopK. ONNX defines TopK's order of equal values (the lower index first), which is
the stable sort's, so the indices are the same even where values tie
(python/tests/test_bench_onnx.py checks both, the ties under ONNX Runtime).
"""

from __future__ import annotations

import sys
from importlib.metadata import version
from pathlib import Path

from gctnet_tools.bench import graph

OPSET = 17


def top_indices_by_topk(values, count: int):
    """The reference's `_top_indices` (indices of the `count` largest `values` per row,
    descending, ties lower index first) as one `torch.topk`."""
    import torch

    return torch.topk(values, count, dim=-1, largest=True, sorted=True)[1]


def cache_key(weights: Path, batch: int, n: int) -> str:
    """The model's name in the cache: graph.cache_key with the torch and onnx versions
    and the opset (read without importing torch: the timing process must not load it).
    """
    versions = f"torch {version('torch')} onnx {version('onnx')} opset {OPSET}"
    return graph.cache_key(weights, batch, n, Path(__file__), versions)


def export(weights: Path, batch: int, n: int, out: Path) -> None:
    import torch

    from gctnet_tools import reference

    model, x = graph.traced_model(weights, batch, n)
    rewrite = (reference, "_top_indices", top_indices_by_topk)
    with graph.export_rewrites(rewrite), torch.no_grad():
        torch.onnx.export(
            model,
            (x,),
            str(out),
            dynamo=False,
            opset_version=OPSET,
            input_names=["x"],
            output_names=["w0", "w1", "keep_0", "a"],
        )


def main(argv=None) -> int:
    return graph.export_main(export, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    sys.exit(main())
