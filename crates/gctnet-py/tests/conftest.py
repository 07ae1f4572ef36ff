"""Shared by the tests of the Python package: the repository's paths and a runner of
the `gct-infer` binary that the results are held against (built by `cargo build
--release` or `cargo test --release`; `GCT_INFER` names another)."""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[3]
TESTDATA = REPO / "testdata"
FIXTURE = TESTDATA / "fixture" / "gctnet-random.safetensors"


def gct_infer_path():
    path = Path(os.environ.get("GCT_INFER", REPO / "target" / "release" / "gct-infer"))
    if not path.exists():
        raise RuntimeError(
            f"{path}: no gct-infer binary to compare with; run `cargo build --release` "
            "first or set GCT_INFER"
        )
    return path


def run_cli(*args):
    """`gct-infer ARGS`, which must succeed; returns its stdout."""
    done = subprocess.run(
        [str(gct_infer_path()), *map(str, args)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


def stereo_pair(name):
    """A bundled stereo pair (`testdata/stereo_pairs/NAME.npz`) as a dict of arrays."""
    with np.load(TESTDATA / "stereo_pairs" / f"{name}.npz") as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="session")
def motorcycle():
    return np.load(TESTDATA / "motorcycle" / "pairs.npy")
