"""The fundamental-matrix baselines (evaluation.fundamental_baselines): pixels from the
pairs' intrinsics, E = K2^T F K1 and its pose, against closed-form geometry; the OpenCV
configurations run everywhere, PoseLib's where it is installed."""

import numpy as np
import pytest

from gctnet_tools import REPO
from gctnet_tools.evaluation import evaluate
from gctnet_tools.evaluation import fundamental_baselines as fb

HELDOUT = REPO / "testdata" / "synthetic_heldout"


@pytest.fixture(scope="module")
def pairs():
    return fb.read_pairs([HELDOUT], 3)


def test_pixels_from_the_intrinsics_give_the_true_pose_through_f(pairs):
    import cv2

    for _, xs, labels, r_gt, t_gt, k1, k2 in pairs:
        px = np.concatenate([fb.pixels(xs[:, :2], k1), fb.pixels(xs[:, 2:], k2)], 1)
        # The pixels are the camera-normalised rows through K: K^-1 [u, v, 1] = x.
        back = np.linalg.solve(k1, np.c_[px[:, :2], np.ones(len(px))].T).T
        assert np.allclose(back[:, :2], xs[:, :2], atol=1e-9)
        # F of the true inliers alone, then E = K2^T F K1: the true pose.
        f, _ = cv2.findFundamentalMat(
            px[labels, :2].copy(), px[labels, 2:].copy(), cv2.FM_8POINT
        )
        e = k2.T @ f @ k1
        pose = evaluate.recover_pose(e / np.linalg.norm(e), xs, labels)
        err_q, err_t = evaluate.pose_errors(*pose, r_gt, t_gt)
        assert err_q < 2.0 and err_t < 5.0, (err_q, err_t)


def test_the_opencv_configurations_report_every_metric(pairs):
    out = fb.baselines(pairs, seeds=2, configs=("opencv-usac-magsac",))
    m = out["methods"]["opencv-usac-magsac"]
    assert out["pairs"] == 3 and m["seeds"] == 2
    assert 0 <= m["map5"] <= 1 and 0 <= m["failures"] <= 3
    assert set(m["std"]) >= {"map5", "median_err_t", "cpu_ms_per_pair"}


def test_pairs_without_intrinsics_are_refused(tmp_path):
    with np.load(HELDOUT / "pair_000.npz") as z:
        np.savez(
            tmp_path / "p.npz", **{k: z[k] for k in z.files if k not in ("K1", "K2")}
        )
    with pytest.raises(SystemExit, match="no K1/K2"):
        fb.read_pairs([tmp_path], None)


def test_poselib_runs_on_the_same_pixels(pairs):
    pytest.importorskip(
        "poselib", reason="poselib is not installed (bench/requirements.txt)"
    )
    m = fb.baselines(pairs[:1], seeds=1, configs=("poselib",))["methods"]["poselib"]
    assert m["failures"] == 0
