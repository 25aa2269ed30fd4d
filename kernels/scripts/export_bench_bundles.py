#!/usr/bin/env python3
"""Random-weight bundles of the real architectures, for `e3pose-bench`.

    python kernels/scripts/export_bench_bundles.py OUT_DIR [--unet-grid 64] [--configs light,paper]
        [--format-version 2] [--no-torch-state]

Writes OUT_DIR/<config>/ with the exporter of `train/` (e3nn kernels, so the
selection-rule zeros are the real ones) and prints each bundle's file sizes.
Timing and sizes only: the weights are random. Format version 2 (default)
stores compact E3CNN kernels; version 1 dense ones (slow to export and
~1 GiB for paper).
"""

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "train"))

import torch  # noqa: E402

from e3pose_train.bundle import export_bundle  # noqa: E402
from e3pose_train.e3cnn import E3CNN, E3CNNConfig  # noqa: E402
from e3pose_train.unet import UNet, UNetConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--unet-grid", type=int, default=64)
    ap.add_argument("--configs", default="light,paper")
    ap.add_argument("--format-version", type=int, default=2, choices=(1, 2))
    ap.add_argument("--no-torch-state", action="store_true")
    a = ap.parse_args()
    for name in a.configs.split(","):
        torch.manual_seed(0)
        ucfg = getattr(UNetConfig, name)(a.unet_grid)
        ecfg = getattr(E3CNNConfig, name)()
        d = export_bundle(Path(a.out) / name, UNet(ucfg), E3CNN(ecfg), model_id=f"bench-{name}",
                          data="random init (benchmark only)", git=("unknown", False),
                          format_version=a.format_version, include_torch_state=not a.no_torch_state)
        sizes = {p.name: p.stat().st_size for p in sorted(d.iterdir())}
        print(d, f"v{a.format_version}", " ".join(f"{k} {v / 2**20:.2f} MiB" for k, v in sizes.items()),
              f"total {sum(sizes.values()) / 2**20:.2f} MiB", flush=True)


if __name__ == "__main__":
    main()
