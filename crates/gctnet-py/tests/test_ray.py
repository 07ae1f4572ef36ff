"""`gctnet.ray` on a local Ray instance: the distributed rows equal the single-process
ones pair for pair, and the summary is `gct-infer eval`'s."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import ray
from conftest import TESTDATA, run_cli

import gctnet
import gctnet.ray


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_two_workers_give_the_single_process_rows_and_the_cli_summary(
    local_ray, tmp_path
):
    data = TESTDATA / "stereo_pairs"
    result = gctnet.ray.run(data, tmp_path / "shards", workers=2, batch_size=4)
    assert result.table["pair"].to_pylist() == list(range(14))
    single = gctnet.ray.prune_pairs(
        gctnet.Dataset(data), gctnet.Pruner(threads=1), range(14)
    )
    for name in [
        "name",
        "essential",
        "R",
        "t",
        "inlier_mask",
        "err_q",
        "err_t",
        "failed",
        "f1",
    ]:
        assert result.table[name].to_pylist() == single[name].to_pylist(), name
    # The shards on disk hold the same rows.
    on_disk = pq.read_table(tmp_path / "shards").sort_by("pair")
    assert on_disk["essential"].to_pylist() == single["essential"].to_pylist()
    # The per-pair errors of gct-infer eval, and its metrics.
    cli = json.loads(
        run_cli("eval", data, "--methods", "network+robust", "--seeds", 1, "--json")
    )
    expected = cli["methods"]["network+robust"]
    for key, value in expected.items():
        if key != "ms_per_pair":
            assert result.summary[key] == pytest.approx(value, abs=1e-12), key
    assert result.summary["pairs"] == 14 == cli["pairs"]


def test_a_bad_pair_stops_the_run_unless_skipped(local_ray, tmp_path):
    data = tmp_path / "set"
    data.mkdir()
    for name in ["chessboard_01", "chessboard_02"]:
        (data / f"{name}.npz").write_bytes(
            (TESTDATA / "stereo_pairs" / f"{name}.npz").read_bytes()
        )
    with np.load(TESTDATA / "stereo_pairs" / "chessboard_03.npz") as d:
        np.savez(
            data / "short.npz",
            xs=d["xs"][:20],
            R=d["R"],
            t=d["t"],
            labels=d["labels"][:20],
        )
    with pytest.raises(
        gctnet.DatasetError, match="1 of 3 pairs failed.*20 correspondences"
    ):
        gctnet.ray.run(data, workers=1)
    result = gctnet.ray.run(data, workers=1, skip_bad=True)
    assert result.summary["pairs"] == 2
    assert [p for p, _ in result.errors] == [2]
