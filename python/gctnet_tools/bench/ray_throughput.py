"""Pairs per second of `gctnet.ray` beside the single-process CLI and the PyTorch
reference run the same way inside Ray (docs/python.md, "Throughput"). A benchmark, not a
test: every configuration runs `--repeats` times, round-robin, and the table gives the
median and the spread (min-max) of the wall time of a whole run over the set, with the
peak resident memory of a worker.

    python -m gctnet_tools.bench.ray_throughput [--data testdata/synthetic_heldout] [--repeats 3]
"""

import argparse
import json
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import ray
import torch

import gctnet
import gctnet.ray
from gctnet_tools import REPO
from gctnet_tools.bench.common import peak_rss_mib
from gctnet_tools.bench.run import machine
from gctnet_tools.bench.torch_forward import load as load_reference

BUNDLED = REPO / "crates" / "gctnet-weights" / "gctnet-default.safetensors"
GCT_INFER = REPO / "target" / "release" / "gct-infer"
# Pairs per block: 8 blocks for the 32 pairs of the default set, so that two workers
# share them evenly.
BATCH = 4


class MeasuredPairPruner(gctnet.ray.PairPruner):
    """gctnet.ray's actor, reporting its peak memory."""

    def __call__(self, batch):
        table = super().__call__(batch)
        return table.append_column(
            "rss_mb", pa.array([peak_rss_mib()] * table.num_rows)
        )


class ReferencePairs:
    """The PyTorch reference's forward pass on each pair, one thread per actor: the
    network alone, as gctnet's `pose="evaluation"` runs it."""

    def __init__(self, data, threads):
        torch.set_num_threads(threads)
        self.dataset = gctnet.Dataset(data)
        self.model = load_reference(BUNDLED)

    def __call__(self, batch):
        essential = []
        with torch.no_grad():
            for i in batch["id"]:
                xs = torch.from_numpy(self.dataset[int(i)].xs).float()
                out = self.model(xs[None, None])
                essential.append(out.e_hat[0].numpy().astype(np.float64))
        return {
            "pair": batch["id"],
            "essential": np.stack(essential),
            "rss_mb": np.full(len(essential), peak_rss_mib()),
        }


def ray_run(data, pairs, actor, kwargs, workers, batch_size):
    start = time.perf_counter()
    table = gctnet.ray.map_pairs(
        pairs,
        actor,
        kwargs,
        workers=workers,
        threads_per_worker=1,
        batch_size=batch_size,
    )
    rss = max(r["rss_mb"] for r in table.select_columns(["rss_mb"]).take_all())
    return time.perf_counter() - start, rss


def configurations(data, pairs):
    """`(name, workers, function returning (seconds, worker peak MB))`."""
    gct = lambda pose: dict(
        data=str(data), weights=None, threads=1, pruner_options=dict(pose=pose)
    )

    def cli(threads, methods):
        def go():
            start = time.perf_counter()
            subprocess.run(
                [
                    GCT_INFER,
                    "eval",
                    data,
                    "--methods",
                    methods,
                    "--seeds",
                    "1",
                    "--threads",
                    str(threads),
                ],
                check=True,
                capture_output=True,
            )
            return time.perf_counter() - start, float("nan")

        return go

    out = []
    for batch in (BATCH, 1):
        for workers in (1, 2):
            out.append(
                (
                    f"gctnet.ray network + robust, batch {batch}",
                    workers,
                    lambda w=workers, b=batch: ray_run(
                        data, pairs, MeasuredPairPruner, gct("robust"), w, b
                    ),
                )
            )
    for workers in (1, 2):
        out.append(
            (
                "gctnet.ray network only (pose evaluation)",
                workers,
                lambda w=workers: ray_run(
                    data, pairs, MeasuredPairPruner, gct("evaluation"), w, BATCH
                ),
            )
        )
        out.append(
            (
                "PyTorch reference in Ray, network only",
                workers,
                lambda w=workers: ray_run(
                    data,
                    pairs,
                    ReferencePairs,
                    dict(data=str(data), threads=1),
                    w,
                    BATCH,
                ),
            )
        )
        out.append(
            (
                f"gct-infer eval --methods network+robust --threads {workers}",
                workers,
                cli(workers, "network+robust"),
            )
        )
        out.append(
            (
                f"gct-infer eval --methods network --threads {workers}",
                workers,
                cli(workers, "network"),
            )
        )
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=REPO / "testdata" / "synthetic_heldout"
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--output", type=Path, default=REPO / "bench" / "results" / "ray.json"
    )
    args = parser.parse_args(argv)
    pairs = len(gctnet.Dataset(args.data))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray.data.DataContext.get_current().enable_progress_bars = False
    configs = configurations(args.data, pairs)
    times = {i: [] for i in range(len(configs))}
    rss = {i: [] for i in range(len(configs))}
    for _ in range(args.repeats):
        for i, (_, _, go) in enumerate(configs):
            seconds, mb = go()
            times[i].append(seconds)
            rss[i].append(mb)
    rows = []
    for i, (name, workers, _) in enumerate(configs):
        med = statistics.median(times[i])
        rows.append(
            dict(
                name=name,
                workers=workers,
                pairs=pairs,
                seconds_median=med,
                seconds_min=min(times[i]),
                seconds_max=max(times[i]),
                pairs_per_second=pairs / med,
                worker_peak_rss_mb=max(rss[i]),
            )
        )
    result = dict(
        machine=machine(),
        data=str(args.data.resolve().relative_to(REPO)),
        repeats=args.repeats,
        rows=rows,
    )
    args.output.write_text(json.dumps(result, indent=1) + "\n")
    cpu = result["machine"]["cpu"]
    lines = [
        f"# gctnet.ray throughput: {cpu}, {result['machine']['cores']} cores",
        "",
        f"`python -m gctnet_tools.bench.ray_throughput`, {pairs} pairs of "
        f"`{result['data']}`, {args.repeats} runs of each configuration, round-robin; "
        "a local Ray instance of 2 CPUs, one thread per worker (docs/python.md, "
        '"Throughput").',
        "",
        "| configuration | workers | pairs/s (median) | run time, s: median (min-max) "
        "| worker peak RSS, MB |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        rss_mb = (
            "—"
            if r["worker_peak_rss_mb"] != r["worker_peak_rss_mb"]
            else (f"{r['worker_peak_rss_mb']:.0f}")
        )
        lines.append(
            f"| {r['name']} | {r['workers']} | {r['pairs_per_second']:.2f} | "
            f"{r['seconds_median']:.1f} ({r['seconds_min']:.1f}-{r['seconds_max']:.1f}) "
            f"| {rss_mb} |"
        )
    table = "\n".join(lines) + "\n"
    args.output.with_suffix(".md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
