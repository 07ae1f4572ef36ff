"""Training smoke tests at toy scale on the CPU (seconds): the loss is finite,
it falls on a fixed batch, checkpoints have the authors' format, and resuming
reproduces an uninterrupted run exactly."""

import json
import pathlib

import numpy as np
import pytest
import torch

from gctnet_tools import convert, reference, synthetic, training
from gctnet_tools.evaluation import evaluate

TOY = {"channels": 16, "gcet_clusters": 8, "gcgt_clusters": 16, "res_blocks": 1}


def toy_model(seed=0):
    torch.manual_seed(seed)
    return reference.GCTNet(reference.GCTNetConfig.from_dict(TOY))


def toy_batch(seed=0, b=4, n=96):
    g = torch.Generator()
    g.manual_seed(seed)
    return synthetic.generate(b, n, g)


def test_classification_loss_balances_and_weights():
    # Against a hand computation: 1 positive (ed 0 -> eta = e^-1), 3 negatives;
    # pos_weight = 3.
    logits = torch.tensor([[2.0, -1.0, 0.5, 0.0]])
    ed = torch.tensor([[0.0, 1.0, 1.0, 1.0]], dtype=torch.float64)
    z = 2.0 * torch.exp(torch.tensor(-1.0))
    expect = (
        3 * -torch.log(torch.sigmoid(z))
        - torch.log(torch.sigmoid(torch.tensor([1.0, -0.5, 0.0]))).sum()
    ) / 4
    torch.testing.assert_close(training.classification_loss(logits, ed), expect)


def test_essential_loss_is_zero_at_gt_and_clamped():
    pb = toy_batch()
    e_gt = synthetic.essential_from_pose(pb.R, pb.t).reshape(-1, 9)
    assert float(training.essential_loss(e_gt, pb.virt)) < 1e-8
    wrong = torch.eye(3, dtype=torch.float64).expand(pb.R.shape[0], 3, 3).reshape(-1, 9)
    value = float(training.essential_loss(wrong, pb.virt))
    assert 0 < value <= training.ESS_MARGIN


def test_loss_finite_and_decreases_on_a_fixed_batch():
    torch.set_num_threads(1)
    model = toy_model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = toy_batch()
    losses = []
    for i in range(30):
        parts = training.train_step(model, opt, batch, use_essential=i >= 10)
        assert parts is not None and all(
            map(lambda v: v == v and abs(v) < 1e6, parts.values())
        )
        losses.append(parts["cls"])
    assert sum(losses[-5:]) / 5 < 0.8 * losses[0]


def test_bf16_autocast_step_runs_with_fp32_geometry():
    model = toy_model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    parts = training.train_step(
        model, opt, toy_batch(), use_essential=True, autocast_dtype=torch.bfloat16
    )
    assert parts is not None and parts["loss"] == parts["loss"]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(toy_batch().xs)
    assert out.logits[0].dtype == torch.bfloat16  # the network did run in bf16
    assert out.e_hat.dtype == torch.float32 and out.ed.dtype == torch.float32


def run(out, iterations, resume=False, extra=()):
    argv = [
        "--out", str(out), "--iterations", str(iterations), "--batch-size", "3", "--n", "64",
        "--val-every", "2", "--log-every", "1", "--val-pairs", "2", "--val-n", "64",
        "--ess-warmup", "2", "--model-config", json.dumps(TOY), "--seed", "5",
    ]  # fmt: skip
    return training.main(argv + (["--resume"] if resume else []) + list(extra))


def test_checkpoint_format_and_resume_is_exact(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    run(straight, 4)
    run(split, 2)
    first = torch.load(split / "checkpoint.pth", weights_only=True)
    assert first["epoch"] == 2
    run(split, 4, resume=True)
    a = torch.load(straight / "checkpoint.pth", weights_only=True)
    b = torch.load(split / "checkpoint.pth", weights_only=True)
    assert {"epoch", "state_dict", "best_acc", "optimizer"} <= set(a)
    assert a["epoch"] == b["epoch"] == 4
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    # Resume changed the weights (it trained) and reproduced them bit for bit.
    assert not torch.equal(
        first["state_dict"]["linear.weight"], b["state_dict"]["linear.weight"]
    )
    assert torch.equal(a["generator"], b["generator"])
    best = torch.load(straight / "model_best.pth", weights_only=True)
    assert isinstance(best["best_acc"], float) and best["epoch"] in (2, 4)
    lines = [json.loads(x) for x in (straight / "log.jsonl").read_text().splitlines()]
    vals = [x for x in lines if "val" in x]
    assert {"synthetic", "motorcycle"} <= set(vals[-1]["val"])
    assert {"mAP@5", "mAP@20", "precision", "recall", "f1"} <= set(
        vals[-1]["val"]["synthetic"]
    )


def test_snapshots_keep_every_validated_iteration_and_convert(tmp_path):
    out = tmp_path / "run"
    run(out, 4, extra=["--keep-snapshots", "--val-real", str(evaluate.STEREO_PAIRS)])
    lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    real = [x["val"]["real"] for x in lines if "val" in x]
    assert len(real) == 2 and {"mAP@5", "f1"} <= set(real[-1])
    snaps = sorted((out / "snapshots").glob("*.pth"))
    assert [p.name for p in snaps] == ["it000002.pth", "it000004.pth"]
    last = torch.load(snaps[-1], weights_only=True)
    ck = torch.load(out / "checkpoint.pth", weights_only=True)
    assert last["epoch"] == 4 and set(last) == {"epoch", "state_dict", "config"}
    for k, v in ck["state_dict"].items():
        assert torch.equal(last["state_dict"][k], v), k
    first = torch.load(snaps[0], weights_only=True)
    assert not torch.equal(
        first["state_dict"]["linear.weight"], last["state_dict"]["linear.weight"]
    )
    # The converter reads a snapshot as it reads the authors' checkpoints.
    assert convert.main([str(snaps[0]), "-o", str(tmp_path / "s.safetensors")]) == 0
    assert (tmp_path / "s.safetensors").stat().st_size > 0


def test_essential_loss_switches_on_by_iteration_or_by_time(tmp_path):
    def flags(out):
        lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
        return [x["ess_on"] for x in lines if "ess_on" in x]

    run(tmp_path / "a", 4)  # --ess-warmup 2: off for iterations 0, 1
    assert flags(tmp_path / "a") == [False, False, True, True]
    extra = [
        "--ess-warmup",
        "100",
        "--time-budget",
        "3600",
        "--ess-warmup-frac",
        "1e-9",
    ]
    run(tmp_path / "b", 3, extra=extra)
    assert flags(tmp_path / "b") == [True, True, True]


def test_resume_without_checkpoint_is_an_error(tmp_path):
    with pytest.raises(SystemExit, match="no such file"):
        run(tmp_path, 2, resume=True)


def test_export_parts_and_join_round_trip(tmp_path):
    run(tmp_path / "run", 2)
    best = tmp_path / "run" / "model_best.pth"
    parts = training.export_parts(best, tmp_path / "parts", part_bytes=20_000)
    assert len(parts) > 2
    joined = training.join_parts(
        tmp_path / "parts", "model_best", tmp_path / "joined.pth"
    )
    a = torch.load(best, weights_only=True)
    b = torch.load(joined, weights_only=True)
    assert list(a["state_dict"]) == list(b["state_dict"])
    assert all(
        torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"]
    )
    assert b["epoch"] == a["epoch"] and b["best_acc"] == a["best_acc"]
    parts[0].unlink()
    with pytest.raises(SystemExit, match="parts"):
        training.join_parts(tmp_path / "parts", "model_best", tmp_path / "again.pth")


def test_full_size_export_fits_the_device_file_limit(tmp_path):
    model = reference.GCTNet()
    ck = tmp_path / "model_best.pth"
    torch.save({"epoch": 1, "state_dict": model.state_dict(), "best_acc": 0.0}, ck)
    parts = training.export_parts(ck, tmp_path / "parts")
    assert len(parts) == 2
    assert all(p.stat().st_size < 16 * 2**20 for p in parts)


def test_pose_errors_and_map_against_known_rotations():
    import math

    import numpy as np

    from gctnet_tools.evaluation import evaluate

    def rz(deg):
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])

    for deg in (0.5, 7.0, 30.0, 170.0):
        eq, et = evaluate.pose_errors(
            rz(deg), np.array([0, 0, -2.0]), np.eye(3), np.array([0, 0, 1.0])
        )
        assert abs(eq - deg) < 1e-6
        assert et < 1e-5  # the translation error ignores sign and scale
    _, et = evaluate.pose_errors(
        np.eye(3), np.array([1.0, 1.0, 0]), np.eye(3), np.array([1.0, 0, 0])
    )
    assert abs(et - 45.0) < 1e-6
    # Three pairs with max errors 3, 12 and 50 deg: accuracies at 5/10/15/20 are
    # 1/3, 1/3, 2/3, 2/3.
    m = evaluate.map_scores([(3.0, 1.0), (2.0, 12.0), (50.0, 1.0)])
    assert abs(m["mAP@5"] - 1 / 3) < 1e-12
    assert abs(m["mAP@10"] - 1 / 3) < 1e-12
    assert abs(m["mAP@20"] - 0.5) < 1e-12
    assert evaluate.prf(np.array([1, 1, 0, 0], bool), np.array([1, 0, 1, 0], bool)) == (
        0.5,
        0.5,
        0.5,
    )


def test_opencv_baseline_solves_the_bundled_pair():
    from gctnet_tools.evaluation import evaluate

    m = evaluate.evaluate_opencv("RANSAC", evaluate.motorcycle_dataset())
    assert m["mAP@5"] == 1.0 and m["err_q_median"] < 1.0


def test_npz_pairs_dataset_reads_the_bundled_real_set():
    d = evaluate.npz_pairs_dataset()
    assert d.xs.shape == (14, 2000, 4) and d.labels.shape == (14, 2000)
    # The same Motorcycle pair as its own directory holds it (pairs.npy, labels.npy,
    # gt.json), read by the other loader.
    m = evaluate.motorcycle_dataset()
    i = sorted(p.stem for p in evaluate.STEREO_PAIRS.glob("*.npz")).index("motorcycle")
    np.testing.assert_array_equal(d.xs[i], m.xs[0])
    np.testing.assert_array_equal(d.labels[i], m.labels[0])
    np.testing.assert_allclose(d.R[i], m.R[0]) and np.testing.assert_allclose(
        d.t[i], m.t[0]
    )
    with pytest.raises(ValueError, match="no .npz pairs"):
        evaluate.npz_pairs_dataset(evaluate.REPO / "docs")


def test_curriculum_widens_the_outlier_range_to_the_full_one():
    full = synthetic.SyntheticConfig().outlier_ratio
    assert training.curriculum_config(0, 0).outlier_ratio == full
    assert training.curriculum_config(0, 100).outlier_ratio == training.CURRICULUM_START
    mid = training.curriculum_config(50, 100).outlier_ratio
    assert mid == pytest.approx(
        tuple((a + b) / 2 for a, b in zip(training.CURRICULUM_START, full))
    )
    assert training.curriculum_config(100, 100).outlier_ratio == full
    # The stereo-rig share passes through at every stage of the curriculum.
    assert training.curriculum_config(0, 0).stereo_rig_prob == 0.0
    for it in (0, 50, 100):
        assert training.curriculum_config(it, 100, 0.3).stereo_rig_prob == 0.3


def test_load_model_reads_a_converted_file_and_refuses_a_missing_one():
    fixture = pathlib.Path(__file__).resolve().parents[2] / "testdata" / "fixture"
    from safetensors.torch import load_file

    path = fixture / "gctnet-random.safetensors"
    model = evaluate.load_model(str(path))
    stored = load_file(str(path))
    state = model.state_dict()
    assert all(torch.equal(state[k], v.float()) for k, v in stored.items())
    with pytest.raises(SystemExit, match="no such file"):
        evaluate.load_model(str(fixture / "absent.safetensors"))
