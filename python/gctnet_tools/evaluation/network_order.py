"""The network's sampling order of a pair's correspondences, from `gct-infer`'s outputs.

The Rust library draws its robust stage's minimal samples in the order of
`sampling_scores` (src/api.rs), higher first:

    s_i = sigmoid(stage_logits_1[i])                 for every correspondence i
    s[keep_0[j]] = 1 + sigmoid(stage_logits_3[j])   for every j (the first DS block's
                                                     survivors, by the last stage)
    s[keep_0[j]] += 1                                for every j in keep_1 (those that
                                                     reached the eight-point step)

`sampling_scores` is that formula on the arrays `gct-infer PAIR.npy -o OUT.npz` writes
(`stage_logits_0..3`, `keep_0`, `keep_1`; docs/cli.md, "Output fields"), so a baseline
handed the rows in `order(...)` samples them as the Rust stage does (PROSAC needs its
input sorted by quality, best first). The network runs as `gct-infer` runs by default
(f32, fused engine, bundled weights) on the pair's `xs` as float32, on one thread.

`NetworkOutputs` runs the binary once per pair and keeps its arrays in a cache
directory, one `.npz` per pair named by the SHA-256 of the float32 input, so a second
run needs no binary. The key is the input alone: empty the directory when the weights
change.
"""

from __future__ import annotations

import hashlib
import pathlib
import subprocess
import tempfile

import numpy as np

from gctnet_tools import REPO

DEFAULT_BINARY = REPO / "target" / "release" / "gct-infer"
DEFAULT_CACHE = REPO / "scratch" / "network_scores"
FIELDS = tuple(f"stage_logits_{i}" for i in range(4)) + ("keep_0", "keep_1")


def sigmoid(w: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-w))


def sampling_scores(out) -> np.ndarray:
    """The Rust `sampling_scores` on one pair's outputs (a mapping with FIELDS)."""
    logits_1 = np.asarray(out["stage_logits_1"], np.float64)
    logits_3 = np.asarray(out["stage_logits_3"], np.float64)
    keep_0 = np.asarray(out["keep_0"], np.int64)
    keep_1 = np.asarray(out["keep_1"], np.int64)
    if len(logits_3) != len(keep_0):
        raise ValueError(
            f"stage_logits_3 has {len(logits_3)} entries, keep_0 {len(keep_0)}"
        )
    s = sigmoid(logits_1)
    s[keep_0] = 1.0 + sigmoid(logits_3)
    # keep_1 indexes keep_0; its entries are distinct, so a fancy-indexed += adds 1
    # once to each, as the Rust loop does.
    s[keep_0[keep_1]] += 1.0
    return s


def order(scores: np.ndarray) -> np.ndarray:
    """Row indices by score, highest first; ties in input order (a stable sort)."""
    return np.argsort(-np.asarray(scores), kind="stable")


class NetworkOutputs:
    """`gct-infer`'s FIELDS for a pair, from the cache or by running `binary`."""

    def __init__(
        self,
        binary: pathlib.Path | None = DEFAULT_BINARY,
        cache: pathlib.Path | None = DEFAULT_CACHE,
    ):
        self.binary = None if binary is None else pathlib.Path(binary)
        self.cache = None if cache is None else pathlib.Path(cache)
        self.runs = 0  # how many times the binary ran (the rest came from the cache)

    @staticmethod
    def key(xs: np.ndarray) -> str:
        x = np.ascontiguousarray(xs, dtype=np.float32).reshape(-1, 4)
        return hashlib.sha256(x.tobytes()).hexdigest()

    def __call__(self, xs: np.ndarray) -> dict:
        key = self.key(xs)
        cached = None if self.cache is None else self.cache / f"{key}.npz"
        if cached is not None and cached.is_file():
            with np.load(cached) as z:
                return {k: z[k] for k in FIELDS}
        if self.binary is None or not self.binary.is_file():
            raise FileNotFoundError(
                f"no cached network outputs for this pair in {self.cache} and no "
                f"gct-infer binary at {self.binary} (build it: cargo build --release)"
            )
        out = self._run(np.ascontiguousarray(xs, dtype=np.float32).reshape(-1, 4))
        if cached is not None:
            cached.parent.mkdir(parents=True, exist_ok=True)
            np.savez(cached, **out)
        return out

    def _run(self, x: np.ndarray) -> dict:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = pathlib.Path(tmp)
            np.save(tmp / "pair.npy", x)
            # --pose evaluation skips the robust stage: the network's outputs are the
            # same under every --pose, and only they are read here.
            subprocess.run(
                [str(self.binary), str(tmp / "pair.npy"), "-o", str(tmp / "out.npz")]
                + ["--quiet", "--threads", "1", "--pose", "evaluation"],
                check=True,
            )
            self.runs += 1
            with np.load(tmp / "out.npz") as z:
                missing = [k for k in FIELDS if k not in z]
                if missing:
                    raise ValueError(f"{self.binary}: output lacks {missing}")
                out = {k: z[k] for k in FIELDS}
        n = len(x)
        if len(out["stage_logits_1"]) != n:
            raise ValueError(
                f"{self.binary}: stage_logits_1 has {len(out['stage_logits_1'])} "
                f"entries for {n} correspondences"
            )
        return out

    def order(self, xs: np.ndarray) -> np.ndarray:
        return order(sampling_scores(self(xs)))
