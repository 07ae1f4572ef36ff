"""What every robust-estimator baseline on the data of `gct-infer eval` shares: the loop
over pairs for one configuration and one seed, the timing, the mean and standard
deviation over seeds, the markdown table and the command-line plumbing.

A baseline is a function `estimate(x, seed) -> (pose, mask)`: `x` the pair's
camera-normalised rows `[N, 4]` (x1, y1, x2, y2) in the order it is given them, `pose`
`(R, t)` with `X2 = R X1 + t` or None for a failed pair, `mask` its inlier decision per
row of `x`. The loop hands it the rows in an order of the caller's choice (a shuffle
for OpenCV, whose seed is fixed; the network's order for PROSAC; the file's order
otherwise) and scores the mask against the labels in the same order.

Metrics and JSON keys are those of `gct-infer eval --json` (`metrics.KEYS`, computed by
gctnet_tools.evaluation.metrics), plus `cpu_ms_per_pair`: the process CPU time
(`time.process_time`) of the same calls whose wall time is `ms_per_pair`. Used by
opencv_baselines and poselib_baselines.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time
from typing import Callable, Sequence

import numpy as np

from gctnet_tools.evaluation import evaluate, metrics

KEYS = metrics.KEYS + ("cpu_ms_per_pair",)

Estimate = Callable[[np.ndarray, int], tuple]


def run_config(
    pairs,
    estimate: Estimate,
    seed: int,
    orders: Sequence[np.ndarray | None] | None = None,
) -> dict:
    """One configuration at one seed over every pair: the summary of `metrics.summary`
    and the CPU time. `orders[i]`, where given, is the permutation of pair i's rows
    handed to `estimate` (None: the file's order)."""
    errors, prfs, failures, wall, cpu = [], [], 0, 0.0, 0.0
    for i, (_, xs, labels, r_gt, t_gt) in enumerate(pairs):
        perm = None if orders is None else orders[i]
        x = xs if perm is None else xs[perm]
        lab = labels if perm is None else labels[perm]
        x = np.ascontiguousarray(x)
        c0, t0 = time.process_time(), time.perf_counter()
        pose, mask = estimate(x, seed)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        if pose is None:
            failures += 1
            errors.append(evaluate.FAILED)
        else:
            errors.append(evaluate.pose_errors(*pose, r_gt, t_gt))
        prfs.append(evaluate.prf(np.asarray(mask, bool), lab))
    out = metrics.summary(errors, prfs, failures, 1000.0 * wall / len(pairs))
    out["cpu_ms_per_pair"] = 1000.0 * cpu / len(pairs)
    return out


def mean_std(runs: list[dict]) -> dict:
    """Every key's mean over the runs (seeds or orders), and under "std" its sample
    standard deviation (0 for a single run)."""
    out = {k: float(np.mean([r[k] for r in runs])) for k in KEYS}
    out["seeds"] = len(runs)
    out["std"] = {
        k: float(np.std([r[k] for r in runs], ddof=1)) if len(runs) > 1 else 0.0
        for k in KEYS
    }
    return out


def markdown(result: dict) -> str:
    """One row per configuration: the means, with ± the standard deviation over seeds
    for mAP, the medians and the times (the spreads that decide a comparison)."""
    rows = [
        "| method | mAP@5 | mAP@10 | mAP@20 | AUC@5 | AUC@10 | AUC@20 | P | R | F1 "
        "| median err_q (deg) | median err_t (deg) | failures | ms/pair | CPU ms/pair |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in result["methods"].items():
        s = m["std"]

        def pm(k, fmt=".3f"):
            return f"{m[k]:{fmt}} ± {s[k]:{fmt}}"

        rows.append(
            f"| {name} | {pm('map5')} | {pm('map10')} | {pm('map20')} | "
            f"{m['auc5']:.3f} | {m['auc10']:.3f} | {m['auc20']:.3f} | {m['precision']:.3f} | "
            f"{m['recall']:.3f} | {m['f1']:.3f} | {pm('median_err_q', '.2f')} | "
            f"{pm('median_err_t', '.2f')} | {m['failures']:.1f} | {pm('ms_per_pair', '.1f')} | "
            f"{pm('cpu_ms_per_pair', '.1f')} |"
        )
    return "\n".join(rows)


def read_all(data: Sequence[pathlib.Path], limit: int | None, prog: str) -> list:
    pairs = [p for d in data for p in evaluate.read_pairs(d, limit)]
    if not pairs:
        raise SystemExit(f"{prog}: no pairs")
    return pairs


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", nargs="+", type=pathlib.Path)
    parser.add_argument("--limit", type=int, help="at most this many pairs per DATA")
    parser.add_argument("--json", type=pathlib.Path, help="also write the result here")
    parser.add_argument(
        "--markdown", action="store_true", help="print the table instead of JSON"
    )


def machine() -> dict:
    """The processor, the date and the load average (1, 5, 15 min, taken when the
    result is written: the machine is shared), for a stored result."""
    model = platform.processor() or platform.machine()
    try:
        out = subprocess.run(
            ["lscpu"], capture_output=True, text=True, check=True
        ).stdout
        model = next(
            line.split(":", 1)[1].strip()
            for line in out.splitlines()
            if line.startswith("Model name")
        )
    except (OSError, subprocess.CalledProcessError, StopIteration):
        pass
    return {
        "cpu": model,
        "date": time.strftime("%Y-%m-%d"),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "load_average": [round(v, 2) for v in os.getloadavg()],
    }


def emit(result: dict, args: argparse.Namespace, module: str, argv=None) -> None:
    """Adds the machine and the command line (`python -m module ARGS`) to `result`,
    writes --json (pretty, newline-terminated) and prints the table or the JSON."""
    result["machine"] = machine()
    result["command"] = " ".join(
        ["python", "-m", module] + list(sys.argv[1:] if argv is None else argv)
    )
    text = json.dumps(result, indent=2)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    print(markdown(result) if args.markdown else text)
