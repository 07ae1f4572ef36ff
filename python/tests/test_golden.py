"""Tests of the committed fixtures (testdata/fixture, testdata/golden): the manifest
matches the files, the weights and inputs regenerate bit for bit from the seed,
the goldens are what the reference computes, and each block fed its golden
input gives its golden output.

The `test_freshness_*` tests hold the committed goldens against the reference that
wrote them (python/gctnet_tools/reference.py, on this machine's PyTorch): they say the
goldens are current, not that the engine matches them; the Rust parity suites do that.
"""

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from gctnet_tools import REPO
from gctnet_tools.fixtures import golden as make_golden
from gctnet_tools.reference import GCTNet, GCTNetConfig

TESTDATA = REPO / "testdata"
MANIFEST = TESTDATA / "golden" / "manifest.json"
F32 = TESTDATA / "fixture" / "gctnet-random.safetensors"
F16 = TESTDATA / "fixture" / "gctnet-random-f16.safetensors"
CHOICES = make_golden.DISCRETE_CHOICES
FUNDAMENTAL = make_golden.FUNDAMENTAL_SET

pytestmark = pytest.mark.skipif(
    not MANIFEST.exists(), reason="run convert/make_golden.py"
)


@pytest.fixture(scope="module")
def manifest():
    return json.loads(MANIFEST.read_text())


def golden(precision, set_name):
    d = TESTDATA / "golden" / precision / set_name
    return {p.stem: torch.from_numpy(np.load(p)) for p in sorted(d.glob("*.npy"))}


@pytest.fixture(scope="module")
def model32():
    torch.set_num_threads(1)
    return make_golden.load_fixture_model(F32)


@pytest.fixture(scope="module")
def model64():
    return make_golden.load_fixture_model(F32).double()


def rel(a, b):
    return float((a.double() - b.double()).abs().max() / b.double().abs().max())


def test_manifest_lists_every_file_with_shape_and_dtype(manifest):
    listed = {e["path"] for e in manifest["files"]}
    on_disk = {
        p.relative_to(REPO).as_posix() for p in (TESTDATA / "golden").rglob("*.npy")
    }
    assert listed == on_disk
    for e in manifest["files"]:
        arr = np.load(REPO / e["path"])
        assert list(arr.shape) == e["shape"] and str(arr.dtype) == e["dtype"], e["path"]
        assert (
            e["path"] == f"testdata/golden/{e['precision']}/{e['set']}/{e['name']}.npy"
        )
        assert e["meaning"]
        if e["name"].endswith(("knn", "sample", "keep")):
            assert e["dtype"] == "int64"
        else:
            assert e["dtype"] == {"f32": "float32", "f64": "float64"}[e["precision"]]


def test_contract_names_present(manifest):
    names = {(e["precision"], e["set"]): set() for e in manifest["files"]}
    for e in manifest["files"]:
        names[(e["precision"], e["set"])].add(e["name"])
    for p in ("f32", "f64"):
        assert set(make_golden.END_TO_END) <= names[(p, "b1_n2000")]
        full = names[(p, "b2_n256")]
        for s in ("ds_0", "ds_1"):
            for n in (
                "conv",
                "res_module1",
                "gc",
                "res_module2",
                "w0",
                "sample",
                "w1",
                "keep",
            ):
                assert f"{s}.{n}" in full
            for n in ("knn", "an", "mx", "ca", "cm", "a_self", "m_self", "a_cross", "m_cross",
                      "fa", "fm", "up_m", "up_a"):  # fmt: skip
                assert f"{s}.gc.{n}" in full
            for n in ("cq", "cv", "side", "transformer"):
                assert f"{s}.gsg.{n}" in full
        assert {"x", "ds_1.input", "ds_1.x_ds", "w2", "E", "ed"} <= full


def test_manifest_header(manifest):
    assert manifest["config"] == GCTNetConfig().to_dict()
    assert manifest["weights"] == {
        "f32": "testdata/fixture/gctnet-random.safetensors",
        "f16": "testdata/fixture/gctnet-random-f16.safetensors",
    }
    assert manifest["generator"].startswith("python convert/make_golden.py")
    assert str(manifest["seed"]) in manifest["generator"]
    sens = manifest["f32_sensitivity"]
    assert len(sens["per_seed"]) >= 8 and sens["noise"] == 1e-7
    keys = {"ds_0.w0", "ds_0.w1", "ds_1.w0", "ds_1.w1", "E", "ed", "inlier_flip",
            "ds_0.keep", "ds_1.keep"}  # fmt: skip
    assert keys <= set(sens["max"])
    documented = " ".join(sens["description"])
    assert all(k in documented for k in sens["max"])
    for k in sens["max"]:
        assert sens["max"][k] == max(r[k] for r in sens["per_seed"])
        # ed's relative error is heavy-tailed (a changed E can put a point near an
        # epipole, where ed explodes), so it gets a looser sanity bound.
        assert 0 <= sens["max"][k] < (100 if k == "ed" else 10)


def test_fixture_metadata_and_f16_copy(manifest):
    with safe_open(str(F32), framework="pt") as f:
        meta = f.metadata()
    assert meta["format"] == "gctnet" and meta["format_version"] == "1"
    assert json.loads(meta["config"]) == GCTNetConfig().to_dict()
    assert meta["dtype"] == "f32" and meta["source_file"] == make_golden.PTH_NAME
    assert len(meta["source_sha256"]) == 64 and meta["epoch"] == "0"
    a, b = load_file(str(F32)), load_file(str(F16))
    assert set(a) == set(b) and len(a) == 946
    assert all(torch.equal(a[k].half(), b[k]) for k in a)


def test_fixture_switches_every_path_on():
    w = load_file(str(F32))
    gammas = [v for k, v in w.items() if k.endswith("gamma")]
    assert len(gammas) == 8 and all(float(g.abs()) >= 0.5 for g in gammas)
    for k, v in w.items():
        if k.endswith("running_var"):
            assert float((v - 1).abs().max()) > 0.05, k
        if k.endswith("running_mean"):
            assert float(v.abs().max()) > 0.01, k


def test_freshness_weights_and_inputs_regenerate_bit_for_bit(manifest):
    torch.set_num_threads(1)
    rng = np.random.default_rng(manifest["seed"])
    calib_x, _ = make_golden.make_inputs(rng, make_golden.CALIBRATION)
    inputs = {
        name: make_golden.make_inputs(rng, spec)[0]
        for name, spec in make_golden.SETS.items()
    }
    model = GCTNet()
    make_golden.randomize(model, rng, torch.from_numpy(calib_x))
    stored = load_file(str(F32))
    for k, v in model.state_dict().items():
        if not k.endswith("num_batches_tracked"):
            assert torch.equal(v, stored[k]), k
    for name, x in inputs.items():
        for p in ("f32", "f64"):
            g = np.load(TESTDATA / "golden" / p / name / "x.npy")
            assert np.array_equal(g, x.astype(g.dtype)), (p, name)
    f_inputs, f_truth = make_golden.make_fundamental_inputs(manifest["seed"])
    for name, want in f_inputs.items():
        g = np.load(TESTDATA / "golden" / "f64" / FUNDAMENTAL / f"{name}.npy")
        assert np.array_equal(g, want), name
    assert manifest["fundamental_sets"][FUNDAMENTAL]["scenes"] == f_truth


@pytest.mark.parametrize("set_name", ["b2_n256", "b1_n2000"])
def test_freshness_f64_goldens_are_what_the_reference_computes(model64, set_name):
    g = golden("f64", set_name)
    trace = make_golden.run_traced(model64, g["x"])
    for name, want in g.items():
        if want.dtype == torch.int64:
            assert torch.equal(trace[name], want), name
        elif name == "E":
            s = 1.0 if float((trace[name] * want).sum()) > 0 else -1.0
            assert rel(s * trace[name], want) < 1e-9
        else:
            assert rel(trace[name], want) < 1e-9, name


# The f32 goldens are what PyTorch's f32 CPU kernels computed on the machine that made
# them; another CPU's kernels (AVX2 against AVX-512 paths) round differently, and the
# differences grow through the layers: on an AMD EPYC (AVX2) the largest relative
# difference is 1.1e-3 (`ed`, the epipolar distance to the eight-point E) and 2.3e-4 in
# the second block, against under 1e-4 where they were made. The bound is therefore
# 2e-3: a changed or corrupted golden or reference differs by O(1); the computation
# itself is held to 1e-9 by the f64 goldens above.
F32_ACROSS_CPUS = 2e-3


def test_freshness_f32_goldens_are_what_the_reference_computes(model32):
    g = golden("f32", "b2_n256")
    forced = {k: g[k] for k in CHOICES}
    trace = make_golden.run_traced(model32, g["x"], forced)
    for name, want in g.items():
        if want.dtype == torch.int64 or name == "E":
            continue
        assert rel(trace[name], want) < F32_ACROSS_CPUS, name


@pytest.mark.parametrize("precision, tol", [("f64", 1e-10), ("f32", 1e-4)])
def test_freshness_each_block_fed_its_golden_input_gives_its_golden_output(
    model32, model64, precision, tol
):
    g = golden(precision, "b2_n256")
    model = model64 if precision == "f64" else model32
    with torch.no_grad():
        for s in ("ds_0", "ds_1"):
            ds = getattr(model, s)
            x_in = g["x"] if s == "ds_0" else g["ds_1.input"]
            assert rel(ds.conv(x_in.transpose(1, 3)), g[f"{s}.conv"]) < tol
            assert rel(ds.res_module1(g[f"{s}.conv"]), g[f"{s}.res_module1"]) < tol
            gc = ds.gc(g[f"{s}.res_module1"], knn_idx=g[f"{s}.gc.knn"])
            assert rel(gc, g[f"{s}.gc"]) < tol
            assert rel(ds.res_module2(g[f"{s}.gc"]), g[f"{s}.res_module2"]) < tol
            q = g[f"{s}.res_module2"]
            b, c, n, _ = q.shape
            idx = g[f"{s}.sample"]
            v = torch.gather(q, 2, idx.view(b, 1, -1, 1).expand(b, c, idx.shape[1], 1))
            assert rel(ds.gsg(q, v), g[f"{s}.gsg"]) < tol
            assert rel(ds.linear_1(g[f"{s}.gsg"]).view(b, n), g[f"{s}.w1"]) < tol
            # Interaction and fusion blocks from their golden inputs.
            assert rel(ds.gc.intra1(g[f"{s}.gc.ca"], g[f"{s}.gc.cm"], g[f"{s}.gc.cm"]),
                       g[f"{s}.gc.a_cross"]) < tol  # fmt: skip
            assert (
                rel(
                    ds.gc.aff2(g[f"{s}.gc.m_self"], g[f"{s}.gc.m_cross"]),
                    g[f"{s}.gc.fm"],
                )
                < tol
            )
        w2 = model.linear(
            torch.gather(
                g["ds_1.gsg"], 2, g["ds_1.keep"].view(2, 1, -1, 1).expand(2, 128, -1, 1)
            )
        )
        assert rel(w2, g["w2"]) < tol


def test_f32_and_f64_goldens_agree_in_ds0(manifest):
    # ds_0 makes the same discrete choices in both precisions at B=2, N=256, so its
    # outputs differ by float32 rounding only. (ds_1 does not: one near-tie in its
    # w1 puts a different point in its keep; see manifest f32_vs_f64.)
    g32, g64 = golden("f32", "b2_n256"), golden("f64", "b2_n256")
    for k in ("ds_0.gc.knn", "ds_0.sample", "ds_0.keep"):
        assert torch.equal(g32[k], g64[k]), k
    for k in ("ds_0.w0", "ds_0.w1", "ds_0.gc", "ds_0.gsg", "ds_1.input"):
        assert rel(g32[k], g64[k]) < 1e-3, k
    assert manifest["f32_vs_f64"]["b2_n256"]["ds_0.w1"] < 1e-3


def test_logits_are_not_saturated():
    for p in ("f32", "f64"):
        g = golden(p, "b1_n2000")
        for k in ("ds_0.w0", "ds_0.w1", "ds_1.w0", "ds_1.w1"):
            frac = float(
                (g[k].abs() > 4.6).double().mean()
            )  # sigmoid outside [0.01, 0.99]
            assert frac < 0.1, (p, k, frac)


def test_freshness_sensitivity_runs_are_the_manifests_draws(manifest):
    """The stored perturbed inputs regenerate from the seeds, and the stored reference
    outputs on them give the manifest's per-seed metrics (the distribution the Rust
    float32 end-to-end test compares with)."""
    sens = manifest["f32_sensitivity"]
    runs = golden("f32", make_golden.SENSITIVITY_RUN_SET)
    assert set(runs) == set(make_golden.SENSITIVITY_RUN_NAMES)
    base = golden("f32", "b1_n2000")
    x64 = base["x"].double().numpy()
    assert runs["x"].shape[0] == len(sens["seeds"]) == len(sens["per_seed"])
    for s, (seed, row) in enumerate(zip(sens["seeds"], sens["per_seed"])):
        z = np.random.default_rng(seed).standard_normal(x64.shape)
        xp = (x64 + sens["noise"] * z).astype(np.float32)
        assert np.array_equal(runs["x"][s : s + 1].numpy(), xp), seed
        run = {k: v[s : s + 1] for k, v in runs.items()}
        for k in ("ds_0.w0", "ds_0.w1", "ds_1.w0", "ds_1.w1", "ed"):
            assert make_golden._rel(run[k], base[k]) == pytest.approx(row[k], rel=1e-6)
        e = min(
            make_golden._rel(run["E"], base["E"]),
            make_golden._rel(-run["E"], base["E"]),
        )
        assert e == pytest.approx(row["E"], rel=1e-6)
        flips = (run["ed"] < make_golden.INLIER_THRESHOLD) != (
            base["ed"] < make_golden.INLIER_THRESHOLD
        )
        assert float(flips.double().mean()) == pytest.approx(row["inlier_flip"])
        keep = make_golden._set_diff(run["ds_0.keep"], base["ds_0.keep"])
        assert keep == pytest.approx(row["ds_0.keep"])
    for q, pct in (("median", 50), ("p75", 75)):
        for k, v in sens[q].items():
            assert v == pytest.approx(
                np.percentile([r[k] for r in sens["per_seed"]], pct)
            )


def test_fundamental_set_names_and_inputs(manifest):
    """The fundamental-matrix-mode set: every layer of the other full set, F_n in E's
    place, and the pixel input, transforms and F; the normalised input is the
    transforms applied to the pixels, with the centroid at the origin and mean distance
    sqrt(2); F is T2^T F_n T1 at unit norm; and the pixels agree with the scene's own
    ground-truth F, so the intrinsics were applied as recorded."""
    names = {e["name"] for e in manifest["files"] if e["set"] == FUNDAMENTAL}
    full = {e["name"] for e in manifest["files"] if e["set"] == "b2_n256"}
    assert names == (full - {"E"}) | {"F_n", "x_px", "T1", "T2", "F"}
    assert {e["precision"] for e in manifest["files"] if e["set"] == FUNDAMENTAL} == {
        "f64"
    }
    g = {k: v.numpy() for k, v in golden("f64", FUNDAMENTAL).items()}
    px, x = g["x_px"][:, 0], g["x"][:, 0]
    for b, scene in enumerate(manifest["fundamental_sets"][FUNDAMENTAL]["scenes"]):
        for t, cols in ((g["T1"][b], slice(0, 2)), (g["T2"][b], slice(2, 4))):
            moved = np.c_[px[b, :, cols], np.ones(len(px[b]))] @ t.T
            assert np.abs(moved[:, :2] - x[b, :, cols]).max() < 1e-13
            assert np.abs(x[b, :, cols].mean(axis=0)).max() < 1e-13
            spread = np.linalg.norm(x[b, :, cols], axis=1).mean()
            assert abs(spread - np.sqrt(2)) < 1e-13
        f = g["T2"][b].T @ g["F_n"][b].reshape(3, 3) @ g["T1"][b]
        f /= np.linalg.norm(f)
        assert np.abs(f.reshape(9) - g["F"][b]).max() < 1e-13
        # Sampson distance in pixels to the ground-truth F: the inliers (1 px noise at
        # focal length 500, here at focal lengths up to 1000) lie within a few pixels.
        f_gt = np.asarray(scene["F_gt"]).reshape(3, 3)
        h1 = np.c_[px[b, :, 0:2], np.ones(len(px[b]))]
        h2 = np.c_[px[b, :, 2:4], np.ones(len(px[b]))]
        l2, l1 = h1 @ f_gt.T, h2 @ f_gt
        r = (h2 * l2).sum(axis=1)
        sampson = r**2 / (l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2)
        assert (np.sqrt(sampson) < 8.0).sum() >= scene["inliers"]
        assert px[b].std(axis=0).min() > 50  # spread over pixels, not normalised


def test_freshness_fundamental_goldens_are_what_the_reference_computes(model64):
    g = golden("f64", FUNDAMENTAL)
    inputs = {k: g[k].numpy() for k in ("x_px", "T1", "T2", "x")}
    trace = make_golden.fundamental_trace(model64, inputs)
    for name, want in g.items():
        if want.dtype == torch.int64:
            assert torch.equal(trace[name], want), name
        elif name in ("F_n", "F"):
            s = 1.0 if float((trace[name] * want).sum()) > 0 else -1.0
            assert rel(s * trace[name], want) < 1e-9, name
        else:
            assert rel(trace[name], want) < 1e-9, name
