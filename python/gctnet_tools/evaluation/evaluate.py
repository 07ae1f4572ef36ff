"""Evaluate GCT-Net against OpenCV RANSAC and USAC_MAGSAC, one command.

    .venv/bin/python -m gctnet_tools.evaluation.evaluate \
        --model trained=scratch/train/model_best.pth --model random=random:0 [--pairs 64] [--n 2000] [--json out.json]

Datasets: the fixed held-out synthetic set (synthetic.validation_set, seed
synthetic.VALIDATION_SEED) and the bundled real pair testdata/motorcycle/.
A model is `name=PATH` with PATH an authors'-format checkpoint (.pth/.pt, the
`state_dict` inside is used), a converted `.safetensors`, or `random:SEED` for a
freshly initialised network. Models run through the PyTorch reference
(gctnet_tools.reference) in float32 on the CPU unless --device says otherwise.

Metrics (docs/architecture.md, "Pose, as the authors' evaluation computes it"):
* mAP@X: mean over thresholds 5, 10, ..., X deg of the share of pairs with
  max(err_q, err_t) below the threshold; a failed pair counts err_q = 180 deg,
  err_t = 90 deg.
* GCT-Net pose: recoverPose (identity K, distance threshold 50) on the rows whose
  ed under the predicted E lies below the value at sorted position max(1, N // 10),
  if at least 5 remain.
* OpenCV: findEssentialMat on the camera-normalised points (identity K,
  prob 0.999, threshold 1e-3 as in the authors' RANSAC baseline), then
  recoverPose on its inlier mask. Several stacked solutions: the first is used.
* Inlier precision / recall / F against the GT labels, per pair then averaged.
  GCT-Net's decision is ed < 1e-4 under its E (the authors' default threshold);
  OpenCV's is its inlier mask. A pair with no predicted inlier has precision 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import time

import cv2
import numpy as np
import torch

from gctnet_tools import REPO, synthetic

MOTORCYCLE = REPO / "testdata" / "motorcycle"
THRESHOLDS_DEG = (5, 10, 15, 20)
EPI_THRESHOLD = 1e-4
OPENCV_METHODS = {"RANSAC": cv2.RANSAC, "USAC_MAGSAC": cv2.USAC_MAGSAC}
FAILED = (180.0, 90.0)


@dataclasses.dataclass
class Dataset:
    name: str
    xs: np.ndarray  # [P, N, 4] float64 camera-normalised
    labels: np.ndarray  # [P, N] bool
    R: np.ndarray  # [P, 3, 3]
    t: np.ndarray  # [P, 3]


def synthetic_dataset(
    num_pairs: int, n: int, seed: int = synthetic.VALIDATION_SEED
) -> Dataset:
    v = synthetic.validation_set(
        num_pairs=num_pairs, n=n, seed=seed, dtype=torch.float64
    )
    return Dataset(
        name=f"synthetic (held-out, {num_pairs} pairs, N={n})",
        xs=v.xs[:, 0].numpy(),
        labels=v.labels.numpy(),
        R=v.R.numpy(),
        t=v.t.numpy(),
    )


def motorcycle_dataset(path: pathlib.Path = MOTORCYCLE) -> Dataset:
    gt = json.loads((path / "gt.json").read_text())
    xs = np.load(path / "pairs.npy")
    return Dataset(
        name=f"motorcycle (real, N={xs.shape[0]})",
        xs=xs[None],
        labels=np.load(path / "labels.npy")[None],
        R=np.array(gt["R"], dtype=np.float64)[None],
        t=np.array(gt["t"], dtype=np.float64)[None],
    )


STEREO_PAIRS = REPO / "testdata" / "stereo_pairs"


def read_pairs(path: pathlib.Path, limit: int | None = None):
    """Yields (name, xs [N, 4] float64, labels [N] bool, R, t) one pair at a time."""
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".npz")
        for f in files[:limit]:
            with np.load(f) as z:
                if "labels" in z:
                    labels = z["labels"].astype(bool).ravel()
                else:
                    labels = z["ys"].reshape(len(z["xs"]), -1)[:, 0] < 1e-4
                yield f.stem, z["xs"].astype(np.float64).reshape(-1, 4), labels, z[
                    "R"
                ].astype(np.float64).reshape(3, 3), z["t"].astype(np.float64).ravel()
        return
    import h5py

    with h5py.File(path, "r") as f:
        count = len(f["xs"])
        for i in range(count if limit is None else min(limit, count)):
            k = str(i)
            xs = np.asarray(f["xs"][k], dtype=np.float64).reshape(-1, 4)
            ys = np.asarray(f["ys"][k], dtype=np.float64).reshape(len(xs), -1)[:, 0]
            yield k, xs, ys < 1e-4, np.asarray(f["Rs"][k], np.float64).reshape(
                3, 3
            ), np.asarray(f["ts"][k], np.float64).ravel()


def npz_pairs_dataset(path: pathlib.Path = STEREO_PAIRS) -> Dataset:
    """A directory of .npz pairs in the format `gct-infer eval` reads (`read_pairs`), in
    file-name order; all pairs must share N."""
    pairs = list(read_pairs(path))
    if not pairs:
        raise ValueError(f"{path}: no .npz pairs")
    return Dataset(
        name=f"{path.name} ({len(pairs)} pairs)",
        xs=np.stack([p[1] for p in pairs]),
        labels=np.stack([p[2] for p in pairs]),
        R=np.stack([p[3] for p in pairs]),
        t=np.stack([p[4] for p in pairs]),
    )


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's branch choice)."""
    tr = np.trace(r)
    diag = np.diag(r)
    k = int(np.argmax([tr, *diag]))
    if k == 0:
        w = math.sqrt(max(1.0 + tr, 0.0)) / 2
        q = [
            w,
            (r[2, 1] - r[1, 2]) / (4 * w),
            (r[0, 2] - r[2, 0]) / (4 * w),
            (r[1, 0] - r[0, 1]) / (4 * w),
        ]
    else:
        i = k - 1
        j, m = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[m, m], 0.0)) * 2
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[m, j] - r[j, m]) / s
        q[1 + i] = s / 4
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + m] = (r[m, i] + r[i, m]) / s
    q = np.array(q)
    return q / np.linalg.norm(q)


def pose_errors(
    r: np.ndarray, t: np.ndarray, r_gt: np.ndarray, t_gt: np.ndarray
) -> tuple[float, float]:
    """(err_q, err_t) in degrees, the formulas of docs/architecture.md (eps = 1e-15)."""
    eps = 1e-15
    q = rotation_to_quaternion(r)
    q_gt = rotation_to_quaternion(r_gt)
    err_q = math.acos(np.clip(1 - 2 * max(eps, 1 - float(q @ q_gt) ** 2), -1.0, 1.0))
    tu = t.ravel() / max(np.linalg.norm(t), eps)
    tg = t_gt.ravel() / max(np.linalg.norm(t_gt), eps)
    err_t = math.acos(
        np.clip(math.sqrt(1 - max(eps, 1 - float(tu @ tg) ** 2)), -1.0, 1.0)
    )
    return math.degrees(err_q), math.degrees(err_t)


def recover_pose(e: np.ndarray, x: np.ndarray, mask: np.ndarray):
    """recoverPose with identity intrinsics and distance threshold 50; None on failure."""
    if e is None or e.shape[0] < 3 or mask.sum() < 5 or not np.all(np.isfinite(e[:3])):
        return None
    p1 = np.ascontiguousarray(x[mask, 0:2])
    p2 = np.ascontiguousarray(x[mask, 2:4])
    try:
        # Keywords pick the (E, points, K, distanceThresh) overload unambiguously.
        _, r, t, _, _ = cv2.recoverPose(
            E=e[:3].astype(np.float64),
            points1=p1,
            points2=p2,
            cameraMatrix=np.eye(3),
            distanceThresh=50.0,
        )
    except cv2.error:
        return None
    return r, t.ravel()


def map_scores(errors: list[tuple[float, float]]) -> dict:
    worst = np.array([max(a, b) for a, b in errors])
    acc = [float(np.mean(worst < th)) for th in THRESHOLDS_DEG]
    return {
        "mAP@5": acc[0],
        "mAP@10": float(np.mean(acc[:2])),
        "mAP@20": float(np.mean(acc[:4])),
    }


def prf(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float, float]:
    tp = float(np.sum(pred & gt))
    p = tp / pred.sum() if pred.sum() > 0 else 0.0
    r = tp / gt.sum() if gt.sum() > 0 else 0.0
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return p, r, f


def summarise(errors, prfs, seconds) -> dict:
    out = map_scores(errors)
    arr = np.array(prfs)
    out.update(
        precision=float(arr[:, 0].mean()),
        recall=float(arr[:, 1].mean()),
        f1=float(arr[:, 2].mean()),
        ms_per_pair=1000.0 * seconds / len(errors),
        err_q_median=float(np.median([e[0] for e in errors])),
        err_t_median=float(np.median([e[1] for e in errors])),
    )
    return out


def model_pose(e_hat: np.ndarray, ed: np.ndarray, x: np.ndarray):
    """The authors' evaluation: recoverPose on the ~10 % rows of smallest ed."""
    n = ed.shape[0]
    th = np.sort(ed)[max(1, n // 10)]
    return recover_pose(e_hat.reshape(3, 3), x, ed < th)


@torch.no_grad()
def predict(
    model, xs: np.ndarray, device="cpu", chunk: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """(e_hat [P, 9], ed [P, N]) from the model in eval mode, float32."""
    was_training = model.training
    model.eval()
    es, eds = [], []
    for i in range(0, xs.shape[0], chunk):
        x = torch.as_tensor(xs[i : i + chunk], dtype=torch.float32, device=device)[
            :, None
        ]
        out = model(x)
        es.append(out.e_hat.double().cpu().numpy())
        eds.append(out.ed.double().cpu().numpy())
    model.train(was_training)
    return np.concatenate(es), np.concatenate(eds)


def evaluate_model(model, data: Dataset, device="cpu") -> dict:
    t0 = time.perf_counter()
    e_hat, ed = predict(model, data.xs, device)
    seconds = time.perf_counter() - t0
    errors, prfs = [], []
    for i in range(data.xs.shape[0]):
        pose = (
            model_pose(e_hat[i], ed[i], data.xs[i])
            if np.all(np.isfinite(e_hat[i]))
            else None
        )
        errors.append(
            FAILED if pose is None else pose_errors(*pose, data.R[i], data.t[i])
        )
        prfs.append(prf(ed[i] < EPI_THRESHOLD, data.labels[i]))
    return summarise(errors, prfs, seconds)


def evaluate_opencv(method: str, data: Dataset, seed: int = 0) -> dict:
    cv2.setRNGSeed(seed)
    errors, prfs = [], []
    t0 = time.perf_counter()
    for i in range(data.xs.shape[0]):
        x = np.ascontiguousarray(data.xs[i])
        e, mask = cv2.findEssentialMat(
            x[:, 0:2],
            x[:, 2:4],
            np.eye(3),
            method=OPENCV_METHODS[method],
            prob=0.999,
            threshold=1e-3,
        )
        mask = np.zeros(len(x), bool) if mask is None else mask.ravel().astype(bool)
        pose = recover_pose(e, x, mask)
        errors.append(
            FAILED if pose is None else pose_errors(*pose, data.R[i], data.t[i])
        )
        prfs.append(prf(mask, data.labels[i]))
    return summarise(errors, prfs, time.perf_counter() - t0)


def load_model(spec: str, device="cpu"):
    """`random:SEED`, an authors'-format checkpoint, a bare state dict or a .safetensors."""
    from gctnet_tools import reference

    if spec.startswith("random:"):
        torch.manual_seed(int(spec.split(":", 1)[1]))
        return reference.GCTNet().to(device).eval()
    path = pathlib.Path(spec)
    if not path.is_file():
        raise SystemExit(f"evaluate: {path}: no such file")
    config = None
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = {k: v.float() for k, v in load_file(str(path)).items()}
    else:
        obj = torch.load(path, map_location="cpu", weights_only=True)
        state = obj.get("state_dict", obj) if isinstance(obj, dict) else obj
        if isinstance(obj, dict) and isinstance(obj.get("config"), dict):
            config = reference.GCTNetConfig.from_dict(obj["config"])
        state = {k.removeprefix("module."): v for k, v in state.items()}
    model = reference.GCTNet(config)
    missing, unexpected = model.load_state_dict(state, strict=False)
    # A converted file drops num_batches_tracked (unused at inference); nothing else
    # may be missing or extra.
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise SystemExit(
            f"evaluate: {path}: state dict does not fit GCTNet: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}"
        )
    return model.to(device).eval()


def markdown_table(results: list[tuple[str, str, dict]]) -> str:
    head = "| data | method | mAP@5 | mAP@10 | mAP@20 | precision | recall | F | median err_q / err_t (deg) | ms/pair |"
    rule = "|---|---|---|---|---|---|---|---|---|---|"
    rows = [head, rule]
    for data, method, m in results:
        rows.append(
            f"| {data} | {method} | {100 * m['mAP@5']:.1f} | {100 * m['mAP@10']:.1f} | "
            f"{100 * m['mAP@20']:.1f} | {100 * m['precision']:.1f} | {100 * m['recall']:.1f} | "
            f"{100 * m['f1']:.1f} | {m['err_q_median']:.2f} / {m['err_t_median']:.2f} | "
            f"{m['ms_per_pair']:.0f} |"
        )
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description="GCT-Net vs OpenCV RANSAC / USAC_MAGSAC on held-out synthetic pairs and the bundled real pair.",
        epilog="example: evaluate.py --model trained=scratch/train/model_best.pth --model random=random:0",
    )
    parser.add_argument(
        "--model", action="append", default=[], metavar="NAME=PATH|random:SEED"
    )
    parser.add_argument(
        "--pairs", type=int, default=64, help="held-out synthetic pairs"
    )
    parser.add_argument(
        "--n", type=int, default=2000, help="correspondences per synthetic pair"
    )
    parser.add_argument("--seed", type=int, default=synthetic.VALIDATION_SEED)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--no-opencv", action="store_true")
    parser.add_argument("--json", type=pathlib.Path, help="also write the numbers here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)

    models = []
    for item in args.model:
        if "=" not in item:
            parser.error(f"--model {item!r}: expected NAME=PATH or NAME=random:SEED")
        name, spec = item.split("=", 1)
        models.append((name, load_model(spec, args.device)))
    datasets = [synthetic_dataset(args.pairs, args.n, args.seed), motorcycle_dataset()]
    results = []
    for data in datasets:
        if not args.no_opencv:
            for method in OPENCV_METHODS:
                results.append(
                    (data.name, f"OpenCV {method}", evaluate_opencv(method, data))
                )
        for name, model in models:
            results.append(
                (data.name, f"GCT-Net {name}", evaluate_model(model, data, args.device))
            )
        print(f"done: {data.name}", file=sys.stderr)
    print(markdown_table(results))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps([{"data": d, "method": m, **v} for d, m, v in results], indent=2)
            + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
