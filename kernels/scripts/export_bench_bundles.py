#!/usr/bin/env python3
"""Random-weight bundles of the real architectures, for `e3pose-bench`.

    python kernels/scripts/export_bench_bundles.py OUT_DIR [--unet-grid 64] [--configs light,paper]

Writes OUT_DIR/<config>/ with the exporter of `train/` (e3nn kernels, so the
selection-rule zeros are the real ones). Timing only: the weights are random.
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
    a = ap.parse_args()
    for name in a.configs.split(","):
        torch.manual_seed(0)
        ucfg = getattr(UNetConfig, name)(a.unet_grid)
        ecfg = getattr(E3CNNConfig, name)()
        d = export_bundle(Path(a.out) / name, UNet(ucfg), E3CNN(ecfg), model_id=f"bench-{name}",
                          data="random init (benchmark only)", git=("unknown", False))
        print(d)


if __name__ == "__main__":
    main()
