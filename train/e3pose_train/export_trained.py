"""Export trained checkpoints as a model bundle.

    python -m e3pose_train.export_trained --unet CKPT_DIR --e3cnn CKPT_DIR --out models/default \\
        --model-id e3pose-light-sim-v1 [--metrics evaluation/per_volume.json] [--data-note TEXT]

The U-Net's grid and spacing come from its checkpoint (they are part of its
configuration); the E3CNN's input size from its config. Training provenance
(steps, wall time, dataset, arguments) goes into the manifest.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .bundle import MANIFEST_RULE_NAMES, export_bundle, load_bundle
from .evaluate import load_e3cnn
from .loop import load_model_state
from .unet import UNet, UNetConfig


def summary_metrics(per_volume: Path) -> dict:
    rows = json.loads(per_volume.read_text())
    ok = [r for r in rows if r.get("status") == "ok"]
    rot = np.array([r["rot_err_deg[default]"] for r in ok])
    tr = np.array([r["trans_err_mm"] for r in ok])
    return {
        "test_volumes": len(rows),
        "test_brain_found": len(ok),
        "test_rot_err_deg_mean": round(float(rot.mean()), 2),
        "test_rot_err_deg_median": round(float(np.median(rot)), 2),
        "test_trans_err_mm_mean": round(float(tr.mean()), 2),
        "test_dice_brain_mean": round(float(np.mean([r["dice_brain"] for r in rows])), 3),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--unet", required=True, type=Path)
    ap.add_argument("--e3cnn", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--model-id", required=True)
    ap.add_argument("--metrics", type=Path, help="per_volume.json from evaluate, summarised into the manifest")
    ap.add_argument("--data-note", default="simulated fetal MRI (e3pose-sim dataset)")
    ap.add_argument("--rotation-rule", default="svd", choices=sorted(MANIFEST_RULE_NAMES),
                    help="svd: the method's (all three axes); cross: e_x := e_y × e_z (BUNDLE.md 5.4). "
                         "Choose on validation data, where evaluate reports both")
    ap.add_argument("--no-torch-state", action="store_true", help="omit torch_state.safetensors (smaller bundle)")
    args = ap.parse_args(argv)

    uck = load_model_state(args.unet)
    unet = UNet(UNetConfig(**uck["meta"]["config"]))
    unet.load_state_dict(uck["model"])
    eck = load_model_state(args.e3cnn)
    e3 = load_e3cnn(args.e3cnn)
    e3.clear_kernel_cache()  # the exporter works from the parameters
    if eck["meta"]["model"] != "e3cnn":
        raise SystemExit(f"{args.e3cnn} is a {eck['meta']['model']!r} ablation; only the E3CNN exports to a bundle")
    training = {
        "unet": {"steps": uck["step"], "wall_minutes": round(uck["elapsed_s"] / 60, 1), "args": uck["meta"]["args"],
                 **({"bn_calibration": uck["meta"]["bn_calibration"]} if "bn_calibration" in uck["meta"] else {})},
        "e3cnn": {"steps": eck["step"], "wall_minutes": round(eck["elapsed_s"] / 60, 1), "args": eck["meta"]["args"]},
    }
    metrics = summary_metrics(args.metrics) if args.metrics else None
    out = export_bundle(args.out, unet, e3, args.model_id, data=args.data_note, metrics=metrics,
                        training=json.loads(json.dumps(training, default=str)),
                        preprocessing={"unet_spacing_mm": float(uck["meta"]["spacing_mm"])},
                        include_torch_state=not args.no_torch_state,
                        rotation_rule=MANIFEST_RULE_NAMES[args.rotation_rule])
    load_bundle(out)  # the exporter's own validation
    size = sum(p.stat().st_size for p in out.iterdir() if p.is_file())
    print(f"wrote {out} ({size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    main()
