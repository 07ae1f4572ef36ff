"""The rendered pair: a fresh render equals the committed files, and OpenCV recovers
the stored pose from the images alone (so the pair and its ground truth agree)."""

import json
import pathlib

import cv2
import numpy as np
import pytest

from gctnet_tools.fixtures import rendered_pair

DATA = pathlib.Path(__file__).resolve().parents[2] / "testdata" / "rendered"


@pytest.fixture(scope="module")
def bundled():
    return {
        "left": cv2.imread(str(DATA / "left.png"), cv2.IMREAD_UNCHANGED),
        "right": cv2.imread(str(DATA / "right.png"), cv2.IMREAD_UNCHANGED),
        "k": np.load(DATA / "K1K2.npy"),
        "gt": json.loads((DATA / "gt.json").read_text()),
    }


def test_fresh_render_is_identical(bundled):
    data = rendered_pair.build()
    np.testing.assert_array_equal(data["left"], bundled["left"])
    np.testing.assert_array_equal(data["right"], bundled["right"])
    np.testing.assert_array_equal(data["K1K2"], bundled["k"])
    np.testing.assert_allclose(data["meta"]["R"], bundled["gt"]["R"], atol=1e-15)
    np.testing.assert_allclose(data["meta"]["t"], bundled["gt"]["t"], atol=1e-15)


def test_stored_pose_is_a_rotation_and_unit_translation(bundled):
    r = np.array(bundled["gt"]["R"])
    t = np.array(bundled["gt"]["t"])
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    assert np.linalg.norm(t) == pytest.approx(1.0, abs=1e-12)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def test_opencv_recovers_the_stored_pose(bundled):
    cv2.setNumThreads(1)
    sift = cv2.SIFT_create()
    k1, d1 = sift.detectAndCompute(bundled["left"], None)
    k2, d2 = sift.detectAndCompute(bundled["right"], None)
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in matches if m.distance < 0.8 * n.distance]
    p1 = np.array([k1[m.queryIdx].pt for m in good])
    p2 = np.array([k2[m.trainIdx].pt for m in good])
    k = bundled["k"][0]
    e, mask = cv2.findEssentialMat(p1, p2, k, cv2.RANSAC, 0.999, 1.0)
    _, r, t, _ = cv2.recoverPose(e, p1, p2, k, mask=mask)
    r_gt = np.array(bundled["gt"]["R"])
    t_gt = np.array(bundled["gt"]["t"])
    rot_err = np.degrees(
        np.arccos(np.clip((np.trace(r @ r_gt.T) - 1.0) / 2.0, -1.0, 1.0))
    )
    assert rot_err < 1.0
    assert angle_deg(t.ravel(), t_gt) < 3.0
