"""What the timing programs share without importing an engine: peak memory, and writing
one pair's outputs under gct-infer's field names for bench/agreement.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def peak_rss_mib() -> float:
    """Peak resident set size of this process (Linux VmHWM), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmHWM in /proc/self/status")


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
