"""Robust pose of gct-infer side by side with OpenCV's on the same correspondences.

    .venv/bin/python -m gctnet_tools.evaluation.compare_robust \
        [--bin target/release/gct-infer] [--runs 10]
        [--sets motorcycle robust_cases synthetic] [--json out.json]

Methods, each over --runs repetitions (gct-infer: --seed 0..runs-1; OpenCV, whose seed
is fixed: the correspondences in runs shuffled orders, the mask mapped back):
  network pose      gct-infer --pose evaluation (deterministic: run once)
  network + robust  gct-infer --pose robust (sampled in the network's order)
  prefiltered       gct-infer --pose prefiltered (the authors' "with RANSAC")
  robust alone      gct-infer --no-network
  OpenCV RANSAC, USAC_MAGSAC, USAC_ACCURATE: findEssentialMat (identity K, prob 0.999,
                    threshold 1e-3) + recoverPose on its mask.

Sets: testdata/motorcycle (one real pair), testdata/robust (the synthetic cases of
make_robust_cases.py), and evaluate.py's held-out synthetic set (--synthetic-pairs).
Metrics are evaluate.py's (mAP@5/10/20, inlier precision/recall/F against the labels,
ms per pair as each method reports it: gct-infer's own time_ms, which includes the
network's forward pass, and OpenCV's wall time in this process).
"""

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from gctnet_tools import REPO
from gctnet_tools.evaluation import evaluate

OPENCV = {
    "OpenCV RANSAC": cv2.RANSAC,
    "OpenCV USAC_MAGSAC": cv2.USAC_MAGSAC,
    "OpenCV USAC_ACCURATE": cv2.USAC_ACCURATE,
}
OURS = {
    "network pose": ["--pose", "evaluation"],
    "network + robust": ["--pose", "robust"],
    "prefiltered": ["--pose", "prefiltered"],
    "robust alone": ["--no-network"],
}


def robust_cases_dataset():
    d = np.load(REPO / "testdata/robust/cases.npz")
    o = d["offsets"]
    return [
        (d["corr"][o[i] : o[i + 1]], d["is_inlier"][o[i] : o[i + 1]])
        for i in range(len(o) - 1)
    ], (d["R_gt"], d["t_gt"])


def as_pairs(data):
    return [(data.xs[i], data.labels[i]) for i in range(len(data.xs))], (
        data.R,
        data.t,
    )


def run_ours(binary, flags, pairs, seed, tmp):
    out = tmp / "out.json"
    subprocess.run(
        [str(binary), str(tmp / "pairs"), "--quiet", "--seed", str(seed), "-o", out]
        + flags,
        check=True,
    )
    res = json.loads(out.read_text())["results"]
    assert len(res) == len(pairs)
    poses, masks, ms = [], [], []
    for r in res:
        p = r["pose"]
        poses.append(None if p is None else (np.array(p["R"]), np.array(p["t"])))
        masks.append(np.array(r["inlier_mask"], bool))
        ms.append(r["time_ms"])
    return poses, masks, ms


def run_opencv(method, pairs, seed):
    rng = np.random.default_rng(seed)
    poses, masks, ms = [], [], []
    for x, _ in pairs:
        perm = rng.permutation(len(x))
        xp = np.ascontiguousarray(x[perm])
        t0 = time.perf_counter()
        e, mask = cv2.findEssentialMat(
            xp[:, :2], xp[:, 2:], np.eye(3), method=method, prob=0.999, threshold=1e-3
        )
        ok = e is not None and e.shape[0] >= 3
        if ok:
            _, r, t, _ = cv2.recoverPose(
                e[:3], xp[:, :2], xp[:, 2:], np.eye(3), mask=mask
            )
        ms.append(1e3 * (time.perf_counter() - t0))
        full = np.zeros(len(x), bool)
        if mask is not None:
            full[perm] = mask.ravel() > 0
        poses.append((r, t.ravel()) if ok else None)
        masks.append(full)
    return poses, masks, ms


def score(pairs, gt, poses, masks, ms):
    errors = [
        (
            evaluate.FAILED
            if p is None
            else evaluate.pose_errors(p[0], p[1], gt[0][i], gt[1][i])
        )
        for i, p in enumerate(poses)
    ]
    prfs = [evaluate.prf(m, lab) for m, (_, lab) in zip(masks, pairs)]
    out = evaluate.summarise(errors, prfs, 1.0)
    out["ms_per_pair"] = float(np.mean(ms))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bin", type=Path, default=REPO / "target/release/gct-infer")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument(
        "--sets", nargs="+", default=["motorcycle", "robust_cases", "synthetic"]
    )
    ap.add_argument("--synthetic-pairs", type=int, default=32)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    sets = {
        "motorcycle": lambda: as_pairs(evaluate.motorcycle_dataset()),
        "robust_cases": robust_cases_dataset,
        "synthetic": lambda: as_pairs(
            evaluate.synthetic_dataset(args.synthetic_pairs, 2000)
        ),
    }
    report = {}
    keys = ["mAP@5", "mAP@10", "mAP@20", "err_q_median", "err_t_median"]
    keys += ["precision", "recall", "f1", "ms_per_pair"]
    for name in args.sets:
        pairs, gt = sets[name]()
        rows = {}
        with tempfile.TemporaryDirectory() as t:
            tmp = Path(t)
            (tmp / "pairs").mkdir()
            for i, (x, _) in enumerate(pairs):
                np.save(tmp / "pairs" / f"{i:04d}.npy", x)
            for label, flags in OURS.items():
                runs = 1 if label == "network pose" else args.runs
                rows[label] = [
                    score(pairs, gt, *run_ours(args.bin, flags, pairs, s, tmp))
                    for s in range(runs)
                ]
        for label, method in OPENCV.items():
            rows[label] = [
                score(pairs, gt, *run_opencv(method, pairs, s))
                for s in range(args.runs)
            ]
        report[name] = {}
        print(f"\n## {name} ({len(pairs)} pairs, {args.runs} runs: mean [min, max])")
        print("| method | " + " | ".join(keys) + " |")
        print("|---" * (len(keys) + 1) + "|")
        for label, runs in rows.items():
            stats = {
                k: (
                    float(np.mean([r[k] for r in runs])),
                    float(np.min([r[k] for r in runs])),
                    float(np.max([r[k] for r in runs])),
                )
                for k in keys
            }
            report[name][label] = stats
            cells = [
                f"{m:.3f} [{lo:.2f}, {hi:.2f}]" if k.startswith("mAP") else f"{m:.3f}"
                for k, (m, lo, hi) in stats.items()
            ]
            print(f"| {label} | " + " | ".join(cells) + " |")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
