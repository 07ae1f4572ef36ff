"""What the timing programs share without importing an engine: their flags and input,
peak memory, and writing one pair's outputs under gct-infer's field names for
agreement."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def peak_rss_mib() -> float:
    """Peak resident set size of this process (Linux VmHWM), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmHWM in /proc/self/status")


def timing_parser(description: str) -> argparse.ArgumentParser:
    """The flags every timing program takes (bench/run.py's `timing_args`), and --dump."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--input", type=Path, required=True, help="[B, N, 4] float .npy")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument(
        "--dump", type=Path, help="write pair 0's outputs of the last run (.npz)"
    )
    return p


def load_input(path: Path, dtype) -> np.ndarray:
    """An [N, 4] or [B, N, 4] .npy as [B, N, 4] of `dtype`."""
    x = np.load(path).astype(dtype)
    return x[None] if x.ndim == 2 else x


def save_outputs(path: Path, w0, w1, keep_0, essential, epipolar_distance) -> None:
    """Writes one pair's outputs as gct-infer's `--output x.npz` names them (README.md,
    "Output fields"): ds_0's logits `w0`, `w1`, its kept indices `keep_0`, the network's
    `essential` [3, 3] and the `epipolar_distance` of every correspondence to it."""
    np.savez(
        path,
        w0=np.asarray(w0),
        w1=np.asarray(w1),
        keep_0=np.asarray(keep_0, np.int64),
        essential=np.asarray(essential).reshape(3, 3),
        epipolar_distance=np.asarray(epipolar_distance),
    )
