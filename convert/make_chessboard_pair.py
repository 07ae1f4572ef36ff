"""A second real image pair for `gct-infer match`: one of OpenCV's stereo chessboard pairs,
undistorted with the rig's calibration, with its intrinsics and ground-truth pose.

The images are OpenCV's stereo calibration samples `leftNN.jpg` / `rightNN.jpg` (640 x 480,
grey), as Debian's `opencv-doc` package ships them (see testdata/stereo_pairs/README.md
for origin and licence). `gct-infer match` models a pinhole camera, so each image is
undistorted here with its camera's calibrated `K` and distortion coefficients
(`cv2.undistort`, the output keeping the same `K`); the calibration is the one
`convert/make_stereo_pairs.py` computed from all 13 pairs and recorded in
testdata/stereo_pairs/calibration.json. The ground-truth pose is the rig's: `R`, `t = T /
|T|` with `X2 = R X1 + t`.

Writes to OUT: `left.png`, `right.png` (lossless, grey), `K1K2.npy` ([2, 3, 3] float64,
the file `gct-infer match --intrinsics` reads) and `gt.json` (source, `R`, `t`, `K1`,
`K2`, image size).

Run:  .venv/bin/python convert/make_chessboard_pair.py [--pair 1] [--images DIR]
          [--out testdata/chessboard]
"""

from __future__ import annotations

import argparse
import json
import pathlib

import cv2
import numpy as np

REPO = pathlib.Path(__file__).resolve().parent.parent
DEFAULT_IMAGES = pathlib.Path("/usr/share/doc/opencv-doc/examples/data")
CALIBRATION = REPO / "testdata" / "stereo_pairs" / "calibration.json"


def undistorted(path: pathlib.Path, k: np.ndarray, dist: np.ndarray) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SystemExit(f"{path}: cannot read (apt-get install opencv-doc?)")
    return cv2.undistort(img, k, dist, None, k)


def make(pair: int, images: pathlib.Path, out: pathlib.Path) -> dict:
    cal = json.loads(CALIBRATION.read_text())["calibration"]
    k1, k2 = np.array(cal["K1"]), np.array(cal["K2"])
    d1, d2 = np.array(cal["D1"]), np.array(cal["D2"])
    r = np.array(cal["R"], dtype=np.float64)
    t = np.array(cal["T"], dtype=np.float64).reshape(3)
    t = t / np.linalg.norm(t)
    left = undistorted(images / f"left{pair:02d}.jpg", k1, d1)
    right = undistorted(images / f"right{pair:02d}.jpg", k2, d2)
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "left.png"), left)
    cv2.imwrite(str(out / "right.png"), right)
    np.save(out / "K1K2.npy", np.stack([k1, k2]).astype(np.float64))
    gt = {
        "source": f"OpenCV stereo calibration sample left{pair:02d}.jpg / "
        f"right{pair:02d}.jpg (Debian opencv-doc), undistorted with the rig's "
        f"calibration, OpenCV {cv2.__version__}",
        "made_by": "convert/make_chessboard_pair.py",
        "pair": pair,
        "image_size_wh": [int(left.shape[1]), int(left.shape[0])],
        "K1": k1.tolist(),
        "K2": k2.tolist(),
        "R": r.tolist(),
        "t": t.tolist(),
    }
    (out / "gt.json").write_text(json.dumps(gt, indent=2) + "\n")
    return gt


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pair", type=int, default=1)
    p.add_argument("--images", type=pathlib.Path, default=DEFAULT_IMAGES)
    p.add_argument("--out", type=pathlib.Path, default=REPO / "testdata" / "chessboard")
    args = p.parse_args(argv)
    make(args.pair, args.images, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
