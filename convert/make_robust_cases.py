"""OpenCV truth for the robust two-view stage (src/geometry/robust/).

Seeded synthetic two-view scenes -> testdata/robust/cases.npz + manifest.json:

  minimal  noise-free minimal sets of five correspondences and their true E (one of the
           five-point solutions must equal it);
  robust   N correspondences at 1 px noise (focal length FOCAL px) with 0-80 % outliers,
           the true pose, and OpenCV's findEssentialMat + recoverPose on the same
           correspondences (RANSAC and USAC_ACCURATE, prob 0.999, threshold 1e-3,
           identity intrinsics), with their pose errors.

    .venv/bin/python convert/make_robust_cases.py [--out testdata/robust]

Arrays are packed like testdata/geometry: per-point arrays are concatenated over cases,
`offsets[i]:offsets[i+1]` is case i.
"""

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np

from make_geometry_cases import pose_error, rotation, skew

SEED = 20240011
FOCAL = 1000.0
NOISE_PX = 1.0
THRESHOLD = 1e-3
MINIMAL_CASES = 40
OUTLIER_SHARES = (0.0, 0.2, 0.5, 0.8)
CASES_PER_SHARE = 10
N_POINTS = 600
OPENCV_METHODS = {"ransac": cv2.RANSAC, "usac_accurate": cv2.USAC_ACCURATE}


def random_pose(rng):
    """Rotation of 5-30 degrees about a random axis, unit translation in any direction."""
    r = rotation(rng.normal(size=3), math.radians(rng.uniform(5, 30)))
    t = rng.normal(size=3)
    return r, t / np.linalg.norm(t)


def project(rng, r, t, n, noise):
    """n points in front of both cameras (depth 3-10), seen within +-0.6 of the axis in
    image 1, with Gaussian noise of `noise` (normalised units) on every coordinate."""
    rows = []
    while len(rows) < n:
        u, v = rng.uniform(-0.6, 0.6, 2)
        z = rng.uniform(3, 10)
        x1 = np.array([u * z, v * z, z])
        x2 = r @ x1 + t
        if x2[2] <= 0.1:
            continue
        rows.append([u, v, x2[0] / x2[2], x2[1] / x2[2]])
    corr = np.array(rows)
    return corr + rng.normal(scale=noise, size=corr.shape)


def true_e(r, t):
    e = skew(t) @ r
    return e / np.linalg.norm(e)


def opencv_pose(corr, method, seed_order):
    """findEssentialMat + recoverPose on the correspondences in a shuffled order (OpenCV's
    seed is fixed), the mask mapped back to input order."""
    x1 = np.ascontiguousarray(corr[seed_order, :2])
    x2 = np.ascontiguousarray(corr[seed_order, 2:])
    e, mask = cv2.findEssentialMat(
        x1, x2, np.eye(3), method=method, prob=0.999, threshold=THRESHOLD
    )
    if e is None or e.shape[0] < 3:
        return None
    e = e[:3]
    _, r, t, mask = cv2.recoverPose(e, x1, x2, np.eye(3), mask=mask)
    inliers = np.zeros(len(corr), bool)
    inliers[seed_order] = mask.ravel() > 0
    return r, t.ravel(), inliers


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("testdata/robust"))
    args = ap.parse_args()
    rng = np.random.default_rng(SEED)
    out = {}

    minimal = []
    for _ in range(MINIMAL_CASES):
        r, t = random_pose(rng)
        minimal.append((project(rng, r, t, 5, 0.0), true_e(r, t)))
    out["minimal_corr"] = np.stack([c for c, _ in minimal])
    out["minimal_e"] = np.stack([e for _, e in minimal])

    corr_all, labels_all, offsets, shares, rs, ts = [], [], [0], [], [], []
    cv = {m: dict(r=[], t=[], err=[]) for m in OPENCV_METHODS}
    for share in OUTLIER_SHARES:
        for _ in range(CASES_PER_SHARE):
            r, t = random_pose(rng)
            n_out = int(round(share * N_POINTS))
            inl = project(rng, r, t, N_POINTS - n_out, NOISE_PX / FOCAL)
            outl = rng.uniform(-0.6, 0.6, (n_out, 4))
            corr = np.r_[inl, outl]
            labels = np.r_[np.ones(len(inl), bool), np.zeros(n_out, bool)]
            perm = rng.permutation(N_POINTS)
            corr, labels = corr[perm], labels[perm]
            for name, method in OPENCV_METHODS.items():
                res = opencv_pose(corr, method, np.arange(N_POINTS))
                rr, tt = (np.full((3, 3), np.nan), np.full(3, np.nan))
                err = (math.pi, math.pi / 2)
                if res is not None:
                    rr, tt = res[0], res[1]
                    err = pose_error(rr, tt, r, t)
                cv[name]["r"].append(rr)
                cv[name]["t"].append(tt)
                cv[name]["err"].append(err)
            corr_all.append(corr)
            labels_all.append(labels)
            offsets.append(offsets[-1] + N_POINTS)
            shares.append(share)
            rs.append(r)
            ts.append(t)
    out["corr"] = np.concatenate(corr_all)
    out["is_inlier"] = np.concatenate(labels_all)
    out["offsets"] = np.array(offsets, np.int64)
    out["outlier_share"] = np.array(shares)
    out["R_gt"] = np.stack(rs)
    out["t_gt"] = np.stack(ts)
    summary = {}
    for name in OPENCV_METHODS:
        out[f"{name}_R"] = np.stack(cv[name]["r"])
        out[f"{name}_t"] = np.stack(cv[name]["t"])
        err = np.degrees(np.array(cv[name]["err"]))
        out[f"{name}_err_deg"] = err
        worst = err.max(axis=1)
        summary[name] = {
            f"{s:.1f}": float(np.mean(worst[np.array(shares) == s] < 1.0))
            for s in OUTLIER_SHARES
        }
        summary[name]["all"] = float(np.mean(worst < 1.0))

    args.out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out / "cases.npz", **out)
    manifest = {
        "made_by": "convert/make_robust_cases.py",
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "seed": SEED,
        "convention": "X2 = R X1 + t; x2^T E x1 = 0; rows (x1, y1, x2, y2), camera-normalised",
        "focal_px": FOCAL,
        "noise_px": NOISE_PX,
        "threshold": THRESHOLD,
        "points_per_case": N_POINTS,
        "outlier_shares": list(OUTLIER_SHARES),
        "cases_per_share": CASES_PER_SHARE,
        "minimal_cases": MINIMAL_CASES,
        "opencv_share_within_1_degree": summary,
    }
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
