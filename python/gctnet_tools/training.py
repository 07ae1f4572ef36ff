"""Train GCT-Net (gctnet_tools.reference) on synthetic pairs (gctnet_tools.synthetic).

    .venv/bin/python -m gctnet_tools.training --out scratch/train --iterations 500000 \
        [--device cuda --bf16 --tf32] [--batch-size 32] [--n 2000] [--time-budget 600] \
        [--resume]

Objective (paper, "Loss function"; the CLNet-family training code it follows):
* L = sum over the 4 logits [ds_0.w0, ds_0.w1, ds_1.w0, ds_1.w1] of a balanced
  BCE: labels y = (GT ed < 1e-4), where ds_1's labels are the GT distances
  gathered by ds_0's keep indices (its logits index that order); the positive
  weight is max(#neg / #pos, 1) per pair; the logits are multiplied by the
  dynamic temperature eta = exp(-|ed - 1e-4| / 1e-4) on positives, 1 on
  negatives (CLNet's label-ambiguity weighting); mean over rows and pairs.
* + delta * L_e from iteration --ess-warmup on: L_e = mean over GT-exact virtual
  correspondences of min(ed(virtual, E_hat), 0.1) (the paper's L_reg with the
  authors' 0.1 clamp); delta = 0.5, warm-up 20k of 500k iterations in the paper.
* Adam, lr 1e-3, no weight decay.

Checkpoints (authors' format): OUT/checkpoint.pth (latest) and OUT/model_best.pth
(best held-out synthetic mAP@5, ties broken by mAP@20 then F), each a dict
{"epoch", "state_dict", "best_acc", "optimizer"} plus "config", "generator",
"best_key" and "args" for resuming; all of it loads with weights_only=True.
OUT/log.jsonl holds one JSON object per logged iteration / validation. With
--keep-snapshots every validated iteration's weights are also kept, as
OUT/snapshots/it{iteration:06d}.pth ({"epoch", "state_dict", "config"}, what
the converter reads), so that a checkpoint can be selected afterwards by
`gct-infer eval` on the evaluation sets rather than by the small validation alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import pathlib
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from gctnet_tools import reference, synthetic
from gctnet_tools.evaluation import evaluate

EPI_THRESHOLD = 1e-4
ESS_MARGIN = 0.1


def _fp32(fn):
    """Run a geometry function in float32 outside autocast: the 9x9 eigen-solve and
    ~1e-4 distances need it, and eigh has no bf16 kernel. Float64 stays float64."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        low = (torch.float16, torch.bfloat16)
        args = [a.float() if torch.is_tensor(a) and a.dtype in low else a for a in args]
        device = next((a.device.type for a in args if torch.is_tensor(a)), "cpu")
        with torch.autocast(device_type=device, enabled=False):
            return fn(*args, **kwargs)

    return wrapped


def _geometry_in_fp32() -> None:
    """Wrap the reference's geometry for autocast runs. GCTNet.forward calls these
    module-level names, so wrapping them covers it; float32/64 calls are unchanged.
    Done only when autocast is asked for, so plain runs use the reference as is."""
    if not getattr(reference.weighted_eight_point, "_train_fp32", False):
        reference.weighted_eight_point = _fp32(reference.weighted_eight_point)
        reference.symmetric_epipolar_distance = _fp32(
            reference.symmetric_epipolar_distance
        )
        reference.weighted_eight_point._train_fp32 = True


def classification_loss(logits: torch.Tensor, ed: torch.Tensor) -> torch.Tensor:
    """Balanced, temperature-weighted BCE of one stage; logits and ed [B, M]."""
    logits = logits.float()
    is_pos = (ed < EPI_THRESHOLD).float()
    with torch.no_grad():
        pos = is_pos.sum(1, keepdim=True)
        neg = (1 - is_pos).sum(1, keepdim=True)
        pos_w = torch.clamp((F.relu(neg - 1) + 1) / (F.relu(pos - 1) + 1), min=1.0)
        eta = torch.exp(-(ed - EPI_THRESHOLD).abs() / EPI_THRESHOLD).float()
        eta = is_pos * eta + (1 - is_pos)
    return F.binary_cross_entropy_with_logits(eta * logits, is_pos, pos_weight=pos_w)


@_fp32
def essential_loss(e_hat: torch.Tensor, virt: torch.Tensor) -> torch.Tensor:
    e = e_hat.float().reshape(-1, 3, 3)
    d = synthetic.symmetric_epipolar_distance(virt.float(), e)
    return torch.clamp(d, max=ESS_MARGIN).mean()


def gct_loss(
    out, batch: synthetic.PairBatch, use_essential: bool, ess_weight: float = 0.5
):
    """Total loss and its parts (floats) for one forward output."""
    ed0 = batch.ed
    ed1 = torch.gather(ed0, 1, out.keep[0])
    stage_ed = [ed0, ed0, ed1, ed1]
    cls = sum(classification_loss(lg, d) for lg, d in zip(out.logits, stage_ed))
    ess = essential_loss(out.e_hat, batch.virt)
    total = cls + ess_weight * ess if use_essential else cls
    return total, {"cls": float(cls.detach()), "ess": float(ess.detach())}


def train_step(model, optimizer, batch, use_essential: bool, autocast_dtype=None):
    """One Adam step; a non-finite loss or gradient skips the update (returns None)."""
    model.train()
    if autocast_dtype is not None:
        _geometry_in_fp32()
    device = batch.xs.device.type
    with torch.autocast(
        device_type=device,
        dtype=autocast_dtype or torch.bfloat16,
        enabled=autocast_dtype is not None,
    ):
        out = model(batch.xs)
        loss, parts = gct_loss(out, batch, use_essential)
    optimizer.zero_grad(set_to_none=True)
    if not torch.isfinite(loss):
        return None
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    # One device sync for the whole check (matters on the GPU).
    if not bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all()):
        optimizer.zero_grad(set_to_none=True)
        return None
    optimizer.step()
    parts["loss"] = float(loss.detach())
    parts["ess_on"] = bool(use_essential)
    return parts


def validate(model, datasets, device) -> dict:
    out = {}
    for key, data in datasets.items():
        m = evaluate.evaluate_model(model, data, device)
        out[key] = {k: round(v, 5) for k, v in m.items()}
    return out


def best_key(metrics: dict) -> list:
    s = metrics["synthetic"]
    return [s["mAP@5"], s["mAP@20"], s["f1"]]


def save_checkpoint(
    path: pathlib.Path, model, optimizer, iteration, generator, best, args
):
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "epoch": int(iteration),
            "state_dict": model.state_dict(),
            "best_acc": float(best[0]) if best else -1.0,
            "optimizer": optimizer.state_dict(),
            "config": model.config.to_dict(),
            "generator": generator.get_state(),
            "best_key": [float(v) for v in best] if best else [],
            "args": {
                k: (str(v) if isinstance(v, pathlib.Path) else v)
                for k, v in vars(args).items()
            },
        },
        tmp,
    )
    tmp.replace(path)


def save_snapshot(path: pathlib.Path, model, iteration):
    """The weights of one iteration, without the optimizer (a third of a checkpoint)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "epoch": int(iteration),
            "state_dict": model.state_dict(),
            "config": model.config.to_dict(),
        },
        tmp,
    )
    tmp.replace(path)


PART_BYTES = 15 * 2**20  # parts under 16 MiB each


def export_parts(
    checkpoint: pathlib.Path, out_dir: pathlib.Path, part_bytes: int = PART_BYTES
) -> list:
    """Split a checkpoint's float32 state dict (no optimizer) into files of at most
    ~part_bytes each, so that it can leave a machine that returns small files only.
    join_parts() reassembles an authors'-format checkpoint bit for bit."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    parts, current, size = [], {}, 0
    for k, v in ck["state_dict"].items():
        nbytes = v.numel() * v.element_size()
        if current and size + nbytes > part_bytes:
            parts.append(current)
            current, size = {}, 0
        current[k] = v
        size += nbytes
    parts.append(current)
    meta = {k: ck[k] for k in ("epoch", "best_acc", "config", "best_key") if k in ck}
    names = []
    for i, part in enumerate(parts):
        name = out_dir / f"{checkpoint.stem}.part{i}of{len(parts)}.pth"
        torch.save({**meta, "state_dict": part, "order": list(ck["state_dict"])}, name)
        names.append(name)
    return names


def join_parts(part_dir: pathlib.Path, stem: str, out: pathlib.Path) -> pathlib.Path:
    files = sorted(part_dir.glob(f"{stem}.part*of*.pth"))
    if not files:
        raise SystemExit(f"train: --join: no {stem}.part*of*.pth under {part_dir}")
    loaded = [torch.load(f, map_location="cpu", weights_only=True) for f in files]
    total = int(files[0].name.rsplit("of", 1)[1].split(".")[0])
    if len(files) != total:
        raise SystemExit(
            f"train: --join: {len(files)} of {total} parts of {stem} under {part_dir}"
        )
    merged = {}
    for part in loaded:
        merged.update(part["state_dict"])
    order = loaded[0]["order"]
    if sorted(order) != sorted(merged):
        raise SystemExit(
            f"train: --join: parts of {stem} do not hold the keys they list"
        )
    first = loaded[0]
    ck = {
        "epoch": first["epoch"],
        "state_dict": {k: merged[k] for k in order},
        "best_acc": first["best_acc"],
        "optimizer": {},
        "config": first.get("config"),
        "best_key": first.get("best_key", []),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, out)
    return out


# Outlier-ratio range at the start of a curriculum; it widens linearly to the
# generator's full range (SyntheticConfig.outlier_ratio) over --curriculum iterations.
CURRICULUM_START = (0.3, 0.6)


def curriculum_config(
    it: int, length: int, stereo_rig: float = 0.0
) -> synthetic.SyntheticConfig:
    """The data of iteration `it`: easy pairs (fewer outliers) first, so that the
    scores learn to rank before they must find a few inliers among many; a share
    `stereo_rig` of the pairs from a stereo rig (SyntheticConfig.stereo_rig_prob)."""
    full = synthetic.SyntheticConfig(stereo_rig_prob=stereo_rig)
    if length <= 0 or it >= length:
        return full
    f = it / length
    lo, hi = (a + f * (b - a) for a, b in zip(CURRICULUM_START, full.outlier_ratio))
    return dataclasses.replace(full, outlier_ratio=(lo, hi))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Train GCT-Net on synthetic two-view pairs."
    )
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("scratch/train"))
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument(
        "--bf16", action="store_true", help="bf16 autocast (GPU); geometry stays fp32"
    )
    p.add_argument(
        "--tf32", action="store_true", help="allow TF32 matmuls/convs on GPU"
    )
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument(
        "--n", type=int, default=2000, help="correspondences per training pair"
    )
    p.add_argument("--iterations", type=int, default=500000)
    p.add_argument(
        "--time-budget", type=float, default=0.0, help="wall seconds; 0 = none"
    )
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument(
        "--ess-warmup", type=int, default=20000, help="iterations before L_e is on"
    )
    p.add_argument(
        "--ess-warmup-frac",
        type=float,
        default=0.0,
        help="with --time-budget: also switch L_e on after this fraction of the budget",
    )
    p.add_argument(
        "--curriculum",
        type=int,
        default=0,
        help="iterations over which the outlier-ratio range widens from easy to the "
        "full range (0 = full range from the start)",
    )
    p.add_argument(
        "--stereo-rig",
        type=float,
        default=0.0,
        help="share of the training pairs from a stereo rig (camera 2 beside camera 1, "
        "nearly parallel axes); 0 = none",
    )
    p.add_argument("--val-every", type=int, default=1000)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--val-pairs", type=int, default=64)
    p.add_argument("--val-n", type=int, default=2000)
    p.add_argument("--no-motorcycle", action="store_true")
    p.add_argument(
        "--val-real",
        type=pathlib.Path,
        help="also validate on this directory of .npz pairs (e.g. testdata/stereo_pairs), "
        "logged as 'real'",
    )
    p.add_argument(
        "--keep-snapshots",
        action="store_true",
        help="keep every validated iteration's weights in OUT/snapshots/",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument(
        "--model-config", default="{}", help="JSON overrides of GCTNetConfig (tests)"
    )
    p.add_argument(
        "--resume", action="store_true", help="continue from OUT/checkpoint.pth"
    )
    p.add_argument(
        "--export-parts",
        type=pathlib.Path,
        help="after training, split OUT/model_best.pth (weights only) into <15 MiB files here",
    )
    p.add_argument(
        "--join",
        type=pathlib.Path,
        metavar="DIR",
        help="no training: rebuild OUT/model_best.pth from the parts in DIR",
    )
    return p


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    if args.join:
        path = join_parts(args.join, "model_best", args.out / "model_best.pth")
        return {"joined": str(path)}
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.tf32:
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    autocast_dtype = torch.bfloat16 if args.bf16 else None
    args.out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(args.seed)
    config = reference.GCTNetConfig.from_dict(json.loads(args.model_config))
    model = reference.GCTNet(config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    generator = torch.Generator(device=device)
    generator.manual_seed(args.seed)
    start, best = 0, []
    ckpt_path = args.out / "checkpoint.pth"
    if args.resume:
        if not ckpt_path.is_file():
            raise SystemExit(f"train: --resume: {ckpt_path}: no such file")
        ck = torch.load(ckpt_path, map_location=device, weights_only=True)
        if ck.get("config") != config.to_dict():
            raise SystemExit(
                f"train: {ckpt_path}: model config {ck.get('config')} != {config.to_dict()}"
            )
        model.load_state_dict(ck["state_dict"])
        optimizer.load_state_dict(ck["optimizer"])
        # Generator states are CPU byte tensors, whatever the generator's device.
        generator.set_state(ck["generator"].cpu())
        start, best = int(ck["epoch"]), list(ck.get("best_key", []))

    datasets = {"synthetic": evaluate.synthetic_dataset(args.val_pairs, args.val_n)}
    if not args.no_motorcycle:
        datasets["motorcycle"] = evaluate.motorcycle_dataset()
    if args.val_real:
        datasets["real"] = evaluate.npz_pairs_dataset(args.val_real)
    log = open(args.out / "log.jsonl", "a")
    t0 = time.time()
    it = start
    skipped = 0
    last = {}
    while it < args.iterations:
        if args.time_budget and time.time() - t0 > args.time_budget:
            break
        batch = synthetic.generate(
            args.batch_size,
            args.n,
            generator,
            curriculum_config(it, args.curriculum, args.stereo_rig),
        )
        elapsed = time.time() - t0
        if (
            args.ess_warmup_frac > 0
            and args.time_budget
            and elapsed >= args.ess_warmup_frac * args.time_budget
        ):
            args.ess_warmup = min(args.ess_warmup, it)  # on from now, and it stays on
        parts = train_step(
            model, optimizer, batch, it >= args.ess_warmup, autocast_dtype
        )
        it += 1
        if parts is None:
            skipped += 1
        else:
            last = parts
        if it % args.log_every == 0:
            rec = {
                "it": it,
                "time": round(time.time() - t0, 1),
                "skipped": skipped,
                **last,
            }
            log.write(json.dumps(rec) + "\n")
            log.flush()
        if it % args.val_every == 0 or it == args.iterations:
            _validate_and_save(
                model, optimizer, it, generator, datasets, device, args, log, t0, best
            )
    if it % args.val_every != 0 and it != args.iterations:
        _validate_and_save(
            model, optimizer, it, generator, datasets, device, args, log, t0, best
        )
    log.close()
    return {
        "iterations": it,
        "skipped": skipped,
        "best_key": best,
        "seconds": time.time() - t0,
    }


def _validate_and_save(
    model, optimizer, it, generator, datasets, device, args, log, t0, best
):
    metrics = validate(model, datasets, device)
    key = best_key(metrics)
    improved = not best or key > best
    if improved:
        best[:] = key
    save_checkpoint(
        args.out / "checkpoint.pth", model, optimizer, it, generator, best, args
    )
    if improved:
        save_checkpoint(
            args.out / "model_best.pth", model, optimizer, it, generator, best, args
        )
    if args.keep_snapshots:
        save_snapshot(args.out / "snapshots" / f"it{it:06d}.pth", model, it)
    rec = {
        "it": it,
        "time": round(time.time() - t0, 1),
        "val": metrics,
        "best": improved,
    }
    log.write(json.dumps(rec) + "\n")
    log.flush()
    print(json.dumps(rec), file=sys.stderr, flush=True)


if __name__ == "__main__":
    summary = main()
    print(json.dumps(summary))
