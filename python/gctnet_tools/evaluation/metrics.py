"""The summary metrics of `gct-infer eval`, in Python, on per-pair errors and masks.

The authors' mAP (`evaluate.map_scores`) and per-pair precision / recall / F1
(`evaluate.prf`) come from gctnet_tools.evaluation.evaluate unchanged; this module adds
the exact AUC that SuperGlue-style papers report, the medians, and the summary with the
keys of `gct-infer eval --json`, so the OpenCV baselines (opencv_baselines) and the Rust
metrics (tests/eval.rs) are measured with one set of formulas.
"""

from __future__ import annotations

import numpy as np

from gctnet_tools.evaluation import evaluate

AUC_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
KEYS = (
    "map5",
    "map10",
    "map20",
    "auc5",
    "auc10",
    "auc20",
    "precision",
    "recall",
    "f1",
    "median_err_q",
    "median_err_t",
    "failures",
    "ms_per_pair",
)


def pose_auc(worst_deg, thresholds=AUC_THRESHOLDS_DEG) -> list[float]:
    """SuperGlue's pose AUC: the recall curve of max(err_q, err_t) (degrees) from
    (0, 0) through each sorted error, flat to the threshold, integrated with the
    trapezoidal rule and divided by the threshold."""
    errors = np.sort(np.asarray(worst_deg, dtype=np.float64))
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs


def summary(errors_deg, prfs, failures: int, ms_per_pair: float) -> dict:
    """`errors_deg`: (err_q, err_t) per pair in degrees, failures as evaluate.FAILED;
    `prfs`: (precision, recall, f1) per pair."""
    maps = evaluate.map_scores(errors_deg)
    worst = [max(q, t) for q, t in errors_deg]
    auc = pose_auc(worst)
    arr = np.asarray(prfs, dtype=np.float64)
    return {
        "map5": maps["mAP@5"],
        "map10": maps["mAP@10"],
        "map20": maps["mAP@20"],
        "auc5": auc[0],
        "auc10": auc[1],
        "auc20": auc[2],
        "precision": float(arr[:, 0].mean()),
        "recall": float(arr[:, 1].mean()),
        "f1": float(arr[:, 2].mean()),
        "median_err_q": float(np.median([q for q, _ in errors_deg])),
        "median_err_t": float(np.median([t for _, t in errors_deg])),
        "failures": int(failures),
        "ms_per_pair": float(ms_per_pair),
    }
