"""Closed-form checks of the Python reference metrics in convert/make_geometry_cases.py."""

import math

import numpy as np
import pytest

from gctnet_tools.fixtures import geometry_cases as g


def quaternion_eigen(r):
    """Independent extraction: eigenvector of the symmetric 4x4 K (Bar-Itzhack)."""
    m = r
    k = (
        np.array(
            [
                [m[0, 0] - m[1, 1] - m[2, 2], 0, 0, 0],
                [m[0, 1] + m[1, 0], m[1, 1] - m[0, 0] - m[2, 2], 0, 0],
                [m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], m[2, 2] - m[0, 0] - m[1, 1], 0],
                [
                    m[2, 1] - m[1, 2],
                    m[0, 2] - m[2, 0],
                    m[1, 0] - m[0, 1],
                    m[0, 0] + m[1, 1] + m[2, 2],
                ],
            ]
        )
        / 3.0
    )
    w, v = np.linalg.eigh(k)
    q = v[[3, 0, 1, 2], np.argmax(w)]
    return q / np.linalg.norm(q)


@pytest.mark.parametrize("seed", range(20))
def test_quaternion_matches_eigen_method_and_angle(seed):
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0.01, math.pi - 0.01)
    r = g.rotation(rng.normal(size=3), angle)
    q = np.array(g.quaternion_from_matrix(r))
    assert abs(abs(np.dot(q, quaternion_eigen(r))) - 1) < 1e-12
    assert abs(2 * math.acos(min(1.0, abs(q[0]))) - angle) < 1e-9


@pytest.mark.parametrize("deg", [0.5, 3.0, 20.0, 90.0, 170.0])
def test_pose_error_closed_form(deg):
    a = math.radians(deg)
    r = g.rotation([0, 1, 0], a)
    t = np.array([math.sin(a), 0, -math.cos(a)]) * 3
    err_q, err_t = g.pose_error(r, t, np.eye(3), np.array([0, 0, 1.0]))
    assert abs(err_q - a) < 1e-9
    assert abs(err_t - min(a, math.pi - a)) < 1e-9


def test_pose_error_floor_and_zero_t():
    err_q, err_t = g.pose_error(
        np.eye(3), np.zeros(3), np.eye(3), np.array([1.0, 0, 0])
    )
    # q / (|q| + eps) for q = (1, 0, 0, 0) twice: (q . q_gt) = (1 + eps)^-2, not 1.
    dq = (1 / (1 + 1e-15)) ** 2
    assert err_q == pytest.approx(math.acos(1 - 2 * max(1e-15, 1 - dq * dq)), rel=1e-6)
    assert err_t == pytest.approx(math.pi / 2, abs=1e-12)


def test_map_at_counts_strictly_below():
    d = math.radians
    errs = [
        (d(1), d(2)),
        (d(4), d(7)),
        (d(12), d(1)),
        (d(19.9), d(19)),
        (d(5), 0),
        (math.pi, math.pi / 2),
    ]
    assert g.map_at(errs, 5) == pytest.approx(1 / 6, abs=1e-15)
    assert g.map_at(errs, 10) == pytest.approx((1 / 6 + 3 / 6) / 2, abs=1e-15)
    assert g.map_at(errs, 20) == pytest.approx((1 + 3 + 4 + 5) / 6 / 4, abs=1e-15)


def test_symmetric_epipolar_distance_closed_form():
    e = np.array([[0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # [t]x, t = x axis, R = I
    corr = np.array([[0.3, 0.1, -0.2, 0.25], [1, -2, 3, 1.0]])
    d2 = (corr[:, 1] - corr[:, 3]) ** 2
    np.testing.assert_allclose(
        g.symmetric_epipolar_distance(corr, e), 2 * d2 / (1 + 1e-15), rtol=1e-15
    )


def test_eight_point_recovers_noise_free_e():
    rng = np.random.default_rng(3)
    r, t = g.rotation([1, 2, 3], 0.3), np.array([0.2, -0.4, 0.9])
    t /= np.linalg.norm(t)
    z = rng.uniform(3, 8, 40)
    x = np.c_[rng.uniform(-0.5, 0.5, (40, 2)) * z[:, None], z]
    y = x @ r.T + t
    corr = np.c_[x[:, :2] / x[:, 2:], y[:, :2] / y[:, 2:]]
    e = g.weighted_eight_point(corr, np.ones(40))
    e_gt = g.skew(t) @ r
    e_gt /= np.linalg.norm(e_gt)
    assert min(np.abs(e - e_gt).max(), np.abs(e + e_gt).max()) < 1e-9
