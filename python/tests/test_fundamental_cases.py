"""testdata/fundamental/ is what its maker writes (seeded, deterministic) on this
machine's OpenCV, and its true F holds every noise-free correspondence."""

import numpy as np

from gctnet_tools import REPO
from gctnet_tools.fixtures import fundamental_cases

CASES = REPO / "testdata" / "fundamental" / "cases.npz"


def test_the_committed_cases_regenerate_bit_for_bit():
    fresh = fundamental_cases.make()
    with np.load(CASES) as committed:
        assert sorted(committed.files) == sorted(fresh)
        for name, array in fresh.items():
            assert np.array_equal(committed[name], array, equal_nan=True), name


def test_the_true_f_satisfies_the_noise_free_constraints():
    with np.load(CASES) as d:
        for px, f in zip(d["seven_px"], d["seven_true"]):
            x1 = np.c_[px[:, :2], np.ones(7)]
            x2 = np.c_[px[:, 2:], np.ones(7)]
            residual = np.abs(np.einsum("ni,ij,nj->n", x2, f, x1))
            scale = np.linalg.norm(x1, axis=1) * np.linalg.norm(x2, axis=1)
            assert (residual / scale).max() < 1e-12
            assert abs(np.linalg.det(f)) < 1e-12
