"""Times the PyTorch reference exported to ONNX (export_onnx) under ONNX Runtime on CPU,
the way torch_forward times PyTorch: warm-up runs, then timed runs of the same input, in
one process, a pinned thread count. Prints one JSON object.

    python -m gctnet_tools.bench.onnxruntime_forward --weights W.safetensors \
        --input pairs.npy --threads 2

The CPU execution provider in f32 with `intra_op_num_threads` = --threads and
`inter_op_num_threads` = 1 (operators one after another, as the other engines run
them), otherwise ONNX Runtime's defaults (all graph optimisations). One timed run is the
model (input to the eight-point system A) plus, in numpy float32 as the reference
computes it, the 9x9 eigen-solve and the epipolar distances (graph.time_graph). The
model for the input's (B, N) is exported once, in a separate process so that its memory
does not count here, and cached under --cache.
"""

from __future__ import annotations

import sys

import numpy as np
import onnxruntime

from gctnet_tools.bench import graph
from gctnet_tools.bench.common import exported_parser, load_input, report
from gctnet_tools.bench.export_onnx import cache_key


def session(path, threads: int) -> onnxruntime.InferenceSession:
    """An f32 CPU session on the model at `path` with `threads` intra-op threads."""
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
    return onnxruntime.InferenceSession(
        str(path), options, providers=["CPUExecutionProvider"]
    )


def main(argv=None) -> int:
    p = exported_parser(__doc__.splitlines()[0], "bench-onnx")
    args = p.parse_args(argv)
    x = load_input(args.input, np.float32)
    b, n, _ = x.shape
    path = args.cache / (cache_key(args.weights, b, n) + ".onnx")
    graph.exported("export_onnx", args.weights, b, n, path)
    if args.export_only:
        return 0
    sess = session(path, args.threads)

    def infer(xin):
        return sess.run(["w0", "w1", "keep_0", "a"], {"x": xin})

    times, outputs = graph.time_graph(infer, x, args.warmup, args.runs)
    info = {
        "engine": "onnxruntime-f32",
        "onnxruntime": onnxruntime.__version__,
        "providers": sess.get_providers(),
        "n": n,
        "batch": b,
        "threads": args.threads,
    }
    report(args.dump, info, times, outputs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
