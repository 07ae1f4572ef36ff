"""OpenCV truth for the geometry module (docs/architecture.md, "Geometry").

Seeded synthetic two-view scenes -> testdata/geometry/cases.npz + manifest.json:
the correspondences, the E handed to cv2.recoverPose, OpenCV's outputs for three
call forms, the ground-truth pose, the reference pose errors and mAP@5/10/20.

    .venv/bin/python convert/make_geometry_cases.py [--out testdata/geometry]

Call forms per case (identity intrinsics, default distanceThresh 50):
  all   cv2.recoverPose(E, x1, x2)                     on every correspondence
  mask  cv2.recoverPose(E, x1, x2, eye(3), mask=m_in)  with an input mask
  eval  the authors' eval_nondecompose: ed from E, keep ed <= sorted(ed)[max(1, N//10)],
        cv2.recoverPose(E, x1[sel], x2[sel]) if at least 5 are kept, else a failure

Arrays are packed: per-point arrays are concatenated over cases, `offsets[i]:offsets[i+1]`
is case i. The reference metrics (quaternion pose error, mAP via the authors' cumulative
histogram) are defined here and checked in convert/tests/test_geometry_cases.py.
"""

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np

SEED = 20240004
EPS = 1e-15
DIST = 50.0

# name, number of pairs, scene parameters (see make_scene)
CATEGORIES = [
    (
        "general",
        140,
        dict(rot=(2, 30), depth=(3, 10), noise=(0, 1e-3, 3e-3), out=(0, 0.2, 0.5)),
    ),
    (
        "large_rotation",
        40,
        dict(rot=(30, 60), depth=(3, 10), noise=(1e-3,), out=(0, 0.3)),
    ),
    (
        "small_baseline",
        50,
        dict(rot=(1, 10), depth=(15, 45), noise=(0, 5e-4, 1e-3), out=(0, 0.2)),
    ),
    ("far_points", 30, dict(rot=(1, 10), depth=(30, 90), noise=(5e-4,), out=(0, 0.2))),
    (
        "near_planar",
        50,
        dict(rot=(2, 20), depth=(3, 10), noise=(0, 1e-3), out=(0, 0.3), planar=True),
    ),
    (
        "forward_motion",
        50,
        dict(rot=(0.5, 5), depth=(3, 12), noise=(0, 1e-3), out=(0, 0.2), forward=True),
    ),
    ("noise_free", 20, dict(rot=(2, 30), depth=(3, 10), noise=(0,), out=(0,))),
]
E_SOURCES = ("ransac", "gt_perturbed", "eight_point")


def rotation(axis, angle):
    """Rodrigues rotation matrix for a unit axis and an angle in radians."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array(
        [[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]
    )
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def symmetric_epipolar_distance(corr, e):
    """docs/architecture.md, "Geometry", with its 1e-15 terms."""
    x1 = np.c_[corr[:, :2], np.ones(len(corr))]
    x2 = np.c_[corr[:, 2:], np.ones(len(corr))]
    l2 = x1 @ e.T  # rows: E x1
    l1 = x2 @ e  # rows: E^T x2
    r = np.sum(x2 * l2, axis=1)
    return r**2 * (
        1.0 / (l2[:, 0] ** 2 + l2[:, 1] ** 2 + 1e-15)
        + 1.0 / (l1[:, 0] ** 2 + l1[:, 1] ** 2 + 1e-15)
    )


def weighted_eight_point(corr, w):
    """docs/architecture.md, "Geometry": smallest eigenvector of A = sum w row^T row (float64)."""
    x1, y1, x2, y2 = corr.T
    rows = np.stack(
        [x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, np.ones_like(x1)], 1
    )
    a = (rows * w[:, None]).T @ rows
    _, vec = np.linalg.eigh(a)
    e = vec[:, 0].reshape(3, 3)
    return e / np.linalg.norm(e)


def dot(a, b):
    """Left-to-right sum of products, the operation order the Rust side uses: near the
    eps floor the errors amplify rounding in the dot product by ~1/sqrt(loss), so both
    sides must round identically for 1e-9 agreement."""
    s = 0.0
    for x, y in zip(a, b):
        s += float(x) * float(y)
    return s


def quaternion_from_matrix(r):
    """Shepperd's method, (w, x, y, z), normalised as q / (|q| + eps)."""
    m00, m11, m22 = r[0, 0], r[1, 1], r[2, 2]
    tr = m00 + m11 + m22
    if tr >= m00 and tr >= m11 and tr >= m22:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [
            0.25 * s,
            (r[2, 1] - r[1, 2]) / s,
            (r[0, 2] - r[2, 0]) / s,
            (r[1, 0] - r[0, 1]) / s,
        ]
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = [
            (r[2, 1] - r[1, 2]) / s,
            0.25 * s,
            (r[0, 1] + r[1, 0]) / s,
            (r[0, 2] + r[2, 0]) / s,
        ]
    elif m11 >= m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = [
            (r[0, 2] - r[2, 0]) / s,
            (r[0, 1] + r[1, 0]) / s,
            0.25 * s,
            (r[1, 2] + r[2, 1]) / s,
        ]
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = [
            (r[1, 0] - r[0, 1]) / s,
            (r[0, 2] + r[2, 0]) / s,
            (r[1, 2] + r[2, 1]) / s,
            0.25 * s,
        ]
    n = math.sqrt(dot(q, q)) + EPS
    return [v / n for v in q]


def pose_error(r, t, r_gt, t_gt):
    """(err_q, err_t) in radians, the formulas of docs/architecture.md (the authors' evaluate_R_t)."""
    q, q_gt = quaternion_from_matrix(r), quaternion_from_matrix(r_gt)
    dq = dot(q, q_gt)
    loss_q = max(EPS, 1.0 - dq * dq)
    err_q = math.acos(1.0 - 2.0 * loss_q)
    t, t_gt = np.ravel(t), np.ravel(t_gt)
    nt, nt_gt = math.sqrt(dot(t, t)) + EPS, math.sqrt(dot(t_gt, t_gt)) + EPS
    dt = dot([v / nt for v in t], [v / nt_gt for v in t_gt])
    loss_t = max(EPS, 1.0 - dt * dt)
    err_t = math.acos(math.sqrt(1.0 - loss_t))
    return err_q, err_t


def map_at(errors, max_degrees):
    """The authors' mAP: cumulative histogram of max(err_q, err_t) in degrees over
    bins [0, 5), [5, 10), ..., then the mean of the first max_degrees/5 entries."""
    errors = np.asarray(errors, float).reshape(-1, 2)
    deg = np.maximum(errors[:, 0] * 180.0 / np.pi, errors[:, 1] * 180.0 / np.pi)
    ths = np.arange(7) * 5
    hist, _ = np.histogram(deg, ths)
    acc = np.cumsum(hist.astype(float) / len(deg))
    return float(np.mean(acc[: max_degrees // 5]))


def make_scene(rng, p):
    """One pair: camera-normalised correspondences, inlier labels, GT (R, t), unit t."""
    n = int(rng.integers(60, 201))
    angle = math.radians(rng.uniform(*p["rot"]))
    r = rotation(rng.normal(size=3), angle)
    if p.get("forward"):
        t = np.array([0.0, 0.0, 1.0]) + rng.normal(scale=0.05, size=3)
    else:
        t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    zmin, zmax = p["depth"]
    pts = []
    while len(pts) < n:
        if p.get("planar"):
            # Plane z = z0 + a x + b y, thickness 1e-3 of the depth.
            z0 = rng.uniform(zmin, zmax)
            a, b = rng.uniform(-0.3, 0.3, 2)
            u, v = rng.uniform(-0.6, 0.6, 2)
            z = z0 / (1 - a * u - b * v) * (1 + rng.normal(scale=1e-3))
        else:
            u, v = rng.uniform(-0.6, 0.6, 2)
            z = rng.uniform(zmin, zmax)
        x = np.array([u * z, v * z, z])
        y = r @ x + t
        if y[2] > 0.1 and abs(y[0] / y[2]) < 1.0 and abs(y[1] / y[2]) < 1.0:
            pts.append(np.r_[x[:2] / x[2], y[:2] / y[2]])
    corr = np.array(pts)
    noise = float(rng.choice(p["noise"]))
    corr = corr + rng.normal(scale=noise, size=corr.shape) if noise > 0 else corr
    share = float(rng.choice(p["out"]))
    label = np.ones(n, bool)
    n_out = int(round(share * n))
    if n_out:
        idx = rng.choice(n, n_out, replace=False)
        corr[idx, 2:] = rng.uniform(-0.8, 0.8, (n_out, 2))
        label[idx] = False
    return corr, label, r, t, noise, share


def essential_for(rng, source, corr, label, r, t):
    """The E given to recoverPose, and the input mask for the `mask` call form."""
    e_gt = skew(t) @ r
    e_gt /= np.linalg.norm(e_gt)
    if source == "ransac":
        e, m = cv2.findEssentialMat(
            corr[:, :2],
            corr[:, 2:],
            np.eye(3),
            method=cv2.RANSAC,
            prob=0.999,
            threshold=1e-3,
        )
        if e is not None and e.shape[0] >= 3:
            return e[:3].copy(), m.ravel().astype(bool)
        source = "gt_perturbed"
    if source == "eight_point":
        e = weighted_eight_point(corr, label.astype(float))
    else:
        sigma = float(rng.choice([0.0, 1e-3, 1e-2]))
        e = e_gt + rng.normal(scale=sigma, size=(3, 3))
    return e, rng.random(len(corr)) < 0.8


def recover(e, corr, mask=None):
    if mask is None:
        good, r, t, m = cv2.recoverPose(e, corr[:, :2].copy(), corr[:, 2:].copy())
    else:
        good, r, t, m = cv2.recoverPose(
            e,
            corr[:, :2].copy(),
            corr[:, 2:].copy(),
            np.eye(3),
            mask=mask.astype(np.uint8)[:, None],
        )
    return int(good), r, t.ravel(), m.ravel() > 0


def evaluation_selection(corr, e):
    """The authors' eval_nondecompose with scores = -ed: keep -ed >= sort(-ed)[::-1][k]."""
    ed = symmetric_epipolar_distance(corr, e)
    scores = -ed
    k = max(1, len(scores) // 10)
    th = np.sort(scores)[::-1][k]
    return scores >= th, ed


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--out",
        default=str(Path(__file__).resolve().parent.parent / "testdata/geometry"),
    )
    args = ap.parse_args()
    rng = np.random.default_rng(SEED)
    cols = {
        k: []
        for k in [
            "corr",
            "ed",
            "label",
            "mask_in",
            "mask_all",
            "mask_mask",
            "sel",
            "mask_eval",
        ]
    }
    per = {
        k: []
        for k in [
            "category",
            "source",
            "noise",
            "outlier_share",
            "e",
            "r_gt",
            "t_gt",
            "r_all",
            "t_all",
            "good_all",
            "r_mask",
            "t_mask",
            "good_mask",
            "eval_ok",
            "r_eval",
            "t_eval",
            "good_eval",
            "err",
            "cv_r1",
            "cv_r2",
            "cv_t",
        ]
    }
    offsets = [0]
    for ci, (name, count, params) in enumerate(CATEGORIES):
        for j in range(count):
            source = E_SOURCES[j % len(E_SOURCES)]
            corr, label, r, t, noise, share = make_scene(rng, params)
            e, m_in = essential_for(rng, source, corr, label, r, t)
            good_a, r_a, t_a, mask_a = recover(e, corr)
            good_b, r_b, t_b, mask_b = recover(e, corr, m_in)
            sel, ed = evaluation_selection(corr, e)
            mask_c = np.zeros(len(corr), bool)
            if sel.sum() >= 5:
                good_c, r_c, t_c, m_c = recover(e, corr[sel])
                mask_c[np.flatnonzero(sel)] = m_c
                err = pose_error(r_c, t_c, r, t)
                ok = True
            else:
                good_c, r_c, t_c = 0, np.full((3, 3), np.nan), np.full(3, np.nan)
                err = (math.pi, math.pi / 2)
                ok = False
            r1, r2, tt = cv2.decomposeEssentialMat(e)
            for k, v in zip(cols, [corr, ed, label, m_in, mask_a, mask_b, sel, mask_c]):
                cols[k].append(v)
            vals = [
                ci,
                E_SOURCES.index(source),
                noise,
                share,
                e,
                r,
                t,
                r_a,
                t_a,
                good_a,
                r_b,
                t_b,
                good_b,
                ok,
                r_c,
                t_c,
                good_c,
                err,
                r1,
                r2,
                tt.ravel(),
            ]
            for k, v in zip(per, vals):
                per[k].append(v)
            offsets.append(offsets[-1] + len(corr))

    arrays = {"offsets": np.array(offsets, np.int64)}
    arrays["corr"] = np.concatenate(cols["corr"]).astype(np.float64)
    arrays["ed"] = np.concatenate(cols["ed"]).astype(np.float64)
    for k in ["label", "mask_in", "mask_all", "mask_mask", "sel", "mask_eval"]:
        arrays[k] = np.concatenate(cols[k]).astype(np.uint8)
    for k, v in per.items():
        dtype = (
            np.int64
            if k
            in ("category", "source", "good_all", "good_mask", "good_eval", "eval_ok")
            else np.float64
        )
        arrays[k] = np.array(v, dtype=dtype)
    errs = arrays["err"]
    arrays["map"] = np.array([map_at(errs, d) for d in (5, 10, 20)])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "cases.npz", **arrays)
    manifest = {
        "made_by": "convert/make_geometry_cases.py (seeded, deterministic)",
        "seed": SEED,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "pairs": len(offsets) - 1,
        "points": int(offsets[-1]),
        "categories": [c[0] for c in CATEGORIES],
        "e_sources": list(E_SOURCES),
        "map_5_10_20": arrays["map"].tolist(),
        "layout": "per-point arrays concatenated over cases, case i = offsets[i]:offsets[i+1]; "
        "matrices row-major; masks uint8; r_eval/t_eval NaN where eval_ok = 0",
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(json.dumps(manifest, indent=2))


if __name__ == "__main__":
    main()
