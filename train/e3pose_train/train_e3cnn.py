"""Train the rotation network on brain-centred crops.

    python -m e3pose_train.train_e3cnn --data DATASET --out CKPT_DIR [--steps N] [--resume]

Crops are made the way the Rust pipeline makes them (a cube about the brain's
centre of mass, side = mean bounding-box extent / 0.6, resampled with the
antialiasing prefilter, min-max rescaled), from the ground-truth brain label
with the jitter a U-Net mask brings (centre ±2.5 mm, extent ±10%), under a
uniformly random rotation Q of the sampling grid; the targets are then Qᵀ·M.

Ablation switches (the paper's): ``--model cnn`` (standard CNN),
``--model vector`` (pseudovector replaced by a vector), ``--axes yz`` (train
e_y ⊕ e_z only; e_x = e_y × e_z at inference), ``--loss half`` (|sin θ/2| for
e_x too), ``--loss geodesic``, ``--no-artifact-aug``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from tqdm import tqdm

from .augment import IntensityAug, apply_intensity, band_factor, random_unit_vector
from .data import (
    Sample,
    antialias_sigma,
    centred_points,
    gaussian_smooth,
    load_split,
    minmax,
    random_rotation,
    sample_trilinear,
    uniform,
)
from .e3cnn import ABLATION_VECTOR_IRREPS, E3CNN, E3CNNConfig, rotation_from_vectors
from .loop import Run, load_init, lr_schedule

CROP_FRACTION = 0.6


# ---- crops -----------------------------------------------------------------

@dataclass
class CropAug:
    rotate: bool = True
    centre_jitter_mm: float = 2.5
    extent_jitter: float = 0.10
    p_low_res: float = 0.9
    low_res_mm: tuple[float, float] = (3.0, 7.5)
    p_band: float = 0.5
    band_sigma_mm: tuple[float, float] = (2.3, 4.6)
    band_alpha: tuple[float, float] = (0.2, 0.8)
    intensity: IntensityAug | None = None

    @staticmethod
    def none(rotate: bool = True) -> CropAug:
        """Evaluation crops: a random orientation but no other change."""
        return CropAug(rotate=rotate, centre_jitter_mm=0.0, extent_jitter=0.0, p_low_res=0.0, p_band=0.0)


def rotation_crop(sample: Sample, n: int, aug: CropAug, gen: torch.Generator):
    """(crop [n, n, n] float32 in [0, 1], target axes [3, 3] columns e_x, e_y, e_z
    in the crop's tensor axes, Q)."""
    com, extent_vox = sample.brain_com, sample.brain_extent
    s = sample.spacing_mm
    vol = sample.image01
    resolution = s
    if aug.p_low_res > 0 and uniform(gen, 0, 1) < aug.p_low_res:
        resolution = max(s, uniform(gen, *aug.low_res_mm))
    extent_mm = float(extent_vox.mean()) * s * (1.0 + uniform(gen, -aug.extent_jitter, aug.extent_jitter))
    crop_mm = extent_mm / CROP_FRACTION / n
    vol = gaussian_smooth(vol, antialias_sigma(max(resolution, crop_mm), s))
    centre = com + torch.randn(3, generator=gen, dtype=torch.float64) * (aug.centre_jitter_mm / s)
    q = random_rotation(gen) if aug.rotate else torch.eye(3, dtype=torch.float64)
    points = centred_points(n, centre, crop_mm / s, q)
    crop = sample_trilinear(vol, points)
    if aug.p_band > 0 and uniform(gen, 0, 1) < aug.p_band:
        # the band of a previous slice through the brain, evaluated at the crop's sample points
        brain = sample.brain_voxels
        c = brain[int(torch.randint(brain.shape[0], (), generator=gen))].to(torch.float64)
        crop = crop * band_factor(points, c, random_unit_vector(gen), uniform(gen, *aug.band_sigma_mm) / s,
                                  uniform(gen, *aug.band_alpha)).to(crop.dtype)
    crop = minmax(crop)
    if aug.intensity is not None:
        crop = minmax(apply_intensity(crop, aug.intensity, gen))
    return crop.float(), q.T @ sample.axes, q


# ---- models ----------------------------------------------------------------

class PlainCNN(nn.Module):
    """The "standard CNN" ablation: conv-norm-ReLU blocks, global average pool,
    a linear map to three 3-vectors (no symmetry built in).

    Instance norm, as in the E3CNN, so that the ablation changes the symmetry
    and nothing else that matters: with the batch of 2 the E3CNN trains at,
    batch norm's running statistics would be estimated from two volumes."""

    def __init__(self, levels: int = 4, base: int = 12):
        super().__init__()
        layers, c = [], 1
        for n in range(levels):
            f = base * 2**n
            if n > 0:
                layers.append(nn.MaxPool3d(2))
            layers += [nn.Conv3d(c, f, 3, padding=1), nn.InstanceNorm3d(f, affine=True), nn.ReLU(inplace=True),
                       nn.Conv3d(f, f, 3, padding=1), nn.InstanceNorm3d(f, affine=True), nn.ReLU(inplace=True)]
            c = f
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(c, 9)

    def forward(self, x):
        h = self.features(x).mean(dim=(2, 3, 4))
        return self.head(h).reshape(-1, 3, 3)


def build_model(kind: str, config: str):
    cfg = {"light": E3CNNConfig.light, "paper": E3CNNConfig.paper, "tiny": E3CNNConfig.tiny}[config]()
    if kind == "e3cnn":
        return E3CNN(cfg), cfg
    if kind == "vector":
        cfg.irreps_out = ABLATION_VECTOR_IRREPS
        return E3CNN(cfg), cfg
    if kind == "cnn":
        return PlainCNN(levels=cfg.levels), cfg
    raise ValueError(f"unknown model kind {kind!r}")


# ---- loss and inference rules ------------------------------------------------

def unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def rotation_loss(pred_rows: torch.Tensor, target_cols: torch.Tensor, kind: str = "paper",
                  axes: str = "xyz") -> torch.Tensor:
    """Mean over the batch. ``pred_rows`` [B, 3, 3] rows ê_x, ê_y, ê_z; targets columns.

    |sin θ| = ‖ê × e‖ and |sin θ/2| = ‖ê − e‖/2 for unit vectors (stable where
    arccos is not)."""
    p = unit(pred_rows)
    t = target_cols.transpose(-1, -2).to(p.dtype)  # rows e_x, e_y, e_z
    if kind == "geodesic":
        # θ = atan2(sin, cos) of R̂ᵀR: exact at 0, unlike a clamped arccos
        e = rotation_from_vectors(p).transpose(-1, -2) @ t.transpose(-1, -2)
        cos = (e.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
        w = torch.stack([e[..., 2, 1] - e[..., 1, 2], e[..., 0, 2] - e[..., 2, 0], e[..., 1, 0] - e[..., 0, 1]], -1)
        sin = ((w * w).sum(-1) + 1e-12).sqrt() / 2.0
        return torch.atan2(sin, cos).mean()
    half = (p - t).norm(dim=-1) / 2.0  # [B, 3]
    sin_x = torch.linalg.cross(p[:, 0], t[:, 0]).norm(dim=-1)
    terms = {"x": sin_x if kind == "paper" else half[:, 0], "y": half[:, 1], "z": half[:, 2]}
    return sum(terms[a] for a in axes).mean()


def rotation_svd(pred_rows: torch.Tensor) -> torch.Tensor:
    return rotation_from_vectors(pred_rows.double())


def rotation_cross(pred_rows: torch.Tensor) -> torch.Tensor:
    """e_x := e_y × e_z, then the same SVD orthonormalisation."""
    p = pred_rows.double()
    ex = torch.linalg.cross(unit(p[:, 1]), unit(p[:, 2]))
    return rotation_from_vectors(torch.stack([ex, p[:, 1], p[:, 2]], dim=1))


def geodesic_deg(r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    cos = ((r * t).sum((-1, -2)) - 1.0) / 2.0
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


# ---- training ----------------------------------------------------------------

def axis_errors_deg(pred_rows: torch.Tensor, target_cols: torch.Tensor) -> torch.Tensor:
    """[B, 3] angles (°) between each predicted axis and its target: e_x blind
    to its sign (as the paper's loss is), e_y and e_z signed. Which axes a
    network has learned shows here long before the rotation error moves: an
    equivariant network cannot give an axis without its sign, so e_y stays at
    chance (90°) until it has found a front/back cue."""
    p = unit(pred_rows.double())
    cos = (p * target_cols.transpose(-1, -2).double()).sum(-1).clamp(-1.0, 1.0)
    ang = torch.rad2deg(torch.arccos(cos))
    return torch.cat([torch.minimum(ang[:, :1], 180.0 - ang[:, :1]), ang[:, 1:]], dim=1)


def evaluate_crops(model, val: list[tuple[torch.Tensor, torch.Tensor]], batch: int = 4) -> dict:
    model.eval()
    errs = {"svd": [], "cross": []}
    axes = []
    with torch.no_grad():
        for i in range(0, len(val), batch):
            x = torch.stack([c for c, _ in val[i:i + batch]])[:, None]
            t = torch.stack([a for _, a in val[i:i + batch]]).double()
            pred = model(x)
            errs["svd"].append(geodesic_deg(rotation_svd(pred), t))
            errs["cross"].append(geodesic_deg(rotation_cross(pred), t))
            axes.append(axis_errors_deg(pred, t))
    model.train()
    out = {}
    for k, v in errs.items():
        v = torch.cat(v)
        out[f"{k}_mean"] = float(v.mean())
        out[f"{k}_median"] = float(v.median())
        out[f"{k}_over30"] = float((v > 30).double().mean())
    a = torch.cat(axes)
    for j, name in enumerate(("ex_unsigned", "ey", "ez")):
        out[f"{name}_mean"] = float(a[:, j].mean())
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path, help="dataset directory (train.csv, val.csv)")
    ap.add_argument("--out", required=True, type=Path, help="checkpoint directory")
    ap.add_argument("--config", default="light", choices=["light", "paper", "tiny"])
    ap.add_argument("--model", default="e3cnn", choices=["e3cnn", "vector", "cnn"])
    ap.add_argument("--loss", default="paper", choices=["paper", "half", "geodesic"])
    ap.add_argument("--axes", default="xyz", choices=["xyz", "yz"])
    ap.add_argument("--no-artifact-aug", action="store_true", help="no extra spin-history band augmentation")
    ap.add_argument("--intensity", default="paper", choices=["paper", "mild", "none"],
                    help="intensity augmentation: the paper's E3CNN ranges (log γ ∈ [−2, 0.1]), "
                         "the U-Net's milder gamma (log γ ∈ [−0.8, 0]), or none")
    ap.add_argument("--p-low-res", type=float, default=0.9, help="probability of the low-resolution blur")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=2)
    # Every conv is followed by an instance norm, so the loss does not see the
    # scale of a conv's weights, and Adam moves each weight by about lr
    # whatever its gradient: with weights of unit size (randn) lr is the
    # relative change per step. At 1e-3 the net fitted 8 volumes several
    # times slower than at 1e-2..3e-2 (fit_probe; train/README.md).
    ap.add_argument("--lr", type=float, default=2e-2)
    ap.add_argument("--clip", type=float, default=5.0)
    ap.add_argument("--val-every", type=int, default=200)
    ap.add_argument("--val-n", type=int, default=60)
    ap.add_argument("--ckpt-every", type=int, default=50)
    ap.add_argument("--limit", type=int, default=None, help="use only the first N training samples")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--snapshot-every", type=int, default=500, help="keep a copy of the checkpoint every N steps")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--init", type=Path, default=None,
                    help="start from this checkpoint's weights (same config) with a fresh optimiser and schedule")
    ap.add_argument("--max-minutes", type=float, default=None, help="stop (with a checkpoint) after this wall time")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    model, cfg = build_model(args.model, args.config)
    if args.init is not None:
        load_init(model, args.init, cfg.to_dict(), "E3CNN")
    n = cfg.input_grid[0]
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    meta = {"args": vars(args), "config": cfg.to_dict(), "model": args.model}
    run = Run(args.out, model, opt, meta, args.resume)

    with tqdm(desc="loading train", unit="vol") as bar:
        train = load_split(args.data, "train", args.limit, bar.update)
    with tqdm(desc="loading val", unit="vol") as bar:
        val_samples = load_split(args.data, "val", args.val_n, bar.update)
    vgen = torch.Generator().manual_seed(12345)
    val = [rotation_crop(s, n, CropAug.none(), vgen)[:2] for s in val_samples]
    intensity = {"paper": IntensityAug(), "mild": IntensityAug.unet(), "none": None}[args.intensity]
    aug = CropAug(intensity=intensity, p_band=0.0 if args.no_artifact_aug else 0.5, p_low_res=args.p_low_res)

    model.train()
    start = time.monotonic()
    bar = tqdm(total=args.steps, initial=run.step, desc=f"train {args.model}", unit="step")
    running = None
    while run.step < args.steps:
        gen = torch.Generator().manual_seed(args.seed * 1_000_003 + run.step)
        crops, targets = [], []
        for _ in range(args.batch):
            s = train[int(torch.randint(len(train), (), generator=gen))]
            c, t, _ = rotation_crop(s, n, aug, gen)
            crops.append(c)
            targets.append(t)
        x = torch.stack(crops)[:, None]
        t = torch.stack(targets)
        lr = lr_schedule(args.lr, run.step, args.steps)
        for g in opt.param_groups:
            g["lr"] = lr
        loss = rotation_loss(model(x), t, args.loss, args.axes)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip))
        opt.step()
        run.tick()
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        bar.update(1)
        bar.set_postfix(loss=f"{running:.3f}", lr=f"{lr:.1e}")
        rec = {"loss": loss.item(), "grad_norm": gnorm, "lr": lr}
        if run.step % args.val_every == 0 or run.step == args.steps:
            rec["val"] = v = evaluate_crops(model, val)
            bar.write(f"step {run.step}: val rotation error svd {v['svd_mean']:.1f}° mean / "
                      f"{v['svd_median']:.1f}° median, cross {v['cross_mean']:.1f}° / "
                      f"{v['cross_median']:.1f}°; axes e_x (unsigned) {v['ex_unsigned_mean']:.1f}°, "
                      f"e_y {v['ey_mean']:.1f}°, e_z {v['ez_mean']:.1f}° ({run.elapsed / 60:.1f} min)")
        if run.end_step(rec, args, start, bar.write):
            break
    bar.close()
    run.save()


if __name__ == "__main__":
    main()
