"""Times the PyTorch reference (gctnet_tools.reference) on converted weights, the way
`gct-infer bench` times the Rust engine: warm-up runs, then timed runs of the same input,
in one process, eval mode, no autograd, a pinned thread count. Prints one JSON object.

    python -m gctnet_tools.bench.torch_forward --weights W.safetensors \
        --input pairs.npy --threads 2

`--dtype f64` runs the reference in float64 (the truth of agreement); `--dump` writes the
last run's outputs for it.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from gctnet_tools.bench.common import load_input, report, timing_parser
from gctnet_tools.reference import GCTNet, GCTNetConfig


def load(path: Path) -> GCTNet:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
    config = (
        GCTNetConfig.from_dict(json.loads(meta["config"])) if "config" in meta else None
    )
    model = GCTNet(config)
    state = {k: v.float() for k, v in load_file(str(path)).items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    bad = [k for k in missing if not k.endswith("num_batches_tracked")] + list(
        unexpected
    )
    if bad:
        raise SystemExit(f"{path}: keys do not match the reference: {bad[:10]}")
    return model.eval()


def main(argv=None) -> int:
    p = timing_parser(__doc__.splitlines()[0])
    p.add_argument("--dtype", choices=["f32", "f64"], default="f32")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    model = load(args.weights)
    dtype = np.float64 if args.dtype == "f64" else np.float32
    if args.dtype == "f64":
        model = model.double()
    x = load_input(args.input, dtype)
    b, n, _ = x.shape
    xt = torch.from_numpy(x).view(b, 1, n, 4)
    times = []
    with torch.inference_mode():
        for i in range(args.warmup + args.runs):
            t0 = time.perf_counter()
            out = model(xt)
            dt = (time.perf_counter() - t0) * 1e3
            if i >= args.warmup:
                times.append(dt)
    info = {
        "engine": "pytorch",
        "dtype": args.dtype,
        "torch": torch.__version__,
        "n": n,
        "batch": b,
        "threads": torch.get_num_threads(),
    }
    outputs = (
        out.logits[0][0],
        out.logits[1][0],
        out.keep[0][0],
        out.e_hat[0],
        out.ed[0],
    )
    report(args.dump, info, times, outputs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
