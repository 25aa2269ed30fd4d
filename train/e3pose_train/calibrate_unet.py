"""Recalibrate a trained U-Net's BatchNorm statistics on full pipeline views.

    python -m e3pose_train.calibrate_unet --data DATASET --unet CKPT_DIR [--views 96] [--out CKPT_DIR]

The running statistics a U-Net checkpoint carries are an exponential average
over the last small batches of training patches; the pipeline normalises whole
``grid``³ views with them. This replaces them with the exact statistics of
``--views`` training volumes seen as the pipeline sees them
(``unet.recalibrate_batchnorm``), reports the validation Dice before and
after, and writes the checkpoint back (``--out`` to write a copy instead).
Only the BatchNorm buffers change; training can resume from the result.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch
from tqdm import tqdm

from .data import load_split
from .loop import load_model_state
from .train_unet import CALIBRATION_SOURCES, GridAug, calibration_views, evaluate_views, unet_view
from .unet import UNet, UNetConfig, recalibrate_batchnorm


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--unet", required=True, type=Path, help="checkpoint directory or file")
    ap.add_argument("--out", type=Path, help="write the calibrated checkpoint here (a directory) instead")
    ap.add_argument("--views", type=int, default=96, help="training volumes to calibrate on")
    ap.add_argument("--source", default="pipeline", choices=CALIBRATION_SOURCES)
    ap.add_argument("--val-n", type=int, default=60)
    ap.add_argument("--seed", type=int, default=2718)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.views < 1:
        raise SystemExit("--views must be at least 1")

    src = args.unet / "checkpoint.pt" if args.unet.is_dir() else args.unet
    ck = load_model_state(src)
    cfg = UNetConfig(**ck["meta"]["config"])
    model = UNet(cfg)
    model.load_state_dict(ck["model"])
    grid, spacing = cfg.input_grid[0], float(ck["meta"]["spacing_mm"])

    with tqdm(desc="loading", unit="vol") as bar:
        train = load_split(args.data, "train", args.views, bar.update)
        val_samples = load_split(args.data, "val", args.val_n, bar.update)
    val = [unet_view(s, grid, spacing, GridAug.none(), torch.Generator()) for s in val_samples]
    before = evaluate_views(model, val)
    views = calibration_views(train, grid, spacing, args.source, args.seed)
    recalibrate_batchnorm(model, views)
    after = evaluate_views(model, val)
    for name, v in (("before", before), ("after", after)):
        print(f"{name}: val Dice brain {v['dice_brain_mean']:.3f} (min {v['dice_brain_min']:.3f}), "
              f"eyes {v['dice_eyes_mean']:.3f} on {len(val)} volumes", flush=True)

    ck["model"] = model.state_dict()
    ck["meta"] = {**ck["meta"], "bn_calibration": {"views": len(views), "source": args.source, "seed": args.seed,
                                                    "at_step": ck["step"], "val_before": before, "val_after": after}}
    dst = (args.out / "checkpoint.pt") if args.out else src
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(".tmp")
    torch.save(ck, tmp)
    os.replace(tmp, dst)
    print(f"wrote {dst}")


if __name__ == "__main__":
    main()
