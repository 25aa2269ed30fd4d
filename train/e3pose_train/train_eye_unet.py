"""Train the second-stage eye U-Net: a 3 mm crop about the brain centre.

    python -m e3pose_train.train_eye_unet --data DATASET [DATASET ...] --out CKPT_DIR [--steps N] [--init UNET_CKPT]
        [--resume]

Why a second stage: the pipeline's U-Net runs at 6 mm, where a fetal eye
(ocular diameter 8–16 mm) is one or two voxels, and it learns to predict no
eye at all (the shipped U-Net marks none on any validation view). This stage
looks again at 3 mm, over a ``--grid``³ crop (48³ = 144 mm) centred on the
first stage's brain centre of mass, with the navigator's own axes, and
segments background / brain / eyes there. It is what the landmark baseline of
the sensitivity study uses for its eye mask (``e3pose sensitivity
--landmark-model``); E(3)-Pose itself never needs it.

The crop is the one the Rust side builds (``pipeline::eye_stage``): the volume
min-max rescaled, antialiased to the crop spacing, resampled trilinearly onto
the crop grid, rescaled again. Training draws it about the *true* brain centre
plus N(0, ``--centre-jitter-mm``) per axis (the first stage's centre is that
far off), under a uniformly random rotation, a ±10% spacing scale, axis
flips, a coarser resolution half of the time (3–8 mm: the 3 mm research
volumes stand in for every navigator size), and the U-Net intensity
augmentations. Loss: class-weighted cross-entropy (1 / 2 / 30 by default) +
0.5·Dice, as ``train_unet``.

Validation reports what the landmark method needs rather than Dice alone:
on each view, whether two or more eye voxels pass ``--eye-threshold``, the
peak eye posterior, the distance from the predicted to the true eye centroid,
and the angle of the brain → eye-centroid direction, split at 4 mm voxels.
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from .augment import IntensityAug, apply_intensity
from .data import (
    EYES,
    Sample,
    antialias_sigma,
    centred_points,
    gaussian_smooth,
    load_split,
    minmax,
    random_rotation,
    sample_nearest,
    sample_trilinear,
    uniform,
)
from .loop import Run, lr_schedule
from .train_unet import load_init, segmentation_step
from .unet import UNet, UNetConfig, recalibrate_batchnorm

EYE_CLASS_WEIGHTS = (1.0, 2.0, 30.0)
EYE_THRESHOLD = 0.5
FINE_VOXEL_MM = 4.0


@dataclass
class EyeViewAug:
    rotate: bool = True
    centre_jitter_mm: float = 6.0
    scale: tuple[float, float] = (0.9, 1.1)
    p_flip: float = 0.5
    p_low_res: float = 0.5
    low_res_mm: tuple[float, float] = (3.0, 8.0)
    intensity: IntensityAug | None = field(default_factory=IntensityAug.unet)

    @staticmethod
    def validation(centre_jitter_mm: float) -> EyeViewAug:
        """The pipeline's crop, about a centre as far off as the first stage's."""
        return EyeViewAug(rotate=False, centre_jitter_mm=centre_jitter_mm, scale=(1.0, 1.0), p_flip=0.0,
                          p_low_res=0.0, intensity=None)


def eye_crop(image01: torch.Tensor, source_mm: float, centre_idx: torch.Tensor, grid: int, spacing_mm: float,
             resolution_mm: float, rotation: torch.Tensor | None = None) -> torch.Tensor:
    """The stage's input (``grid``³ at ``spacing_mm`` about ``centre_idx``,
    index space of a volume already min-max scaled, of voxel ``source_mm``),
    antialiased to the coarser of ``resolution_mm`` and the crop spacing."""
    vol = gaussian_smooth(image01, antialias_sigma(max(resolution_mm, spacing_mm), source_mm))
    points = centred_points(grid, centre_idx, spacing_mm / source_mm, rotation)
    return minmax(sample_trilinear(vol, points))


def eye_view(sample: Sample, grid: int, spacing_mm: float, aug: EyeViewAug, gen: torch.Generator):
    """(image [g, g, g] in [0, 1], labels [g, g, g] int64, crop centre in
    index space): the eye stage's input about the brain centre, under ``aug``."""
    s = sample.spacing_mm
    jitter = torch.randn(3, generator=gen, dtype=torch.float64) * (aug.centre_jitter_mm / s)
    centre = sample.brain_com.double() + jitter
    step_mm = spacing_mm * uniform(gen, *aug.scale)
    resolution = s
    if aug.p_low_res > 0 and uniform(gen, 0, 1) < aug.p_low_res:
        resolution = max(s, uniform(gen, *aug.low_res_mm))
    q = random_rotation(gen) if aug.rotate else None
    image = eye_crop(sample.image01, s, centre, grid, step_mm, resolution, q)
    labels = sample_nearest(sample.labels, centred_points(grid, centre, step_mm / s, q)).long()
    for axis in range(3):
        if aug.p_flip > 0 and uniform(gen, 0, 1) < aug.p_flip:
            image, labels = image.flip(axis), labels.flip(axis)
    if aug.intensity is not None:
        image = minmax(apply_intensity(image, aug.intensity, gen))
    return image.float().contiguous(), labels.contiguous(), centre


def _angle_deg(u: torch.Tensor, v: torch.Tensor) -> float:
    c = float((u @ v) / (u.norm() * v.norm()).clamp_min(1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def evaluate_eye_views(model: UNet, views, spacing_mm: float, threshold: float = EYE_THRESHOLD) -> dict:
    """Landmark-oriented metrics of the eye posterior on ``(image, labels,
    voxel_mm)`` views (crop voxels at ``spacing_mm``)."""
    model.eval()
    rows = []
    with torch.no_grad():
        for image, labels, voxel_mm in views:
            p = model.predict(image[None, None])[0, EYES]
            truth = torch.nonzero(labels == EYES).double()
            brain = torch.nonzero(labels == 1).double()
            found = torch.nonzero(p > threshold).double()
            pred_mask, true_mask = p > threshold, labels == EYES
            denom = int(pred_mask.sum() + true_mask.sum())
            row = {"fine": voxel_mm <= FINE_VOXEL_MM + 1e-6, "peak": float(p.max()), "voxels": len(found),
                   "dice": 2 * int((pred_mask & true_mask).sum()) / denom if denom else 1.0,
                   "centroid_mm": None, "direction_deg": None}
            if len(found) >= 2 and len(truth) > 0:
                row["centroid_mm"] = float((found.mean(0) - truth.mean(0)).norm()) * spacing_mm
                if len(brain) > 0:
                    b = brain.mean(0)
                    row["direction_deg"] = _angle_deg(found.mean(0) - b, truth.mean(0) - b)
            rows.append(row)
    model.train()

    def summary(sel):
        if not sel:
            return {"n": 0}
        hit = [r for r in sel if r["centroid_mm"] is not None]
        def med(k):
            return statistics.median(r[k] for r in hit if r[k] is not None) if hit else None
        return {"n": len(sel), "found": len(hit), "dice_eyes_mean": statistics.fmean(r["dice"] for r in sel),
                "peak_median": statistics.median(r["peak"] for r in sel),
                "voxels_median": statistics.median(r["voxels"] for r in sel),
                "centroid_mm_median": med("centroid_mm"), "direction_deg_median": med("direction_deg")}

    return {"all": summary(rows), "fine": summary([r for r in rows if r["fine"]]),
            "coarse": summary([r for r in rows if not r["fine"]])}


def _fmt(s: dict) -> str:
    if not s.get("n"):
        return "none"
    c = s["centroid_mm_median"]
    d = s["direction_deg_median"]
    return (f"found {s['found']}/{s['n']}, Dice {s['dice_eyes_mean']:.2f}, peak {s['peak_median']:.2f}, "
            f"centroid {'-' if c is None else f'{c:.1f} mm'}, direction {'-' if d is None else f'{d:.0f}°'}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path, nargs="+",
                    help="one or more datasets; their train (and val) splits are pooled")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--config", default="light", choices=["light", "paper", "tiny"])
    ap.add_argument("--grid", type=int, default=48, help="crop side (voxels)")
    ap.add_argument("--spacing-mm", type=float, default=3.0, help="crop spacing (mm)")
    ap.add_argument("--centre-jitter-mm", type=float, default=6.0,
                    help="sd of the crop centre about the true brain centre, per axis (mm)")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--class-weights", type=float, nargs=3, default=list(EYE_CLASS_WEIGHTS),
                    metavar=("BACKGROUND", "BRAIN", "EYES"))
    ap.add_argument("--eye-threshold", type=float, default=EYE_THRESHOLD,
                    help="eye posterior above which a voxel is an eye (kept in the bundle)")
    ap.add_argument("--init", type=Path, default=None,
                    help="start from this U-Net checkpoint's weights (same levels and features; the grid may differ)")
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--val-n", type=int, default=60)
    ap.add_argument("--ckpt-every", type=int, default=50)
    ap.add_argument("--snapshot-every", type=int, default=1000)
    ap.add_argument("--calibration-views", type=int, default=32)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--max-minutes", type=float, default=None)
    args = ap.parse_args(argv)
    if not all(math.isfinite(w) and w > 0 for w in args.class_weights):
        raise SystemExit(f"--class-weights must be three positive numbers, got {args.class_weights}")
    if not 0 < args.eye_threshold < 1:
        raise SystemExit(f"--eye-threshold must lie in (0, 1), got {args.eye_threshold}")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    cfg = {"light": UNetConfig.light, "paper": UNetConfig.paper, "tiny": UNetConfig.tiny}[args.config](args.grid)
    model = UNet(cfg)
    if args.init is not None:
        load_init(model, args.init, same_grid=False)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    meta = {"args": vars(args), "config": cfg.to_dict(), "spacing_mm": args.spacing_mm, "stage": "eyes",
            "eye_threshold": args.eye_threshold}
    run = Run(args.out, model, opt, meta, args.resume)

    train, val_samples = [], []
    for root in args.data:
        with tqdm(desc=f"loading train {root.name}", unit="vol") as bar:
            train += load_split(root, "train", args.limit, bar.update)
        with tqdm(desc=f"loading val {root.name}", unit="vol") as bar:
            val_samples += load_split(root, "val", args.val_n, bar.update)
    vgen = torch.Generator().manual_seed(54321)
    vaug = EyeViewAug.validation(args.centre_jitter_mm)
    val = []
    for s in val_samples:
        image, labels, _ = eye_view(s, args.grid, args.spacing_mm, vaug, vgen)
        val.append((image, labels, s.spacing_mm))
    cgen = torch.Generator().manual_seed(2718)
    # spread over the pooled datasets, so every kind of navigator sets the statistics
    every = max(1, len(train) // max(args.calibration_views, 1))
    calibration = [eye_view(s, args.grid, args.spacing_mm, vaug, cgen)[0]
                   for s in train[::every][:args.calibration_views]]

    def calibrated(net: UNet) -> UNet:
        net = copy.deepcopy(net)
        if calibration:
            recalibrate_batchnorm(net, calibration)
        return net

    aug = EyeViewAug(centre_jitter_mm=args.centre_jitter_mm)
    model.train()
    start = time.monotonic()
    bar = tqdm(total=args.steps, initial=run.step, desc="train eye unet", unit="step")
    running = None
    while run.step < args.steps:
        gen = torch.Generator().manual_seed(args.seed * 1_000_003 + run.step)
        xs, ys = [], []
        for _ in range(args.batch):
            s = train[int(torch.randint(len(train), (), generator=gen))]
            x, y, _ = eye_view(s, args.grid, args.spacing_mm, aug, gen)
            xs.append(x)
            ys.append(y)
        lr = lr_schedule(args.lr, run.step, args.steps)
        loss = segmentation_step(model, opt, xs, ys, lr, args.class_weights)
        run.tick()
        running = loss if running is None else 0.98 * running + 0.02 * loss
        bar.update(1)
        bar.set_postfix(loss=f"{running:.3f}", lr=f"{lr:.1e}")
        rec = {"loss": loss, "lr": lr}
        if run.step % args.val_every == 0 or run.step == args.steps:
            rec["val"] = v = evaluate_eye_views(calibrated(model), val, args.spacing_mm, args.eye_threshold)
            bar.write(f"step {run.step} ({run.elapsed / 60:.1f} min): ≤4 mm {_fmt(v['fine'])}; "
                      f">4 mm {_fmt(v['coarse'])}")
        if run.end_step(rec, args, start, bar.write):
            break
    bar.close()
    if run.step >= args.steps and calibration:
        recalibrate_batchnorm(model, calibration)
        model.train()
        run.meta["bn_calibration"] = {"views": len(calibration), "source": "eye_stage", "at_step": run.step}
    run.save()


if __name__ == "__main__":
    main()
