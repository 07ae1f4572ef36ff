"""What the timing programs share without importing an engine: their flags and input,
peak memory, their JSON report and writing one pair's outputs under gct-infer's field
names for agreement."""

from __future__ import annotations

import argparse
import json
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


def exported_parser(description: str, cache: str) -> argparse.ArgumentParser:
    """timing_parser's flags and those of a program that times an exported graph: its
    cache (default target/`cache`) and --export-only."""
    from gctnet_tools import REPO

    p = timing_parser(description)
    p.add_argument(
        "--cache", type=Path, default=REPO / "target" / cache, help="export cache"
    )
    p.add_argument(
        "--export-only",
        action="store_true",
        help="export the graph for the input's shape if absent and exit",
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


def report(dump: Path | None, info: dict, times: list, outputs: tuple) -> None:
    """Ends a timing program: writes `outputs` (save_outputs's order) to `dump` if given
    and prints one JSON object, `info` with the timed runs and this process's peak memory
    (taken before the dump)."""
    rss = peak_rss_mib()
    if dump:
        save_outputs(dump, *outputs)
    print(json.dumps({**info, "times_ms": times, "peak_rss_mib": rss}))
