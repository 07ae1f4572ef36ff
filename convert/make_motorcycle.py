"""Build the bundled real test pair: SIFT matches on Middlebury 2014 Motorcycle.

The pair ships inside the scikit-image wheel (`skimage.data.stereo_motorcycle()`,
images down-sampled by 4, calibration in that function's docstring), so nothing is
downloaded. The putative matches follow the authors' data pipeline (OANet/CLNet
dump scripts, which GCT-Net reuses): 2000 SIFT keypoints per image and, for each
keypoint of the left image, its nearest neighbour in descriptor space in the right
image, with no ratio test. A ratio test would discard most outliers before the
network sees them; GCT-Net is meant to receive the raw nearest-neighbour set
(paper, "Implementation details": N = 2000 SIFT correspondences).

Ground truth (rectified stereo, docs/architecture.md, "Geometry" conventions):
* R = I and X2 = X1 + t with t = (-baseline, 0, 0): the right camera sits
  `baseline` along +x of the left one, so x2 = x1 - baseline / Z.
* A match (u1, v1) -> (u2, v2) is an inlier iff the left disparity map has a
  value d at the pixel nearest (u1, v1) and the point it predicts, (u1 - d, v1),
  lies within LABEL_TOL_PX (Euclidean, pixels) of (u2, v2). Such a match also has
  GT symmetric epipolar distance < 1e-4 (the rule used in training); the script
  checks that implication. The epipolar rule alone is far looser here: for
  rectified stereo it only asks |v1 - v2| < ~7 px, so any match on the same
  scanline would count, which is why the disparity rule is the label.

Run:  .venv/bin/python convert/make_motorcycle.py [--out testdata/motorcycle]
The output is deterministic (single-threaded OpenCV, stable sorts).
"""

import argparse
import json
import pathlib

import cv2
import numpy as np
import skimage
import skimage.data

# Calibration of the down-sampled pair, from the docstring of
# skimage.data.stereo_motorcycle (scikit-image 0.26).
FOCAL_PX = 994.978
CX_LEFT = 311.193
CY = 254.877
DOFFS_PX = 31.086  # cx_right - cx_left
BASELINE_M = 0.193001

N_KEYPOINTS = 2000
LABEL_TOL_PX = 2.0
EPI_THRESHOLD = 1e-4


def intrinsics() -> np.ndarray:
    """K1, K2 as a [2, 3, 3] float64 array (same focal and cy, cx offset by doffs)."""
    k1 = np.array([[FOCAL_PX, 0.0, CX_LEFT], [0.0, FOCAL_PX, CY], [0.0, 0.0, 1.0]])
    k2 = k1.copy()
    k2[0, 2] = CX_LEFT + DOFFS_PX
    return np.stack([k1, k2])


def gt_pose() -> tuple[np.ndarray, np.ndarray]:
    """R (3x3) and unit t (3,) with X2 = R X1 + t."""
    return np.eye(3), np.array([-1.0, 0.0, 0.0])


def essential(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    e = tx @ r
    return e / np.linalg.norm(e)


def symmetric_epipolar_distance(pairs: np.ndarray, e: np.ndarray) -> np.ndarray:
    """docs/architecture.md, "Symmetric epipolar distance" for [N, 4] normalised rows."""
    ones = np.ones((pairs.shape[0], 1))
    x1 = np.concatenate([pairs[:, 0:2], ones], axis=1)
    x2 = np.concatenate([pairs[:, 2:4], ones], axis=1)
    ex1 = x1 @ e.T
    etx2 = x2 @ e
    num = np.sum(x2 * ex1, axis=1) ** 2
    return num * (
        1.0 / (ex1[:, 0] ** 2 + ex1[:, 1] ** 2 + 1e-15)
        + 1.0 / (etx2[:, 0] ** 2 + etx2[:, 1] ** 2 + 1e-15)
    )


def strongest(keypoints, descriptors, n):
    """The n keypoints of largest response. SIFT's nfeatures may return a few
    more on ties; a stable sort on (-response, x, y) keeps the choice fixed."""
    order = sorted(
        range(len(keypoints)),
        key=lambda i: (-keypoints[i].response, keypoints[i].pt[0], keypoints[i].pt[1]),
    )[:n]
    pts = np.array([keypoints[i].pt for i in order], dtype=np.float64)
    return pts, descriptors[order]


def sift_matches(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """[N, 4] pixel rows (u1, v1, u2, v2): each left keypoint's nearest neighbour."""
    cv2.setNumThreads(1)
    # contrastThreshold 1e-5 as in the authors' SIFT dump: keep weak corners so
    # that nfeatures, not the contrast test, decides how many there are.
    sift = cv2.SIFT_create(nfeatures=N_KEYPOINTS, contrastThreshold=1e-5)
    gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    k1, d1 = sift.detectAndCompute(gl, None)
    k2, d2 = sift.detectAndCompute(gr, None)
    if len(k1) < N_KEYPOINTS or len(k2) < N_KEYPOINTS:
        raise RuntimeError(
            f"SIFT found {len(k1)} / {len(k2)} keypoints, want {N_KEYPOINTS}"
        )
    p1, d1 = strongest(k1, d1, N_KEYPOINTS)
    p2, d2 = strongest(k2, d2, N_KEYPOINTS)
    # Exact L2 nearest neighbour in float64 (argmin is deterministic, first on ties).
    a = d1.astype(np.float64)
    b = d2.astype(np.float64)
    dist = (a * a).sum(1)[:, None] - 2.0 * a @ b.T + (b * b).sum(1)[None, :]
    nn = np.argmin(dist, axis=1)
    return np.concatenate([p1, p2[nn]], axis=1)


def disparity_labels(pairs_px: np.ndarray, disp: np.ndarray):
    """Inlier iff the left disparity at the nearest pixel predicts the right point
    within LABEL_TOL_PX. Returns (labels, residual_px, has_gt)."""
    h, w = disp.shape
    ui = np.clip(np.rint(pairs_px[:, 0]).astype(np.int64), 0, w - 1)
    vi = np.clip(np.rint(pairs_px[:, 1]).astype(np.int64), 0, h - 1)
    d = disp[vi, ui].astype(np.float64)
    has_gt = np.isfinite(d)
    pred_u = pairs_px[:, 0] - np.where(has_gt, d, 0.0)
    residual = np.hypot(pred_u - pairs_px[:, 2], pairs_px[:, 1] - pairs_px[:, 3])
    residual = np.where(has_gt, residual, np.inf)
    return has_gt & (residual <= LABEL_TOL_PX), residual, has_gt


def normalise(pairs_px: np.ndarray, k: np.ndarray) -> np.ndarray:
    out = np.empty_like(pairs_px)
    for side in range(2):
        kk = k[side]
        out[:, 2 * side] = (pairs_px[:, 2 * side] - kk[0, 2]) / kk[0, 0]
        out[:, 2 * side + 1] = (pairs_px[:, 2 * side + 1] - kk[1, 2]) / kk[1, 1]
    return out


def build() -> dict:
    left, right, disp = skimage.data.stereo_motorcycle()
    pairs_px = sift_matches(left, right)
    k = intrinsics()
    pairs = normalise(pairs_px, k)
    r, t = gt_pose()
    e = essential(r, t)
    ed = symmetric_epipolar_distance(pairs, e)
    labels, residual, has_gt = disparity_labels(pairs_px, disp)
    epi_ok = ed < EPI_THRESHOLD
    if np.any(labels & ~epi_ok):
        raise RuntimeError("a disparity-consistent match fails the GT epipolar test")
    n = len(labels)
    meta = {
        "source": "skimage.data.stereo_motorcycle() (Middlebury 2014 Motorcycle, "
        f"down-sampled by 4), scikit-image {skimage.__version__}, OpenCV {cv2.__version__}",
        "made_by": "convert/make_motorcycle.py",
        "image_size_wh": [int(left.shape[1]), int(left.shape[0])],
        "image_size_wh_right": [int(right.shape[1]), int(right.shape[0])],
        "K1": k[0].tolist(),
        "K2": k[1].tolist(),
        "R": r.tolist(),
        "t": t.tolist(),
        "t_metric_m": (t * BASELINE_M).tolist(),
        "E": e.tolist(),
        "convention": "X2 = R X1 + t; x2^T E x1 = 0; rows (x1, y1, x2, y2), "
        "x1 in the left image",
        "matching": f"SIFT nfeatures={N_KEYPOINTS} contrastThreshold=1e-5 on grey images, "
        "the N strongest by response per image, each left keypoint's L2 nearest "
        "neighbour in the right image, no ratio test, no mutual check",
        "label_rule": "inlier iff the left GT disparity d at the nearest pixel of "
        f"(u1, v1) is finite and |(u1 - d, v1) - (u2, v2)| <= {LABEL_TOL_PX} px; "
        f"every such match also has GT symmetric epipolar distance < {EPI_THRESHOLD}",
        "label_tolerance_px": LABEL_TOL_PX,
        "n": int(n),
        "n_inliers": int(labels.sum()),
        "inlier_share": float(labels.mean()),
        "n_without_gt_disparity": int((~has_gt).sum()),
        "n_epipolar_only_inliers": int(epi_ok.sum()),
        "n_within_1px": int((residual <= 1.0).sum()),
        "n_within_5px": int((residual <= 5.0).sum()),
    }
    return {
        "pairs": pairs,
        "pairs_px": pairs_px,
        "K1K2": k,
        "labels": labels,
        "meta": meta,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_out = (
        pathlib.Path(__file__).resolve().parent.parent / "testdata" / "motorcycle"
    )
    parser.add_argument("--out", type=pathlib.Path, default=default_out)
    args = parser.parse_args()
    data = build()
    args.out.mkdir(parents=True, exist_ok=True)
    np.save(args.out / "pairs.npy", data["pairs"].astype(np.float64))
    np.save(args.out / "pairs_px.npy", data["pairs_px"].astype(np.float64))
    np.save(args.out / "K1K2.npy", data["K1K2"].astype(np.float64))
    np.save(args.out / "labels.npy", data["labels"].astype(bool))
    with open(args.out / "gt.json", "w") as f:
        json.dump(data["meta"], f, indent=2)
        f.write("\n")
    m = data["meta"]
    print(
        f"wrote {args.out}: N={m['n']} inliers={m['n_inliers']} "
        f"({100 * m['inlier_share']:.1f} %), no GT disparity {m['n_without_gt_disparity']}, "
        f"epipolar-only inliers {m['n_epipolar_only_inliers']}"
    )


if __name__ == "__main__":
    main()
