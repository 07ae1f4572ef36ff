"""OpenCV `findEssentialMat` + `recoverPose` baselines on the data `gct-infer eval` reads.

    .venv/bin/python -m gctnet_tools.evaluation.opencv_baselines testdata/stereo_pairs \
        [more DATA ...] [--orders 10] [--limit K] [--json out.json] [--markdown] \
        [--methods RANSAC,USAC_MAGSAC,USAC_ACCURATE] [--settings default,0.9999/10k]

DATA is a directory of `.npz` pairs (`xs`, `R`, `t`, `labels` or `ys`) or an
OANet-format HDF5 file (groups `xs`, `ys`, `Rs`, `ts`), as for `gct-infer eval`.

Per pair: `cv2.findEssentialMat` on the camera-normalised points with identity K and
threshold 1e-3 (the authors' RANSAC baseline), then `recoverPose` on its inlier mask
(identity K, distance threshold 50, as gctnet_tools.evaluation.evaluate has it).
Methods RANSAC, USAC_MAGSAC and USAC_ACCURATE, each at OpenCV's defaults (confidence 0.999, 1000
iterations) and at confidence 0.9999 with 10 000 iterations. OpenCV's random seed is
fixed, so each configuration runs on `--orders` shuffled input orders (the shuffle is
seeded by its index; OpenCV's RNG is reset before each order), and every metric is
reported as the mean and standard deviation over orders. `--methods` and `--settings`
pick a subset of the configurations (all six by default).

Metrics and JSON keys are those of `gct-infer eval --json` (metrics: the authors' mAP
and P/R/F from evaluate, SuperGlue's AUC, medians in degrees); `ms_per_pair` is the wall time of findEssentialMat + recoverPose.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import cv2
import numpy as np

from gctnet_tools.evaluation import evaluate, metrics

METHODS = {
    "RANSAC": cv2.RANSAC,
    "USAC_MAGSAC": cv2.USAC_MAGSAC,
    "USAC_ACCURATE": cv2.USAC_ACCURATE,
}
SETTINGS = {"": (0.999, 1000), "@0.9999/10k": (0.9999, 10000)}
SETTING_NAMES = {"default": "", "0.9999/10k": "@0.9999/10k"}
THRESHOLD = 1e-3


def opencv_pose(x: np.ndarray, method: int, prob: float, max_iters: int):
    """(pose or None, inlier mask) for one ordering of the rows. An OpenCV exception
    (its five-point solver asserts on some degenerate samples) is a failed pair."""
    try:
        e, mask = cv2.findEssentialMat(
            x[:, 0:2],
            x[:, 2:4],
            np.eye(3),
            method=method,
            prob=prob,
            threshold=THRESHOLD,
            maxIters=max_iters,
        )
    except cv2.error:
        return None, np.zeros(len(x), bool)
    mask = np.zeros(len(x), bool) if mask is None else mask.ravel().astype(bool)
    return evaluate.recover_pose(e, x, mask), mask


def run_config(pairs, method: int, prob: float, max_iters: int, order: int) -> dict:
    cv2.setRNGSeed(0)
    rng = np.random.default_rng(order)
    errors, prfs, failures, seconds = [], [], 0, 0.0
    for _, xs, labels, r_gt, t_gt in pairs:
        perm = rng.permutation(len(xs))
        x = np.ascontiguousarray(xs[perm])
        t0 = time.perf_counter()
        pose, mask = opencv_pose(x, method, prob, max_iters)
        seconds += time.perf_counter() - t0
        if pose is None:
            failures += 1
            errors.append(evaluate.FAILED)
        else:
            errors.append(evaluate.pose_errors(*pose, r_gt, t_gt))
        prfs.append(evaluate.prf(mask, labels[perm]))
    return metrics.summary(errors, prfs, failures, 1000.0 * seconds / len(pairs))


def mean_std(runs: list[dict]) -> dict:
    out = {}
    for k in metrics.KEYS:
        v = np.array([r[k] for r in runs], dtype=np.float64)
        out[k] = float(v.mean())
    out["seeds"] = len(runs)
    out["std"] = {
        k: float(np.std([r[k] for r in runs], ddof=1)) if len(runs) > 1 else 0.0
        for k in metrics.KEYS
    }
    return out


def baselines(pairs, orders: int = 10, methods=METHODS, settings=SETTINGS) -> dict:
    out = {}
    for name, method in methods.items():
        for suffix, (prob, iters) in settings.items():
            runs = [run_config(pairs, method, prob, iters, o) for o in range(orders)]
            out[f"opencv-{name.lower()}{suffix}"] = mean_std(runs)
    return {"pairs": len(pairs), "methods": out}


def markdown(result: dict) -> str:
    rows = [
        "| method | mAP@5 | mAP@10 | mAP@20 | AUC@5 | AUC@10 | AUC@20 | P | R | F1 | ms/pair |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in result["methods"].items():
        s = m["std"]
        rows.append(
            f"| {name} | {m['map5']:.3f} ± {s['map5']:.3f} | {m['map10']:.3f} | {m['map20']:.3f} | "
            f"{m['auc5']:.3f} | {m['auc10']:.3f} | {m['auc20']:.3f} | {m['precision']:.3f} | "
            f"{m['recall']:.3f} | {m['f1']:.3f} | {m['ms_per_pair']:.1f} |"
        )
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="+", type=pathlib.Path)
    parser.add_argument("--orders", type=int, default=10)
    parser.add_argument("--limit", type=int)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--markdown", action="store_true")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--settings", default=",".join(SETTING_NAMES))
    args = parser.parse_args(argv)
    try:
        methods = {m: METHODS[m] for m in args.methods.split(",")}
        settings = {
            SETTING_NAMES[s]: SETTINGS[SETTING_NAMES[s]]
            for s in args.settings.split(",")
        }
    except KeyError as e:
        raise SystemExit(f"opencv_baselines: unknown method or setting {e}")
    cv2.setNumThreads(args.threads)
    pairs = [p for d in args.data for p in evaluate.read_pairs(d, args.limit)]
    if not pairs:
        raise SystemExit("opencv_baselines: no pairs")
    result = baselines(pairs, args.orders, methods, settings)
    text = json.dumps(result, indent=2)
    if args.json:
        args.json.write_text(text + "\n")
    print(markdown(result) if args.markdown else text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
