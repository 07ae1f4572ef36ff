"""Side-by-side CPU benchmark of the Rust engine (`gct-infer bench`) and the PyTorch
reference (`convert/reference.py`, via bench/torch_forward.py) on the same converted
weights, the same inputs and the same thread count.

For every (N, B) both engines run in fresh processes, alternating (Rust, PyTorch, Rust,
PyTorch, ...), each process doing warm-up runs and then timed runs of one forward pass.
The table reports the median over all timed runs, the spread (p25-p75, min-max), the
ratio of the medians (PyTorch / Rust) and each process's peak resident memory (VmHWM,
which includes the loaded weights and, for PyTorch, the torch libraries).

    .venv/bin/python bench/run.py            # the grid and the scaling run, ~10 min on 2 cores
    .venv/bin/python bench/run.py --quick    # N = 2000, B = 1 only

Writes bench/results/{results.json, results.md, scaling.png}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
BIN = REPO / "target" / "release" / "gct-infer"
DEFAULT_WEIGHTS = REPO / "testdata" / "fixture" / "gctnet-random.safetensors"
GRID_N = [500, 1000, 2000, 4000, 8000]
GRID_B = [1, 8]
SCALING_N = [500, 1000, 2000, 4000, 8000, 16000]


def runs_for(n: int, b: int) -> tuple[int, int]:
    """(rounds, timed runs per process): fewer repetitions where one forward is long."""
    work = n * b
    if work <= 2000:
        return 3, 5
    if work <= 8000:
        return 2, 4
    if work <= 32000:
        return 2, 2
    return 2, 1


def quantile(xs: list, q: float) -> float:
    s = sorted(xs)
    pos = q * (len(s) - 1)
    lo, hi = int(np.floor(pos)), int(np.ceil(pos))
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def run_json(cmd: list, env: dict) -> dict:
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{res.stderr}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def timing_args(inp: Path, weights: Path, threads: int, runs: int) -> list:
    """The flags both timing programs take: same input, weights, threads and loop."""
    return [
        "--input",
        str(inp),
        "--weights",
        str(weights),
        "--threads",
        str(threads),
        "--warmup",
        "1",
        "--runs",
        str(runs),
    ]


def rust(inp: Path, weights: Path, threads: int, runs: int, env: dict) -> dict:
    cmd = [str(BIN), "bench", *timing_args(inp, weights, threads, runs), "--json"]
    return run_json(cmd, env)


def torch_ref(inp: Path, weights: Path, threads: int, runs: int, env: dict) -> dict:
    script = str(REPO / "bench" / "torch_forward.py")
    return run_json(
        [sys.executable, script, *timing_args(inp, weights, threads, runs)], env
    )


def measure(n: int, b: int, weights: Path, threads: int, tmp: Path, env: dict) -> dict:
    rng = np.random.default_rng(1000 * n + b)
    inp = tmp / f"x_b{b}_n{n}.npy"
    np.save(inp, rng.uniform(-1.0, 1.0, size=(b, n, 4)).astype(np.float32))
    rounds, runs = runs_for(n, b)
    times = {"rust": [], "pytorch": []}
    rss = {"rust": [], "pytorch": []}
    for _ in range(rounds):
        for name, fn in (("rust", rust), ("pytorch", torch_ref)):
            r = fn(inp, weights, threads, runs, env)
            times[name] += r["times_ms"]
            rss[name].append(r["peak_rss_mib"])
    row = {"n": n, "batch": b, "rounds": rounds, "runs_per_round": runs}
    for name in times:
        t = times[name]
        row[name] = {
            "median_ms": statistics.median(t),
            "p25_ms": quantile(t, 0.25),
            "p75_ms": quantile(t, 0.75),
            "min_ms": min(t),
            "max_ms": max(t),
            "times_ms": t,
            "peak_rss_mib": max(rss[name]),
        }
    row["ratio"] = row["pytorch"]["median_ms"] / row["rust"]["median_ms"]
    row["rss_ratio"] = row["pytorch"]["peak_rss_mib"] / row["rust"]["peak_rss_mib"]
    print(
        f"N={n:>5} B={b}: rust {row['rust']['median_ms']:9.1f} ms, "
        f"pytorch {row['pytorch']['median_ms']:9.1f} ms, ratio {row['ratio']:.2f}x; "
        f"RSS {row['rust']['peak_rss_mib']:.0f} / {row['pytorch']['peak_rss_mib']:.0f} MiB",
        flush=True,
    )
    return row


def machine() -> dict:
    cpu = "unknown"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    flags = Path("/proc/cpuinfo").read_text()
    import torch

    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"],
        capture_output=True,
        text=True,
        cwd=REPO,
    ).stdout.strip()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "avx512f": " avx512f" in flags,
        "os": platform.platform(),
        "torch": torch.__version__,
        "rustc": subprocess.run(
            ["rustc", "--version"], capture_output=True, text=True
        ).stdout.strip(),
        "commit": commit,
        "loadavg_start": os.getloadavg(),
    }


def cell(r: dict) -> str:
    return (
        f"{r['median_ms']:.1f} ({r['p25_ms']:.1f}-{r['p75_ms']:.1f}; "
        f"{r['min_ms']:.1f}-{r['max_ms']:.1f})"
    )


def table(rows: list) -> str:
    out = [
        "| N | B | Rust ms: median (p25-p75; min-max) | PyTorch ms: median (p25-p75; min-max) "
        "| ratio | Rust peak RSS MiB | PyTorch peak RSS MiB |",
        "|---:|---:|---|---|---:|---:|---:|",
    ]
    for r in rows:
        out.append(
            f"| {r['n']} | {r['batch']} | {cell(r['rust'])} | {cell(r['pytorch'])} "
            f"| **{r['ratio']:.2f}x** | {r['rust']['peak_rss_mib']:.0f} "
            f"| {r['pytorch']['peak_rss_mib']:.0f} |"
        )
    return "\n".join(out)


def plot(rows: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted((r for r in rows if r["batch"] == 1), key=lambda r: r["n"])
    n = [r["n"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, style in (("rust", "o-"), ("pytorch", "s--")):
        a.plot(n, [r[name]["median_ms"] for r in rows], style, label=name)
        a.fill_between(
            n,
            [r[name]["p25_ms"] for r in rows],
            [r[name]["p75_ms"] for r in rows],
            alpha=0.2,
        )
        b.plot(n, [r[name]["peak_rss_mib"] for r in rows], style, label=name)
    for ax, title, unit in (
        (a, "forward time, B = 1", "ms (median, p25-p75 band)"),
        (b, "peak resident memory, B = 1", "MiB (process VmHWM)"),
    ):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("correspondences N")
        ax.set_ylabel(unit)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="only N = 2000, B = 1")
    p.add_argument("--no-build", action="store_true")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = p.parse_args(argv)
    if not args.no_build:
        subprocess.run(
            ["cargo", "build", "--release", "--bin", "gct-infer"], cwd=REPO, check=True
        )
    # Both engines see the same pinned thread count and otherwise their defaults (an
    # OMP_WAIT_POLICY=PASSIVE, for one, slowed PyTorch by ~25% at N = 2000).
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    env.pop("OMP_WAIT_POLICY", None)
    env.pop("RAYON_NUM_THREADS", None)
    env.pop("CANDLE_NUM_THREADS", None)
    info = machine()
    started = time.time()
    grid = [(2000, 1)] if args.quick else [(n, b) for b in GRID_B for n in GRID_N]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n, b in grid:
            rows.append(measure(n, b, args.weights, args.threads, Path(tmp), env))
        scaling = [r for r in rows if r["batch"] == 1]
        if not args.quick:
            for n in SCALING_N:
                if not any(r["n"] == n for r in scaling):
                    scaling.append(
                        measure(n, 1, args.weights, args.threads, Path(tmp), env)
                    )
    info["loadavg_end"] = os.getloadavg()
    info["wall_s"] = time.time() - started
    info["threads"] = args.threads
    info["weights"] = str(
        args.weights.relative_to(REPO)
        if args.weights.is_relative_to(REPO)
        else args.weights
    )
    args.out.mkdir(parents=True, exist_ok=True)
    suffix = "-quick" if args.quick else ""
    (args.out / f"results{suffix}.json").write_text(
        json.dumps({"machine": info, "grid": rows, "scaling": scaling}, indent=1)
    )
    scaling = sorted(scaling, key=lambda r: r["n"])
    md = [
        f"Machine: {info['cpu']}, {info['cores']} cores (AVX-512: {info['avx512f']}), "
        f"{info['os']}; torch {info['torch']}, {info['rustc']}; commit {info['commit']}; "
        f"{args.threads} threads each; load average {info['loadavg_start'][0]:.2f} at start, "
        f"{info['loadavg_end'][0]:.2f} at end; harness wall time {info['wall_s']:.0f} s.",
        "",
        "### Grid",
        "",
        table(rows),
    ]
    if not args.quick:
        md += ["", "### Scaling (B = 1)", "", table(scaling)]
        plot(scaling, args.out / "scaling.png")
    (args.out / f"results{suffix}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
