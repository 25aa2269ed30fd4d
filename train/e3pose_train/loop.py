"""What both training scripts share: resumable checkpoints, the learning-rate
schedule and the metrics log."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import torch


def lr_schedule(base: float, step: int, total: int) -> float:
    """Constant, then a cosine down to 10% over the last 40% of the planned steps."""
    f = step / max(total, 1)
    if f < 0.6:
        return base
    return base * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(f - 0.6, 0.4) / 0.4)))


class Run:
    """A checkpoint directory: ``checkpoint.pt`` (model, optimizer, step, wall
    time trained), ``run.json`` (arguments and config), ``metrics.jsonl``."""

    def __init__(self, out: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, meta: dict, resume: bool):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.model, self.opt, self.meta = model, opt, meta
        self.path = self.out / "checkpoint.pt"
        self.step, self.elapsed = 0, 0.0
        if resume and self.path.exists():
            ck = torch.load(self.path, weights_only=False)
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            self.step, self.elapsed = ck["step"], ck.get("elapsed_s", 0.0)
            print(f"resumed {self.path} at step {self.step} ({self.elapsed / 60:.1f} min trained)", flush=True)
        (self.out / "run.json").write_text(json.dumps(meta, indent=2, default=str))
        self.log = open(self.out / "metrics.jsonl", "a")
        self._t = time.monotonic()

    def tick(self) -> None:
        """One optimiser step done: count it and its wall time."""
        now = time.monotonic()
        self.step += 1
        self.elapsed += now - self._t
        self._t = now

    def record(self, rec: dict) -> None:
        rec = {"step": self.step, "elapsed_s": round(self.elapsed, 2), **rec}
        self.log.write(json.dumps(rec) + "\n")
        self.log.flush()

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        torch.save({"model": self.model.state_dict(), "optimizer": self.opt.state_dict(), "step": self.step,
                    "elapsed_s": self.elapsed, "meta": self.meta}, tmp)
        os.replace(tmp, self.path)

    def end_step(self, rec: dict, args, started: float, write) -> bool:
        """The bookkeeping after one optimiser step: the metrics record, a
        snapshot or a checkpoint on their cadence (``args.snapshot_every``,
        ``args.ckpt_every``); True when ``args.max_minutes`` since
        ``started`` (``time.monotonic()``) say stop."""
        self.record(rec)
        if args.snapshot_every and self.step % args.snapshot_every == 0:
            self.snapshot()
        elif self.step % args.ckpt_every == 0:
            self.save()
        if args.max_minutes is not None and (time.monotonic() - started) / 60 > args.max_minutes:
            write(f"stopping after {args.max_minutes} min at step {self.step}")
            return True
        return False

    def snapshot(self) -> None:
        """A copy of the current checkpoint kept as ``checkpoint-step<N>.pt``
        (for comparisons at equal training budget)."""
        self.save()
        dst = self.out / f"checkpoint-step{self.step}.pt"
        with open(self.path, "rb") as src, open(dst, "wb") as out:
            out.write(src.read())


def load_model_state(path: Path) -> dict:
    """The model weights of a checkpoint (``checkpoint.pt`` or its directory)."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    return torch.load(path, weights_only=False)


def load_init(model: torch.nn.Module, path: Path, mine: dict, what: str, ignore: tuple[str, ...] = ()) -> None:
    """Loads ``--init``'s weights into ``model``, refusing (SystemExit, naming
    the flag) an unreadable checkpoint, one whose config is not ``mine`` (less
    the keys in ``ignore``) or weights that do not fit. ``what`` names the
    network in the message."""
    try:
        init = load_model_state(path)
    except (OSError, RuntimeError) as e:
        raise SystemExit(f"--init {path}: cannot read the checkpoint ({e})") from e
    theirs = init.get("meta", {}).get("config")
    if theirs is not None:
        theirs = {k: v for k, v in theirs.items() if k not in ignore}
        mine = {k: v for k, v in mine.items() if k not in ignore}
        if theirs != mine:
            raise SystemExit(f"--init {path}: its {what} config {theirs} is not this run's {mine}")
    try:
        model.load_state_dict(init["model"])
    except (KeyError, RuntimeError) as e:
        raise SystemExit(f"--init {path}: its weights do not fit this {what} ({e})") from e
