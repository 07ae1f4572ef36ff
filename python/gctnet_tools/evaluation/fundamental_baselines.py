"""OpenCV and PoseLib fundamental-matrix baselines on the data `gct-infer eval` reads, by
the authors' protocol of fundamental-matrix mode: F from the pixels, E = K2^T F K1 with
the pair's intrinsics, the pose from E.

    .venv/bin/python -m gctnet_tools.evaluation.fundamental_baselines \
        testdata/synthetic_heldout [more DATA ...] [--seeds 10] [--limit K] \
        [--json out.json] [--markdown] [--configs opencv-fm-ransac,...]

DATA: directories of `.npz` pairs with `K1`, `K2` (the bundled sets carry them). Each
pair's camera-normalised rows are taken to pixels, `K [x, y, 1]`, and every method sees
the same pixels with the same threshold, 1 px, as `gct-infer eval --methods
fundamental,network+fundamental` (`--fundamental-threshold`, default 1):

* OpenCV `findFundamentalMat(x1, x2, method, 1.0, 0.999, 10 000)` with `FM_RANSAC`
  (the distance to the epipolar line), `USAC_MAGSAC` and `USAC_ACCURATE` (the Sampson
  error). OpenCV's generators are seeded internally, so each seed is a shuffle of the
  rows (a generator seeded by the seed, drawn pair after pair), with `cv2.setRNGSeed(0)`
  once per seed; one thread.
* PoseLib `estimate_fundamental(x1, x2, {"max_epipolar_error": 1.0, "seed": seed}, {})`:
  its defaults otherwise (success_prob 0.9999, 1 000 to 100 000 iterations, LO-RANSAC
  and the final refinement).

For every method `E = K2^T F K1` and the pose is `recoverPose` on the camera-normalised
rows of its inliers (gctnet_tools.evaluation.evaluate.recover_pose, as for the
essential-matrix baselines); no F, or fewer than 5 inliers, is a failed pair. The mask is
the method's own. Metrics and JSON keys are those of `gct-infer eval --json`, as mean and
standard deviation over the seeds (gctnet_tools.evaluation.baselines); the times are the
library call's.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from gctnet_tools.evaluation import baselines as common
from gctnet_tools.evaluation import evaluate, metrics

THRESHOLD_PX = 1.0
CONFIGS = ("opencv-fm-ransac", "opencv-usac-magsac", "opencv-usac-accurate", "poselib")


def read_pairs(data, limit):
    """(name, xs, labels, R, t, K1, K2) of every `.npz` pair of the directories."""
    out = []
    for d in data:
        for f in sorted(p for p in d.iterdir() if p.suffix == ".npz")[:limit]:
            with np.load(f) as z:
                if "K1" not in z or "K2" not in z:
                    raise SystemExit(
                        f"{f}: no K1/K2: the fundamental matrix needs pixels"
                    )
                labels = (
                    z["labels"].astype(bool).ravel()
                    if "labels" in z
                    else z["ys"].reshape(len(z["xs"]), -1)[:, 0] < 1e-4
                )
                out.append(
                    (
                        f.stem,
                        z["xs"].astype(np.float64).reshape(-1, 4),
                        labels,
                        z["R"].astype(np.float64).reshape(3, 3),
                        z["t"].astype(np.float64).ravel(),
                        z["K1"].astype(np.float64),
                        z["K2"].astype(np.float64),
                    )
                )
    if not out:
        raise SystemExit("fundamental_baselines: no pairs")
    return out


def pixels(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Camera-normalised points [M, 2] to pixels with K."""
    return x * np.array([k[0, 0], k[1, 1]]) + np.array([k[0, 2], k[1, 2]])


def fundamental(config: str, px: np.ndarray, seed: int):
    """(F, mask) of one configuration on pixel rows [N, 4]; F None where none."""
    if config == "poselib":
        import poselib

        f, info = poselib.estimate_fundamental(
            px[:, :2], px[:, 2:], {"max_epipolar_error": THRESHOLD_PX, "seed": seed}, {}
        )
        return np.asarray(f), np.asarray(info["inliers"], bool)
    import cv2

    method = {
        "opencv-fm-ransac": cv2.FM_RANSAC,
        "opencv-usac-magsac": cv2.USAC_MAGSAC,
        "opencv-usac-accurate": cv2.USAC_ACCURATE,
    }[config]
    try:
        f, mask = cv2.findFundamentalMat(
            np.ascontiguousarray(px[:, :2]),
            np.ascontiguousarray(px[:, 2:]),
            method,
            THRESHOLD_PX,
            0.999,
            10_000,
        )
    except cv2.error:
        return None, np.zeros(len(px), bool)
    if f is None or f.shape != (3, 3):
        return None, np.zeros(len(px), bool)
    return f, mask.ravel().astype(bool)


def run(pairs, config: str, seed: int) -> dict:
    """One configuration at one seed over every pair."""
    rng = np.random.default_rng(seed)
    errors, prfs, failures, wall, cpu = [], [], 0, 0.0, 0.0
    for _, xs, labels, r_gt, t_gt, k1, k2 in pairs:
        # OpenCV's own generators are fixed: its runs differ by the rows' order.
        perm = (
            rng.permutation(len(xs))
            if config.startswith("opencv")
            else np.arange(len(xs))
        )
        x, lab = xs[perm], labels[perm]
        px = np.concatenate([pixels(x[:, :2], k1), pixels(x[:, 2:], k2)], axis=1)
        c0, t0 = time.process_time(), time.perf_counter()
        f, mask = fundamental(config, px, seed)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        pose = None
        if f is not None and np.all(np.isfinite(f)):
            e = k2.T @ f @ k1
            pose = evaluate.recover_pose(e / np.linalg.norm(e), x, mask)
        if pose is None:
            failures += 1
            errors.append(evaluate.FAILED)
        else:
            errors.append(evaluate.pose_errors(*pose, r_gt, t_gt))
        prfs.append(evaluate.prf(mask, lab))
    out = metrics.summary(errors, prfs, failures, 1000.0 * wall / len(pairs))
    out["cpu_ms_per_pair"] = 1000.0 * cpu / len(pairs)
    return out


def baselines(pairs, seeds: int = 10, configs=CONFIGS) -> dict:
    import cv2

    cv2.setNumThreads(1)
    out = {}
    for config in configs:
        runs = []
        for seed in range(seeds):
            cv2.setRNGSeed(0)
            runs.append(run(pairs, config, seed))
        out[config] = common.mean_std(runs)
    return {"pairs": len(pairs), "threshold_px": THRESHOLD_PX, "methods": out}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_arguments(parser)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--configs", default=",".join(CONFIGS))
    args = parser.parse_args(argv)
    configs = [c for c in args.configs.split(",") if c]
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown:
        parser.error(f"unknown --configs {unknown}; choose from {', '.join(CONFIGS)}")
    pairs = read_pairs(args.data, args.limit)
    common.emit(baselines(pairs, args.seeds, configs), args, __name__, argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
