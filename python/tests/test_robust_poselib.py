"""PoseLib's stored outputs on the robust cases (testdata/robust/poselib.npz and .json,
convert/make_robust_poselib.py) against the cases they claim to describe. The checks
of the stored file run everywhere; regenerating it needs poselib (bench/requirements.txt)
and is skipped without it, as in CI."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gctnet_tools.evaluation import evaluate
from gctnet_tools.fixtures import robust_poselib
from gctnet_tools.fixtures.geometry_cases import pose_error

ROBUST = Path(__file__).resolve().parents[2] / "testdata" / "robust"
SETTINGS = tuple(robust_poselib.SETTINGS)


@pytest.fixture(scope="module")
def stored():
    with np.load(ROBUST / "poselib.npz") as z:
        arrays = {k: z[k] for k in z}
    with np.load(ROBUST / "cases.npz") as c:
        cases = {k: c[k] for k in ("offsets", "R_gt", "t_gt", "outlier_share")}
        cases["is_inlier"] = c["is_inlier"]
    meta = json.loads((ROBUST / "poselib.json").read_text())
    return arrays, cases, meta


def test_shapes_and_poses_are_rotations_and_unit_length_translations(stored):
    arrays, cases, _ = stored
    n_cases = len(cases["offsets"]) - 1
    n_points = int(cases["offsets"][-1])
    for s in SETTINGS:
        r, t = arrays[f"R_{s}"], arrays[f"t_{s}"]
        assert r.shape == (n_cases, 3, 3) and t.shape == (n_cases, 3)
        for k in ("err_q_deg", "err_t_deg", "num_inliers", "iterations"):
            assert arrays[f"{k}_{s}"].shape == (n_cases,)
        assert arrays[f"inlier_mask_{s}"].shape == (n_points,)
        assert arrays[f"inlier_mask_{s}"].dtype == bool
        np.testing.assert_allclose(
            np.einsum("cji,cjk->cik", r, r),
            np.broadcast_to(np.eye(3), r.shape),
            atol=1e-9,
        )
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
        # PoseLib's t is unit up to its final refinement's drift (measured 4e-5).
        np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-3)


def test_errors_recomputed_from_the_stored_poses_equal_the_stored_errors(stored):
    arrays, cases, _ = stored
    for s in SETTINGS:
        for i in range(len(cases["R_gt"])):
            args = (arrays[f"R_{s}"][i], arrays[f"t_{s}"][i])
            gt = (cases["R_gt"][i], cases["t_gt"][i])
            q, t = (math.degrees(e) for e in pose_error(*args, *gt))
            assert q == pytest.approx(arrays[f"err_q_deg_{s}"][i], abs=1e-9)
            assert t == pytest.approx(arrays[f"err_t_deg_{s}"][i], abs=1e-9)
            # The evaluation's own implementation of the same formulas agrees.
            q2, t2 = evaluate.pose_errors(*args, *gt)
            assert (q2, t2) == pytest.approx((q, t), abs=1e-6)
            # The translation error is sign-free: flipping t leaves it unchanged.
            _, t_flip = pose_error(args[0], -args[1], *gt)
            assert math.degrees(t_flip) == pytest.approx(t, abs=1e-9)
            assert t <= 90.0


def test_inliers_counts_and_summary_agree_with_the_cases(stored):
    arrays, cases, meta = stored
    o, labels = cases["offsets"], cases["is_inlier"]
    manifest = json.loads((ROBUST / "manifest.json").read_text())
    assert meta["threshold"] == manifest["threshold"]
    assert meta["poselib"] == "2.0.5"
    for s in SETTINGS:
        opts = meta["ransac_options"][s]
        assert opts["max_epipolar_error"] == manifest["threshold"]
        assert opts["seed"] == robust_poselib.SEED
        assert opts["max_iterations"] == {"defaults": 100_000, "10k": 10_000}[s]
        assert np.all(arrays[f"iterations_{s}"] <= opts["max_iterations"])
        mask = arrays[f"inlier_mask_{s}"]
        for i in range(len(o) - 1):
            m, lab = mask[o[i] : o[i + 1]], labels[o[i] : o[i + 1]]
            assert m.sum() == arrays[f"num_inliers_{s}"][i]
            # At 1 px noise and a 1e-3 threshold PoseLib's inliers are true ones.
            assert (m & lab).sum() / m.sum() > 0.9, (s, i)
        worst = np.maximum(arrays[f"err_q_deg_{s}"], arrays[f"err_t_deg_{s}"])
        share = cases["outlier_share"]
        expected = {
            f"{v:.1f}": float(np.mean(worst[share == v] < 1.0))
            for v in np.unique(share)
        }
        expected["all"] = float(np.mean(worst < 1.0))
        assert meta["share_within_1_degree"][s] == expected
        assert set(expected) == {"0.0", "0.2", "0.5", "0.8", "all"}


def test_regenerated_outputs_equal_the_stored_ones(tmp_path, stored):
    pytest.importorskip(
        "poselib",
        reason="poselib is not installed (bench/requirements.txt; CI installs "
        "python/requirements.txt only)",
    )
    arrays, _, meta = stored
    assert robust_poselib.main(["--out", str(tmp_path)]) == 0
    with np.load(tmp_path / "poselib.npz") as z:
        assert sorted(z) == sorted(arrays)
        for k in z:
            if z[k].dtype.kind == "f":
                np.testing.assert_allclose(
                    z[k], arrays[k], rtol=0, atol=1e-9, err_msg=k
                )
            else:
                np.testing.assert_array_equal(z[k], arrays[k], err_msg=k)
    fresh = json.loads((tmp_path / "poselib.json").read_text())
    assert fresh == meta
