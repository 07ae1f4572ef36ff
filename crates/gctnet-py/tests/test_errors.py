"""Bad input raises the documented exception class, with the library's message naming
the file, key or value; never a crash or a silent wrong answer."""

import numpy as np
import pytest
from conftest import FIXTURE, TESTDATA
from safetensors.numpy import load_file, save_file

import gctnet
from gctnet import errors


@pytest.fixture(scope="module")
def pruner():
    return gctnet.Pruner(threads=1)


@pytest.fixture(scope="module")
def xs():
    return np.load(TESTDATA / "motorcycle" / "pairs.npy")


def test_every_class_is_a_gctnet_error_and_input_errors_are_value_errors():
    for name in errors.__all__:
        assert issubclass(getattr(errors, name), errors.GctnetError)
    assert issubclass(errors.InputError, ValueError)
    assert issubclass(errors.InvalidOptionError, ValueError)


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((64, 3)), "expected an array of shape [N, 4], got shape [64, 3]"),
        (
            np.zeros((2, 64, 4)),
            "expected an array of shape [N, 4], got shape [2, 64, 4]",
        ),
        (
            np.zeros((64, 4), np.int64),
            "expected a float32 or float64 array, got dtype int64",
        ),
        (
            np.full((64, 4), 0.1),
            "pair 0 is degenerate: every point of image 1 is the same point",
        ),
        (np.zeros((20, 4)), "20 correspondences given, GCT-Net needs at least 32"),
        ("not numbers", "expected a float32 or float64 array"),
    ],
)
def test_unusable_matches_raise_input_error(pruner, bad, message):
    with pytest.raises(errors.InputError) as e:
        pruner.prune(bad)
    assert message in str(e.value)


def test_nan_and_pixel_coordinates_are_named(pruner, xs):
    nan = xs.copy()
    nan[17, 2] = np.nan
    with pytest.raises(
        errors.InputError, match="correspondence 17 of pair 0 holds a non-finite value"
    ):
        pruner.prune(nan)
    with pytest.raises(errors.InputError, match="these look like pixel coordinates"):
        pruner.prune(np.load(TESTDATA / "motorcycle" / "pairs_px.npy"))


def test_weights_files_that_cannot_be_used_are_named(tmp_path):
    with pytest.raises(
        errors.WeightsError, match="missing.safetensors: cannot read the file"
    ):
        gctnet.Pruner(tmp_path / "missing.safetensors")
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{garbage")
    with pytest.raises(
        errors.WeightsError, match="corrupt.safetensors: not a valid safetensors file"
    ):
        gctnet.Pruner(corrupt)
    tensors = load_file(FIXTURE)
    metadata = __import__("safetensors").safe_open(FIXTURE, "np").metadata()
    del tensors["ds_0.gc.inter1.gamma"]
    save_file(tensors, tmp_path / "missing_key.safetensors", metadata=metadata)
    with pytest.raises(
        errors.WeightsError, match="missing tensor `ds_0.gc.inter1.gamma`"
    ):
        gctnet.Pruner(tmp_path / "missing_key.safetensors")
    with pytest.raises(errors.WeightsError, match="<weights given as bytes>"):
        gctnet.Pruner(b"not a weights file")


@pytest.mark.parametrize(
    "kwargs, cls, message",
    [
        (dict(backend="tpu"), errors.InvalidOptionError, "unknown backend `tpu`"),
        (dict(precision="f8"), errors.InvalidOptionError, "unknown precision `f8`"),
        (dict(pose="best"), errors.InvalidOptionError, "unknown pose `best`"),
        (dict(threads=0), errors.InvalidOptionError, "`threads` = 0"),
        (
            dict(epipolar_threshold=-1.0),
            errors.InvalidOptionError,
            "`epipolar_threshold` = -1",
        ),
        (dict(robust={"confidence": 2.0}), errors.InvalidOptionError, "confidence = 2"),
        (
            dict(robust={"iterations": 5}),
            errors.InvalidOptionError,
            "unknown robust option `iterations`",
        ),
        (
            dict(robust={"seed": "x"}),
            errors.InvalidOptionError,
            "`seed` = x: expected a non-negative integer",
        ),
        (
            dict(backend="candle", precision="bf16"),
            errors.UnsupportedError,
            "bf16 precision runs on the fused engine only",
        ),
        (
            dict(precision="f32", bf16_kernel="emulated"),
            errors.InvalidOptionError,
            "applies to the bf16 precisions only",
        ),
        (
            dict(bf16_kernel="tiles", precision="bf16"),
            errors.InvalidOptionError,
            "unknown bf16 kernel",
        ),
        (dict(backend="candle:cuda:0"), errors.DeviceError, "device `cuda:0`"),
        (
            dict(weights=3),
            errors.InvalidOptionError,
            "weights: expected a path, bytes or None",
        ),
    ],
)
def test_bad_options_are_refused_at_construction(kwargs, cls, message):
    with pytest.raises(cls, match=message.replace("(", r"\(").replace("`", "`")):
        gctnet.Pruner(**kwargs)


def _cpu_flags():
    try:
        with open("/proc/cpuinfo") as f:
            return set(f.read().split())
    except OSError:
        return set()


@pytest.mark.parametrize(
    "kernel,flags",
    [
        ("amx", {"amx_bf16", "amx_tile"}),
        ("avx512-bf16", {"avx512f", "avx512bw", "avx512_bf16"}),
        ("emulated", set()),
    ],
)
def test_a_bf16_kernel_runs_where_the_cpu_has_it_and_is_refused_elsewhere(
    kernel, flags
):
    # AMX also needs the operating system's permission, which /proc/cpuinfo does not
    # show: there the flags decide only that a refusal is expected.
    present = flags <= _cpu_flags()
    try:
        p = gctnet.Pruner(precision="bf16", bf16_kernel=kernel)
    except errors.UnsupportedError as e:
        assert kernel in str(e) and (kernel == "amx" or not present), str(e)
    else:
        assert present and p.bf16_kernel == kernel


def test_an_unknown_bf16_kernel_is_refused():
    with pytest.raises(errors.InvalidOptionError, match="avx512-bf16"):
        gctnet.Pruner(precision="bf16", bf16_kernel="tensor-cores")


def test_scores_must_match_and_suit_the_pose(pruner, xs):
    with pytest.raises(
        errors.InputError, match="scores: 3 values for 2000 correspondences"
    ):
        pruner.prune(xs, scores=np.ones(3))
    with pytest.raises(errors.InvalidOptionError, match="`scores`"):
        gctnet.Pruner(pose="evaluation").prune(xs, scores=np.ones(len(xs)))


def test_bad_intrinsics_are_named(pruner):
    px = np.load(TESTDATA / "motorcycle" / "pairs_px.npy")
    k = np.eye(3)
    skew = np.array([[500.0, 1.0, 320], [0, 500, 240], [0, 0, 1]])
    with pytest.raises(errors.InputError, match="K1: .*skew is not supported"):
        pruner.prune_pixels(px, skew, k)
    with pytest.raises(
        errors.InputError, match=r"K2: expected an array of shape \[3, 3\] or \[4\]"
    ):
        pruner.prune_pixels(px, k, np.eye(2))


def test_batches_of_nothing_or_of_bad_pairs_are_refused(pruner, xs):
    with pytest.raises(errors.InputError, match="the batch holds no pairs"):
        pruner.prune_batch(np.zeros((0, 64, 4)))
    with pytest.raises(
        errors.InputError, match=r"pairs\[1\]: expected an array of shape \[N, 4\]"
    ):
        pruner.prune_batch([xs, xs[:, :3]])


def test_robust_essential_errors(xs):
    with pytest.raises(
        errors.InputError, match="too few points: needed at least 5, got 4"
    ):
        gctnet.robust_essential(xs[:4])
    with pytest.raises(errors.InvalidOptionError, match="sampson_threshold"):
        gctnet.robust_essential(xs, sampson_threshold=0.0)
    with pytest.raises(
        errors.InvalidOptionError, match="unknown robust option `thresh`"
    ):
        gctnet.robust_essential(xs, thresh=1e-3)
    collinear = np.stack([np.linspace(0, 1, 50)] * 4, axis=1)
    with pytest.raises(
        errors.GeometryError, match="all points of image 1 lie on one line"
    ):
        gctnet.robust_essential(collinear)
    prior = np.full(len(xs), 0.5)
    with pytest.raises(errors.InputError, match="inlier_probability: 4 values"):
        gctnet.robust_essential(xs, inlier_probability=prior[:4])
    prior[3] = 1.5
    with pytest.raises(
        errors.InputError, match=r"inlier probability 1.5 at index 3 is not in \[0, 1\]"
    ):
        gctnet.robust_essential(xs, inlier_probability=prior)
    with pytest.raises(errors.InvalidOptionError, match="prior_floor"):
        gctnet.robust_essential(xs, prior_floor=-0.5)
    for bad in ("no", True):
        with pytest.raises(
            errors.InvalidOptionError, match='sprt.*"guided", "always" or "never"'
        ):
            gctnet.robust_essential(xs, sprt=bad)


def test_images_and_sets_that_cannot_be_read_are_named(tmp_path):
    with pytest.raises(errors.ImageError, match="nope.png"):
        gctnet.match_images(tmp_path / "nope.png", TESTDATA / "motorcycle" / "left.png")
    with pytest.raises(errors.InvalidOptionError, match="K1 and K2 go together"):
        gctnet.match_images("a.png", "b.png", K1=np.eye(3))
    with pytest.raises(errors.DatasetError, match="missing.hdf5"):
        gctnet.Dataset(tmp_path / "missing.hdf5")
    with pytest.raises(errors.DatasetError, match="missing-group.hdf5"):
        d = gctnet.Dataset(TESTDATA / "oanet" / "missing-group.hdf5")
        d[0]
    with pytest.raises(IndexError):
        gctnet.Dataset(TESTDATA / "stereo_pairs")[99]
