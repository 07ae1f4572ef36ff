"""Evaluation sets too big for one machine: every pair pruned on a Ray cluster.

    import gctnet.ray
    result = gctnet.ray.run("yfcc-sift-2000-test.hdf5", "results/", workers=8)
    print(result.summary["map5"])

The pair indices go through Ray Data in blocks of `batch_size`; an actor pool of
`workers` actors, each holding one `gctnet.Pruner` (loaded once) and the set opened
once, prunes each block and scores it against the ground truth; the rows (one per pair,
with its index and name) are written as Parquet shards, and `gct-infer eval`'s metrics
(`gctnet.summarise`) are computed over them. The same call runs on a laptop (a local
Ray instance is started) and on a cluster (`address="auto"` or `ray://HOST:10001`).

On a cluster every node reads the set itself, so the set must be at the same path on
each (a shared file system); the weights are read once here and shipped to the actors
through Ray's object store, and the wheel must be installed on every node (or given in
`runtime_env`). From the shell:

    python -m gctnet.ray DATA --output DIR [--workers N] [--address auto]
"""

import argparse
import json
import resource
import sys
import time
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import ray

from . import (
    FAILED_POSE_ERROR,
    Dataset,
    GeometryError,
    Pruner,
    pose_error,
    precision_recall_f1,
    summarise,
)
from .errors import DatasetError, GctnetError

#: One row per pair. Angles in radians; `essential` and `R` row-major.
SCHEMA = pa.schema(
    [
        ("pair", pa.int64()),
        ("name", pa.string()),
        ("n", pa.int64()),
        ("num_inliers", pa.int64()),
        ("essential", pa.list_(pa.float64(), 9)),
        ("R", pa.list_(pa.float64(), 9)),
        ("t", pa.list_(pa.float64(), 3)),
        ("inlier_mask", pa.list_(pa.bool_())),
        ("err_q", pa.float64()),
        ("err_t", pa.float64()),
        ("failed", pa.bool_()),
        ("precision", pa.float64()),
        ("recall", pa.float64()),
        ("f1", pa.float64()),
        ("labelled", pa.int64()),
        ("predicted", pa.int64()),
        ("ms", pa.float64()),
        ("error", pa.string()),
    ]
)


def prune_pairs(dataset, pruner, indices):
    """Prunes pairs `indices` of `dataset` with `pruner` and scores them against the
    ground truth, as `gct-infer eval --methods network+robust` does: a pair where the
    robust stage finds no pose is a failed pair (errors pi and pi/2); a pair that cannot
    be read or pruned at all gets its message in `error`. Returns a table of `SCHEMA`.
    """
    rows = {field.name: [] for field in SCHEMA}
    for index in indices:
        index = int(index)
        row = dict.fromkeys(rows)
        row.update(pair=index, name=str(index), failed=True)
        try:
            pair = dataset[index]
            row.update(name=pair.name, n=len(pair))
            start = time.perf_counter()
            try:
                pruned = pruner.prune(pair.xs)
                mask, essential, R, t = (
                    pruned.inlier_mask,
                    pruned.essential,
                    pruned.R,
                    pruned.t,
                )
            except GeometryError:
                mask, essential, R, t = np.zeros(len(pair), bool), None, None, None
            row["ms"] = (time.perf_counter() - start) * 1e3
            err = None if R is None else pose_error(R, t, pair.R, pair.t)
            if err is not None and not (np.isnan(err[0]) or np.isnan(err[1])):
                row.update(err_q=err[0], err_t=err[1], failed=False)
            else:
                row.update(err_q=FAILED_POSE_ERROR[0], err_t=FAILED_POSE_ERROR[1])
            p, r, f1 = precision_recall_f1(mask, pair.labels)
            row.update(
                num_inliers=int(mask.sum()),
                essential=None if essential is None else essential.ravel().tolist(),
                R=None if R is None else R.ravel().tolist(),
                t=None if t is None else t.tolist(),
                inlier_mask=mask.tolist(),
                precision=p,
                recall=r,
                f1=f1,
                labelled=int(pair.labels.sum()),
                predicted=int(mask.sum()),
            )
        except GctnetError as e:
            row["error"] = str(e)
        for key, value in row.items():
            rows[key].append(value)
    return pa.Table.from_pydict(rows, schema=SCHEMA)


class PairPruner:
    """The actor of the pool: one `Pruner` and the set, opened once per worker."""

    def __init__(self, data, weights, threads, pruner_options):
        self.dataset = Dataset(data)
        self.pruner = Pruner(weights, threads=threads, **pruner_options)

    def __call__(self, batch):
        return prune_pairs(self.dataset, self.pruner, batch["id"])


def map_pairs(
    pairs, actor, constructor_kwargs, *, workers, threads_per_worker, batch_size
):
    """Pair indices `0 .. pairs` in blocks of `batch_size` through a pool of `workers`
    actors `actor(**constructor_kwargs)` of `threads_per_worker` CPUs each; the
    materialised Ray dataset of what they return."""
    # Blocks made here, not by read tasks: a read task would wait for a CPU that the
    # actor pool holds (on a machine with as many CPUs as workers, forever).
    blocks = ray.data.from_items(
        [{"id": i} for i in range(pairs)],
        override_num_blocks=max(1, -(-pairs // batch_size)),
    )
    return blocks.map_batches(
        actor,
        fn_constructor_kwargs=constructor_kwargs,
        batch_size=batch_size,
        batch_format="numpy",
        concurrency=workers,
        num_cpus=threads_per_worker,
    ).materialize()


@dataclass
class Result:
    """What `run` returns: the rows, ordered by pair index, the metrics over the pairs
    without an error, and where the shards went."""

    table: pa.Table
    summary: dict
    output: str
    seconds: float

    @property
    def errors(self):
        """`(pair, message)` of every pair that could not be read or pruned."""
        t = self.table.filter(pc.is_valid(self.table["error"]))
        return list(zip(t["pair"].to_pylist(), t["error"].to_pylist()))


def summary_of(table):
    """`gctnet.summarise` over the rows of `table` that hold no error."""
    ok = table.filter(pc.is_null(table["error"]))
    if ok.num_rows == 0:
        raise GctnetError("no pair could be pruned: " + str(table["error"][0]))
    col = lambda name: ok[name].to_numpy(zero_copy_only=False)
    return summarise(
        col("err_q"),
        col("err_t"),
        failed=col("failed"),
        precision=col("precision"),
        recall=col("recall"),
        f1=col("f1"),
        ms=col("ms"),
    )


def run(
    data,
    output=None,
    *,
    weights=None,
    workers=2,
    threads_per_worker=1,
    batch_size=8,
    address=None,
    skip_bad=False,
    limit=None,
    **pruner_options,
):
    """Prunes every pair of `data` (an OANet-format HDF5 file or a directory of `.npz`
    pairs) on `workers` Ray actors of `threads_per_worker` threads each, writes the rows
    as Parquet shards under `output` (if given) and returns a `Result` with the metrics.

    `weights`: a safetensors file read here and shipped to the workers (None: the
    bundled weights). `pruner_options`: `Pruner`'s keywords (`pose`, `robust`,
    `precision`, ...). `address`: the cluster to join (None: the running or a new local
    instance). A pair that cannot be read or pruned is a `DatasetError` after the run,
    unless `skip_bad`, which leaves it out of the metrics (its row keeps the message).
    `limit`: the first `limit` pairs only.
    """
    start = time.perf_counter()
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    pairs = len(Dataset(data))
    if limit is not None:
        pairs = min(pairs, limit)
    if weights is not None:
        with open(weights, "rb") as f:
            weights = ray.put(f.read())
    pruned = map_pairs(
        pairs,
        PairPruner,
        dict(
            data=str(data),
            weights=weights,
            threads=threads_per_worker,
            pruner_options=pruner_options,
        ),
        workers=workers,
        threads_per_worker=threads_per_worker,
        batch_size=batch_size,
    )
    if output is not None:
        pruned.write_parquet(str(output))
    table = pa.concat_tables(ray.get(pruned.to_arrow_refs())).sort_by("pair")
    bad = table.filter(pc.is_valid(table["error"]))
    if bad.num_rows and not skip_bad:
        raise DatasetError(
            f"{bad.num_rows} of {pairs} pairs failed, the first: pair "
            f"{bad['pair'][0]}: {bad['error'][0]} (skip_bad=True leaves them out)"
        )
    return Result(table, summary_of(table), output, time.perf_counter() - start)


def peak_rss_mb():
    """This process's peak resident memory, MB (Linux reports KB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m gctnet.ray",
        description="Prune every pair of an evaluation set on Ray and print gct-infer eval's metrics.",
    )
    parser.add_argument(
        "data", help="an OANet-format HDF5 file or a directory of .npz pairs"
    )
    parser.add_argument("--output", help="directory for the Parquet shards")
    parser.add_argument(
        "--weights", help="a converted safetensors file (default: bundled)"
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads-per-worker", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=8, help="pairs per block")
    parser.add_argument("--address", help="the Ray cluster (default: a local instance)")
    parser.add_argument("--limit", type=int, help="the first LIMIT pairs only")
    parser.add_argument("--skip-bad", action="store_true")
    args = parser.parse_args(argv)
    try:
        result = run(
            args.data,
            args.output,
            weights=args.weights,
            workers=args.workers,
            threads_per_worker=args.threads_per_worker,
            batch_size=args.batch_size,
            address=args.address,
            skip_bad=args.skip_bad,
            limit=args.limit,
        )
    except GctnetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    pairs = result.table.num_rows
    print(
        json.dumps(
            {
                "pairs": pairs,
                "seconds": round(result.seconds, 3),
                "pairs_per_second": round(pairs / result.seconds, 3),
                "errors": len(result.errors),
                "summary": result.summary,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
