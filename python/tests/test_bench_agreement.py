"""The benchmark's agreement metrics (gctnet_tools.bench.agreement) and the parts of the
exported graph that must not change a value (gctnet_tools.bench.graph, what the OpenVINO
and ONNX exports share), without OpenVINO or ONNX Runtime."""

import math
from unittest import mock

import numpy as np
import pytest
import torch

from gctnet_tools import reference
from gctnet_tools.bench import agreement, common, export_onnx, graph


def test_essential_difference_ignores_scale_and_sign():
    rng = np.random.default_rng(1)
    e = rng.standard_normal(9)
    assert agreement.essential_difference(e, e) == 0.0
    assert agreement.essential_difference(-3.0 * e, e) < 1e-15
    assert agreement.essential_difference(e.reshape(3, 3), 0.5 * e) < 1e-15


def test_essential_difference_is_the_chord_between_unit_matrices():
    # Unit vectors at angle t apart are 2 sin(t / 2) apart; the sign flip makes the
    # distance that of the smaller of t and pi - t.
    u, v = np.zeros(9), np.zeros(9)
    u[0], v[4] = 1.0, 1.0
    for t in (0.1, 0.7, 1.2, 2.5):
        w = math.cos(t) * u + math.sin(t) * v
        want = 2.0 * math.sin(min(t, math.pi - t) / 2.0)
        assert agreement.essential_difference(w, u) == pytest.approx(want, abs=1e-15)
    assert agreement.essential_difference(u, v) == pytest.approx(math.sqrt(2.0))


def test_essential_difference_refuses_bad_input():
    with pytest.raises(ValueError, match="9 entries"):
        agreement.essential_difference(np.ones(8), np.ones(9))
    with pytest.raises(ValueError, match="zero"):
        agreement.essential_difference(np.zeros(9), np.ones(9))


def test_kept_set_difference_counts_indices_not_kept():
    ref = np.arange(10)
    assert agreement.kept_set_difference(ref[::-1], ref) == 0.0
    swapped = ref.copy()
    swapped[3] = 42
    assert agreement.kept_set_difference(swapped, ref) == pytest.approx(0.1)
    assert agreement.kept_set_difference(ref + 10, ref) == 1.0
    # Rows are pairs: 1 of 4 in the first, 2 of 4 in the second.
    a = np.array([[0, 1, 2, 9], [4, 5, 8, 9]])
    b = np.array([[0, 1, 2, 3], [4, 5, 6, 7]])
    assert agreement.kept_set_difference(a, b) == pytest.approx(3 / 8)
    with pytest.raises(ValueError, match="size"):
        agreement.kept_set_difference(ref[:5], ref)


def test_decision_difference_and_max_abs_difference():
    ref = np.array([True, False, True, False])
    assert agreement.decision_difference(ref, ref) == 0.0
    assert agreement.decision_difference(~ref, ref) == 1.0
    assert agreement.decision_difference([True, True, True, False], ref) == 0.25
    assert agreement.max_abs_difference([1.0, -2.0, 3.0], [1.5, -2.0, 1.0]) == 2.0
    with pytest.raises(ValueError, match="shapes"):
        agreement.max_abs_difference([1.0], [1.0, 2.0])


def test_outputs_round_trip_with_the_reference_decision(tmp_path):
    rng = np.random.default_rng(2)
    ed = np.array([1e-6, 2e-4, 5e-5, 1.0])
    e = rng.standard_normal(9)
    common.save_outputs(tmp_path / "a.npz", ed, ed, [3, 1], e, ed)
    out = agreement.load_outputs(tmp_path / "a.npz")
    assert out["inlier_mask"].tolist() == [True, False, True, False]
    assert out["essential"].shape == (3, 3)
    zero = agreement.agreement(out, out)
    assert all(v == 0.0 for v in zero.values()), zero
    np.savez(tmp_path / "b.npz", w0=ed)
    with pytest.raises(ValueError, match="keep_0"):
        agreement.load_outputs(tmp_path / "b.npz")


def test_gather_rewrite_picks_the_same_elements():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 1, 40, 6, generator=g, dtype=torch.float64)
    idx = torch.stack([torch.randperm(40, generator=g)[:15] for _ in range(2)])
    for t in (x, x[:, :, :, 0:4], torch.randn(2, 8, 40, 1, generator=g)):
        want = reference._gather_points(t, idx)
        got = graph.gather_points_by_index(t, idx)
        assert got.shape == want.shape
        assert torch.equal(got, want)


# The rewrites of each export: the shared ones (graph.export_rewrites) and the ONNX
# exporter's own top-index rewrite on top of them.
EXPORT_REWRITES = {
    "openvino": (),
    "onnx": ((reference, "_top_indices", export_onnx.top_indices_by_topk),),
}


@pytest.mark.parametrize("export", EXPORT_REWRITES)
def test_exported_network_changes_no_value(one_thread, export):
    # The model as each export traces it (every rewrite in force, the eigen-solve a
    # placeholder) against the reference itself, two pairs: the same logits, keeps and
    # eight-point system, bit for bit.
    torch.manual_seed(4)
    model = reference.GCTNet().eval()
    x = torch.rand(2, 1, 64, 4) * 2 - 1
    with torch.no_grad():
        trace = {}
        ref = model(x, trace=trace)
        wrapped = graph.network_to_system(model)
        with graph.export_rewrites(*EXPORT_REWRITES[export]):
            w0, w1, keep, a = wrapped(x)
    assert torch.equal(w0, ref.logits[0]) and torch.equal(w1, ref.logits[1])
    assert torch.equal(keep, ref.keep[0])
    assert torch.equal(a, trace["eight_point.A"])


def test_top_indices_by_topk_is_the_stable_sort():
    # Distinct values (torch.topk orders ties as it likes; ONNX's TopK does not, which
    # test_bench_onnx.py checks under ONNX Runtime).
    g = torch.Generator().manual_seed(6)
    values = torch.randn(3, 50, generator=g)
    for count in (1, 10, 50):
        want = reference._top_indices(values, count)
        assert torch.equal(export_onnx.top_indices_by_topk(values, count), want)


def test_numpy_tail_matches_the_reference():
    # The eigen-solve and distances after the IR against reference.py's own, float64.
    assert graph.EPISYM_EPS == reference.EPISYM_EPS
    torch.manual_seed(5)
    pts = torch.rand(2, 1, 64, 4, dtype=torch.float64) * 2 - 1
    w2 = torch.randn(2, 2, 64, dtype=torch.float64)
    trace = {}
    e_ref = reference.weighted_eight_point(pts, w2, trace)
    x = pts.squeeze(1)
    ed_ref = reference.symmetric_epipolar_distance(x[..., 0:2], x[..., 2:4], e_ref)
    e, ed = graph.essential_and_distances(trace["eight_point.A"].numpy(), x.numpy())
    for i in range(2):
        assert agreement.essential_difference(e[i], e_ref[i].numpy()) < 1e-12
    # The sign of E does not change a distance.
    np.testing.assert_allclose(ed, ed_ref.numpy(), rtol=1e-9, atol=0)
