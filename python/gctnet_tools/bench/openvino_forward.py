"""Times the PyTorch reference exported to OpenVINO (export_openvino) on CPU, the way
torch_forward times PyTorch: warm-up runs, then timed runs of the same input, in one
process, a pinned thread count. Prints one JSON object.

    python -m gctnet_tools.bench.openvino_forward --weights W.safetensors \
        --input pairs.npy --threads 2 --precision bf16

`--precision` is OpenVINO's INFERENCE_PRECISION_HINT on CPU: f32, or bf16 (AMX or
AVX-512 BF16 where the CPU has them). One timed run is the IR (input to the eight-point
system A) plus, in numpy float32 as the reference computes it, the 9x9 eigen-solve and
the epipolar distances (graph.time_graph). The IR for the input's (B, N) is exported
once, in a separate process so that its memory does not count here, and cached under
--cache.
"""

from __future__ import annotations

import sys

import numpy as np
import openvino

from gctnet_tools.bench import graph
from gctnet_tools.bench.common import exported_parser, load_input, report
from gctnet_tools.bench.export_openvino import cache_key


def main(argv=None) -> int:
    p = exported_parser(__doc__.splitlines()[0], "bench-openvino")
    p.add_argument("--precision", choices=["f32", "bf16"], default="f32")
    args = p.parse_args(argv)
    x = load_input(args.input, np.float32)
    b, n, _ = x.shape
    xml = args.cache / (cache_key(args.weights, b, n) + ".xml")
    graph.exported("export_openvino", args.weights, b, n, xml, companions=[".bin"])
    if args.export_only:
        return 0
    compiled = openvino.Core().compile_model(
        str(xml),
        "CPU",
        {
            "INFERENCE_PRECISION_HINT": args.precision,
            "INFERENCE_NUM_THREADS": args.threads,
            "PERFORMANCE_HINT": "LATENCY",
        },
    )
    request = compiled.create_infer_request()

    def infer(xin):
        res = request.infer([xin])
        return [res[compiled.output(k)] for k in range(4)]

    times, outputs = graph.time_graph(infer, x, args.warmup, args.runs)
    info = {
        "engine": f"openvino-{args.precision}",
        "openvino": openvino.__version__,
        "precision": compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name(),
        "n": n,
        "batch": b,
        "threads": compiled.get_property("INFERENCE_NUM_THREADS"),
    }
    report(args.dump, info, times, outputs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
