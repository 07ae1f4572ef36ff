"""The evaluation pieces (`Dataset`, `pose_error`, `precision_recall_f1`, `summarise`)
against the committed metric cases and `gct-infer eval`, and `match_images` against
`gct-infer match`."""

import json

import numpy as np
import pytest
from conftest import TESTDATA, run_cli, stereo_pair

import gctnet


@pytest.mark.parametrize(
    "case",
    json.loads((TESTDATA / "eval_metrics" / "cases.json").read_text()),
    ids=lambda c: c["name"],
)
def test_summarise_agrees_with_the_reference_metrics(case):
    errors = np.array(case["errors_rad"])
    prf = [
        gctnet.precision_recall_f1(m["predicted"], m["labels"]) for m in case["masks"]
    ]
    failed = [tuple(e) == gctnet.FAILED_POSE_ERROR for e in errors]
    got = gctnet.summarise(
        errors[:, 0],
        errors[:, 1],
        failed=failed,
        precision=[p[0] for p in prf],
        recall=[p[1] for p in prf],
        f1=[p[2] for p in prf],
    )
    for key, value in case["expected"].items():
        assert abs(got[key] - value) < 1e-9, key


def test_pose_error_is_the_angle_between_rotations_and_directions():
    c, s = np.cos(0.1), np.sin(0.1)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    err_q, err_t = gctnet.pose_error(rz, [1.0, 0, 0], np.eye(3), [0, 2.0, 0])
    assert abs(err_q - 0.1) < 1e-12 and abs(err_t - np.pi / 2) < 1e-12
    # The translation's sign is not observable from E: opposite directions are 0 apart
    # (up to the authors' clip of the cosine to 1 - 1e-15, acos of which is 4.5e-8).
    assert gctnet.pose_error(np.eye(3), [0, 0, -1.0], np.eye(3), [0, 0, 3.0])[1] < 1e-7


def test_dataset_reads_the_npz_pairs_as_stored():
    data = gctnet.Dataset(TESTDATA / "stereo_pairs")
    assert len(data) == 14
    pair = data[0]
    stored = stereo_pair(pair.name)
    assert np.array_equal(pair.xs, stored["xs"])
    assert np.array_equal(pair.R, stored["R"]) and np.array_equal(pair.t, stored["t"])
    assert np.array_equal(pair.labels, stored["labels"])
    assert data[-1].name == data[13].name


def test_a_loop_over_the_set_gives_the_cli_evaluation(tmp_path):
    # What gctnet.ray computes per pair, in one process: the CLI's rows and summary.
    run_cli(
        "eval",
        TESTDATA / "stereo_pairs",
        "--methods",
        "network+robust",
        "--seeds",
        1,
        "--output",
        tmp_path / "rows.json",
        "--limit",
        4,
    )
    cli = {r["pair"]: r for r in json.loads((tmp_path / "rows.json").read_text())}
    data, pruner = gctnet.Dataset(TESTDATA / "stereo_pairs"), gctnet.Pruner()
    for i in range(4):
        pair = data[i]
        pruned = pruner.prune(pair.xs)
        err_q, err_t = gctnet.pose_error(pruned.R, pruned.t, pair.R, pair.t)
        row = cli[pair.name]
        assert np.degrees(err_q) == pytest.approx(row["err_q_deg"], abs=1e-12)
        assert np.degrees(err_t) == pytest.approx(row["err_t_deg"], abs=1e-12)
        assert pruned.num_inliers == row["predicted"]
        p, r, f1 = gctnet.precision_recall_f1(pruned.inlier_mask, pair.labels)
        assert (p, r, f1) == (row["precision"], row["recall"], row["f1"])


def test_match_images_equals_the_cli_match(tmp_path):
    left, right = (
        TESTDATA / "motorcycle" / "left.png",
        TESTDATA / "motorcycle" / "right.png",
    )
    k = np.load(TESTDATA / "motorcycle" / "K1K2.npy")
    run_cli(
        "match",
        left,
        right,
        "--intrinsics",
        TESTDATA / "motorcycle" / "K1K2.npy",
        "--output",
        tmp_path / "m.npz",
    )
    got = gctnet.match_images(left, right, k[0], k[1])
    assert not got.intrinsics_guessed
    with np.load(tmp_path / "m.npz") as cli:
        assert np.array_equal(got.pixels, cli["correspondences_px"])
        assert np.array_equal(got.xs, cli["correspondences"])
        assert np.array_equal(got.matches, cli["matches"])
        assert np.array_equal(got.keypoints1, cli["keypoints1"])
        assert np.array_equal(got.pruned.w1, cli["w1"])
        assert np.array_equal(got.pruned.essential, cli["essential"])
        assert np.array_equal(got.pruned.R, cli["R"])


def test_match_images_gives_a_side_channel_checkpoint_each_matchs_ratio_and_mutual_check():
    """An OANet checkpoint that reads the ratio test and the mutual check after each
    match's coordinates gets them from the matcher, with or without intrinsics."""
    left, right = (
        TESTDATA / "chessboard" / "left.png",
        TESTDATA / "chessboard" / "right.png",
    )
    pruner = gctnet.Pruner(TESTDATA / "oanet-model" / "sides.safetensors")
    got = gctnet.match_images(left, right, max_keypoints=500, pruner=pruner)
    assert got.pruned.model == "fundamental"
    assert len(got.pruned.logits) == 3 and got.pruned.keep == ()
    assert got.ratios.shape == got.mutual.shape == (len(got),)
    assert got.ratios.min() > 0 and got.ratios.max() <= 1
    assert got.mutual.dtype == np.bool_ and 0 < got.mutual.sum() < len(got)
    k = np.load(TESTDATA / "chessboard" / "K1K2.npy")
    calibrated = gctnet.match_images(left, right, k[0], k[1], pruner=pruner)
    assert calibrated.pruned.model == "essential"


def test_match_images_without_intrinsics_says_they_were_guessed(tmp_path):
    left, right = (
        TESTDATA / "chessboard" / "left.png",
        TESTDATA / "chessboard" / "right.png",
    )
    got = gctnet.match_images(left, right, max_keypoints=500)
    assert got.intrinsics_guessed
    assert got.K1[0, 0] == 1.2 * 640 and got.K1[0, 2] == 320
    assert len(got) == len(got.pruned) == 500
    # Without intrinsics the default is the fundamental matrix, as for `gct-infer match`.
    assert got.pruned.model == "fundamental"
    run_cli(
        "match", left, right, "--max-keypoints", 500, "--output", tmp_path / "f.npz"
    )
    with np.load(tmp_path / "f.npz") as cli:
        assert np.array_equal(got.pixels, cli["correspondences_px"])
        assert np.array_equal(got.pruned.fundamental.fundamental, cli["fundamental"])
        assert np.array_equal(got.pruned.inlier_mask, cli["inlier_mask"])
    e = gctnet.match_images(left, right, max_keypoints=500, model="essential")
    assert e.pruned.model == "essential" and e.pruned.fundamental is None
    with pytest.raises(gctnet.InvalidOptionError, match="model"):
        gctnet.match_images(left, right, model="homography")
