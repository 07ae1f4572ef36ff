"""Times the PyTorch reference (convert/reference.py) on converted weights, the way
`gct-infer bench` times the Rust engine: warm-up runs, then timed runs of the same input,
in one process, eval mode, no autograd, a pinned thread count. Prints one JSON object.

    python bench/torch_forward.py --weights W.safetensors --input pairs.npy --threads 2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "convert"))

from reference import GCTNet, GCTNetConfig  # noqa: E402


def peak_rss_mib() -> float:
    """Peak resident set size of this process (Linux VmHWM), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmHWM in /proc/self/status")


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
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--input", type=Path, required=True, help="[B, N, 4] float .npy")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--runs", type=int, default=5)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    model = load(args.weights)
    x = np.load(args.input).astype(np.float32)
    if x.ndim == 2:
        x = x[None]
    b, n, _ = x.shape
    xt = torch.from_numpy(x).view(b, 1, n, 4)
    times = []
    with torch.inference_mode():
        for i in range(args.warmup + args.runs):
            t0 = time.perf_counter()
            model(xt)
            dt = (time.perf_counter() - t0) * 1e3
            if i >= args.warmup:
                times.append(dt)
    print(
        json.dumps(
            {
                "engine": "pytorch",
                "torch": torch.__version__,
                "n": n,
                "batch": b,
                "threads": torch.get_num_threads(),
                "times_ms": times,
                "peak_rss_mib": peak_rss_mib(),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
