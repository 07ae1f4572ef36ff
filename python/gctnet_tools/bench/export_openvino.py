"""Exports the PyTorch reference (gctnet_tools.reference, on converted weights) to an
OpenVINO IR for one fixed input shape [B, 1, N, 4], for openvino_forward.

    python -m gctnet_tools.bench.export_openvino --weights W.safetensors \
        --batch 1 --n 2000 --out m.xml

The IR is graph.py's exported graph (input to the eight-point system A, with its two
rewrites), traced with `torch.jit.trace` and converted by `openvino.convert_model`.
Weights are stored in f32 (`compress_to_fp16=False`; OpenVINO would store f16 by default).
"""

from __future__ import annotations

import sys
from importlib.metadata import version
from pathlib import Path

from gctnet_tools.bench import graph


def cache_key(weights: Path, batch: int, n: int) -> str:
    """The IR's name in the cache: graph.cache_key with the OpenVINO and torch versions
    (read without importing either: the timing process must not load torch)."""
    versions = f"openvino {version('openvino')} torch {version('torch')}"
    return graph.cache_key(weights, batch, n, Path(__file__), versions)


def export(weights: Path, batch: int, n: int, out: Path) -> None:
    import openvino
    import torch

    model, x = graph.traced_model(weights, batch, n)
    with graph.export_rewrites(), torch.no_grad():
        traced = torch.jit.trace(model, x, check_trace=False)
        ov_model = openvino.convert_model(
            traced, example_input=x, input=[(batch, 1, n, 4)]
        )
    openvino.save_model(ov_model, str(out), compress_to_fp16=False)


def main(argv=None) -> int:
    return graph.export_main(export, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    sys.exit(main())
