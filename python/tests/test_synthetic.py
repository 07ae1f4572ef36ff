"""The synthetic generator: conventions checked against OpenCV, labels against an
independent float64 NumPy recomputation, and the promised statistics."""

import math

import cv2
import numpy as np
import pytest
import torch

from gctnet_tools import synthetic


def make(batch=8, n=2000, seed=0, **kw):
    g = torch.Generator()
    g.manual_seed(seed)
    return synthetic.generate(batch, n, g, **kw)


@pytest.fixture(scope="module")
def pb():
    return make(16, 2000, seed=3)


def numpy_ed(x, r, t):
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    e = tx @ r
    e = e / np.linalg.norm(e)
    x1 = np.c_[x[:, 0:2], np.ones(len(x))]
    x2 = np.c_[x[:, 2:4], np.ones(len(x))]
    a = x1 @ e.T
    c = x2 @ e
    return np.sum(x2 * a, 1) ** 2 * (
        1 / (a[:, 0] ** 2 + a[:, 1] ** 2 + 1e-15)
        + 1 / (c[:, 0] ** 2 + c[:, 1] ** 2 + 1e-15)
    )


def test_shapes_dtypes_finite(pb):
    assert pb.xs.shape == (16, 1, 2000, 4) and pb.xs.dtype == torch.float32
    assert pb.labels.shape == (16, 2000) and pb.labels.dtype == torch.bool
    assert pb.R.shape == (16, 3, 3) and pb.t.shape == (16, 3)
    assert pb.virt.shape == (16, synthetic.SyntheticConfig().n_virtual, 4)
    assert torch.isfinite(pb.xs).all() and torch.isfinite(pb.ed).all()


def test_seeded_and_reproducible():
    a, b, c = make(2, 500, seed=7), make(2, 500, seed=7), make(2, 500, seed=8)
    assert torch.equal(a.xs, b.xs) and torch.equal(a.labels, b.labels)
    assert not torch.equal(a.xs, c.xs)
    v1 = synthetic.validation_set(num_pairs=5, n=300, chunk=2)
    v2 = synthetic.validation_set(num_pairs=5, n=300, chunk=2)
    assert torch.equal(v1.xs, v2.xs) and torch.equal(v1.R, v2.R)
    assert v1.xs.shape == (5, 1, 300, 4)


def test_labels_equal_independent_numpy_rule(pb):
    for i in range(pb.xs.shape[0]):
        x = pb.xs[i, 0].double().numpy()
        ed = numpy_ed(x, pb.R[i].numpy(), pb.t[i].numpy())
        # xs is float32: compare the rule away from the threshold where rounding
        # of the stored coordinates cannot flip it.
        clear = np.abs(np.log(ed + 1e-30) - math.log(1e-4)) > 1e-2
        np.testing.assert_array_equal((ed < 1e-4)[clear], pb.labels[i].numpy()[clear])


def test_pose_is_a_rotation_within_range(pb):
    r = pb.R
    eye = torch.eye(3, dtype=r.dtype).expand_as(r)
    assert torch.allclose(r @ r.transpose(1, 2), eye, atol=1e-12)
    assert torch.allclose(
        torch.linalg.det(r), torch.ones(16, dtype=r.dtype), atol=1e-12
    )
    angle = torch.rad2deg(
        torch.arccos(((r.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    )
    assert angle.max() < 40.0
    assert torch.allclose(pb.t.norm(dim=1), torch.ones(16, dtype=pb.t.dtype))


def test_virtual_points_give_exact_pose_under_opencv(pb):
    """recoverPose on the noise-free virtual matches returns our (R, t): same
    X2 = R X1 + t convention and sign of t as OpenCV."""
    for i in range(4):
        v = pb.virt[i].double().numpy()
        e, _ = cv2.findEssentialMat(v[:, :2], v[:, 2:], np.eye(3), method=cv2.LMEDS)
        _, r, t, _ = cv2.recoverPose(e[:3], v[:, :2], v[:, 2:], np.eye(3))
        np.testing.assert_allclose(r, pb.R[i].numpy(), atol=2e-3)
        np.testing.assert_allclose(t.ravel(), pb.t[i].numpy(), atol=5e-3)


def test_labelled_inliers_support_the_gt_rotation(pb):
    errs = []
    for i in range(8):
        p = pb.xs[i, 0].double().numpy()[pb.labels[i].numpy()]
        e, _ = cv2.findEssentialMat(
            p[:, :2], p[:, 2:], np.eye(3), method=cv2.RANSAC, threshold=1e-3
        )
        _, r, _, _ = cv2.recoverPose(e[:3], p[:, :2], p[:, 2:], np.eye(3))
        errs.append(
            np.degrees(
                np.arccos(np.clip((np.trace(r.T @ pb.R[i].numpy()) - 1) / 2, -1, 1))
            )
        )
    assert np.median(errs) < 2.0


def test_outlier_ratio_and_kinds(pb):
    share = pb.labels.double().mean(1)
    # Built inlier share is 5-50 %; chance epipolar hits add a little.
    assert share.min() >= 0.03 and share.max() <= 0.6
    for kind in range(5):
        assert (pb.kind == kind).sum() > 500
    # True matches with 0.5-1.5 px noise stay labelled inliers; uniform ones do not.
    assert pb.labels[pb.kind == synthetic.KIND_INLIER].double().mean() > 0.97
    assert pb.labels[pb.kind == synthetic.KIND_UNIFORM].double().mean() < 0.05
    near = pb.ed[pb.kind == synthetic.KIND_NEAR_EPIPOLAR]
    frac = ((near > 1e-4) & (near < 3e-3)).double().mean()
    assert frac > 0.9


def test_coordinates_are_camera_normalised(pb):
    # Normalised = K^-1 pixels, inside the image.
    for i in range(4):
        for side, k, size in ((0, pb.K1[i], pb.size1[i]), (1, pb.K2[i], pb.size2[i])):
            px = pb.pixels[i, :, 2 * side : 2 * side + 2]
            assert (
                (px >= 0).all()
                and (px[:, 0] <= size[0]).all()
                and (px[:, 1] <= size[1]).all()
            )
            norm = (
                torch.cat([px, torch.ones_like(px[:, :1])], 1) @ torch.linalg.inv(k).T
            )
            torch.testing.assert_close(
                norm[:, :2].float(),
                pb.xs[i, 0, :, 2 * side : 2 * side + 2],
                atol=1e-6,
                rtol=0,
            )
    f = pb.K1[:, 0, 0]
    assert (f >= 500).all() and (f <= 2000).all()
    w = pb.size1[:, 0].maximum(pb.size1[:, 1])
    assert (w >= 640).all() and (w <= 1600).all()


def test_rejects_bad_sizes():
    with pytest.raises(ValueError, match="n >= 8"):
        make(1, 4)


def test_stereo_rig_share():
    """stereo_rig_prob = 0 leaves the stream untouched; = 1 gives rigs: small
    rotation, baseline along camera 1's x axis, labels still the GT rule, and the
    labelled inliers give the rig's pose under OpenCV."""
    base = make(4, 500, seed=11)
    off = make(4, 500, seed=11, config=synthetic.SyntheticConfig(stereo_rig_prob=0.0))
    assert torch.equal(base.xs, off.xs) and torch.equal(base.R, off.R)
    cfg = synthetic.SyntheticConfig(stereo_rig_prob=1.0)
    rig = make(8, 2000, seed=5, config=cfg)
    angle = torch.rad2deg(
        torch.arccos(((rig.R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    )
    assert angle.max() <= cfg.rig_max_rotation_deg + 1e-9
    # X2 = R X1 + t with camera 2's centre c2 = -R^T t: mostly along x.
    c2 = -(rig.R.transpose(1, 2) @ rig.t[..., None])[..., 0]
    assert (c2[:, 0].abs() > 0.9).all()
    for i in range(4):
        x = rig.xs[i, 0].double().numpy()
        ed = numpy_ed(x, rig.R[i].numpy(), rig.t[i].numpy())
        clear = np.abs(np.log(ed + 1e-30) - math.log(1e-4)) > 1e-2
        np.testing.assert_array_equal((ed < 1e-4)[clear], rig.labels[i].numpy()[clear])
        v = rig.virt[i].double().numpy()
        e, _ = cv2.findEssentialMat(v[:, :2], v[:, 2:], np.eye(3), method=cv2.LMEDS)
        _, r, t, _ = cv2.recoverPose(e[:3], v[:, :2], v[:, 2:], np.eye(3))
        np.testing.assert_allclose(r, rig.R[i].numpy(), atol=2e-3)
        np.testing.assert_allclose(t.ravel(), rig.t[i].numpy(), atol=5e-3)
    mixed = make(64, 200, seed=2, config=synthetic.SyntheticConfig(stereo_rig_prob=0.5))
    c2 = -(mixed.R.transpose(1, 2) @ mixed.t[..., None])[..., 0]
    share = (
        (
            (c2[:, 0].abs() > 0.9)
            & (
                torch.rad2deg(
                    torch.arccos(
                        ((mixed.R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(
                            -1, 1
                        )
                    )
                )
                <= 2.0
            )
        )
        .double()
        .mean()
    )
    assert 0.3 < share < 0.75
