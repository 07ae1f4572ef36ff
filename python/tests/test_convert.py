"""Tests of convert/convert.py: bit-exact round trip, accepted input layouts,
refusals that name the fault and leave no file, dtypes and metadata."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from gctnet_tools import REPO, convert
from gctnet_tools.reference import GCTNet, GCTNetConfig

N_TENSORS = 1088 - 142  # 142 num_batches_tracked buffers are dropped


def random_state_dict(config=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    sd = GCTNet(config).state_dict()
    return {
        k: (torch.randn(v.shape, generator=g) if v.is_floating_point() else v.clone())
        for k, v in sd.items()
    }


@pytest.fixture(scope="module")
def state():
    return random_state_dict()


def save_authors(path, sd, **extra):
    ckpt = {
        "epoch": 12,
        "state_dict": sd,
        "best_acc": 0.4375,
        "optimizer": {"state": {}},
    }
    ckpt.update(extra)
    torch.save(ckpt, path)
    return path


def run_main(capsys, *argv):
    rc = convert.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def assert_no_output(tmp_path, out):
    assert not out.exists()
    assert [
        p.name
        for p in tmp_path.iterdir()
        if p.suffix == ".tmp" or p.name.startswith(".")
    ] == []


def test_round_trip_is_bit_exact(tmp_path, state, capsys):
    src = save_authors(tmp_path / "model_best.pth", state)
    out = tmp_path / "gctnet.safetensors"
    rc, stdout, _ = run_main(capsys, src, "-o", out)
    assert rc == 0
    loaded = load_file(str(out))
    expected = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    assert len(loaded) == len(expected) == N_TENSORS
    assert set(loaded) == set(expected)
    for k, v in expected.items():
        assert loaded[k].dtype == torch.float32
        assert torch.equal(loaded[k], v), k
    params = sum(v.numel() for v in expected.values())
    assert (
        f"{N_TENSORS} tensors, {params} parameters, {out.stat().st_size} bytes"
        in stdout
    )


def test_metadata_contract(tmp_path, state, capsys):
    src = save_authors(tmp_path / "model_best.pth", state)
    out = tmp_path / "gctnet.safetensors"
    assert run_main(capsys, src, "-o", out)[0] == 0
    with safe_open(str(out), framework="pt") as f:
        meta = f.metadata()
    assert meta["format"] == "gctnet" and meta["format_version"] == "1"
    assert meta["dtype"] == "f32"
    assert json.loads(meta["config"]) == GCTNetConfig().to_dict()
    assert meta["source_file"] == "model_best.pth"
    assert meta["source_sha256"] == convert.sha256_of(src)
    assert meta["epoch"] == "12" and meta["best_acc"] == "0.4375"
    assert all(isinstance(v, str) for v in meta.values())


def test_output_file_mode_follows_umask(tmp_path, state, capsys):
    src = save_authors(tmp_path / "model_best.pth", state)
    out = tmp_path / "gctnet.safetensors"
    old = os.umask(0o022)
    try:
        assert run_main(capsys, src, "-o", out)[0] == 0
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644


def test_output_is_deterministic(tmp_path, state, capsys):
    src = save_authors(tmp_path / "model_best.pth", state)
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    assert run_main(capsys, src, "-o", a)[0] == 0
    assert run_main(capsys, src, "-o", b)[0] == 0
    assert a.read_bytes() == b.read_bytes()


def test_bare_state_dict_and_data_parallel_prefix(tmp_path, state, capsys):
    bare = tmp_path / "bare.pth"
    torch.save(state, bare)
    dp = tmp_path / "dp.pth"
    save_authors(dp, {f"module.{k}": v for k, v in state.items()})
    for src in (bare, dp):
        out = tmp_path / f"{src.stem}.safetensors"
        assert run_main(capsys, src, "-o", out)[0] == 0
        loaded = load_file(str(out))
        assert len(loaded) == N_TENSORS
        assert torch.equal(
            loaded["ds_1.gsg.conv2.2.weight"], state["ds_1.gsg.conv2.2.weight"]
        )
    with safe_open(str(tmp_path / "bare.safetensors"), framework="pt") as f:
        assert "epoch" not in f.metadata() and "best_acc" not in f.metadata()


def test_numpy_best_acc_is_accepted(tmp_path, state, capsys):
    src = save_authors(
        tmp_path / "np.pth", state, best_acc=np.float64(0.625), epoch=np.int64(7)
    )
    out = tmp_path / "np.safetensors"
    rc, _, err = run_main(capsys, src, "-o", out)
    assert rc == 0, err
    with safe_open(str(out), framework="pt") as f:
        assert f.metadata()["best_acc"] == "0.625" and f.metadata()["epoch"] == "7"


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda sd: sd.pop("ds_1.gc.inter2.gamma"), "missing key ds_1.gc.inter2.gamma"),
        (
            lambda sd: sd.__setitem__("ds_0.extra.weight", torch.zeros(3)),
            "unexpected key ds_0.extra.weight",
        ),
        (
            lambda sd: sd.__setitem__(
                "ds_0.gsg.conv3.4.weight", torch.zeros(128, 64, 1, 1)
            ),
            "wrong shape for ds_0.gsg.conv3.4.weight: (128, 64, 1, 1), expected (128, 128, 1, 1)",
        ),
        (
            lambda sd: sd.__setitem__("linear.bias", torch.zeros(2, dtype=torch.int64)),
            "wrong dtype for linear.bias",
        ),
    ],
    ids=["missing", "extra", "shape", "dtype"],
)
def test_bad_checkpoints_fail_by_name_and_leave_no_file(
    tmp_path, state, capsys, mutate, message
):
    sd = dict(state)
    mutate(sd)
    src = save_authors(tmp_path / "bad.pth", sd)
    out = tmp_path / "out.safetensors"
    rc, stdout, err = run_main(capsys, src, "-o", out)
    assert rc == 1
    assert message in err
    assert stdout == ""
    assert_no_output(tmp_path, out)


def test_missing_architecture_key_is_named(tmp_path, state, capsys):
    sd = dict(state)
    del sd["ds_0.conv.0.weight"]
    src = save_authors(tmp_path / "bad.pth", sd)
    out = tmp_path / "out.safetensors"
    rc, _, err = run_main(capsys, src, "-o", out)
    assert rc == 1 and "missing key ds_0.conv.0.weight" in err
    assert_no_output(tmp_path, out)


def test_checkpoint_that_would_run_code_is_refused(tmp_path, capsys):
    src = tmp_path / "evil.pth"
    torch.save({"state_dict": {}, "payload": GCTNetConfig()}, src)  # a pickled class
    out = tmp_path / "out.safetensors"
    rc, _, err = run_main(capsys, src, "-o", out)
    assert rc == 1 and "cannot be read" in err
    assert_no_output(tmp_path, out)


def test_not_a_state_dict(tmp_path, capsys):
    src = tmp_path / "list.pth"
    torch.save({"state_dict": {"a": 1}}, src)
    rc, _, err = run_main(capsys, src, "-o", tmp_path / "o.safetensors")
    assert rc == 1 and "not tensors (a)" in err
    rc, _, err = run_main(
        capsys, tmp_path / "nope.pth", "-o", tmp_path / "o.safetensors"
    )
    assert rc == 1 and "no such file" in err


@pytest.mark.parametrize(
    "dtype, torch_dtype", [("f16", torch.float16), ("bf16", torch.bfloat16)]
)
def test_half_precision_outputs(tmp_path, state, capsys, dtype, torch_dtype):
    src = save_authors(tmp_path / "model_best.pth", state)
    out = tmp_path / f"{dtype}.safetensors"
    assert run_main(capsys, src, "-o", out, "--dtype", dtype)[0] == 0
    loaded = load_file(str(out))
    assert len(loaded) == N_TENSORS
    for k in ("ds_0.conv.0.weight", "ds_1.gc.conv.3.weight", "linear.bias"):
        assert loaded[k].dtype == torch_dtype
        assert torch.equal(loaded[k], state[k].to(torch_dtype))
    with safe_open(str(out), framework="pt") as f:
        assert f.metadata()["dtype"] == dtype


def test_f16_overflow_is_refused(tmp_path, state, capsys):
    sd = dict(state)
    sd["linear.bias"] = torch.tensor([1e6, 0.0])
    src = save_authors(tmp_path / "big.pth", sd)
    out = tmp_path / "o.safetensors"
    rc, _, err = run_main(capsys, src, "-o", out, "--dtype", "f16")
    assert rc == 1 and "linear.bias overflows f16" in err
    assert_no_output(tmp_path, out)


def test_config_is_inferred_from_shapes(tmp_path, capsys):
    cfg = GCTNetConfig(channels=64, gcet_clusters=128, gcgt_clusters=256, res_blocks=2)
    src = save_authors(tmp_path / "small.pth", random_state_dict(cfg))
    out = tmp_path / "small.safetensors"
    rc, _, err = run_main(capsys, src, "-o", out)
    assert rc == 0, err
    with safe_open(str(out), framework="pt") as f:
        assert json.loads(f.metadata()["config"]) == cfg.to_dict()


def test_command_line_help_and_exit_codes(tmp_path, state):
    script = REPO / "convert" / "convert.py"  # the documented command
    res = subprocess.run(
        [sys.executable, script, "--help"], capture_output=True, text=True
    )
    assert res.returncode == 0
    assert "model_best.pth" in res.stdout and "--dtype" in res.stdout
    src = save_authors(tmp_path / "model_best.pth", state)
    out = tmp_path / "cli.safetensors"
    res = subprocess.run(
        [sys.executable, script, src, "-o", out], capture_output=True, text=True
    )
    assert res.returncode == 0 and res.stdout.startswith(f"wrote {out}:")
    res = subprocess.run([sys.executable, script, src], capture_output=True, text=True)
    assert res.returncode == 2 and "-o" in res.stderr


def converted_config(path):
    with safe_open(str(path), framework="pt") as f:
        return json.loads(f.metadata()["config"])


# An OANet-style training config (the command-line options as a dict), E mode.
OANET_OPTIONS = {"net_depth": 12, "clusters": 500, "use_ratio": 0, "use_mutual": 0}


def test_e_mode_is_the_absence_of_the_fundamental_key(tmp_path, state, capsys):
    # Files converted before the key existed lack it; E-mode files still do, so an
    # E-mode checkpoint converts to the bytes it always did.
    src = save_authors(tmp_path / "model_best.pth", state)
    out = tmp_path / "e.safetensors"
    rc, stdout, _ = run_main(capsys, src, "-o", out)
    assert rc == 0 and "fundamental" not in stdout
    assert "fundamental" not in converted_config(out)
    assert GCTNetConfig.from_dict(converted_config(out)).fundamental is False


def test_fundamental_flag_for_a_checkpoint_without_config(tmp_path, state, capsys):
    src = save_authors(tmp_path / "model_best.pth", state)
    out = tmp_path / "f.safetensors"
    rc, stdout, err = run_main(capsys, src, "-o", out, "--fundamental")
    assert rc == 0, err
    assert "fundamental-matrix mode" in stdout
    assert converted_config(out) == {**GCTNetConfig().to_dict(), "fundamental": True}
    assert GCTNetConfig.from_dict(converted_config(out)) == GCTNetConfig(
        fundamental=True
    )
    # The tensors are those of the E-mode conversion: only the metadata differs.
    e = tmp_path / "e.safetensors"
    assert run_main(capsys, src, "-o", e)[0] == 0
    a, b = load_file(str(out)), load_file(str(e))
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize(
    "config",
    [
        {**GCTNetConfig().to_dict(), "fundamental": True},  # our training code's
        {**OANET_OPTIONS, "use_fundamental": True},  # OANet-style options
        {**OANET_OPTIONS, "use_fundamental": 1},
    ],
    ids=["ours", "oanet", "oanet-int"],
)
def test_fundamental_mode_is_read_from_the_stored_config(
    tmp_path, state, capsys, config
):
    src = save_authors(tmp_path / "model_best.pth", state, config=config)
    for argv in ([], ["--fundamental"]):  # the flag agrees, so it changes nothing
        out = tmp_path / f"out{len(argv)}.safetensors"
        rc, _, err = run_main(capsys, src, "-o", out, *argv)
        assert rc == 0, err
        assert converted_config(out)["fundamental"] is True


@pytest.mark.parametrize(
    "config, says",
    [
        ({**OANET_OPTIONS, "use_fundamental": False}, "'use_fundamental' = False"),
        ({**GCTNetConfig().to_dict(), "fundamental": False}, "'fundamental' = False"),
        (GCTNetConfig().to_dict(), "a model config without 'fundamental'"),
    ],
    ids=["oanet", "ours-explicit", "ours-implicit"],
)
def test_flag_against_a_stored_e_mode_config_is_an_error(
    tmp_path, state, capsys, config, says
):
    src = save_authors(tmp_path / "model_best.pth", state, config=config)
    out = tmp_path / "out.safetensors"
    rc, stdout, err = run_main(capsys, src, "-o", out, "--fundamental")
    assert rc == 1 and stdout == ""
    assert "--fundamental" in err and f"config says E mode ({says})" in err
    assert_no_output(tmp_path, out)
    # Without the flag the stored config is simply followed.
    assert run_main(capsys, src, "-o", out)[0] == 0
    assert "fundamental" not in converted_config(out)


@pytest.mark.parametrize(
    "config, message",
    [
        ({"use_fundamental": "yes"}, "config 'use_fundamental' is 'yes', expected"),
        ({"fundamental": 2}, "config 'fundamental' is 2, expected true or false"),
        (
            {"fundamental": True, "use_fundamental": False},
            "config 'fundamental' = True but 'use_fundamental' = False",
        ),
    ],
    ids=["string", "int", "disagree"],
)
def test_unreadable_stored_mode_is_refused(tmp_path, state, capsys, config, message):
    src = save_authors(tmp_path / "model_best.pth", state, config=config)
    out = tmp_path / "out.safetensors"
    rc, _, err = run_main(capsys, src, "-o", out)
    assert rc == 1 and message in err
    assert_no_output(tmp_path, out)


def test_fundamental_on_the_command_line(tmp_path, state):
    script = REPO / "convert" / "convert.py"
    res = subprocess.run(
        [sys.executable, script, "--help"], capture_output=True, text=True
    )
    assert "--fundamental" in res.stdout
    src = save_authors(tmp_path / "model_best.pth", state)
    out = tmp_path / "cli.safetensors"
    res = subprocess.run(
        [sys.executable, script, src, "-o", out, "--fundamental"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    assert converted_config(out)["fundamental"] is True
