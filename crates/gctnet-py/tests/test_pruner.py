"""`gctnet.Pruner` against the command line and the PyTorch reference: the same
library behind both, so in f32 with the same options every output is bit for bit the
CLI's; in f64 the network is the reference's to the parity suites' 1e-9."""

import threading

import numpy as np
import pytest
import torch
from conftest import FIXTURE, TESTDATA, run_cli, stereo_pair

import gctnet

# The arrays `gct-infer --output x.npz` writes for a pair, by the Pruned attribute that
# holds the same values.
NPZ_FIELDS = {
    "w0": lambda p: p.w0,
    "w1": lambda p: p.w1,
    "probability": lambda p: p.probability,
    "stage_logits_0": lambda p: p.logits[0],
    "stage_logits_1": lambda p: p.logits[1],
    "stage_logits_2": lambda p: p.logits[2],
    "stage_logits_3": lambda p: p.logits[3],
    "keep_0": lambda p: p.keep[0],
    "keep_1": lambda p: p.keep[1],
    "epipolar_distance": lambda p: p.epipolar_distance,
    "network_essential": lambda p: p.network_essential,
    "network_inlier_mask": lambda p: p.network_inlier_mask,
    "essential": lambda p: p.essential,
    "inlier_mask": lambda p: p.inlier_mask,
    "num_inliers": lambda p: p.num_inliers,
    "R": lambda p: p.R,
    "t": lambda p: p.t,
    "pose_mask": lambda p: p.pose_mask,
    "robust_iterations": lambda p: p.robust.iterations,
    "robust_num_inliers": lambda p: p.robust.num_inliers,
    "robust_score": lambda p: p.robust.score,
}


def assert_same_as_cli(pruned, npz_path):
    with np.load(npz_path) as cli:
        missing = set(NPZ_FIELDS) - set(cli.files)
        assert not missing, f"the CLI wrote no {missing}"
        for name, get in NPZ_FIELDS.items():
            ours = np.asarray(get(pruned))
            theirs = cli[name].reshape(ours.shape)
            assert ours.dtype.kind == theirs.dtype.kind or name.startswith(
                ("keep", "num", "robust_")
            ), name
            assert np.array_equal(ours, theirs), f"{name} differs from the CLI's"


@pytest.fixture(scope="module")
def pruner():
    return gctnet.Pruner(threads=2)


@pytest.mark.parametrize("pair", ["motorcycle", "chessboard_01", "chessboard_03"])
def test_prune_equals_the_cli_bit_for_bit_in_f32(tmp_path, pruner, pair, motorcycle):
    xs = motorcycle if pair == "motorcycle" else stereo_pair(pair)["xs"]
    np.save(tmp_path / "xs.npy", xs)
    run_cli(tmp_path / "xs.npy", "--threads", 2, "--output", tmp_path / "cli.npz")
    assert_same_as_cli(pruner.prune(xs), tmp_path / "cli.npz")


def test_prune_pixels_equals_the_cli_with_intrinsics(tmp_path, pruner):
    px = np.load(TESTDATA / "motorcycle" / "pairs_px.npy")
    k = np.load(TESTDATA / "motorcycle" / "K1K2.npy")
    run_cli(
        TESTDATA / "motorcycle" / "pairs_px.npy",
        "--pixels",
        "--intrinsics",
        TESTDATA / "motorcycle" / "K1K2.npy",
        "--output",
        tmp_path / "cli.npz",
    )
    assert_same_as_cli(pruner.prune_pixels(px, k[0], k[1]), tmp_path / "cli.npz")
    # (fx, fy, cx, cy) is the same camera as its 3x3 K.
    k4 = [[m[0, 0], m[1, 1], m[0, 2], m[1, 2]] for m in k]
    again = pruner.prune_pixels(px, k4[0], k4[1])
    assert np.array_equal(
        again.inlier_mask, pruner.prune_pixels(px, k[0], k[1]).inlier_mask
    )


@pytest.mark.parametrize("pose", ["prefiltered", "evaluation", "inliers"])
def test_each_pose_method_equals_the_cli(tmp_path, motorcycle, pose):
    np.save(tmp_path / "xs.npy", motorcycle)
    run_cli(tmp_path / "xs.npy", "--pose", pose, "--output", tmp_path / "cli.npz")
    pruned = gctnet.Pruner(pose=pose).prune(motorcycle)
    assert pruned.pose_from == pose
    with np.load(tmp_path / "cli.npz") as cli:
        for name in ["essential", "inlier_mask", "R", "t", "w1"]:
            assert np.array_equal(NPZ_FIELDS[name](pruned), cli[name]), name


def test_options_reach_the_robust_stage_as_the_cli_flags_do(tmp_path, motorcycle):
    np.save(tmp_path / "xs.npy", motorcycle)
    run_cli(
        tmp_path / "xs.npy",
        "--robust-threshold",
        "2e-3",
        "--seed",
        7,
        "--no-local-optimisation",
        "--sprt",
        "never",
        "--threshold",
        "3e-4",
        "--output",
        tmp_path / "cli.npz",
    )
    pruner = gctnet.Pruner(
        epipolar_threshold=3e-4,
        robust=dict(
            sampson_threshold=2e-3, seed=7, local_optimisation=False, sprt="never"
        ),
    )
    assert_same_as_cli(pruner.prune(motorcycle), tmp_path / "cli.npz")


def test_float32_input_equals_the_cli_on_the_same_float32_file(
    tmp_path, pruner, motorcycle
):
    xs = motorcycle.astype(np.float32)
    np.save(tmp_path / "xs.npy", xs)
    run_cli(tmp_path / "xs.npy", "--output", tmp_path / "cli.npz")
    assert_same_as_cli(pruner.prune(xs), tmp_path / "cli.npz")


def test_strided_and_list_inputs_give_the_same_result(pruner, motorcycle):
    base = pruner.prune(motorcycle)
    wide = np.zeros((len(motorcycle), 8))
    wide[:, ::2] = motorcycle  # a view with a column stride of 2
    for xs in [wide[:, ::2], np.asfortranarray(motorcycle), motorcycle.tolist()]:
        assert np.array_equal(pruner.prune(xs).essential, base.essential)


def test_robust_essential_equals_the_cli_without_network(tmp_path, motorcycle):
    np.save(tmp_path / "xs.npy", motorcycle)
    run_cli(tmp_path / "xs.npy", "--no-network", "--output", tmp_path / "cli.npz")
    est = gctnet.robust_essential(motorcycle)
    with np.load(tmp_path / "cli.npz") as cli:
        assert np.array_equal(est.essential, cli["essential"])
        assert np.array_equal(est.inlier_mask, cli["inlier_mask"])
        assert np.array_equal(est.R, cli["R"])
        assert est.iterations == int(cli["robust_iterations"][0])


def test_scores_order_the_robust_stage_as_robust_essential_does(pruner, motorcycle):
    # The network's own order through `scores` gives the network's default pose; a
    # matcher's order gives what the robust stage alone gives with it.
    base = pruner.prune(motorcycle)
    same = pruner.prune(motorcycle, scores=base.sampling_scores)
    assert np.array_equal(same.essential, base.essential)
    order = np.linspace(1.0, 0.0, len(motorcycle))
    guided = pruner.prune(motorcycle, scores=order)
    # The network's inlier prior weights the score either way.
    prior = base.inlier_probabilities
    alone = gctnet.robust_essential(motorcycle, scores=order, inlier_probability=prior)
    assert np.array_equal(guided.essential, alone.essential)
    assert np.array_equal(guided.w1, base.w1)
    default = gctnet.robust_essential(
        motorcycle, scores=base.sampling_scores, inlier_probability=prior
    )
    assert np.array_equal(default.essential, base.essential)


def test_inlier_probabilities_are_the_latest_stage_sigmoid(pruner, motorcycle):
    out = pruner.prune(motorcycle)
    sigmoid = lambda w: 1.0 / (1.0 + np.exp(-w))
    want = sigmoid(out.logits[1])
    want[out.keep[0]] = sigmoid(out.logits[3])
    assert np.allclose(out.inlier_probabilities, want, rtol=0, atol=1e-15)
    assert np.all((out.inlier_probabilities >= 0) & (out.inlier_probabilities <= 1))


def test_batch_equals_one_pair_at_a_time(pruner, motorcycle):
    a, b = stereo_pair("chessboard_01")["xs"], stereo_pair("chessboard_03")["xs"]
    singles = [pruner.prune(x) for x in (a, b)]
    batched = pruner.prune_batch(np.stack([a, b]))
    listed = pruner.prune_batch([a, b[:1500]])
    assert np.array_equal(listed[1].essential, pruner.prune(b[:1500]).essential)
    for s, t in zip(singles, batched):
        for name in ["w0", "w1", "essential", "inlier_mask", "R", "t"]:
            assert np.array_equal(NPZ_FIELDS[name](s), NPZ_FIELDS[name](t)), name
    assert np.array_equal(listed[0].w1, singles[0].w1)


def test_f64_matches_the_pytorch_reference():
    from gctnet_tools.fixtures import golden as make_golden

    torch.set_num_threads(1)
    x = np.load(TESTDATA / "golden" / "f64" / "b2_n256" / "x.npy")  # [B, 1, N, 4]
    reference = make_golden.load_fixture_model(FIXTURE).double()
    with torch.no_grad():
        ref = reference(torch.from_numpy(x))
    pruner = gctnet.Pruner(FIXTURE, precision="f64", pose="evaluation")
    ours = pruner.prune_batch(x[:, 0])
    rel = lambda a, b: np.abs(a - b).max() / np.abs(b).max()
    for b, pruned in enumerate(ours):
        for stage in range(4):
            assert rel(pruned.logits[stage], ref.logits[stage][b].numpy()) < 1e-9
        for block in range(2):
            assert np.array_equal(pruned.keep[block], ref.keep[block][b].numpy())
        e_ref = ref.e_hat[b].numpy().reshape(3, 3)
        e = pruned.network_essential * np.sign(np.vdot(pruned.network_essential, e_ref))
        assert np.abs(e - e_ref).max() < 1e-9
        assert rel(pruned.epipolar_distance, ref.ed[b].numpy()) < 1e-9


def test_an_oanet_checkpoint_matches_oanets_own_outputs():
    """An OANet file (random weights saved by OANet's code, converted) through the same
    Pruner: every stage's logits and the last E as OANet's code recorded them, no DS-block
    fields, every match kept."""
    model = TESTDATA / "oanet-model"
    xs = np.load(model / "plain-input.npz")["xs"][:, 0]  # [B, N, 4]
    oanet = np.load(model / "plain-oanet.npz")
    pruner = gctnet.Pruner(model / "plain.safetensors", precision="f64")
    rel = lambda a, b: np.abs(a - b).max() / np.abs(b).max()
    for b, pruned in enumerate(pruner.prune_batch(xs)):
        stages = ["weights_init", "weights_iter.0"]
        assert len(pruned.logits) == len(stages)
        for logits, stage in zip(pruned.logits, stages):
            assert rel(logits, oanet[f"{stage}.logits"][b]) < 1e-9
        e_ref = oanet["weights_iter.0.E"][b].reshape(3, 3)
        e = pruned.network_essential * np.sign(np.vdot(pruned.network_essential, e_ref))
        assert np.abs(e - e_ref).max() < 1e-9
        assert pruned.w0 is None and pruned.w1 is None and pruned.keep == ()
        assert np.array_equal(pruned.final_kept, np.arange(xs.shape[1]))


def test_side_channels_reach_an_oanet_checkpoint_that_reads_them():
    """The `sides` fixture (ratio and mutual check after the coordinates): with its side
    channels every stage's logits are OANet's recorded ones; without them it is refused,
    naming the shape it needs."""
    model = TESTDATA / "oanet-model"
    data = np.load(model / "sides-input.npz")
    oanet = np.load(model / "sides-oanet.npz")
    pruner = gctnet.Pruner(model / "sides.safetensors", precision="f64")
    rel = lambda a, b: np.abs(a - b).max() / np.abs(b).max()
    stages = ["weights_init", "weights_iter.0", "weights_iter.1"]
    for b in range(data["xs"].shape[0]):
        pruned = pruner.prune(data["xs"][b, 0], sides=data["sides"][b])
        assert len(pruned.logits) == len(stages)
        for logits, stage in zip(pruned.logits, stages):
            assert rel(logits, oanet[f"{stage}.logits"][b]) < 1e-9
    with pytest.raises(ValueError, match=r"\[B, N, 6\]"):
        pruner.prune(data["xs"][0, 0])


def test_one_pruner_shared_by_threads_gives_the_one_thread_results(pruner):
    pairs = [
        stereo_pair(n)["xs"]
        for n in ["chessboard_01", "chessboard_02", "chessboard_03"]
    ]
    pairs += [p[::-1].copy() for p in pairs]
    expected = [pruner.prune(p).essential for p in pairs]
    got = [None] * len(pairs)

    def work(i):
        got[i] = pruner.prune(pairs[i]).essential

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(pairs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for e, g in zip(expected, got):
        assert np.array_equal(e, g)


def test_the_gil_is_released_while_pruning(motorcycle):
    # While a thread prunes, this one keeps running Python: with the GIL held for the
    # whole call it could not count at all until the call returned.
    pruner = gctnet.Pruner(threads=1)
    done = threading.Event()
    counted = 0

    def work():
        for _ in range(3):
            pruner.prune(motorcycle)
        done.set()

    worker = threading.Thread(target=work)
    worker.start()
    while not done.is_set():
        counted += 1
    worker.join()
    assert counted > 1000


def test_properties_and_help_describe_the_pruner():
    p = gctnet.Pruner(precision="bf16", threads=1)
    assert (p.precision, p.backend, p.threads, p.pose) == ("bf16", "fused", 1, "robust")
    assert p.bf16_kernel in ("amx", "avx512-bf16", "emulated")
    assert p.min_points == 32
    assert "camera-normalised" in gctnet.Pruner.prune.__doc__
    assert "weights" in gctnet.Pruner.__doc__ and "backend" in gctnet.Pruner.__doc__
    assert gctnet.Pruner.__text_signature__.startswith("(weights=None")


def test_weights_as_bytes_equal_weights_as_a_file(motorcycle):
    a = gctnet.Pruner(FIXTURE).prune(motorcycle)
    b = gctnet.Pruner(FIXTURE.read_bytes()).prune(motorcycle)
    assert np.array_equal(a.w1, b.w1)


F_FIELDS = {
    "fundamental": lambda p: p.fundamental.fundamental,
    "planar": lambda p: p.fundamental.planar,
    "plane_inliers": lambda p: p.fundamental.plane_inliers,
    "inlier_mask": lambda p: p.inlier_mask,
    "essential": lambda p: p.essential,
    "R": lambda p: p.R,
    "t": lambda p: p.t,
    "robust_iterations": lambda p: p.fundamental.iterations,
}


@pytest.mark.parametrize("with_k", [True, False])
def test_prune_fundamental_equals_the_cli(tmp_path, pruner, with_k):
    px_file = TESTDATA / "motorcycle" / "pairs_px.npy"
    k_file = TESTDATA / "motorcycle" / "K1K2.npy"
    k = np.load(k_file)
    flags = ["--intrinsics", k_file, "--model", "fundamental"] if with_k else []
    run_cli(
        px_file, "--pixels", *flags, "--threads", 2, "--output", tmp_path / "cli.npz"
    )
    px = np.load(px_file)
    pruned = (
        pruner.prune_fundamental(px, k[0], k[1])
        if with_k
        else (pruner.prune_fundamental(px))
    )
    assert pruned.model == "fundamental" and pruned.pose_from == "fundamental"
    assert pruned.robust is None and pruned.network_fundamental is None
    with np.load(tmp_path / "cli.npz") as cli:
        for name, get in F_FIELDS.items():
            ours = np.asarray(get(pruned))
            assert np.array_equal(ours, cli[name].reshape(ours.shape)), name
    # E is K2^T F K1 with the intrinsics given.
    if with_k:
        e = k[1].T @ pruned.fundamental.fundamental @ k[0]
        assert np.allclose(pruned.essential, e / np.linalg.norm(e), atol=1e-12)
        assert np.allclose(pruned.fundamental.essential(k[0], k[1]), pruned.essential)
    with pytest.raises(gctnet.InvalidOptionError, match="K1 and K2"):
        pruner.prune_fundamental(px, k[0])


def test_robust_fundamental_equals_the_cli_and_agrees_with_opencv(tmp_path):
    import cv2

    px_file = TESTDATA / "motorcycle" / "pairs_px.npy"
    run_cli(px_file, "--pixels", "--no-network", "--output", tmp_path / "cli.npz")
    px = np.load(px_file)
    est = gctnet.robust_fundamental(px)
    with np.load(tmp_path / "cli.npz") as cli:
        assert np.array_equal(est.fundamental, cli["fundamental"])
        assert np.array_equal(est.inlier_mask, cli["inlier_mask"])
    assert not est.planar and est.num_inliers == est.inlier_mask.sum()
    # OpenCV's USAC_MAGSAC at the same 1 px finds nearly the same inliers.
    _, mask = cv2.findFundamentalMat(
        px[:, :2].copy(), px[:, 2:].copy(), cv2.USAC_MAGSAC, 1.0, 0.999, 10000
    )
    mask = mask.ravel().astype(bool)
    agree = np.mean(mask == est.inlier_mask)
    assert agree > 0.95, agree
    loose = gctnet.robust_fundamental(px, sampson_threshold=3.0, seed=4)
    assert loose.num_inliers > est.num_inliers
    with pytest.raises(gctnet.InputError):
        gctnet.robust_fundamental(px[:6])
    with pytest.raises(gctnet.InvalidOptionError):
        gctnet.robust_fundamental(px, sampson_threshold=-1.0)


def test_pairs_carry_their_intrinsics():
    import json

    cal = json.loads((TESTDATA / "stereo_pairs" / "calibration.json").read_text())
    data = gctnet.Dataset(TESTDATA / "stereo_pairs")
    k1, k2 = data[0].K
    assert np.array_equal(k1, np.array(cal["calibration"]["K1"]))
    assert np.array_equal(k2, np.array(cal["calibration"]["K2"]))
