"""How fast does the rotation network fit a handful of volumes?

    python -m e3pose_train.fit_probe --data DATASET [--limit 8] [--steps 150] [--lr 2e-2]

A cheap instrument for optimisation settings (learning rate, optimiser): it
trains a fresh E3CNN on the first ``--limit`` training volumes under uniformly
random rotations, without any other augmentation, and every ``--every`` steps
prints one JSON line with the running loss and the rotation error on fixed
crops of those same volumes in new orientations (``fit_*``). Every
``--val-every`` steps a line also has the error on validation crops
(``val_*``), which with a handful of training volumes mostly shows how much
of the fit generalises. Two settings
are comparable when they share ``--data``, ``--limit``, ``--seed`` and
``--steps``: the training draws are then identical.

This is how the learning rate was chosen (train/README.md, "Learning rate").
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torch import nn

from .data import load_split
from .train_e3cnn import CropAug, build_model, evaluate_crops, rotation_crop, rotation_loss


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--config", default="light", choices=["light", "paper", "tiny"])
    ap.add_argument("--limit", type=int, default=8, help="fit the first N training volumes")
    ap.add_argument("--val-n", type=int, default=60)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--every", type=int, default=50, help="print a line every N steps")
    ap.add_argument("--val-every", type=int, default=150, help="add the validation error every N steps")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--lr", type=float, default=2e-2)
    ap.add_argument("--optimizer", default="adam", choices=["adam", "sgd"],
                    help="adam, or the paper's SGD (momentum 0.99, weight decay 3e-5)")
    ap.add_argument("--clip", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="also write the lines as one JSON file")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    model, cfg = build_model("e3cnn", args.config)
    n = cfg.input_grid[0]
    train = load_split(args.data, "train", args.limit)
    if not train:
        raise SystemExit(f"{args.data}: no training volumes")
    vals = load_split(args.data, "val", args.val_n)
    probe_gen = torch.Generator().manual_seed(999)
    # 32 fixed orientations of the fitted volumes (each volume in turn), none of them a training draw
    per_volume = max(1, 32 // len(train))
    fitted = [rotation_crop(s, n, CropAug.none(), probe_gen)[:2] for s in train for _ in range(per_volume)][:32]
    val = [rotation_crop(s, n, CropAug.none(), probe_gen)[:2] for s in vals]
    if args.optimizer == "adam":
        opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    else:
        opt = torch.optim.SGD(model.parameters(), lr=args.lr, momentum=0.99, weight_decay=3e-5)
    aug = CropAug.none()

    lines, running, start = [], None, time.monotonic()
    model.train()
    for step in range(1, args.steps + 1):
        gen = torch.Generator().manual_seed(args.seed * 1_000_003 + step)
        crops, targets = [], []
        for _ in range(args.batch):
            c, t, _ = rotation_crop(train[int(torch.randint(len(train), (), generator=gen))], n, aug, gen)
            crops.append(c)
            targets.append(t)
        loss = rotation_loss(model(torch.stack(crops)[:, None]), torch.stack(targets))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = float(nn.utils.clip_grad_norm_(model.parameters(), args.clip))
        opt.step()
        running = loss.item() if running is None else 0.95 * running + 0.05 * loss.item()
        if step % args.every and step != args.steps:
            continue
        f = evaluate_crops(model, fitted)
        rec = {"step": step, "running_loss": round(running, 3), "grad_norm": round(grad_norm, 2),
               "fit_cross_mean": round(f["cross_mean"], 1), "fit_ey_mean": round(f["ey_mean"], 1),
               "fit_ez_mean": round(f["ez_mean"], 1), "wall_s": round(time.monotonic() - start, 1)}
        if val and (step % args.val_every == 0 or step == args.steps):
            v = evaluate_crops(model, val)
            rec.update(val_cross_mean=round(v["cross_mean"], 1), val_ey_mean=round(v["ey_mean"], 1),
                       val_ez_mean=round(v["ez_mean"], 1))
        print(json.dumps(rec), flush=True)
        lines.append(rec)
    if args.out is not None:
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "lines": lines},
                                       indent=1))
    return lines


if __name__ == "__main__":
    main()
