"""The bundled Motorcycle pair: files agree with each other, with a fresh build,
and with geometry recovered independently by OpenCV from the labelled inliers."""

import json
import pathlib

import cv2
import numpy as np
import pytest
import skimage.data

from gctnet_tools.fixtures import motorcycle

DATA = pathlib.Path(__file__).resolve().parents[2] / "testdata" / "motorcycle"


@pytest.fixture(scope="module")
def bundled():
    return {
        "pairs": np.load(DATA / "pairs.npy"),
        "pairs_px": np.load(DATA / "pairs_px.npy"),
        "k": np.load(DATA / "K1K2.npy"),
        "labels": np.load(DATA / "labels.npy"),
        "gt": json.loads((DATA / "gt.json").read_text()),
    }


def test_shapes_and_dtypes(bundled):
    assert bundled["pairs"].shape == (2000, 4) and bundled["pairs"].dtype == np.float64
    assert bundled["pairs_px"].shape == (2000, 4)
    assert bundled["k"].shape == (2, 3, 3)
    assert bundled["labels"].shape == (2000,) and bundled["labels"].dtype == bool
    assert bundled["gt"]["n_inliers"] == int(bundled["labels"].sum())


def test_normalised_equals_pixels_through_k(bundled):
    k = bundled["k"]
    for side in range(2):
        px = bundled["pairs_px"][:, 2 * side : 2 * side + 2]
        homog = np.concatenate([px, np.ones((len(px), 1))], axis=1)
        norm = homog @ np.linalg.inv(k[side]).T
        np.testing.assert_allclose(
            norm[:, :2], bundled["pairs"][:, 2 * side : 2 * side + 2], atol=1e-12
        )


def test_freshness_build_is_identical(bundled):
    data = motorcycle.build()
    np.testing.assert_array_equal(data["pairs_px"], bundled["pairs_px"])
    np.testing.assert_array_equal(data["labels"], bundled["labels"])
    assert data["meta"] == bundled["gt"]


def test_inliers_give_the_stereo_pose_under_opencv(bundled):
    """OpenCV's 5-point RANSAC on the labelled inliers alone, a solver that knows
    nothing of our labelling, must find the rectified-stereo pose R = I,
    t = (-1, 0, 0); and almost every labelled inlier must be an OpenCV inlier."""
    p = bundled["pairs"][bundled["labels"]]
    e, mask = cv2.findEssentialMat(
        p[:, 0:2], p[:, 2:4], np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=1e-3
    )
    assert e is not None
    _, r, t, _ = cv2.recoverPose(e[:3], p[:, 0:2], p[:, 2:4], np.eye(3))
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    assert angle < 1.0
    assert float(t.ravel() @ np.array([-1.0, 0.0, 0.0])) > np.cos(np.radians(2.0))
    assert mask.ravel().mean() > 0.95


def test_outlier_share_is_real(bundled):
    """Raw nearest-neighbour SIFT matches are mostly wrong; the labels must say so,
    and the labelled outliers must really be off the disparity prediction."""
    share = bundled["labels"].mean()
    assert 0.2 < share < 0.6
    _, _, disp = skimage.data.stereo_motorcycle()
    _, residual, _ = motorcycle.disparity_labels(bundled["pairs_px"], disp)
    assert np.all(residual[~bundled["labels"]] > motorcycle.LABEL_TOL_PX)
