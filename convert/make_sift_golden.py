"""Writes testdata/chessboard/sift_left.npz: OpenCV's SIFT keypoints and descriptors on
testdata/chessboard/left.png, the golden that tests/sift.rs holds the crate's SIFT to.

Made with OpenCV 5.1.0 (opencv-python, cv2.__version__ is checked below) on one thread:
`cv2.SIFT_create(nfeatures=2000, contrastThreshold=1e-5).detectAndCompute(image)`,
the detector options of `MatchOptions::default()` and of the authors' SIFT dump (the
contrast threshold so low that `nfeatures` decides), other options at OpenCV's defaults
(3 layers per octave, edge threshold 10, sigma 1.6, the image doubled first).

The keypoints are sorted by (-response, x, y) and cut to 2000, as `matching::detect`
orders its own. Arrays:
* `keypoints`, float32 [N, 6]: x, y (pixels), size (diameter, pixels), angle (degrees),
  response, octave (OpenCV's, -1 for the doubled image; the `KeyPoint.octave` low byte).
* `descriptors`, uint8 [N, 128]: OpenCV's descriptors (integers in 0..=255).

Run:  .venv/bin/python convert/make_sift_golden.py [--out testdata/chessboard/sift_left.npz]
The output is deterministic for the same OpenCV build.
"""

import argparse
import pathlib
import sys

import cv2
import numpy as np

REPO = pathlib.Path(__file__).resolve().parent.parent
OPENCV_VERSION = "5.1.0"
N_KEYPOINTS = 2000


def golden(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cv2.setNumThreads(1)
    sift = cv2.SIFT_create(nfeatures=N_KEYPOINTS, contrastThreshold=1e-5)
    kps, desc = sift.detectAndCompute(image, None)
    order = sorted(
        range(len(kps)), key=lambda i: (-kps[i].response, kps[i].pt[0], kps[i].pt[1])
    )[:N_KEYPOINTS]

    def octave(k) -> int:
        o = k.octave & 255
        return o - 256 if o >= 128 else o

    rows = [
        [*kps[i].pt, kps[i].size, kps[i].angle, kps[i].response, octave(kps[i])]
        for i in order
    ]
    keypoints = np.array(rows, dtype=np.float32)
    descriptors = np.rint(desc[order]).astype(np.uint8)
    return keypoints, descriptors


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=pathlib.Path, default=REPO / "testdata/chessboard/sift_left.npz"
    )
    args = parser.parse_args()
    if cv2.__version__ != OPENCV_VERSION:
        print(
            f"OpenCV {cv2.__version__}, the golden was made with {OPENCV_VERSION}",
            file=sys.stderr,
        )
        return 1
    image = cv2.imread(str(REPO / "testdata/chessboard/left.png"), cv2.IMREAD_UNCHANGED)
    if image.ndim != 2:
        raise RuntimeError("testdata/chessboard/left.png should be a grey image")
    keypoints, descriptors = golden(image)
    np.savez_compressed(args.out, keypoints=keypoints, descriptors=descriptors)
    print(f"{args.out}: {len(keypoints)} keypoints")
    return 0


if __name__ == "__main__":
    sys.exit(main())
