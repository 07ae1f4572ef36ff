"""How far one engine's outputs are from a float64 run of the PyTorch reference on the
same input: the agreement columns of bench/run.py's table (bench/README.md, "Agreement").

Every engine's outputs are read from an .npz with gct-infer's output field names
(README.md, "Output fields", one pair): `w0`, `w1` (ds_0's logits, input order), `keep_0`
(ds_0's kept indices), `essential` (E, any sign, any scale) and `inlier_mask` (the
network's decision, epipolar distance to its E below 1e-4). No engine is imported here,
so the tests run without OpenVINO.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gctnet_tools.fixtures.golden import INLIER_THRESHOLD, _set_diff

FIELDS = ("w0", "w1", "keep_0", "essential", "inlier_mask")


def max_abs_difference(a: np.ndarray, ref: np.ndarray) -> float:
    """max |a - ref| over all elements (same shapes)."""
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    if a.shape != ref.shape:
        raise ValueError(f"shapes differ: {a.shape} against {ref.shape}")
    return float(np.max(np.abs(a - ref)))


def kept_set_difference(keep: np.ndarray, keep_ref: np.ndarray) -> float:
    """Fraction of the reference's kept indices that the engine did not keep,
    1 - |A intersect B| / |B| (order inside the kept list ignored); rows are pairs."""
    keep, keep_ref = np.atleast_2d(keep), np.atleast_2d(keep_ref)
    if keep.shape != keep_ref.shape:
        raise ValueError(
            f"kept sets differ in size: {keep.shape} against {keep_ref.shape}"
        )
    return _set_diff(keep, keep_ref)


def essential_difference(e: np.ndarray, e_ref: np.ndarray) -> float:
    """Frobenius norm of the difference of the two essential matrices after scaling each
    to unit Frobenius norm, with the sign of `e` that makes it smallest (E is defined up
    to scale and sign): in [0, sqrt(2)], 0 for the same E."""
    a = np.asarray(e, np.float64).ravel()
    b = np.asarray(e_ref, np.float64).ravel()
    if a.size != 9 or b.size != 9:
        raise ValueError(
            f"an essential matrix has 9 entries, got {a.size} and {b.size}"
        )
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        raise ValueError("an essential matrix is zero")
    a, b = a / na, b / nb
    return float(min(np.linalg.norm(a - b), np.linalg.norm(a + b)))


def decision_difference(mask: np.ndarray, mask_ref: np.ndarray) -> float:
    """Fraction of correspondences whose inlier decision differs."""
    mask, mask_ref = np.asarray(mask, bool), np.asarray(mask_ref, bool)
    if mask.shape != mask_ref.shape:
        raise ValueError(f"shapes differ: {mask.shape} against {mask_ref.shape}")
    return float(np.mean(mask != mask_ref))


def agreement(out: dict, ref: dict) -> dict:
    """The agreement columns of `out` against the float64 reference `ref` (both as
    `load_outputs` returns them)."""
    return {
        "w0_max_abs": max_abs_difference(out["w0"], ref["w0"]),
        "w1_max_abs": max_abs_difference(out["w1"], ref["w1"]),
        "keep_0_differ": kept_set_difference(out["keep_0"], ref["keep_0"]),
        "essential_diff": essential_difference(out["essential"], ref["essential"]),
        "inliers_differ": decision_difference(out["inlier_mask"], ref["inlier_mask"]),
    }


def load_outputs(path: Path) -> dict:
    """The fields of FIELDS from an .npz written by common.save_outputs or by `gct-infer
    --output` for one pair; without `inlier_mask`, the reference's decision
    `epipolar_distance < 1e-4`."""
    with np.load(path) as z:
        out = {k: z[k] for k in FIELDS if k in z.files}
        if "inlier_mask" not in out and "epipolar_distance" in z.files:
            out["inlier_mask"] = z["epipolar_distance"] < INLIER_THRESHOLD
    missing = [k for k in FIELDS if k not in out]
    if missing:
        raise ValueError(f"{path}: no field(s) {missing}")
    return out
