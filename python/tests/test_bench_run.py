"""The benchmark driver's engine selection and tables (gctnet_tools.bench.run), without
running an engine."""

import json

import pytest

from gctnet_tools.bench import run

ALL = {"f32", "bf16", "bf16x3"}


def test_engines_default_to_all_in_alternation_order():
    assert run.parse_engines(None, ALL) == list(run.LABELS)
    # A list is put in LABELS order, whatever order it is given in.
    got = run.parse_engines("onnxruntime-f32, rust,pytorch", ALL)
    assert got == ["rust", "pytorch", "onnxruntime-f32"]


def test_engines_without_a_precision_of_the_binary(capsys):
    # An older gct-infer: no bf16x3 row by default (with a note), an error when asked.
    got = run.parse_engines(None, {"f32", "bf16"})
    assert "rust-bf16x3" not in got and "rust-bf16" in got
    assert "no gct-infer bf16x3 row" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--precision bf16x3"):
        run.parse_engines("rust,rust-bf16x3", {"f32", "bf16"})


def test_engines_refuses_unknown_names():
    with pytest.raises(SystemExit, match="unknown engine.*'openvino'"):
        run.parse_engines("rust,openvino", ALL)
    with pytest.raises(SystemExit, match="unknown engine"):
        run.parse_engines(" , ", ALL)


def test_every_engine_has_a_command_and_exported_ones_an_export():
    cmds = run.engines(list(run.LABELS))
    assert list(cmds) == list(run.LABELS)
    exported = {k for keys in run.EXPORTED.values() for k in keys}
    for k, cmd in cmds.items():
        program = cmd[2].rsplit(".", 1)[-1] if cmd[1] == "-m" else None
        assert (k in exported) == (program in run.EXPORTED), k
        if program in run.EXPORTED:
            assert k in run.EXPORTED[program]


def row(n, **medians):
    r = {"n": n, "batch": 1}
    for k, m in medians.items():
        r[k] = {
            "median_ms": m,
            "p25_ms": m,
            "p75_ms": m,
            "min_ms": m,
            "max_ms": m,
            "peak_rss_mib": 100.0,
            "ratio": m / medians["rust"] if "rust" in medians else None,
        }
    return r


def test_table_gives_the_ratio_to_gct_infer_f32_or_none():
    lines = run.table([row(2000, rust=100.0, pytorch=250.0)], ["rust", "pytorch"])
    lines = lines.splitlines()
    assert "| PyTorch f32 | 250.0 |" in lines[3] and "**2.50x**" in lines[3]
    assert "**1.00x**" in lines[2]
    alone = run.table([row(2000, pytorch=250.0)], ["pytorch"]).splitlines()
    assert "| **-** |" in alone[2]


def test_cpu_kind_names_the_line_and_the_widest_kernel():
    def kind(cpu, avx512f, amx_bf16):
        return run.cpu_kind({"cpu": cpu, "avx512f": avx512f, "amx_bf16": amx_bf16})

    assert kind("Intel(R) Xeon(R) Platinum 8480+", True, True) == "intel-xeon-amx"
    assert kind("AMD EPYC 9R45 96-Core Processor", True, False) == "amd-epyc-avx512"
    assert kind("AMD EPYC 7B13 64-Core Processor", False, False) == "amd-epyc-avx2"
    assert kind("Intel(R) Core(TM) i7-12700", False, False) == (
        "intel-r-core-tm-i7-12700-avx2"
    )
    assert kind("", False, False) == "unknown-cpu-avx2"


def test_each_stored_result_lies_in_its_machines_folder():
    # bench/results/ keeps one folder per kind of CPU; a result file's own machine
    # record says which.
    files = sorted((run.REPO / "bench" / "results").glob("*/**/results*.json"))
    assert files, "no stored harness results"
    for f in files:
        machine = json.loads(f.read_text())["machine"]
        folder = f.relative_to(run.REPO / "bench" / "results").parts[0]
        assert run.cpu_kind(machine) == folder, f


def test_measure_alternates_the_engines_the_given_rounds(monkeypatch, tmp_path):
    calls = []

    def fake(cmd, inp, weights, threads, runs, env):
        calls.append((cmd[0], runs))
        t = {"a": 10.0, "b": 20.0}[cmd[0]]
        return {"times_ms": [t] * runs, "peak_rss_mib": 50.0}

    monkeypatch.setattr(run, "time_engine", fake)
    cmds = {"rust": ["a"], "openvino-bf16": ["b"]}
    r = run.measure(500, 1, tmp_path / "w", 2, tmp_path, {}, cmds, run.SMALL_RUNS)
    rounds, runs = run.SMALL_RUNS
    assert calls == [("a", runs), ("b", runs)] * rounds
    assert (r["rounds"], r["runs_per_round"]) == run.SMALL_RUNS
    assert len(r["rust"]["times_ms"]) == rounds * runs
    assert r["openvino-bf16"]["ratio"] == 2.0
    # Without repeats, the default for the cell's size.
    calls.clear()
    run.measure(500, 1, tmp_path / "w", 2, tmp_path, {}, cmds)
    assert len(calls) == 2 * run.runs_for(500, 1)[0]


def test_quick_and_small_are_refused_together():
    with pytest.raises(SystemExit):
        run.main(["--quick", "--small", "--no-build"])
