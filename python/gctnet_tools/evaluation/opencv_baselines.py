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
and P/R/F from evaluate, SuperGlue's AUC, medians in degrees); `ms_per_pair` is the wall
time of findEssentialMat + recoverPose, `cpu_ms_per_pair` their process CPU time. The
loop, the mean and spread and the table are gctnet_tools.evaluation.baselines', shared
with the PoseLib and pycolmap baselines (poselib_baselines).
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from gctnet_tools.evaluation import baselines as common
from gctnet_tools.evaluation import evaluate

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


def baselines(pairs, orders: int = 10, methods=METHODS, settings=SETTINGS) -> dict:
    out = {}
    for name, method in methods.items():
        for suffix, (prob, iters) in settings.items():

            def estimate(x, _seed, method=method, prob=prob, iters=iters):
                return opencv_pose(x, method, prob, iters)

            runs = []
            for o in range(orders):
                # OpenCV's RNG is reset once per order, and the order's shuffles come
                # from a generator seeded by its index, drawn pair after pair.
                cv2.setRNGSeed(0)
                rng = np.random.default_rng(o)
                perms = [rng.permutation(len(p[1])) for p in pairs]
                runs.append(common.run_config(pairs, estimate, o, perms))
            out[f"opencv-{name.lower()}{suffix}"] = common.mean_std(runs)
    return {"pairs": len(pairs), "methods": out}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_arguments(parser)
    parser.add_argument("--orders", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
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
    pairs = common.read_all(args.data, args.limit, "opencv_baselines")
    result = baselines(pairs, args.orders, methods, settings)
    result["versions"] = {"opencv": cv2.__version__}
    result["threads"] = args.threads
    common.emit(result, args, "gctnet_tools.evaluation.opencv_baselines", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
