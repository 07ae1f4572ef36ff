"""Checks of convert/make_robust_cases.py and the cases it wrote to testdata/robust/."""

import json
from pathlib import Path

from gctnet_tools.fixtures import robust_cases as m
import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def algebraic_residual(corr, e):
    x1 = np.c_[corr[:, :2], np.ones(len(corr))]
    x2 = np.c_[corr[:, 2:], np.ones(len(corr))]
    return np.sum(x2 * (x1 @ e.T), axis=1)


def test_noise_free_projections_satisfy_the_epipolar_constraint():
    rng = np.random.default_rng(0)
    r, t = m.random_pose(rng)
    corr = m.project(rng, r, t, 50, 0.0)
    assert np.abs(algebraic_residual(corr, m.true_e(r, t))).max() < 1e-12
    assert abs(np.linalg.norm(t) - 1) < 1e-12
    assert abs(np.linalg.det(r) - 1) < 1e-12


def test_stored_cases_match_the_manifest_and_the_truth():
    d = np.load(ROOT / "testdata/robust/cases.npz")
    manifest = json.loads((ROOT / "testdata/robust/manifest.json").read_text())
    assert manifest["points_per_case"] == m.N_POINTS
    assert manifest["seed"] == m.SEED
    n_cases = len(m.OUTLIER_SHARES) * m.CASES_PER_SHARE
    assert len(d["offsets"]) == n_cases + 1
    for i, e in enumerate(d["minimal_e"]):
        assert np.abs(algebraic_residual(d["minimal_corr"][i], e)).max() < 1e-12
    for i in range(n_cases):
        a, b = d["offsets"][i], d["offsets"][i + 1]
        corr, lab = d["corr"][a:b], d["is_inlier"][a:b]
        assert abs((~lab).mean() - d["outlier_share"][i]) < 1e-9
        e = m.true_e(d["R_gt"][i], d["t_gt"][i])
        # 1 px noise at FOCAL px: inliers have residuals of order 1e-3, outliers ~0.1.
        assert np.median(np.abs(algebraic_residual(corr[lab], e))) < 5e-3
