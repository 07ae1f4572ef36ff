"""The evaluation data: the committed files equal a fresh build, the HDF5 fixtures have
the two layouts they claim, the bundled real pairs are consistent with their ground
truth, and the metrics module and the OpenCV baselines give closed-form answers."""

import json
import math
import pathlib

import cv2
import h5py
import numpy as np
import pytest

from gctnet_tools.evaluation import evaluate, metrics, opencv_baselines
from gctnet_tools.fixtures import eval_data

TESTDATA = pathlib.Path(__file__).resolve().parents[2] / "testdata"


def test_freshness_build_equals_the_committed_files(tmp_path):
    eval_data.main(["--testdata", str(tmp_path)])
    for name in ("synthetic-default.hdf5", "synthetic-latest.hdf5", "bad-dtype.hdf5"):
        with h5py.File(TESTDATA / "oanet" / name) as a, h5py.File(
            tmp_path / "oanet" / name
        ) as b:
            assert sorted(a) == sorted(b) == sorted(eval_data.OANET_GROUPS)
            for g in a:
                assert sorted(a[g]) == sorted(b[g])
                for k in a[g]:
                    assert a[g][k].dtype == b[g][k].dtype
                    np.testing.assert_array_equal(a[g][k][()], b[g][k][()])
    committed = json.loads((TESTDATA / "eval_metrics" / "cases.json").read_text())
    fresh = json.loads((tmp_path / "eval_metrics" / "cases.json").read_text())
    assert committed == fresh
    for f in sorted((TESTDATA / "synthetic_heldout").glob("*.npz"))[:3]:
        with np.load(f) as a, np.load(tmp_path / "synthetic_heldout" / f.name) as b:
            for k in ("xs", "R", "t", "labels", "K1", "K2"):
                np.testing.assert_array_equal(a[k], b[k])


def superblock_version(path) -> int:
    data = path.read_bytes()
    assert data[:8] == b"\x89HDF\r\n\x1a\n"
    return data[8]


def test_hdf5_layouts_and_oanet_shapes():
    assert superblock_version(TESTDATA / "oanet" / "synthetic-default.hdf5") == 0
    assert superblock_version(TESTDATA / "oanet" / "synthetic-latest.hdf5") >= 2
    with h5py.File(TESTDATA / "oanet" / "synthetic-default.hdf5") as f:
        for i, n in enumerate(eval_data.FIXTURE_SIZES):
            k = str(i)
            assert f["xs"][k].shape == (1, n, 4) and f["xs"][k].dtype == np.float32
            assert f["ys"][k].shape == (n, 1)
            assert f["Rs"][k].shape == (3, 3) and f["ts"][k].shape == (3, 1)
            r = f["Rs"][k][()]
            np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    with h5py.File(TESTDATA / "oanet" / "missing-group.hdf5") as f:
        assert "ys" not in f
    with h5py.File(TESTDATA / "oanet" / "too-few.hdf5") as f:
        assert f["xs"]["1"].shape == (1, eval_data.TOO_FEW, 4)


def test_pose_auc_closed_form():
    # Errors 1 and 2 degrees: the curve (0,0)-(1,.5)-(2,1) then flat to 5: area 4 of 5.
    assert metrics.pose_auc([1.0, 2.0], [5.0]) == [0.8]
    # Both beyond the threshold: nothing recalled.
    assert metrics.pose_auc([7.0, 180.0], [5.0]) == [0.0]
    # One of two at 2.5 under a 5-degree threshold: 0.5 * 2.5 / 2 + 0.5 * 2.5 over 5.
    assert math.isclose(metrics.pose_auc([2.5, 90.0], [5.0])[0], 0.375)


def test_bundled_real_pairs_match_their_ground_truth():
    d = TESTDATA / "stereo_pairs"
    files = sorted(d.glob("*.npz"))
    assert len(files) == 14
    cal = json.loads((d / "calibration.json").read_text())["calibration"]
    assert cal["boards_used"] == 13 and cal["rms_stereo_px"] < 1.0
    for f in files:
        with np.load(f) as z:
            assert z["xs"].shape == (2000, 4)
            if f.stem == "motorcycle":
                # Labels from the GT disparity, a stricter rule than the epipolar one.
                assert not np.any(z["labels"] & ~(z["ys"] < 1e-4))
            else:
                np.testing.assert_array_equal(z["labels"], z["ys"] < 1e-4)
            r, t = z["R"], z["t"]
            np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
            assert math.isclose(np.linalg.norm(t), 1.0)
            if f.stem.startswith("chessboard"):
                np.testing.assert_allclose(r, np.array(cal["R"]), atol=1e-12)
            # OpenCV on the labelled inliers alone recovers the ground-truth pose.
            x = z["xs"][z["labels"]]
            e, mask = cv2.findEssentialMat(
                x[:, :2], x[:, 2:], np.eye(3), method=cv2.RANSAC, threshold=1e-3
            )
            _, r_est, t_est, _ = cv2.recoverPose(e[:3], x[:, :2], x[:, 2:], np.eye(3))
            from gctnet_tools.evaluation import evaluate

            err_q, err_t = evaluate.pose_errors(r_est, t_est.ravel(), r, t)
            assert max(err_q, err_t) < 5.0, (f.stem, err_q, err_t)


def test_opencv_baselines_recover_an_exact_pose(tmp_path):
    rng = np.random.default_rng(3)
    angle = np.deg2rad(8.0)
    r = cv2.Rodrigues(np.array([0.0, angle, 0.0]))[0]
    t = np.array([-1.0, 0.1, 0.2])
    t /= np.linalg.norm(t)
    pts = rng.uniform([-2, -2, 4], [2, 2, 10], (300, 3))
    p2 = pts @ r.T + t
    xs = np.concatenate([pts[:, :2] / pts[:, 2:], p2[:, :2] / p2[:, 2:]], 1)
    np.savez(tmp_path / "p.npz", xs=xs, R=r, t=t, labels=np.ones(300, bool))
    pairs = list(evaluate.read_pairs(tmp_path))
    out = opencv_baselines.baselines(
        pairs,
        orders=2,
        methods={"RANSAC": cv2.RANSAC},
        settings={"": (0.999, 1000)},
    )
    m = out["methods"]["opencv-ransac"]
    assert out["pairs"] == 1
    assert set(metrics.KEYS) <= set(m)
    assert m["map5"] == 1.0 and m["failures"] == 0
    assert m["precision"] == 1.0 and m["recall"] > 0.99
    assert m["median_err_q"] < 0.01 and m["median_err_t"] < 0.01
    assert m["std"]["map5"] == 0.0


def test_opencv_baselines_cli_picks_methods_and_settings(tmp_path, capsys):
    rng = np.random.default_rng(4)
    pts = rng.uniform([-2, -2, 4], [2, 2, 10], (200, 3))
    t = np.array([-1.0, 0.0, 0.0])
    p2 = pts + t
    xs = np.concatenate([pts[:, :2] / pts[:, 2:], p2[:, :2] / p2[:, 2:]], 1)
    np.savez(tmp_path / "p.npz", xs=xs, R=np.eye(3), t=t, labels=np.ones(200, bool))
    assert (
        opencv_baselines.main(
            [str(tmp_path), "--orders", "1", "--methods", "USAC_MAGSAC"]
            + ["--settings", "default"]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert list(out["methods"]) == ["opencv-usac_magsac"]
    with pytest.raises(SystemExit, match="unknown method or setting"):
        opencv_baselines.main([str(tmp_path), "--methods", "LMEDS"])
