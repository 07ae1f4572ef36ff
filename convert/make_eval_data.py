"""Make the evaluation test data and the synthetic held-out evaluation set.

    .venv/bin/python convert/make_eval_data.py            # everything below, committed
    .venv/bin/python convert/make_eval_data.py --large /tmp/big.hdf5 --pairs 20000

Writes, deterministically (seeded torch CPU generator, fixed NumPy seeds):

* testdata/oanet/: small OANet-format HDF5 files written with h5py the way the OANet
  dump scripts write them (one group per variable, one dataset per pair named "0" ..
  "N-1": `xs [1, n, 4]` float32, `ys [n, 1]` float32 GT symmetric epipolar distance,
  `Rs [3, 3]`, `ts [3, 1]`, `ratios`, `mutuals` `[n, 1]`, scalar `cx1s` .. `f2s`):
  `synthetic-default.hdf5` (h5py's default layout), `synthetic-latest.hdf5`
  (`libver='latest'`), `expected.npz` (their values as plain arrays, `xs_0`, `ys_0`,
  `Rs_0`, `ts_0`, ...), and malformed variants for the error tests: `missing-group`
  (no `ys`), `bad-shape` (`xs/1` is `[1, 256, 3]`), `bad-dtype` (`Rs/2` is int32),
  `too-few` (pair 1 has 20 correspondences), `missing-pair` (no `Rs/3`), `truncated`
  (the default file cut to two thirds).
* testdata/synthetic_heldout/: the synthetic held-out evaluation set, 32 pairs of
  N = 2000 from `synthetic.validation_set` (the fixed held-out seed), one `.npz` per
  pair (`xs` float32 as the OANet dumps store it, `R`, `t`, `labels`).
* testdata/eval_metrics/cases.json: per-pair errors and masks, with the summary metrics
  that convert/eval_metrics.py (the authors' formulas from convert/evaluate.py, plus
  SuperGlue's AUC) computes on them; tests/eval.rs requires the Rust metrics to agree.

`--large PATH --pairs P` writes a P-pair file of N = 2000 (not committed) for the
memory check of `gct-infer eval`.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import shutil

import h5py
import numpy as np
import torch

import eval_metrics
import evaluate
import synthetic

REPO = pathlib.Path(__file__).resolve().parent.parent
OANET_GROUPS = (
    "xs",
    "ys",
    "Rs",
    "ts",
    "ratios",
    "mutuals",
    "cx1s",
    "cy1s",
    "cx2s",
    "cy2s",
    "f1s",
    "f2s",
)
FIXTURE_SEED = 1207
FIXTURE_SIZES = (200, 256, 180, 300)
TOO_FEW = 20  # below the network's minimum N
HELDOUT_PAIRS = 32
HELDOUT_N = 2000


def oanet_items(batch: synthetic.PairBatch, i: int, rng: np.random.Generator) -> dict:
    """The twelve OANet variables of pair i, in the dump scripts' shapes and dtypes."""
    n = batch.xs.shape[2]
    k1, k2 = batch.K1[i].numpy(), batch.K2[i].numpy()
    return {
        "xs": batch.xs[i].numpy().astype(np.float32),  # [1, n, 4]
        "ys": batch.ed[i].numpy().astype(np.float32).reshape(n, 1),
        "Rs": batch.R[i].numpy().astype(np.float64),
        "ts": batch.t[i].numpy().astype(np.float64).reshape(3, 1),
        "ratios": rng.uniform(0.5, 1.0, (n, 1)).astype(np.float32),
        "mutuals": (rng.uniform(0, 1, (n, 1)) < 0.4).astype(np.float32),
        "cx1s": np.float64(k1[0, 2]),
        "cy1s": np.float64(k1[1, 2]),
        "cx2s": np.float64(k2[0, 2]),
        "cy2s": np.float64(k2[1, 2]),
        "f1s": np.float64(k1[0, 0]),
        "f2s": np.float64(k2[0, 0]),
    }


def write_oanet(path: pathlib.Path, pairs: list[dict], libver=None, skip=()) -> None:
    """One group per variable, one dataset per pair, as the dump scripts do."""
    kwargs = {} if libver is None else {"libver": libver}
    with h5py.File(path, "w", **kwargs) as f:
        groups = {g: f.create_group(g) for g in OANET_GROUPS if g not in skip}
        for i, items in enumerate(pairs):
            for g, grp in groups.items():
                if (g, i) in skip:
                    continue
                grp.create_dataset(str(i), data=items[g])


def fixture_pairs() -> list[dict]:
    g = torch.Generator().manual_seed(FIXTURE_SEED)
    rng = np.random.default_rng(FIXTURE_SEED)
    out = []
    for n in FIXTURE_SIZES:
        batch = synthetic.generate(1, n, g, dtype=torch.float64)
        out.append(oanet_items(batch, 0, rng))
    return out


def write_fixtures(out: pathlib.Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    pairs = fixture_pairs()
    write_oanet(out / "synthetic-default.hdf5", pairs)
    write_oanet(out / "synthetic-latest.hdf5", pairs, libver="latest")

    write_oanet(out / "missing-group.hdf5", pairs, skip=("ys",))
    bad_shape = [dict(p) for p in pairs]
    bad_shape[1]["xs"] = bad_shape[1]["xs"][..., :3]
    write_oanet(out / "bad-shape.hdf5", bad_shape)
    bad_dtype = [dict(p) for p in pairs]
    bad_dtype[2]["Rs"] = np.rint(bad_dtype[2]["Rs"]).astype(np.int32)
    write_oanet(out / "bad-dtype.hdf5", bad_dtype)
    too_few = [dict(p) for p in pairs]
    too_few[1]["xs"] = too_few[1]["xs"][:, :TOO_FEW]
    too_few[1]["ys"] = too_few[1]["ys"][:TOO_FEW]
    write_oanet(out / "too-few.hdf5", too_few)
    write_oanet(out / "missing-pair.hdf5", pairs, skip=(("Rs", 3),))
    # The same values as plain arrays, for the readers' tests.
    np.savez_compressed(
        out / "expected.npz",
        **{
            f"{g}_{i}": p[g]
            for i, p in enumerate(pairs)
            for g in ("xs", "ys", "Rs", "ts")
        },
    )
    full = (out / "synthetic-default.hdf5").read_bytes()
    (out / "truncated.hdf5").write_bytes(full[: len(full) * 2 // 3])


def write_heldout(out: pathlib.Path) -> None:
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    v = synthetic.validation_set(
        num_pairs=HELDOUT_PAIRS, n=HELDOUT_N, dtype=torch.float64
    )
    for i in range(HELDOUT_PAIRS):
        np.savez_compressed(
            out / f"pair_{i:03d}.npz",
            xs=v.xs[i, 0].numpy().astype(np.float32),
            R=v.R[i].numpy().astype(np.float64),
            t=v.t[i].numpy().astype(np.float64),
            labels=v.labels[i].numpy().astype(bool),
        )


def metric_cases() -> list[dict]:
    """Per-pair errors (radians, as the Rust evaluation records them) and masks, with
    failures, a single pair, and errors spread over and beyond the thresholds."""
    rng = np.random.default_rng(20260207)
    cases = []
    for name, pairs, fail_share, scale in (
        ("spread", 40, 0.15, 25.0),
        ("accurate", 25, 0.0, 4.0),
        ("mostly-failed", 12, 0.7, 40.0),
        ("single", 1, 0.0, 7.0),
        ("even-count", 10, 0.2, 12.0),
    ):
        errors, masks = [], []
        for _ in range(pairs):
            if rng.uniform() < fail_share:
                errors.append([math.pi, math.pi / 2])
            else:
                q, t = rng.exponential(scale, 2)
                errors.append([math.radians(min(q, 179.0)), math.radians(min(t, 89.0))])
            n = int(rng.integers(5, 40))
            labels = rng.uniform(0, 1, n) < rng.uniform(0.05, 0.6)
            pred = np.where(rng.uniform(0, 1, n) < 0.8, labels, ~labels)
            if rng.uniform() < 0.1:
                pred[:] = False  # nothing predicted: precision 0 by definition
            masks.append({"predicted": pred.tolist(), "labels": labels.tolist()})
        cases.append({"name": name, "errors_rad": errors, "masks": masks})
    for case in cases:
        deg = [(math.degrees(q), math.degrees(t)) for q, t in case["errors_rad"]]
        prfs = [
            evaluate.prf(np.array(m["predicted"]), np.array(m["labels"]))
            for m in case["masks"]
        ]
        failures = sum(
            1 for q, t in case["errors_rad"] if (q, t) == (math.pi, math.pi / 2)
        )
        s = eval_metrics.summary(deg, prfs, failures, 0.0)
        del s["ms_per_pair"]
        case["expected"] = s
    return cases


def write_large(path: pathlib.Path, pairs: int, n: int = HELDOUT_N) -> None:
    """A P-pair OANet file for the memory check: 64 distinct synthetic pairs, each
    written P / 64 times under successive names (the reader's memory depends on the
    file's size and pair count, not on the pairs' diversity)."""
    g = torch.Generator().manual_seed(FIXTURE_SEED + 1)
    rng = np.random.default_rng(FIXTURE_SEED + 1)
    batch = synthetic.generate(64, n, g, dtype=torch.float64)
    items = [oanet_items(batch, j, rng) for j in range(64)]
    with h5py.File(path, "w") as f:
        groups = {name: f.create_group(name) for name in OANET_GROUPS}
        for i in range(pairs):
            for name, value in items[i % 64].items():
                groups[name].create_dataset(str(i), data=value)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--testdata", type=pathlib.Path, default=REPO / "testdata")
    parser.add_argument(
        "--large", type=pathlib.Path, help="write a large file here only"
    )
    parser.add_argument("--pairs", type=int, default=20000)
    args = parser.parse_args(argv)
    if args.large:
        write_large(args.large, args.pairs)
        print(f"wrote {args.large}: {args.pairs} pairs")
        return 0
    write_fixtures(args.testdata / "oanet")
    write_heldout(args.testdata / "synthetic_heldout")
    cases_dir = args.testdata / "eval_metrics"
    cases_dir.mkdir(parents=True, exist_ok=True)
    (cases_dir / "cases.json").write_text(json.dumps(metric_cases(), indent=1) + "\n")
    print(f"wrote {args.testdata}/oanet, synthetic_heldout, eval_metrics")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
