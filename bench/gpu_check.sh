#!/usr/bin/env bash
# The candle backend on an NVIDIA GPU, checked in two steps, so that the GPU machine needs
# neither a compiler nor the internet:
#
#   bench/gpu_check.sh prepare        here: build with --features cuda (bench/cuda_toolkit.sh)
#                                     and pack the binaries into target/gpu-check/
#   bench/gpu_check.sh run OUT_DIR    there, in a copy of the repository with target/gpu-check/:
#                                     the AMX kernel's tests where that machine's CPU has AMX,
#                                     the parity suites on cuda:0, forward times against the
#                                     fused CPU engine, peak GPU memory; results in OUT_DIR
#
# What travels: gct-infer, the parity test binaries (parity_f64, parity_f32, blocks) and
# those that hold the AMX tests (precision, the library's unit tests),
# stripped and compressed (within 64 MiB), and the repository's tracked files, which hold
# the weights and goldens the tests read (GCTNET_REPOSITORY points the tests at them).
#
# What the GPU machine must have: an NVIDIA driver for CUDA 13 (R580 or later; libcuda.so.1)
# and the CUDA 13 libraries the build links (libcudart.so.13, libcublas.so.13,
# libcublasLt.so.13, libcurand.so.10, libnvrtc.so.13), from a CUDA 13 toolkit or the PyPI
# wheels (a CUDA 13 torch brings them). `run` looks for them in the usual places, adds what
# it finds to LD_LIBRARY_PATH, and where one is missing says which and stops (exit 3).
#
# Environment (run): GCTNET_GPU_RUNS (timed runs, default 5), GCTNET_GPU_WARMUP (default 2),
# GCTNET_GPU_SIZES (default "2000 8000 16000"), GCTNET_GPU_BATCHES (default "1 32").
set -euo pipefail
cd "$(dirname "$0")/.."

BUNDLE=target/gpu-check
TESTS="parity_f64 parity_f32 blocks"
# The test binaries whose AMX tests run where the CPU has AMX (ignored elsewhere); `gctnet`
# is the library's unit tests.
AMX_TESTS="precision gctnet"

prepare() {
    echo "== build gct-infer and the parity suites with --features cuda"
    bench/cuda_toolkit.sh build --release -p gct-infer --features cuda
    local listing
    listing=$(mktemp)
    # shellcheck disable=SC2046
    # eval and bundled-weights: the features the precision tests need.
    bench/cuda_toolkit.sh test --release -p gctnet --features cuda,eval,bundled-weights --no-run \
        --lib $(printf -- '--test %s ' $TESTS precision) --message-format json >"$listing"
    rm -rf "$BUNDLE"
    mkdir -p "$BUNDLE/bin"
    cp target/release/gct-infer "$BUNDLE/bin/"
    for t in $TESTS $AMX_TESTS; do
        local exe
        exe=$(python3 - "$listing" "$t" <<'PY'
import json
import sys

for line in open(sys.argv[1]):
    if not line.startswith("{"):
        continue
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == sys.argv[2] and m.get("executable") and m["profile"]["test"]:
        print(m["executable"])
PY
        )
        [ -n "$exe" ] || { echo "no test binary for $t" >&2; exit 1; }
        cp "$exe" "$BUNDLE/bin/$t"
    done
    rm -f "$listing"
    strip "$BUNDLE"/bin/*
    git rev-parse HEAD >"$BUNDLE/commit"
    tar -C "$BUNDLE" -cJf "$BUNDLE/bin.tar.xz" bin
    rm -rf "$BUNDLE/bin"
    ls -l "$BUNDLE"
    local size
    size=$(du -sb "$BUNDLE" | cut -f1)
    echo "bundle: $size bytes (at most 64 MiB travel with the repository)"
    [ "$size" -lt $((64 * 1024 * 1024)) ] || { echo "the bundle is over 64 MiB" >&2; exit 1; }
}

# The directories that may hold a CUDA library, most specific first.
library_dirs() {
    local py
    for py in python3 /usr/bin/python3; do
        command -v "$py" >/dev/null 2>&1 || continue
        "$py" - <<'PY' 2>/dev/null || true
import glob
import site
import sysconfig

roots = set(site.getsitepackages() + [site.getusersitepackages(), sysconfig.get_paths()["purelib"]])
for root in sorted(roots):
    for d in sorted(glob.glob(f"{root}/nvidia/*/lib")) + sorted(glob.glob(f"{root}/nvidia/*/*/lib")):
        print(d)
PY
    done
    ls -d /usr/local/cuda*/lib64 /usr/local/cuda*/targets/x86_64-linux/lib /opt/cuda*/lib64 \
        /usr/lib/x86_64-linux-gnu /usr/lib64 /usr/lib/wsl/lib 2>/dev/null || true
}

# Puts every library the binary lacks on LD_LIBRARY_PATH if it is anywhere on the machine;
# writes what it found and what it did not to $1/libraries.txt. Fails (exit 3) if one is missing.
find_libraries() {
    local out=$1 bin=$2 report="$1/libraries.txt" missing lib dir found
    : >"$report"
    for _ in 1 2 3; do
        missing=$(ldd "$bin" | awk '/not found/ {print $1}')
        [ -n "$missing" ] || break
        for lib in $missing; do
            found=
            while read -r dir; do
                if [ -e "$dir/$lib" ]; then
                    found=$dir
                    break
                fi
            done < <(library_dirs)
            if [ -n "$found" ]; then
                echo "$lib: found in $found" | tee -a "$report"
                export LD_LIBRARY_PATH="$found${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
            fi
        done
    done
    missing=$(ldd "$bin" | awk '/not found/ {print $1}')
    ldd "$bin" | grep -E 'cuda|cublas|curand|nvrtc' | tee -a "$report" || true
    if [ -n "$missing" ]; then
        {
            echo "missing on this machine: $missing"
            echo "libcuda.so.1 comes with the NVIDIA driver (R580 or later for CUDA 13); the others"
            echo "with a CUDA 13 toolkit or the PyPI wheels nvidia-cuda-runtime, nvidia-cublas,"
            echo "nvidia-curand, nvidia-cuda-nvrtc (pinned in bench/cuda_toolkit.sh)."
        } | tee -a "$report" >&2
        exit 3
    fi
}

# Largest GPU memory in use (MiB) while "$@" runs, less what was in use before it.
with_peak_memory() {
    local peak_file=$1
    shift
    local before
    before=$(nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i 0 | head -n 1)
    (
        peak=$before
        while :; do
            used=$(nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i 0 | head -n 1)
            [ "$used" -gt "$peak" ] && peak=$used
            echo $((peak - before)) >"$peak_file"
            sleep 0.2
        done
    ) &
    local poller=$! status=0
    "$@" || status=$?
    sleep 0.3
    kill "$poller" 2>/dev/null || true
    wait "$poller" 2>/dev/null || true
    return "$status"
}

run() {
    local out=${1:?usage: bench/gpu_check.sh run OUT_DIR}
    mkdir -p "$out"
    out=$(cd "$out" && pwd)
    local runs=${GCTNET_GPU_RUNS:-5} warmup=${GCTNET_GPU_WARMUP:-2}
    local sizes=${GCTNET_GPU_SIZES:-"2000 8000 16000"} batches=${GCTNET_GPU_BATCHES:-"1 32"}
    [ -f "$BUNDLE/bin.tar.xz" ] || { echo "no $BUNDLE/bin.tar.xz: run 'bench/gpu_check.sh prepare' first" >&2; exit 1; }
    local work
    work=$(mktemp -d)
    tar -C "$work" -xJf "$BUNDLE/bin.tar.xz"
    local bin="$work/bin"
    if ! command -v nvidia-smi >/dev/null 2>&1; then
        echo "no nvidia-smi on this machine: no NVIDIA driver is installed" | tee "$out/machine.txt" >&2
        exit 3
    fi
    {
        echo "commit built: $(cat "$BUNDLE/commit")"
        echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) threads"
        nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap --format=csv
    } 2>&1 | tee "$out/machine.txt"
    find_libraries "$out" "$bin/gct-infer"

    # The AMX kernel's tests need a CPU with AMX, which the machines that build this
    # project often lack and a GPU machine's host often has.
    local status=0 suite
    export GCTNET_REPOSITORY=$PWD
    if grep -qw amx_tile /proc/cpuinfo; then
        echo "== AMX kernel tests (this CPU has AMX)" | tee "$out/amx.txt"
        for suite in $AMX_TESTS; do
            "$bin/$suite" amx --ignored --nocapture 2>&1 | tee -a "$out/amx.txt" || status=1
        done
    else
        echo "== AMX kernel tests: not run, this CPU has no AMX" | tee "$out/amx.txt"
    fi

    echo "== parity suites on cuda:0"
    export GCTNET_TEST_DEVICE=cuda:0 GCTNET_TEST_ALL_SEEDS=1
    for suite in $TESTS; do
        echo "-- $suite" | tee -a "$out/parity.txt"
        "$bin/$suite" --nocapture --test-threads 1 2>&1 | tee -a "$out/parity.txt" || status=1
    done
    unset GCTNET_TEST_DEVICE GCTNET_TEST_ALL_SEEDS

    echo "== forward times: candle on cuda:0 against the fused engine on this CPU"
    local results="$out/timings.jsonl" n b engine r w
    : >"$results"
    for n in $sizes; do
        for b in $batches; do
            for engine in "candle --device cuda:0" fused; do
                # The fused engine at the largest sizes takes seconds a pass: fewer runs.
                r=$runs
                w=$warmup
                if [ "$engine" = fused ] && [ $((b * n)) -gt 100000 ]; then
                    r=2
                    w=1
                fi
                echo "-- $engine B=$b N=$n"
                # shellcheck disable=SC2086
                if with_peak_memory "$out/peak" "$bin/gct-infer" bench --backend $engine \
                    --batch "$b" --n "$n" --warmup "$w" --runs "$r" --json >"$out/one.json" 2>"$out/one.err"; then
                    python3 - "$out/one.json" "$engine" "$(cat "$out/peak")" <<'PY' | tee -a "$results"
import json
import sys

d = json.load(open(sys.argv[1]))
d["engine"] = sys.argv[2].split()[0]
d["gpu_peak_mib"] = int(sys.argv[3]) if sys.argv[2].startswith("candle") else None
d.pop("times_ms", None)
print(json.dumps(d))
PY
                else
                    python3 -c 'import json,sys; print(json.dumps({"engine": sys.argv[1].split()[0], "batch": int(sys.argv[2]), "n": int(sys.argv[3]), "error": open(sys.argv[4]).read()[-400:]}))' \
                        "$engine" "$b" "$n" "$out/one.err" | tee -a "$results"
                fi
            done
        done
    done
    rm -f "$out/one.json" "$out/one.err" "$out/peak"

    python3 - "$results" <<'PY' | tee "$out/timings.md"
import json
import sys

rows = [json.loads(line) for line in open(sys.argv[1]) if line.startswith("{")]
by = {(r["engine"], r["batch"], r["n"]): r for r in rows}
print("| B | N | candle cuda:0 median ms (p25-p75) | GPU peak MiB | fused CPU median ms (p25-p75), threads | fused / candle |")
print("|---|---|---|---|---|---|")
for (b, n) in sorted({(r["batch"], r["n"]) for r in rows}):
    c, f = by.get(("candle", b, n)), by.get(("fused", b, n))

    def cell(r):
        if r is None:
            return "not run"
        if "error" in r:
            return "failed: " + r["error"].strip().splitlines()[-1][:80]
        return f"{r['median_ms']:.1f} ({r['p25_ms']:.1f}-{r['p75_ms']:.1f})"

    ratio = (f"{f['median_ms'] / c['median_ms']:.2f}x" if c and f and "error" not in c and "error" not in f else "")
    peak = c.get("gpu_peak_mib") if c and "error" not in c else ""
    threads = f", {f['threads']}" if f and "error" not in f else ""
    print(f"| {b} | {n} | {cell(c)} | {peak} | {cell(f)}{threads} | {ratio} |")
PY
    rm -rf "$work"
    return "$status"
}

case "${1:-}" in
prepare) prepare ;;
run) run "${2:-}" ;;
*)
    echo "usage: bench/gpu_check.sh prepare | run OUT_DIR" >&2
    exit 2
    ;;
esac
