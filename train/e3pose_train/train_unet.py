"""Train the segmentation U-Net (background / brain / eyes).

    python -m e3pose_train.train_unet --data DATASET --out CKPT_DIR [--steps N] [--resume]

The U-Net sees what the Rust pipeline gives it: the volume min-max rescaled,
resampled (antialiased) onto a cubic grid of ``--grid`` voxels at
``--spacing-mm`` about the field-of-view centre, rescaled again. Training
draws that grid under a uniformly random rotation, a translation of ±30 mm,
a scaling of the spacing, axis flips, low resolution, and intensity
augmentations (bias, gamma, noise), and trains on a random ``--patch`` cube of
it (the network is fully convolutional; a smaller patch is cheaper per step).
Loss: class-weighted cross-entropy (background 1, brain 8, eyes 2 by default;
``--class-weights``) + 0.5·Dice. ``--init`` starts from another U-Net
checkpoint's weights (a fine-tune, with a fresh optimiser and schedule).

BatchNorm's running statistics, which inference uses, are an exponential
average over the last few small patch batches; validation therefore runs on a
copy whose statistics are recalibrated on ``--calibration-views`` full
pipeline views (``unet.recalibrate_batchnorm``), and the checkpoint written at
the end of the planned steps carries those statistics. ``val_ema`` in the
metrics log is the same validation with the running averages.
"""

from __future__ import annotations

import argparse
import copy
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from . import loop
from .augment import IntensityAug, apply_intensity
from .data import (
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
from .unet import UNet, UNetConfig, recalibrate_batchnorm

CLASS_WEIGHTS = (1.0, 8.0, 2.0)
DICE_WEIGHT = 0.5


@dataclass
class GridAug:
    rotate: bool = True
    translate_mm: float = 30.0
    scale: tuple[float, float] = (0.8, 1.2)
    p_flip: float = 0.5
    p_low_res: float = 0.75
    low_res_mm: tuple[float, float] = (3.0, 8.0)
    intensity: IntensityAug | None = None

    @staticmethod
    def none() -> GridAug:
        return GridAug(rotate=False, translate_mm=0.0, scale=(1.0, 1.0), p_flip=0.0, p_low_res=0.0)


def unet_view(sample: Sample, grid: int, spacing_mm: float, aug: GridAug, gen: torch.Generator,
              patch: int | None = None, patch_on_brain: bool = False):
    """(image [g, g, g] in [0, 1], labels [g, g, g] int64): the U-Net input the
    pipeline would build (a ``grid``³ view about the FOV centre), under ``aug``.

    With ``patch``, a ``patch``³ sub-block of that view is returned, cut
    *after* the view's min-max rescale so its intensities are scaled exactly
    as at inference (containing the brain centre when ``patch_on_brain``)."""
    s = sample.spacing_mm
    centre_idx = (torch.tensor(sample.image.shape, dtype=torch.float64) - 1) / 2
    step_mm = spacing_mm * uniform(gen, *aug.scale)
    resolution = s
    if aug.p_low_res > 0 and uniform(gen, 0, 1) < aug.p_low_res:
        resolution = max(s, uniform(gen, *aug.low_res_mm))
    vol = gaussian_smooth(sample.image01, antialias_sigma(max(resolution, step_mm), s))
    shift = (torch.rand(3, generator=gen, dtype=torch.float64) * 2 - 1) * (aug.translate_mm / s)
    q = random_rotation(gen) if aug.rotate else None
    points = centred_points(grid, centre_idx + shift, step_mm / s, q)
    image = minmax(sample_trilinear(vol, points))
    labels = sample_nearest(sample.labels, points).long()
    if patch is not None and patch < grid:
        hi = grid - patch
        start = [int(torch.randint(hi + 1, (), generator=gen)) for _ in range(3)]
        brain = torch.nonzero(labels == 1)
        if patch_on_brain and brain.shape[0] > 0:
            c = brain.double().mean(0)
            start = [min(max(int(c[a]) - patch // 2 + int(torch.randint(-patch // 4, patch // 4 + 1, (),
                                                                           generator=gen)), 0), hi)
                     for a in range(3)]
        sl = tuple(slice(a, a + patch) for a in start)
        image, labels = image[sl], labels[sl]
    for axis in range(3):
        if aug.p_flip > 0 and uniform(gen, 0, 1) < aug.p_flip:
            image, labels = image.flip(axis), labels.flip(axis)
    if aug.intensity is not None:
        image = minmax(apply_intensity(image, aug.intensity, gen))
    return image.float().contiguous(), labels.contiguous()


CALIBRATION_SOURCES = ("pipeline", "augmented")


def calibration_views(samples, grid: int, spacing_mm: float, source: str = "pipeline",
                      seed: int = 0) -> list[torch.Tensor]:
    """Full-grid U-Net inputs for BatchNorm calibration: as the pipeline builds
    them (``pipeline``), or under the training augmentations (``augmented``)."""
    if source not in CALIBRATION_SOURCES:
        raise ValueError(f"view source {source!r} is not one of {CALIBRATION_SOURCES}")
    gen = torch.Generator().manual_seed(seed)
    aug = GridAug.none() if source == "pipeline" else GridAug(intensity=IntensityAug.unet())
    return [unet_view(s, grid, spacing_mm, aug, gen)[0] for s in samples]


def segmentation_loss(logits: torch.Tensor, labels: torch.Tensor,
                      class_weights: tuple[float, float, float] = CLASS_WEIGHTS) -> torch.Tensor:
    w = torch.tensor(class_weights, dtype=logits.dtype)
    ce = F.cross_entropy(logits, labels, weight=w)
    probs = torch.softmax(logits, dim=1)
    onehot = F.one_hot(labels, logits.shape[1]).permute(0, 4, 1, 2, 3).to(probs.dtype)
    dims = (0, 2, 3, 4)
    inter = (probs * onehot).sum(dims)
    dice = (2 * inter + 1.0) / (probs.sum(dims) + onehot.sum(dims) + 1.0)
    return ce + DICE_WEIGHT * (1.0 - dice[1:].mean())


def load_init(model: UNet, path: Path, *, same_grid: bool = True) -> None:
    """Loads ``--init``'s weights into ``model`` (see ``loop.load_init``); with
    ``same_grid=False`` the input grid may differ (the convolutions do not
    depend on it)."""
    loop.load_init(model, path, model.config.to_dict(), "U-Net", () if same_grid else ("input_grid",))


def segmentation_step(model: UNet, opt: torch.optim.Optimizer, xs, ys, lr: float, class_weights) -> float:
    """One optimiser step on a batch of views at learning rate ``lr``; returns the loss."""
    for g in opt.param_groups:
        g["lr"] = lr
    loss = segmentation_loss(model(torch.stack(xs)[:, None]), torch.stack(ys), tuple(class_weights))
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.item()


def dice_scores(pred: torch.Tensor, labels: torch.Tensor, classes=(1, 2)) -> list[float]:
    out = []
    for c in classes:
        a, b = pred == c, labels == c
        denom = a.sum() + b.sum()
        out.append(float(2 * (a & b).sum() / denom) if denom > 0 else 1.0)
    return out


def evaluate_views(model: UNet, views, thresholds=(0.9, 0.8)) -> dict:
    """Brain and eye Dice of the thresholded posteriors (the pipeline's rule)."""
    model.eval()
    brain, eyes = [], []
    with torch.no_grad():
        for image, labels in views:
            p = model.predict(image[None, None])[0]
            pred = torch.zeros_like(labels)
            pred[p[2] > thresholds[1]] = 2
            pred[p[1] > thresholds[0]] = 1
            d = dice_scores(pred, labels)
            brain.append(d[0])
            eyes.append(d[1])
    model.train()
    b, e = torch.tensor(brain), torch.tensor(eyes)
    return {"dice_brain_mean": float(b.mean()), "dice_brain_min": float(b.min()), "dice_eyes_mean": float(e.mean())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--config", default="light", choices=["light", "paper", "tiny"])
    ap.add_argument("--grid", type=int, default=64, help="U-Net input grid at inference (voxels per side)")
    ap.add_argument("--spacing-mm", type=float, default=6.0, help="U-Net grid spacing (mm)")
    ap.add_argument("--patch", type=int, default=48, help="training patch side (voxels)")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--val-n", type=int, default=24)
    ap.add_argument("--ckpt-every", type=int, default=50)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--calibration-views", type=int, default=32,
                    help="training volumes whose pipeline views set the BatchNorm statistics for validation "
                         "and for the final checkpoint (0: keep the running averages)")
    ap.add_argument("--snapshot-every", type=int, default=500, help="keep a copy of the checkpoint every N steps")
    ap.add_argument("--class-weights", type=float, nargs=3, default=list(CLASS_WEIGHTS),
                    metavar=("BACKGROUND", "BRAIN", "EYES"), help="cross-entropy weight of each class")
    ap.add_argument("--init", type=Path, default=None,
                    help="start from this U-Net checkpoint's weights (file or directory; same config)")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--max-minutes", type=float, default=None)
    args = ap.parse_args(argv)
    if not all(math.isfinite(w) and w > 0 for w in args.class_weights):
        raise SystemExit(f"--class-weights must be three positive numbers, got {args.class_weights}")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    cfg = {"light": UNetConfig.light, "paper": UNetConfig.paper, "tiny": UNetConfig.tiny}[args.config](args.grid)
    if args.patch % 2 ** (cfg.levels - 1):
        raise SystemExit(f"--patch {args.patch} must be divisible by {2 ** (cfg.levels - 1)}")
    model = UNet(cfg)
    if args.init is not None:
        load_init(model, args.init)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    meta = {"args": vars(args), "config": cfg.to_dict(), "spacing_mm": args.spacing_mm}
    run = Run(args.out, model, opt, meta, args.resume)

    with tqdm(desc="loading train", unit="vol") as bar:
        train = load_split(args.data, "train", args.limit, bar.update)
    with tqdm(desc="loading val", unit="vol") as bar:
        val_samples = load_split(args.data, "val", args.val_n, bar.update)
    vgen = torch.Generator().manual_seed(54321)
    val = [unet_view(s, args.grid, args.spacing_mm, GridAug.none(), vgen) for s in val_samples]
    calibration = calibration_views(train[:args.calibration_views], args.grid, args.spacing_mm)

    def calibrated(net: UNet) -> UNet:
        net = copy.deepcopy(net)
        if calibration:
            recalibrate_batchnorm(net, calibration)
        return net
    aug = GridAug(intensity=IntensityAug.unet())

    model.train()
    start = time.monotonic()
    bar = tqdm(total=args.steps, initial=run.step, desc="train unet", unit="step")
    running = None
    while run.step < args.steps:
        gen = torch.Generator().manual_seed(args.seed * 1_000_003 + run.step)
        xs, ys = [], []
        for _ in range(args.batch):
            s = train[int(torch.randint(len(train), (), generator=gen))]
            # a patch about the brain half of the time, else anywhere in the view
            x, y = unet_view(s, args.grid, args.spacing_mm, aug, gen, args.patch, uniform(gen, 0, 1) < 0.5)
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
            rec["val"] = v = evaluate_views(calibrated(model), val)
            if calibration:
                rec["val_ema"] = evaluate_views(model, val)
            bar.write(f"step {run.step}: val Dice brain {v['dice_brain_mean']:.3f} (min {v['dice_brain_min']:.3f}), "
                      f"eyes {v['dice_eyes_mean']:.3f} ({run.elapsed / 60:.1f} min)")
        if run.end_step(rec, args, start, bar.write):
            break
    bar.close()
    if run.step >= args.steps and calibration:
        # training from here (a resume) goes on normalising by batch statistics, so this is safe to keep
        recalibrate_batchnorm(model, calibration)
        model.train()
        run.meta["bn_calibration"] = {"views": len(calibration), "source": "pipeline", "at_step": run.step}
    run.save()


if __name__ == "__main__":
    main()
