"""PoseLib and pycolmap robust relative pose baselines on the data `gct-infer eval` reads.

    .venv/bin/python -m gctnet_tools.evaluation.poselib_baselines testdata/stereo_pairs \
        [more DATA ...] [--seeds 10] [--limit K] [--json out.json] [--markdown] \
        [--configs poselib,poselib@10k,...] [--gct-infer PATH] [--network-scores DIR]

DATA as for opencv_baselines (a directory of `.npz` pairs or an OANet HDF5 file). Needs
PoseLib 2.0.5 and pycolmap 4.2.1 (bench/requirements.txt); each is imported only when a
configuration of it runs.

Both run on the camera-normalised rows with identity cameras (PINHOLE, fx = fy = 1,
principal point 0), so each library's threshold, which it states in the camera's pixel
units, is on normalised coordinates, as OpenCV's and ours are:

* PoseLib `estimate_relative_pose(x1, x2, cam, cam, ransac_opt, bundle_opt)`,
  `max_epipolar_error` 1e-3. PoseLib's README states every threshold in pixels, the
  2D-2D ones (`max_epipolar_error`) on the Sampson error; `estimate_relative_pose`
  takes the threshold to the unprojected (normalised) points by the cameras' focal
  lengths (PoseLib/robust.cc scales it by (1/f1 + 1/f2) / 2: by 1 here) and counts a
  point as an inlier when its squared Sampson error is below the threshold squared and
  it passes a cheirality check. So 1e-3 here is our `RobustOptions::threshold` of 1e-3
  and OpenCV's `findEssentialMat` threshold (squared Sampson error below 1e-6 on
  normalised coordinates). Checked in python/tests/test_poselib_baselines.py: PoseLib's
  mask equals Sampson < 1e-3 under its returned pose on every row not within 20 % of the
  threshold (the rows between may differ: the mask is from the RANSAC model, the pose
  from the refinement after it), and disagrees with 1e-6 or sqrt(1e-3) on over 10 % of
  the rows. Measured on 3000 rows: 99.8 % agreement at 1e-3, 29 % at 1e-6, 71 % at
  sqrt(1e-3), 88 % at 2e-3.
  Seeds: `seed` in the RANSAC options. Defaults otherwise: success_prob
  0.9999, at least 1 000 and at most 100 000 iterations, then PoseLib's non-linear
  refinement on the inliers (BundleOptions defaults, Cauchy loss). The pose is
  PoseLib's (R, t), a pair with fewer than 5 inliers a failure; the inlier mask is its
  `info["inliers"]` (from the RANSAC's best model, before the final refinement).
* PROSAC on the network's order: the same with `progressive_sampling=True`,
  `max_prosac_iterations` = max_iterations, and the rows sorted by the network's
  sampling score, highest first (network_order: the Rust library's `sampling_scores` on
  `gct-infer`'s outputs).
* pycolmap `estimate_essential_matrix(x1, x2, cam, cam, RANSACOptions)`, `max_error`
  1e-3. `help(pycolmap.RANSACOptions)` gives only the default (4.0); COLMAP's
  RANSACOptions (src/colmap/optim/ransac.h) say that an estimator's residual
  "corresponds to a squared error", and its RANSAC counts a residual at most
  max_error squared as an inlier. pycolmap 4.2.1's essential-matrix residual is the
  squared tangent Sampson error (ComputeSquaredTangentSampsonError in its library) in
  the camera's pixels, with no focal-length conversion of the threshold; for an
  identity PINHOLE camera that is the Sampson error on normalised coordinates. So
  max_error 1e-3 is the same Sampson < 1e-3, not squared again: the test above finds
  its inlier mask equal to Sampson < 1e-3 under its returned E on every row (3000 of
  3000; 29 % agreement at 1e-6, 71 % at sqrt(1e-3)). Seeds: its `random_seed` option.
  Its defaults otherwise (confidence 0.9999, at least 1 000 trials, min_inlier_ratio
  0.01, LO-RANSAC), one thread. The pose is its `cam2_from_cam1` (from E by its
  cheirality check; X2 = R X1 + t as ours), the mask its `inlier_mask`; no result, or
  fewer than 5 inliers, is a failure.

Configurations (`--configs`, all by default):

  poselib                PoseLib's defaults (at most 100 000 iterations)
  poselib@10k, @1k       at most 10 000 / 1 000 iterations (the accuracy-time curve
                         1k / 10k / 100k is poselib@1k, poselib@10k, poselib)
  poselib-prosac, -prosac@10k, -prosac@1k   the same, PROSAC on the network's order
  pycolmap@10k           at most 10 000 trials
  pycolmap               pycolmap's defaults (at most 100 000 trials)

Every configuration runs at seeds 0..--seeds-1; every metric of `gct-infer eval --json`
and `cpu_ms_per_pair` is reported as the mean and standard deviation over seeds
(gctnet_tools.evaluation.baselines). The times are those of the library call and the
conversion of its result, not of computing the network's order.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from gctnet_tools.evaluation import baselines as common
from gctnet_tools.evaluation import network_order

THRESHOLD = 1e-3
MIN_INLIERS = 5
# A PINHOLE camera with f = 1 and principal point 0: pixels are normalised coordinates.
# Neither library uses the image size for estimation; 2 x 2 spans the normalised image.
IDENTITY_PARAMS = [1.0, 1.0, 0.0, 0.0]
IMAGE_SIZE = 2

# name -> (library, max iterations, PROSAC on the network's order)
CONFIGS = {
    "poselib": ("poselib", 100_000, False),
    "poselib@10k": ("poselib", 10_000, False),
    "poselib@1k": ("poselib", 1_000, False),
    "poselib-prosac": ("poselib", 100_000, True),
    "poselib-prosac@10k": ("poselib", 10_000, True),
    "poselib-prosac@1k": ("poselib", 1_000, True),
    "pycolmap@10k": ("pycolmap", 10_000, False),
    "pycolmap": ("pycolmap", 100_000, False),
}


def identity_camera_poselib() -> dict:
    return {
        "model": "PINHOLE",
        "width": IMAGE_SIZE,
        "height": IMAGE_SIZE,
        "params": IDENTITY_PARAMS,
    }


def poselib_estimator(max_iterations: int, prosac: bool):
    """`estimate(x, seed)` for baselines.run_config: PoseLib's relative pose."""
    import poselib

    cam = identity_camera_poselib()

    def estimate(x: np.ndarray, seed: int):
        opt = {
            "max_epipolar_error": THRESHOLD,
            "max_iterations": max_iterations,
            "seed": seed,
        }
        if prosac:
            opt["progressive_sampling"] = True
            opt["max_prosac_iterations"] = max_iterations
        pose, info = poselib.estimate_relative_pose(x[:, :2], x[:, 2:], cam, cam, opt)
        mask = np.asarray(info["inliers"], bool)
        r, t = np.asarray(pose.R), np.asarray(pose.t)
        if (
            info["num_inliers"] < MIN_INLIERS
            or not np.all(np.isfinite(r))
            or not np.all(np.isfinite(t))
        ):
            return None, mask
        return (r, t), mask

    return estimate


def pycolmap_estimator(max_trials: int):
    """`estimate(x, seed)` for baselines.run_config: pycolmap's essential matrix."""
    import pycolmap

    cam = pycolmap.Camera(
        model="PINHOLE", width=IMAGE_SIZE, height=IMAGE_SIZE, params=IDENTITY_PARAMS
    )

    def estimate(x: np.ndarray, seed: int):
        opt = pycolmap.RANSACOptions()
        opt.max_error = THRESHOLD
        opt.max_num_trials = max_trials
        opt.random_seed = seed
        opt.num_threads = 1
        res = pycolmap.estimate_essential_matrix(x[:, :2], x[:, 2:], cam, cam, opt)
        if res is None:
            return None, np.zeros(len(x), bool)
        mask = np.asarray(res["inlier_mask"], bool).ravel()
        pose = res["cam2_from_cam1"]
        r = np.asarray(pose.rotation.matrix())
        t = np.asarray(pose.translation).ravel()
        if res["num_inliers"] < MIN_INLIERS or not np.all(np.isfinite(r)):
            return None, mask
        return (r, t), mask

    return estimate


def estimator(config: str):
    library, iterations, prosac = CONFIGS[config]
    if library == "poselib":
        return poselib_estimator(iterations, prosac)
    return pycolmap_estimator(iterations)


def versions(configs) -> dict:
    out = {}
    if any(CONFIGS[c][0] == "poselib" for c in configs):
        import poselib

        out["poselib"] = poselib.__version__
    if any(CONFIGS[c][0] == "pycolmap" for c in configs):
        import pycolmap

        out["pycolmap"] = pycolmap.__version__
    return out


def baselines(pairs, seeds: int = 10, configs=tuple(CONFIGS), network=None) -> dict:
    """Every configuration at seeds 0..seeds-1. `network`: a network_order.NetworkOutputs
    (or any callable xs -> gct-infer's fields), needed by the PROSAC configurations."""
    orders = None
    if any(CONFIGS[c][2] for c in configs):
        if network is None:
            raise ValueError("PROSAC configurations need the network's outputs")
        orders = [
            network_order.order(network_order.sampling_scores(network(p[1])))
            for p in pairs
        ]
    out = {}
    for name in configs:
        estimate = estimator(name)
        given = orders if CONFIGS[name][2] else None
        runs = [common.run_config(pairs, estimate, s, given) for s in range(seeds)]
        out[name] = common.mean_std(runs)
    return {"pairs": len(pairs), "methods": out}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common.add_common_arguments(parser)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--configs", default=",".join(CONFIGS))
    parser.add_argument(
        "--gct-infer",
        type=pathlib.Path,
        default=network_order.DEFAULT_BINARY,
        help="the binary that gives the network's order (PROSAC configurations)",
    )
    parser.add_argument(
        "--network-scores",
        type=pathlib.Path,
        default=network_order.DEFAULT_CACHE,
        help="cache of the binary's outputs, one .npz per pair",
    )
    args = parser.parse_args(argv)
    configs = args.configs.split(",")
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown:
        raise SystemExit(f"poselib_baselines: unknown configuration {unknown}")
    pairs = common.read_all(args.data, args.limit, "poselib_baselines")
    network = network_order.NetworkOutputs(args.gct_infer, args.network_scores)
    result = baselines(pairs, args.seeds, configs, network)
    result["versions"] = versions(configs)
    result["threshold"] = THRESHOLD
    result["seeds"] = args.seeds
    common.emit(result, args, "gctnet_tools.evaluation.poselib_baselines", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
