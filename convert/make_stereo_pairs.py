"""Build the bundled real evaluation set: OpenCV's stereo chessboard pairs and Motorcycle.

Sources, both shipped by packages of the reachable registries, nothing downloaded at
run time:

* OpenCV's stereo calibration sample images `left01.jpg` .. `left14.jpg` and
  `right01.jpg` .. `right14.jpg` (13 pairs, no `*10`), 640 x 480, one fixed stereo rig
  and a 9 x 6 inner-corner chessboard moved in front of it. Debian ships them in the
  `opencv-doc` package (`apt-get install opencv-doc`, files under
  /usr/share/doc/opencv-doc/examples/data); they are OpenCV's `samples/data`.
* Middlebury 2014 Motorcycle from scikit-image, as `convert/make_motorcycle.py` bundles
  it in testdata/motorcycle/ (its matches, labels and pose are reused unchanged).

Ground truth of the chessboard pairs: the rig is calibrated from the chessboard corners
of all 13 pairs, as OpenCV's `stereo_calib` sample does (per-camera `calibrateCamera`,
then `stereoCalibrate` with the intrinsics fixed). Its `R`, `T` map left-camera
coordinates to right-camera ones, `X2 = R X1 + T`, the project's convention; `t` is
`T / |T|`. All 13 pairs share that pose (one rig), each with its own scene.

Putative matches as the authors' data pipeline makes them (the same code as
Motorcycle): 2000 strongest SIFT keypoints per image, each left keypoint's nearest
neighbour in the right image, no ratio test. Keypoints are undistorted and normalised
with the calibrated intrinsics and distortion (`cv2.undistortPoints`).

Labels: the authors' rule, GT symmetric epipolar distance < 1e-4 (docs/architecture.md,
"Symmetric epipolar distance") to `E = [t]x R`; `ys` holds that distance per match.

Each pair is one `.npz` with `xs [N, 4]` float64 (x1, y1, x2, y2), `R [3, 3]`, `t [3]`,
`labels [N]` bool and `ys [N]` float64, the directory format `gct-infer eval` reads.

Run:  .venv/bin/python convert/make_stereo_pairs.py [--images DIR] [--out testdata/stereo_pairs]
Deterministic for a given OpenCV build (single-threaded, stable sorts).
"""

from __future__ import annotations

import argparse
import json
import pathlib

import cv2
import numpy as np

import make_motorcycle

REPO = pathlib.Path(__file__).resolve().parent.parent
DEFAULT_IMAGES = pathlib.Path("/usr/share/doc/opencv-doc/examples/data")
PAIR_IDS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14)
BOARD = (9, 6)  # inner corners, as in OpenCV's stereo_calib sample
EPI_THRESHOLD = make_motorcycle.EPI_THRESHOLD


def load_images(images: pathlib.Path) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for i in PAIR_IDS:
        pair = []
        for side in ("left", "right"):
            path = images / f"{side}{i:02d}.jpg"
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise SystemExit(
                    f"make_stereo_pairs: cannot read {path} (install Debian's opencv-doc or pass --images)"
                )
            pair.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        out.append(tuple(pair))
    return out


def chessboard_corners(rgb: np.ndarray) -> np.ndarray | None:
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCorners(
        grey, BOARD, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not found:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    return cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), crit)


def calibrate(pairs) -> dict:
    """Stereo calibration of the rig from the chessboards seen in both images."""
    board = np.zeros((BOARD[0] * BOARD[1], 3), np.float32)
    board[:, :2] = np.mgrid[0 : BOARD[0], 0 : BOARD[1]].T.reshape(-1, 2)
    obj, left, right = [], [], []
    for l_img, r_img in pairs:
        cl, cr = chessboard_corners(l_img), chessboard_corners(r_img)
        if cl is not None and cr is not None:
            obj.append(board)
            left.append(cl)
            right.append(cr)
    size = (pairs[0][0].shape[1], pairs[0][0].shape[0])
    rms1, k1, d1, _, _ = cv2.calibrateCamera(obj, left, size, None, None)
    rms2, k2, d2, _, _ = cv2.calibrateCamera(obj, right, size, None, None)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    rms, k1, d1, k2, d2, r, t, _, _ = cv2.stereoCalibrate(
        obj,
        left,
        right,
        k1,
        d1,
        k2,
        d2,
        size,
        flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=crit,
    )
    return {
        "boards_used": len(obj),
        "rms_left_px": float(rms1),
        "rms_right_px": float(rms2),
        "rms_stereo_px": float(rms),
        "K1": k1,
        "D1": d1.ravel(),
        "K2": k2,
        "D2": d2.ravel(),
        "R": r,
        "T": t.ravel(),
    }


def undistort(px: np.ndarray, k: np.ndarray, d: np.ndarray) -> np.ndarray:
    return cv2.undistortPoints(px.reshape(-1, 1, 2), k, d).reshape(-1, 2)


def chessboard_pairs(images: pathlib.Path) -> tuple[list[dict], dict]:
    pairs = load_images(images)
    cal = calibrate(pairs)
    r = cal["R"].astype(np.float64)
    t = cal["T"] / np.linalg.norm(cal["T"])
    e = make_motorcycle.essential(r, t)
    out = []
    for i, (l_img, r_img) in zip(PAIR_IDS, pairs):
        px = make_motorcycle.sift_matches(l_img, r_img)
        xs = np.concatenate(
            [
                undistort(px[:, :2], cal["K1"], cal["D1"]),
                undistort(px[:, 2:], cal["K2"], cal["D2"]),
            ],
            axis=1,
        )
        ys = make_motorcycle.symmetric_epipolar_distance(xs, e)
        out.append(
            {
                "name": f"chessboard_{i:02d}",
                "xs": xs,
                "R": r,
                "t": t,
                "labels": ys < EPI_THRESHOLD,
                "ys": ys,
            }
        )
    return out, cal


def motorcycle_pair(path: pathlib.Path = REPO / "testdata" / "motorcycle") -> dict:
    gt = json.loads((path / "gt.json").read_text())
    xs = np.load(path / "pairs.npy")
    r = np.array(gt["R"], dtype=np.float64)
    t = np.array(gt["t"], dtype=np.float64)
    ys = make_motorcycle.symmetric_epipolar_distance(
        xs, make_motorcycle.essential(r, t)
    )
    return {
        "name": "motorcycle",
        "xs": xs,
        "R": r,
        "t": t,
        "labels": np.load(path / "labels.npy"),
        "ys": ys,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=pathlib.Path, default=DEFAULT_IMAGES)
    parser.add_argument(
        "--out", type=pathlib.Path, default=REPO / "testdata" / "stereo_pairs"
    )
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    pairs, cal = chessboard_pairs(args.images)
    pairs.append(motorcycle_pair())
    args.out.mkdir(parents=True, exist_ok=True)
    summary = []
    for p in pairs:
        np.savez_compressed(
            args.out / f"{p['name']}.npz",
            xs=p["xs"].astype(np.float64),
            R=p["R"].astype(np.float64),
            t=p["t"].astype(np.float64),
            labels=p["labels"].astype(bool),
            ys=p["ys"].astype(np.float64),
        )
        summary.append(
            {
                "pair": p["name"],
                "n": int(len(p["xs"])),
                "n_inliers": int(p["labels"].sum()),
            }
        )
    meta = {
        "made_by": "convert/make_stereo_pairs.py",
        "opencv": cv2.__version__,
        "calibration": {
            k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in cal.items()
        },
        "pairs": summary,
    }
    (args.out / "calibration.json").write_text(json.dumps(meta, indent=2) + "\n")
    for s in summary:
        print(f"{s['pair']}: N={s['n']} inliers={s['n_inliers']}")
    print(
        f"calibration: {cal['boards_used']} boards, RMS left {cal['rms_left_px']:.3f} px, "
        f"right {cal['rms_right_px']:.3f} px, stereo {cal['rms_stereo_px']:.3f} px"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
