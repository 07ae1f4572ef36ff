"""Times the PyTorch reference exported to OpenVINO (export_openvino) on CPU, the way
torch_forward times PyTorch: warm-up runs, then timed runs of the same input, in one
process, a pinned thread count. Prints one JSON object.

    python -m gctnet_tools.bench.openvino_forward --weights W.safetensors \
        --input pairs.npy --threads 2 --precision bf16

`--precision` is OpenVINO's INFERENCE_PRECISION_HINT on CPU: f32, or bf16 (AMX or
AVX-512 BF16 where the CPU has them). One timed run is the IR (input to the eight-point
system A) plus, in numpy float32 as the reference computes it, the 9x9 eigen-solve and
the epipolar distances. The IR for the input's (B, N) is exported once, in a separate
process so that its memory does not count here, and cached under --cache.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import openvino

from gctnet_tools import REPO
from gctnet_tools.bench.common import (
    load_input,
    peak_rss_mib,
    save_outputs,
    timing_parser,
)
from gctnet_tools.bench.export_openvino import cache_key, essential_and_distances


def ir_for(weights: Path, batch: int, n: int, cache: Path) -> Path:
    """The cached IR for this shape, exported first if absent."""
    xml = cache / (cache_key(weights, batch, n) + ".xml")
    if not xml.exists():
        tmp = xml.with_suffix(".partial.xml")
        res = subprocess.run(
            [sys.executable, "-m", "gctnet_tools.bench.export_openvino"]
            + ["--weights", str(weights)]
            + ["--batch", str(batch), "--n", str(n), "--out", str(tmp)],
            capture_output=True,
            text=True,
        )
        if res.returncode != 0:
            raise SystemExit(f"export of B={batch}, N={n} failed:\n{res.stderr}")
        tmp.with_suffix(".bin").rename(xml.with_suffix(".bin"))
        tmp.rename(xml)
    return xml


def main(argv=None) -> int:
    p = timing_parser(__doc__.splitlines()[0])
    p.add_argument("--precision", choices=["f32", "bf16"], default="f32")
    p.add_argument(
        "--cache",
        type=Path,
        default=REPO / "target" / "bench-openvino",
        help="IR cache",
    )
    p.add_argument(
        "--export-only", action="store_true", help="export the IR if absent and exit"
    )
    args = p.parse_args(argv)
    x = load_input(args.input, np.float32)
    b, n, _ = x.shape
    xml = ir_for(args.weights, b, n, args.cache)
    if args.export_only:
        return 0
    core = openvino.Core()
    compiled = core.compile_model(
        str(xml),
        "CPU",
        {
            "INFERENCE_PRECISION_HINT": args.precision,
            "INFERENCE_NUM_THREADS": args.threads,
            "PERFORMANCE_HINT": "LATENCY",
        },
    )
    request = compiled.create_infer_request()
    xin = x.reshape(b, 1, n, 4)
    times = []
    for i in range(args.warmup + args.runs):
        t0 = time.perf_counter()
        res = request.infer([xin])
        w0, w1, keep, a = (res[compiled.output(k)] for k in range(4))
        e, ed = essential_and_distances(a.astype(np.float32), x)
        dt = (time.perf_counter() - t0) * 1e3
        if i >= args.warmup:
            times.append(dt)
    rss = peak_rss_mib()
    if args.dump:
        save_outputs(args.dump, w0[0], w1[0], keep[0], e[0], ed[0])
    print(
        json.dumps(
            {
                "engine": f"openvino-{args.precision}",
                "openvino": openvino.__version__,
                "precision": compiled.get_property(
                    "INFERENCE_PRECISION_HINT"
                ).get_type_name(),
                "n": n,
                "batch": b,
                "threads": compiled.get_property("INFERENCE_NUM_THREADS"),
                "times_ms": times,
                "peak_rss_mib": rss,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
