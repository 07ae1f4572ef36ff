"""The reference exported to ONNX (gctnet_tools.bench.export_onnx) under ONNX Runtime
(onnxruntime_forward) against the PyTorch reference itself. Needs onnxruntime and onnx
(bench/requirements.txt); skipped without them, as in CI."""

import json

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from gctnet_tools import REPO, reference  # noqa: E402
from gctnet_tools.bench import agreement, export_onnx, onnxruntime_forward  # noqa: E402
from gctnet_tools.bench.torch_forward import load  # noqa: E402

WEIGHTS = REPO / "crates" / "gctnet-weights" / "gctnet-default.safetensors"


def test_topk_keeps_the_stable_order_of_ties_under_onnxruntime(tmp_path):
    # Values with many exact ties: ONNX's TopK must list equal values lower index first,
    # as the reference's stable sort does.
    class Top(torch.nn.Module):
        def forward(self, v):
            return export_onnx.top_indices_by_topk(v, 12)

    g = torch.Generator().manual_seed(7)
    values = torch.randint(0, 4, (3, 40), generator=g).float()
    path = tmp_path / "top.onnx"
    torch.onnx.export(
        Top(), (values,), str(path), dynamo=False, opset_version=export_onnx.OPSET
    )
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {sess.get_inputs()[0].name: values.numpy()})
    np.testing.assert_array_equal(got, reference._top_indices(values, 12).numpy())


def test_onnxruntime_runs_the_reference(tmp_path, capsys, one_thread):
    # Two pairs, N = 128, the trained weights: the model exported here into the cache
    # where the timing program looks (which saves it a process), then run by it, pair
    # 0's outputs written.
    b, n = 2, 128
    x = np.random.default_rng(8).uniform(-1, 1, (b, n, 4)).astype(np.float32)
    np.save(tmp_path / "x.npy", x)
    cached = tmp_path / "cache" / (export_onnx.cache_key(WEIGHTS, b, n) + ".onnx")
    cached.parent.mkdir()
    export_onnx.export(WEIGHTS, b, n, cached)
    args = ["--weights", str(WEIGHTS), "--input", str(tmp_path / "x.npy")]
    args += ["--threads", "1", "--warmup", "1", "--runs", "2"]
    args += ["--cache", str(tmp_path / "cache"), "--dump", str(tmp_path / "o.npz")]
    assert onnxruntime_forward.main(args) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (report["engine"], report["batch"], report["n"]) == ("onnxruntime-f32", b, n)
    assert len(report["times_ms"]) == 2 and report["threads"] == 1
    assert len(list((tmp_path / "cache").glob("*.onnx"))) == 1
    out = agreement.load_outputs(tmp_path / "o.npz")

    model = load(WEIGHTS)
    with torch.no_grad():
        f32 = model(torch.from_numpy(x).view(b, 1, n, 4))
        f64 = model.double()(torch.from_numpy(x).double().view(b, 1, n, 4))
    # The same kept indices in the same order (the keep is a sort of w1).
    np.testing.assert_array_equal(out["keep_0"], f32.keep[0][0].numpy())
    # An f32 engine's logits: no further from the float64 reference than twice the
    # PyTorch reference's own f32 run is (ONNX Runtime orders its sums differently).
    for i, key in enumerate(("w0", "w1")):
        err = agreement.max_abs_difference(out[key], f64.logits[i][0].numpy())
        err_torch = agreement.max_abs_difference(
            f32.logits[i][0].numpy(), f64.logits[i][0].numpy()
        )
        assert err <= 2 * err_torch, (key, err, err_torch)
    # The distances written are those to the E written (the reference's formula, f64),
    # to f32 rounding: relative, and absolute far below the inlier threshold 1e-4.
    pts = torch.from_numpy(x[:1]).double()
    e = torch.from_numpy(out["essential"].reshape(1, 9)).double()
    ed = reference.symmetric_epipolar_distance(pts[..., 0:2], pts[..., 2:4], e)
    np.testing.assert_allclose(
        np.load(tmp_path / "o.npz")["epipolar_distance"],
        ed[0].numpy(),
        rtol=1e-4,
        atol=1e-9,
    )
