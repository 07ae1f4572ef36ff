"""The shared baseline loop (evaluation.baselines), the network's sampling order
(evaluation.network_order) and the PoseLib and pycolmap baselines
(evaluation.poselib_baselines). The loop and the order run everywhere; the tests that
call PoseLib or pycolmap (bench/requirements.txt) are skipped where they are not
installed, as in CI."""

import json
import math
import stat
import sys

import numpy as np
import pytest

from gctnet_tools.evaluation import baselines, evaluate, metrics, network_order
from gctnet_tools.evaluation import poselib_baselines as plb
from gctnet_tools.fixtures.geometry_cases import skew

NO_POSELIB = "poselib is not installed (bench/requirements.txt; CI installs python/requirements.txt only)"
NO_PYCOLMAP = "pycolmap is not installed (bench/requirements.txt; CI installs python/requirements.txt only)"


def sigmoid(w):
    return 1 / (1 + math.exp(-w))


def scene(rng, n, outliers=0, noise=0.0, r=None, t=None):
    """n points in front of both cameras, the last `outliers` rows replaced by uniform
    ones; (xs, labels, R, t) with X2 = R X1 + t."""
    if r is None:
        a = np.deg2rad(8.0)
        r = np.array(
            [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
        )
    t = np.array([-1.0, 0.1, 0.2]) if t is None else t
    t = t / np.linalg.norm(t)
    pts = rng.uniform([-2, -2, 4], [2, 2, 10], (n, 3))
    p2 = pts @ r.T + t
    xs = np.concatenate([pts[:, :2] / pts[:, 2:], p2[:, :2] / p2[:, 2:]], 1)
    xs += rng.normal(scale=noise, size=xs.shape)
    labels = np.ones(n, bool)
    if outliers:
        xs[n - outliers :] = rng.uniform(-0.5, 0.5, (outliers, 4))
        labels[n - outliers :] = False
    return xs, labels, r, t


def sampson(e, x):
    x1 = np.c_[x[:, :2], np.ones(len(x))]
    x2 = np.c_[x[:, 2:], np.ones(len(x))]
    ex1, etx2 = x1 @ e.T, x2 @ e
    num = np.sum(x2 * ex1, axis=1)
    return np.abs(num) / np.sqrt(
        ex1[:, 0] ** 2 + ex1[:, 1] ** 2 + etx2[:, 0] ** 2 + etx2[:, 1] ** 2
    )


# --- the network's order -------------------------------------------------------------


def test_sampling_scores_follow_the_rust_formula_by_hand():
    # Six rows; the first DS block keeps rows 4, 1, 3 (in that order), the second keeps
    # entry 2 of those, i.e. row 3.
    out = {
        "stage_logits_1": np.array([0.0, 2.0, -2.0, 1.0, 3.0, -1.0]),
        "stage_logits_3": np.array([-1.0, 0.5, 2.0]),
        "keep_0": np.array([4, 1, 3]),
        "keep_1": np.array([2]),
    }
    s = network_order.sampling_scores(out)
    expected = [
        sigmoid(0.0),
        1 + sigmoid(0.5),
        sigmoid(-2.0),
        2 + sigmoid(2.0),
        1 + sigmoid(-1.0),
        sigmoid(-1.0),
    ]
    np.testing.assert_allclose(s, expected, rtol=1e-15)
    # Highest first: the eight-point survivor, then keep_0 by stage 3, then the rest by
    # stage 1 (whatever their stage-1 logit: row 4's 3.0 does not lift it above row 1).
    np.testing.assert_array_equal(network_order.order(s), [3, 1, 4, 0, 5, 2])
    # Ties keep the input order.
    np.testing.assert_array_equal(
        network_order.order([1.0, 2.0, 1.0, 2.0]), [1, 3, 0, 2]
    )
    with pytest.raises(ValueError, match="keep_0"):
        network_order.sampling_scores({**out, "keep_0": np.array([4, 1])})


STUB = """#!{python}
import sys, numpy as np
args = sys.argv[1:]
x = np.load(args[0])
assert x.dtype == np.float32 and x.ndim == 2 and x.shape[1] == 4, x.shape
assert args[1] == "-o" and args[2].endswith(".npz"), args
assert "--threads" in args and "--pose" in args, args
with open({calls!r}, "a") as f:
    f.write(" ".join(args[3:]) + "\\n")
n = len(x)
order = np.argsort(-x[:, 0], kind="stable")
np.savez(args[2], stage_logits_0=x[:, 1], stage_logits_1=x[:, 0].astype(np.float64),
         stage_logits_2=np.zeros(n // 2), stage_logits_3=x[order[: n // 2], 0],
         keep_0=order[: n // 2].astype(np.int64), keep_1=np.arange(n // 4),
         inlier_mask=np.zeros(n, bool))
"""


def test_network_outputs_run_the_binary_once_and_then_read_the_cache(tmp_path):
    binary = tmp_path / "gct-infer"
    calls = tmp_path / "calls.txt"
    binary.write_text(STUB.format(python=sys.executable, calls=str(calls)))
    binary.chmod(binary.stat().st_mode | stat.S_IEXEC)
    xs = np.random.default_rng(0).uniform(-1, 1, (40, 4))
    cache = tmp_path / "cache"
    net = network_order.NetworkOutputs(binary, cache)
    first = net(xs)
    assert net.runs == 1 and len(calls.read_text().splitlines()) == 1
    assert sorted(first) == sorted(network_order.FIELDS)
    np.testing.assert_array_equal(first["stage_logits_1"], xs[:, 0].astype(np.float32))
    # A second instance without a binary finds the pair in the cache, keyed by its
    # float32 values; a different pair is not there.
    cached = network_order.NetworkOutputs(None, cache)
    for k in network_order.FIELDS:
        np.testing.assert_array_equal(cached(xs)[k], first[k])
    assert cached.runs == 0 and len(calls.read_text().splitlines()) == 1
    with pytest.raises(FileNotFoundError, match="no cached network outputs"):
        cached(xs[::-1])
    # The stub's logits are x1 at every stage, keep_0 the top half by x1 and keep_1 its
    # first half: the order is by x1, descending.
    o = net.order(xs)
    np.testing.assert_array_equal(o, np.argsort(-xs[:, 0].astype(np.float32)))


# --- the shared loop ------------------------------------------------------------------


def test_run_config_hands_the_permuted_rows_and_scores_against_the_permuted_labels():
    rng = np.random.default_rng(1)
    xs, labels, r, t = scene(rng, 50, outliers=10)
    pairs = [("a", xs, labels, r, t), ("b", xs, labels, r, t)]
    perms = [rng.permutation(50), None]
    seen = []

    def estimate(x, seed):
        seen.append((x.copy(), seed))
        # An oracle: the true pose, and "inlier" where the row matches the inlier rows.
        inl = (x[:, None, :] == xs[labels][None]).all(-1).any(1)
        return (r, t), inl

    out = baselines.run_config(pairs, estimate, 7, perms)
    np.testing.assert_array_equal(seen[0][0], xs[perms[0]])
    np.testing.assert_array_equal(seen[1][0], xs)
    assert [s for _, s in seen] == [7, 7]
    assert set(baselines.KEYS) <= set(out)
    assert out["precision"] == out["recall"] == out["f1"] == 1.0
    assert out["map5"] == 1.0 and out["failures"] == 0
    assert out["cpu_ms_per_pair"] >= 0 and out["ms_per_pair"] >= 0

    def fail(x, seed):
        return None, np.zeros(len(x), bool)

    out = baselines.run_config(pairs[:1], fail, 0)
    assert out["failures"] == 1 and out["map20"] == 0.0
    assert (out["median_err_q"], out["median_err_t"]) == evaluate.FAILED


def test_mean_std_and_markdown():
    runs = [dict.fromkeys(baselines.KEYS, 1.0), dict.fromkeys(baselines.KEYS, 3.0)]
    m = baselines.mean_std(runs)
    assert m["seeds"] == 2 and m["map5"] == 2.0
    assert m["std"]["cpu_ms_per_pair"] == pytest.approx(math.sqrt(2.0))
    table = baselines.markdown({"pairs": 1, "methods": {"x": m}})
    row = table.splitlines()[2].split(" | ")
    assert row[0] == "| x" and row[1] == "2.000 ± 1.414"
    assert table.splitlines()[0].count("|") == table.splitlines()[2].count("|")
    assert baselines.mean_std(runs[:1])["std"]["map5"] == 0.0


def test_prosac_needs_the_network_and_unknown_configurations_are_refused(tmp_path):
    with pytest.raises(ValueError, match="network"):
        plb.baselines([], 1, ["poselib-prosac@1k"], None)
    with pytest.raises(SystemExit, match="unknown configuration"):
        plb.main([str(tmp_path), "--configs", "poselib@7k"])
    assert set(metrics.KEYS) < set(baselines.KEYS)


# --- PoseLib and pycolmap -------------------------------------------------------------


def test_poselib_threshold_is_the_sampson_error_on_normalised_coordinates():
    pytest.importorskip("poselib", reason=NO_POSELIB)
    # Rows with Sampson errors spread over 1e-4..1e-2 around the true E: the mask
    # follows Sampson < 1e-3 under PoseLib's pose, not the squared error nor its root.
    rng = np.random.default_rng(5)
    xs, _, r, t = scene(rng, 3000)
    scale = np.exp(rng.uniform(np.log(1e-4), np.log(1e-2), (3000, 1)))
    xs[:, 2:] += rng.normal(size=(3000, 2)) * scale
    est = plb.poselib_estimator(10_000, False)
    (r_est, t_est), mask = est(xs, 0)
    s = sampson(skew(t_est) @ r_est, xs)
    # PoseLib's mask comes from its RANSAC model, the pose from the refinement after:
    # rows within 20 % of the threshold may differ, no others.
    clear = np.abs(s / plb.THRESHOLD - 1) > 0.2
    assert np.mean(~clear) < 0.2
    np.testing.assert_array_equal(mask[clear], s[clear] < plb.THRESHOLD)
    for wrong in (plb.THRESHOLD**2, math.sqrt(plb.THRESHOLD)):
        assert np.mean(mask != (s < wrong)) > 0.1


def test_pycolmap_threshold_is_the_sampson_error_on_normalised_coordinates():
    pytest.importorskip("pycolmap", reason=NO_PYCOLMAP)
    rng = np.random.default_rng(6)
    xs, _, r, t = scene(rng, 3000)
    scale = np.exp(rng.uniform(np.log(1e-4), np.log(1e-2), (3000, 1)))
    xs[:, 2:] += rng.normal(size=(3000, 2)) * scale
    import pycolmap

    cam = pycolmap.Camera(model="PINHOLE", width=2, height=2, params=[1.0, 1, 0, 0])
    opt = pycolmap.RANSACOptions(max_error=plb.THRESHOLD, random_seed=0)
    res = pycolmap.estimate_essential_matrix(xs[:, :2], xs[:, 2:], cam, cam, opt)
    s = sampson(np.asarray(res["E"]), xs)
    # Its mask is that of its returned E: Sampson < max_error exactly (up to rounding
    # at the threshold itself).
    clear = np.abs(s / plb.THRESHOLD - 1) > 1e-9
    np.testing.assert_array_equal(
        np.asarray(res["inlier_mask"], bool)[clear], s[clear] < plb.THRESHOLD
    )


@pytest.mark.parametrize(
    "config", ["poselib@1k", "poselib-prosac@1k", "poselib@10k", "pycolmap@10k"]
)
def test_baselines_recover_the_pose_of_a_clean_scene(tmp_path, config):
    library = plb.CONFIGS[config][0]
    pytest.importorskip(
        library, reason=NO_POSELIB if library == "poselib" else NO_PYCOLMAP
    )
    rng = np.random.default_rng(3)
    xs, labels, r, t = scene(rng, 300, outliers=60, noise=1e-4)
    pairs = [("p", xs, labels, r, t)]

    def network(x):
        # Outputs that rank the true inliers first: PROSAC on this order samples them.
        n = len(x)
        keep_0 = np.r_[np.flatnonzero(labels), np.flatnonzero(~labels)][: n // 2]
        return {
            "stage_logits_1": np.where(labels, 1.0, -1.0),
            "stage_logits_3": np.zeros(n // 2),
            "keep_0": keep_0,
            "keep_1": np.arange(n // 4),
        }

    out = plb.baselines(pairs, seeds=2, configs=[config], network=network)
    m = out["methods"][config]
    assert m["seeds"] == 2 and set(baselines.KEYS) <= set(m)
    assert m["map5"] == 1.0 and m["failures"] == 0
    assert m["median_err_q"] < 0.1 and m["median_err_t"] < 0.5
    assert m["precision"] == 1.0 and m["recall"] > 0.95


def test_cli_writes_json_with_versions_and_machine(tmp_path, capsys):
    pytest.importorskip("poselib", reason=NO_POSELIB)
    rng = np.random.default_rng(4)
    xs, labels, r, t = scene(rng, 200, outliers=20)
    np.savez(tmp_path / "p.npz", xs=xs, R=r, t=t, labels=labels)
    out_json = tmp_path / "out.json"
    argv = [str(tmp_path), "--seeds", "1", "--configs", "poselib@1k"]
    assert plb.main(argv + ["--json", str(out_json), "--markdown"]) == 0
    assert capsys.readouterr().out.startswith("| method |")
    res = json.loads(out_json.read_text())
    assert list(res["methods"]) == ["poselib@1k"] and res["pairs"] == 1
    assert res["versions"]["poselib"] == "2.0.5" and res["threshold"] == 1e-3
    assert res["command"].startswith(
        "python -m gctnet_tools.evaluation.poselib_baselines"
    )
    assert {"cpu", "date", "load_average"} <= set(res["machine"])
