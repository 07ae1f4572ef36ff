"""The bundled chessboard pair: files agree with the rig's calibration, the chessboard's
own corners satisfy the ground-truth epipolar geometry, and a rebuild is byte-identical.
"""

import json
import pathlib

import cv2
import numpy as np
import pytest

from gctnet_tools import REPO
from gctnet_tools.fixtures import chessboard_pair

DATA = REPO / "testdata" / "chessboard"


def gt():
    return json.loads((DATA / "gt.json").read_text())


def test_files_agree_with_the_calibration():
    cal = json.loads(chessboard_pair.CALIBRATION.read_text())["calibration"]
    g = gt()
    k = np.load(DATA / "K1K2.npy")
    assert k.shape == (2, 3, 3) and k.dtype == np.float64
    np.testing.assert_array_equal(k[0], np.array(cal["K1"]))
    np.testing.assert_array_equal(k[1], np.array(cal["K2"]))
    np.testing.assert_array_equal(np.array(g["R"]), np.array(cal["R"]))
    t = np.array(cal["T"]).reshape(3)
    np.testing.assert_allclose(
        np.array(g["t"]), t / np.linalg.norm(t), rtol=0, atol=1e-15
    )
    for name in ("left.png", "right.png"):
        img = cv2.imread(str(DATA / name), cv2.IMREAD_UNCHANGED)
        assert img.shape == (480, 640) and img.dtype == np.uint8


def test_chessboard_corners_follow_the_ground_truth_pose():
    """Independent of the calibration's own residuals: the 54 inner corners, detected
    afresh in the undistorted images, lie on each other's epipolar lines of E = [t]x R
    to within a pixel."""
    g = gt()
    k = np.load(DATA / "K1K2.npy")
    pts = []
    for side, name in enumerate(("left.png", "right.png")):
        img = cv2.imread(str(DATA / name), cv2.IMREAD_GRAYSCALE)
        found, corners = cv2.findChessboardCorners(img, (9, 6))
        assert found, name
        corners = cv2.cornerSubPix(
            img,
            corners,
            (11, 11),
            (-1, -1),
            (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01),
        ).reshape(-1, 2)
        homog = np.concatenate([corners, np.ones((len(corners), 1))], axis=1)
        pts.append((np.linalg.inv(k[side]) @ homog.T).T)
    r, t = np.array(g["R"]), np.array(g["t"])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    e = tx @ r
    # Distance of each right corner to its epipolar line, in right-image pixels.
    lines = (e @ pts[0].T).T
    dist = np.abs(np.sum(lines * pts[1], axis=1)) / np.hypot(lines[:, 0], lines[:, 1])
    px = dist * k[1][0, 0]
    assert np.median(px) < 0.5 and px.max() < 1.5, (np.median(px), px.max())


@pytest.mark.skipif(
    not (chessboard_pair.DEFAULT_IMAGES / "left01.jpg").exists(),
    reason="OpenCV's sample images are not installed (apt-get install opencv-doc)",
)
def test_rebuild_is_byte_identical(tmp_path):
    chessboard_pair.make(gt()["pair"], chessboard_pair.DEFAULT_IMAGES, tmp_path)
    for name in ("left.png", "right.png", "K1K2.npy", "gt.json"):
        assert (tmp_path / name).read_bytes() == (DATA / name).read_bytes(), name
