#!/usr/bin/env bash
# The candle backend on an NVIDIA GPU: build with CUDA, run the parity suites on the GPU,
# and time the forward pass against the PyTorch reference on the same GPU.
#
#   bench/gpu_check.sh [OUT_DIR]        (default OUT_DIR: bench/results/gpu)
#
# Needs: the CUDA toolkit (nvcc on PATH, for candle's kernels), a Rust toolchain, and a
# Python with torch (CUDA build), numpy and safetensors for the PyTorch side, and the
# gctnet_tools package installed from python/ (`pip install --no-build-isolation -e python`).
#
# Offline machines: vendor the crates on a machine with internet first,
#   cargo vendor --versioned-dirs vendor > .cargo/config.toml
# and copy the repository with vendor/ and .cargo/config.toml; cargo then builds from
# vendor/ without the network (`--offline` below). The Python packages come from
# `pip download -r python/requirements.txt -d wheels` and
# `pip install --no-index --find-links wheels -r python/requirements.txt`.
#
# Environment: GCTNET_GPU_RUNS (timed runs, default 10), GCTNET_GPU_WARMUP (default 3),
# PYTHON (default python3), CARGO_FLAGS (e.g. --offline).
set -euo pipefail

cd "$(dirname "$0")/.."
OUT=${1:-bench/results/gpu}
RUNS=${GCTNET_GPU_RUNS:-10}
WARMUP=${GCTNET_GPU_WARMUP:-3}
PY=${PYTHON:-python3}
CARGO_FLAGS=${CARGO_FLAGS:-}
WEIGHTS=crates/gctnet-weights/gctnet-default.safetensors
mkdir -p "$OUT"

nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/gpu.txt"

echo "== build (release, --features cuda)"
cargo build --release --features cuda $CARGO_FLAGS --bins --tests

echo "== parity suites on cuda:0 (GCTNET_TEST_DEVICE selects the candle backend's device)"
GCTNET_TEST_DEVICE=cuda:0 GCTNET_TEST_ALL_SEEDS=1 cargo test --release --features cuda $CARGO_FLAGS \
    --test parity_f64 --test blocks --test parity_f32 -- --nocapture 2>&1 | tee "$OUT/parity.txt"

echo "== forward pass timings"
BIN=target/release/gct-infer
RESULTS="$OUT/timings.jsonl"
: >"$RESULTS"
for n in 2000 8000; do
    for b in 1 32; do
        input="$OUT/input_b${b}_n${n}.npy"
        "$PY" - "$input" "$b" "$n" <<'PY'
import sys

import numpy as np

path, b, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(0)
np.save(path, rng.uniform(-1, 1, size=(b, n, 4)).astype(np.float32))
PY
        for backend in "candle --device cuda:0" "fused"; do
            # The fused engine is CPU-only: it gives the CPU figure on the same machine.
            echo "-- rust $backend B=$b N=$n"
            # shellcheck disable=SC2086
            "$BIN" bench --backend $backend --input "$input" \
                --warmup "$WARMUP" --runs "$RUNS" --json |
                "$PY" -c "import json,sys; d=json.load(sys.stdin); d['engine']='rust ${backend}'; print(json.dumps(d))" |
                tee -a "$RESULTS"
        done
        echo "-- pytorch cuda B=$b N=$n (eager, then torch.compile)"
        "$PY" - "$WEIGHTS" "$input" "$WARMUP" "$RUNS" <<'PY' | tee -a "$RESULTS"
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from gctnet_tools.bench.torch_forward import load

weights, path, warmup, runs = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
x = torch.from_numpy(np.load(path)).cuda()
b, n, _ = x.shape
x = x.view(b, 1, n, 4)
model = load(Path(weights)).cuda()


def timed(fn, label):
    times = []
    with torch.inference_mode():
        for i in range(warmup + runs):
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn(x)
            torch.cuda.synchronize()
            if i >= warmup:
                times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    print(json.dumps({"engine": label, "batch": b, "n": n, "median_ms": times[len(times) // 2],
                      "min_ms": times[0], "max_ms": times[-1], "runs": runs}))


timed(model, "pytorch cuda eager")
try:
    timed(torch.compile(model), "pytorch cuda torch.compile")
except Exception as e:  # torch.compile needs a working Triton; report, do not fail
    print(json.dumps({"engine": "pytorch cuda torch.compile", "batch": b, "n": n,
                      "error": f"{type(e).__name__}: {e}"[:300]}))
PY
    done
done

echo "== table"
"$PY" - "$RESULTS" <<'PY' | tee "$OUT/timings.md"
import json
import sys

rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip().startswith("{")]
print("| engine | B | N | median ms | min ms | max ms |")
print("|---|---|---|---|---|---|")
for r in rows:
    if "error" in r:
        print(f"| {r['engine']} | {r['batch']} | {r['n']} | failed: {r['error'][:60]} | | |")
    else:
        print(f"| {r['engine']} | {r['batch']} | {r['n']} | {r['median_ms']:.1f} | "
              f"{r['min_ms']:.1f} | {r['max_ms']:.1f} |")
PY
