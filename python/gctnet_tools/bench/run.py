"""Side-by-side CPU benchmark of gct-infer, PyTorch, OpenVINO and ONNX Runtime.

It times the Rust engine (`gct-infer bench`, f32, bf16, bf16x3), the PyTorch reference
(`gctnet_tools.reference`, via torch_forward), the reference exported to OpenVINO in f32
and bf16 (openvino_forward) and to ONNX under ONNX Runtime in f32 (onnxruntime_forward),
on the same converted weights, the same inputs and the same thread count, and measures
how far each engine's outputs are from a float64 run of the reference (agreement).

For every (N, B) the engines run in fresh processes, alternating in the order of LABELS
(gct-infer f32, gct-infer bf16, ..., ONNX Runtime f32, gct-infer f32, ...), each process
doing warm-up runs and then timed runs of one forward pass. The table reports the median
over all timed runs, the spread (p25-p75, min-max), the ratio of each engine's median to
gct-infer f32's and each process's peak resident memory (VmHWM, which includes the
loaded weights and the engine's libraries).

    .venv/bin/python bench/run.py            # the grid and the scaling run
    .venv/bin/python bench/run.py --quick    # N = 2000, B = 1 only
    .venv/bin/python bench/run.py --small    # N = 500 and 1000, B = 1, more rounds
    .venv/bin/python bench/run.py --engines rust,onnxruntime-f32   # a subset

Writes bench/results/CPU/{results.json, results.md, scaling.png} (results-quick.* with
--quick, results-small.* with --small), CPU the machine's kind (`cpu_kind`: CPU line and widest instruction set, e.g.
amd-epyc-avx2, intel-xeon-amx), so that each kind of CPU keeps its own table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from gctnet_tools import REPO

BIN = REPO / "target" / "release" / "gct-infer"
DEFAULT_WEIGHTS = REPO / "testdata" / "fixture" / "gctnet-random.safetensors"
GRID_N = [500, 1000, 2000, 4000, 8000]
GRID_B = [1, 8]
SCALING_N = [500, 1000, 2000, 4000, 8000, 16000]
# --small: the pairs where one forward pass takes tens of milliseconds, so that the load
# of the machine weighs most; (rounds, timed runs per process) there.
SMALL_GRID = [(500, 1), (1000, 1)]
SMALL_RUNS = (8, 10)
# The agreement columns are measured on the benchmark's own N = 2000, B = 1 input with
# --weights, and on a real pair (camera-normalised, 36 % inliers) with the bundled
# demonstration weights, trained on synthetic pairs (crates/gctnet-weights/README.md).
AGREEMENT_N = 2000
MOTORCYCLE = REPO / "testdata" / "motorcycle" / "pairs.npy"
DEMO_WEIGHTS = REPO / "crates" / "gctnet-weights" / "gctnet-default.safetensors"
# Engine key (results.json, --engines) -> its name in the tables, in the order the engines
# alternate.
LABELS = {
    "rust": "gct-infer f32",
    "rust-bf16": "gct-infer bf16",
    "rust-bf16x3": "gct-infer bf16x3",
    "pytorch": "PyTorch f32",
    "openvino-f32": "OpenVINO f32",
    "openvino-bf16": "OpenVINO bf16",
    "onnxruntime-f32": "ONNX Runtime f32",
}
# gct-infer's --precision of each of its rows other than f32.
RUST_PRECISIONS = {"rust-bf16": "bf16", "rust-bf16x3": "bf16x3"}
# The timing programs of the exported graphs, by the engine keys they time: each is run
# with --export-only for every shape before any timing.
EXPORTED = {
    "openvino_forward": ("openvino-f32", "openvino-bf16"),
    "onnxruntime_forward": ("onnxruntime-f32",),
}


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


def module(name: str) -> list:
    """The interpreter arguments that run this benchmark module."""
    return ["-m", f"gctnet_tools.bench.{name}"]


def precision_values(*subcommand: str) -> set:
    """The values this gct-infer's `--precision` takes (after `subcommand`), from its
    help's "[possible values: ...]"; empty without the flag."""
    res = subprocess.run(
        [str(BIN), *subcommand, "--help"], capture_output=True, text=True
    )
    if res.returncode != 0:
        return set()
    m = re.search(r"--precision.*?\[possible values: ([^\]]*)\]", res.stdout, re.S)
    return {v.strip() for v in m.group(1).split(",")} if m else set()


def parse_engines(spec: str | None, precisions: set) -> list:
    """The engine keys to run, in LABELS order: those of the comma list `spec`, or all
    of them without one; a gct-infer row whose --precision value the binary lacks
    (`precisions`, of both its commands) is dropped from the default with a note, and
    refused when asked for."""
    if spec is None:
        names = list(LABELS)
    else:
        names = [s.strip() for s in spec.split(",") if s.strip()]
        unknown = [s for s in names if s not in LABELS]
        if unknown or not names:
            raise SystemExit(
                f"--engines: unknown engine(s) {unknown or [spec]}; "
                f"known: {','.join(LABELS)}"
            )
    missing = [k for k, p in RUST_PRECISIONS.items() if p not in precisions]
    for k in missing:
        if k in names:
            if spec is not None:
                raise SystemExit(
                    f"--engines {k}: {BIN} takes no --precision {RUST_PRECISIONS[k]}"
                )
            print(
                f"{BIN.name} takes no --precision {RUST_PRECISIONS[k]}: no {LABELS[k]} row"
            )
    return [k for k in LABELS if k in names and k not in missing]


def engines(names: list) -> dict:
    """Engine key -> the command (before the timing flags) that times it, for `names`."""
    out = {"rust": [str(BIN), "bench"]}
    for k, p in RUST_PRECISIONS.items():
        out[k] = [str(BIN), "bench", "--precision", p]
    out["pytorch"] = [sys.executable, *module("torch_forward")]
    for p in ("f32", "bf16"):
        out[f"openvino-{p}"] = [
            sys.executable,
            *module("openvino_forward"),
            "--precision",
            p,
        ]
    out["onnxruntime-f32"] = [sys.executable, *module("onnxruntime_forward")]
    return {k: out[k] for k in names}


def time_engine(cmd: list, inp: Path, weights: Path, threads: int, runs: int, env):
    args = timing_args(inp, weights, threads, runs)
    return run_json(cmd + args + (["--json"] if cmd[0] == str(BIN) else []), env)


def input_file(n: int, b: int, tmp: Path) -> Path:
    """The seeded input of this (N, B), written once."""
    inp = tmp / f"x_b{b}_n{n}.npy"
    if not inp.exists():
        rng = np.random.default_rng(1000 * n + b)
        np.save(inp, rng.uniform(-1.0, 1.0, size=(b, n, 4)).astype(np.float32))
    return inp


def export_graph(program: str, inp: Path, weights: Path, env: dict) -> None:
    """Exports (or finds in the cache) the graph that the timing program `program` (a key
    of EXPORTED) runs for this input's shape and these weights, before any timing."""
    started = time.time()
    cmd = [sys.executable, *module(program), "--export-only"]
    res = subprocess.run(
        cmd + ["--weights", str(weights), "--input", str(inp)],
        capture_output=True,
        text=True,
        env=env,
    )
    if res.returncode != 0:
        raise SystemExit(f"{program} export for {inp}, {weights} failed:\n{res.stderr}")
    print(
        f"{program} graph for {inp.name}, {weights.name}: "
        f"{time.time() - started:.0f} s",
        flush=True,
    )


def measure(
    n: int,
    b: int,
    weights: Path,
    threads: int,
    tmp: Path,
    env: dict,
    cmds: dict,
    repeats: tuple[int, int] | None = None,
) -> dict:
    """One (N, B) cell: every engine, alternating, `repeats` (rounds, timed runs per
    process; default `runs_for`)."""
    inp = input_file(n, b, tmp)
    rounds, runs = repeats or runs_for(n, b)
    times = {name: [] for name in cmds}
    rss = {name: [] for name in cmds}
    for _ in range(rounds):
        for name, cmd in cmds.items():
            r = time_engine(cmd, inp, weights, threads, runs, env)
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
    for name in times:
        # Each engine's median time relative to gct-infer f32's (> 1: slower); none
        # without a gct-infer f32 row.
        row[name]["ratio"] = (
            row[name]["median_ms"] / row["rust"]["median_ms"] if "rust" in row else None
        )
    print(
        f"N={n:>5} B={b}: "
        + ", ".join(
            f"{LABELS[k]} {row[k]['median_ms']:.1f} ms ({ratio(row[k]['ratio'])}, "
            f"{row[k]['peak_rss_mib']:.0f} MiB)"
            for k in cmds
        ),
        flush=True,
    )
    return row


def ratio(r: float | None) -> str:
    """A ratio column's cell: `r` as "1.23x", "-" without a gct-infer f32 row."""
    return "-" if r is None else f"{r:.2f}x"


def agreement_rows(
    inp: Path, weights: Path, threads: int, tmp: Path, env: dict, names: list
) -> dict:
    """Engine key -> agreement columns against a float64 run of the reference, each
    engine of `names` (and gct-infer f64, a check of the comparison) run once (no
    warm-up) on `inp`; pair 0's outputs compared."""
    from gctnet_tools.bench.agreement import agreement, load_outputs

    once = ["--input", str(inp), "--weights", str(weights), "--threads", str(threads)]
    once += ["--warmup", "0", "--runs", "1"]
    torch_cmd = [sys.executable, *module("torch_forward"), *once]
    ov_cmd = [sys.executable, *module("openvino_forward"), *once]
    ort_cmd = [sys.executable, *module("onnxruntime_forward"), *once]
    # gct-infer's main command: `--pose evaluation` keeps the network's own E and its
    # decision (epipolar distance < 1e-4) as `essential` and `inlier_mask`.
    rust_cmd = [str(BIN), str(inp), "--weights", str(weights), "--threads"]
    rust_cmd += [str(threads), "--pose", "evaluation", "--quiet"]
    candidates = {
        "rust": rust_cmd,
        **{k: rust_cmd + ["--precision", p] for k, p in RUST_PRECISIONS.items()},
        "pytorch": torch_cmd,
        "openvino-f32": ov_cmd + ["--precision", "f32"],
        "openvino-bf16": ov_cmd + ["--precision", "bf16"],
        "onnxruntime-f32": ort_cmd,
    }
    runs = {"pytorch-f64": torch_cmd + ["--dtype", "f64"]}
    runs.update({k: candidates[k] for k in names})
    runs["rust-f64"] = rust_cmd + ["--dtype", "f64"]
    outs = {}
    for name, cmd in runs.items():
        path = tmp / f"agreement-{inp.stem}-{weights.stem}-{name}.npz"
        flag = "--output" if cmd[0] == str(BIN) else "--dump"
        res = subprocess.run(
            cmd + [flag, str(path)], capture_output=True, text=True, env=env
        )
        if res.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr}")
        outs[name] = load_outputs(path)
    ref = outs.pop("pytorch-f64")
    rows = {name: agreement(out, ref) for name, out in outs.items()}
    for name, r in rows.items():
        print(
            f"agreement {inp.name}, {weights.name}, {name}: "
            + ", ".join(f"{k} {v:.3g}" for k, v in r.items()),
            flush=True,
        )
    return rows


def rel(path: Path) -> str:
    """`path` relative to the repository where it lies inside it."""
    path = Path(path)
    return str(path.relative_to(REPO) if path.is_relative_to(REPO) else path)


def package_version(name: str) -> str:
    """The installed version of the Python package `name` (read without importing it)."""
    try:
        return version(name)
    except PackageNotFoundError:
        return "not installed"


def machine() -> dict:
    cpu = "unknown"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    flags = Path("/proc/cpuinfo").read_text()

    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"],
        capture_output=True,
        text=True,
        cwd=REPO,
    ).stdout.strip()
    # The kernels the fused engine picks on this machine, as gct-infer reports them.
    kernels = "unknown"
    if BIN.exists():
        done = subprocess.run(
            [str(BIN), "bench", "--n", "64", "--runs", "1", "--warmup", "0", "--json"],
            capture_output=True,
            text=True,
        )
        if done.returncode == 0:
            kernels = json.loads(done.stdout).get("kernels", kernels)
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "kernels": kernels,
        "avx512f": " avx512f" in flags,
        "amx_bf16": " amx_bf16" in flags,
        "os": platform.platform(),
        "torch": package_version("torch"),
        "openvino": package_version("openvino"),
        "onnxruntime": package_version("onnxruntime"),
        "rustc": subprocess.run(
            ["rustc", "--version"], capture_output=True, text=True
        ).stdout.strip(),
        "commit": commit,
        "loadavg_start": os.getloadavg(),
    }


def table(rows: list, names: list) -> str:
    out = [
        "| N | B | engine | median ms | p25-p75 ms | min-max ms | time / gct-infer f32 "
        "| peak RSS MiB |",
        "|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        for k in names:
            e = r[k]
            out.append(
                f"| {r['n']} | {r['batch']} | {LABELS[k]} | {e['median_ms']:.1f} "
                f"| {e['p25_ms']:.1f}-{e['p75_ms']:.1f} | {e['min_ms']:.1f}-{e['max_ms']:.1f} "
                f"| **{ratio(e['ratio'])}** | {e['peak_rss_mib']:.0f} |"
            )
    return "\n".join(out)


def agreement_table(rows: dict) -> str:
    labels = dict(LABELS, **{"rust-f64": "gct-infer f64 (check)"})
    out = [
        "| engine | ds_0 w0: max abs diff | ds_0 w1: max abs diff | ds_0 kept set: "
        "differs | E: sign-aligned diff | inlier decisions: differ |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for k, r in rows.items():
        out.append(
            f"| {labels[k]} | {r['w0_max_abs']:.3g} | {r['w1_max_abs']:.3g} "
            f"| {100 * r['keep_0_differ']:.2f} % | {r['essential_diff']:.3g} "
            f"| {100 * r['inliers_differ']:.2f} % |"
        )
    return "\n".join(out)


def plot(rows: list, names: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted((r for r in rows if r["batch"] == 1), key=lambda r: r["n"])
    n = [r["n"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = ["o-", "o:", "o--", "s--", "^-.", "v-.", "D-"]
    for i, name in enumerate(names):
        style = styles[i % len(styles)]
        a.plot(n, [r[name]["median_ms"] for r in rows], style, label=LABELS[name])
        a.fill_between(
            n,
            [r[name]["p25_ms"] for r in rows],
            [r[name]["p75_ms"] for r in rows],
            alpha=0.2,
        )
        b.plot(n, [r[name]["peak_rss_mib"] for r in rows], style, label=LABELS[name])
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


def cpu_kind(info: dict) -> str:
    """The folder name of a machine's results: its CPU line and the widest instruction
    set its flags show (amx, avx512, otherwise avx2), e.g. `amd-epyc-avx512`."""
    model = info["cpu"].lower()
    line = next(
        (
            name
            for key, name in (("xeon", "intel-xeon"), ("epyc", "amd-epyc"))
            if key in model
        ),
        re.sub(r"[^a-z0-9]+", "-", model).strip("-")[:40] or "unknown-cpu",
    )
    isa = "amx" if info["amx_bf16"] else "avx512" if info["avx512f"] else "avx2"
    return f"{line}-{isa}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="only N = 2000, B = 1")
    p.add_argument(
        "--small",
        action="store_true",
        help=f"only N = 500 and 1000, B = 1, {SMALL_RUNS[0]} rounds of "
        f"{SMALL_RUNS[1]} timed runs per engine",
    )
    p.add_argument(
        "--engines",
        help=f"comma list of the engines to run (default all): {','.join(LABELS)}",
    )
    p.add_argument("--no-build", action="store_true")
    p.add_argument(
        "--export-only",
        action="store_true",
        help="export (or find cached) the OpenVINO and ONNX graphs of this run's shapes "
        "and exit, so that a later timed run spends no time on them",
    )
    p.add_argument(
        "--out",
        type=Path,
        help="output folder (default: bench/results/CPU, CPU this machine's kind)",
    )
    args = p.parse_args(argv)
    if args.quick and args.small:
        p.error("--quick and --small are two different grids: give one")
    if not args.no_build:
        subprocess.run(
            ["cargo", "build", "--release", "--bin", "gct-infer"], cwd=REPO, check=True
        )
    # All engines see the same pinned thread count and otherwise their defaults (an
    # OMP_WAIT_POLICY=PASSIVE, for one, slowed PyTorch by ~25% at N = 2000).
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    env.pop("OMP_WAIT_POLICY", None)
    env.pop("RAYON_NUM_THREADS", None)
    env.pop("CANDLE_NUM_THREADS", None)
    precisions = precision_values("bench") & precision_values()
    names = parse_engines(args.engines, precisions)
    cmds = engines(names)
    info = machine()
    if args.out is None:
        args.out = REPO / "bench" / "results" / cpu_kind(info)
    started = time.time()
    if args.quick:
        grid = [(2000, 1)]
    elif args.small:
        grid = SMALL_GRID
    else:
        grid = [(n, b) for b in GRID_B for n in GRID_N]
    full = not (args.quick or args.small)
    repeats = SMALL_RUNS if args.small else None
    shapes = grid + ([(n, 1) for n in SCALING_N] if full else [])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = [
            {
                "name": f"{args.weights.name}, seeded uniform input "
                f"N = {AGREEMENT_N}, B = 1",
                "input": input_file(AGREEMENT_N, 1, tmp),
                "weights": args.weights,
            },
            {
                "name": f"{DEMO_WEIGHTS.name} (demonstration weights), "
                f"Motorcycle pair {MOTORCYCLE.relative_to(REPO)} (N = 2000)",
                "input": MOTORCYCLE,
                "weights": DEMO_WEIGHTS,
            },
        ]
        irs = [(input_file(n, b, tmp), args.weights) for n, b in shapes]
        irs += [(case["input"], case["weights"]) for case in cases]
        programs = [p for p, keys in EXPORTED.items() if set(keys) & set(names)]
        for inp, weights in dict.fromkeys(irs):
            for program in programs:
                export_graph(program, inp, weights, env)
        info["export_s"] = time.time() - started
        if args.export_only:
            return 0
        for case in cases:
            case["rows"] = agreement_rows(
                case["input"], case["weights"], args.threads, tmp, env, names
            )
            case["input"] = rel(case["input"])
            case["weights"] = rel(case["weights"])
        for n, b in grid:
            rows.append(
                measure(n, b, args.weights, args.threads, tmp, env, cmds, repeats)
            )
        scaling = [r for r in rows if r["batch"] == 1]
        if full:
            for n in SCALING_N:
                if not any(r["n"] == n for r in scaling):
                    scaling.append(
                        measure(n, 1, args.weights, args.threads, tmp, env, cmds)
                    )
    info["loadavg_end"] = os.getloadavg()
    info["wall_s"] = time.time() - started
    info["threads"] = args.threads
    info["weights"] = rel(args.weights)
    args.out.mkdir(parents=True, exist_ok=True)
    suffix = "-quick" if args.quick else "-small" if args.small else ""
    (args.out / f"results{suffix}.json").write_text(
        json.dumps(
            {
                "machine": info,
                "agreement": cases,
                "grid": rows,
                "scaling": scaling,
            },
            indent=1,
        )
    )
    scaling = sorted(scaling, key=lambda r: r["n"])
    md = [
        f"Machine: {info['cpu']}, {info['cores']} cores (AVX-512: {info['avx512f']}, "
        f"AMX-BF16: {info['amx_bf16']}; gct-infer's kernels: {info['kernels']}), "
        f"{info['os']}; torch {info['torch']}, "
        f"OpenVINO {info['openvino']}, ONNX Runtime {info['onnxruntime']}, "
        f"{info['rustc']}; commit {info['commit']}; "
        f"threads: {args.threads} per engine; load average {info['loadavg_start'][0]:.2f} at start, "
        f"{info['loadavg_end'][0]:.2f} at end; harness wall time {info['wall_s']:.0f} s "
        f"(of it {info['export_s']:.0f} s exports of the OpenVINO and ONNX graphs or "
        "cache lookups).",
        "",
        "### Agreement with the float64 reference",
        "",
    ]
    for case in cases:
        md += [f"{case['name']}:", "", agreement_table(case["rows"]), ""]
    md += [
        "### Grid",
        "",
        table(rows, names),
    ]
    if full:
        md += ["", "### Scaling (B = 1)", "", table(scaling, names)]
        plot(scaling, names, args.out / "scaling.png")
    (args.out / f"results{suffix}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
