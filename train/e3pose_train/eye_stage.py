"""Export / load the second-stage eye model (spec: train/BUNDLE.md section 8).

    python -m e3pose_train.eye_stage --checkpoint CKPT_DIR --out models/default/eye-stage --model-id ID \\
        --golden-data DATASET [--metrics VAL_JSON]

An eye stage is a directory of its own: ``manifest.json`` (format
``e3pose-eye-stage``, version 1: the crop rule and one U-Net section written
exactly as a pose bundle's), ``weights.safetensors`` (the U-Net with
BatchNorm folded, ``unet.*``), and ``golden.safetensors``: a parity check
that travels with the weights. The golden holds one real navigator from
``--golden-data`` (its stored array and voxel size), a crop centre, the crop
the trainer builds there, and the softmax the PyTorch U-Net gives on it in
float64. The Rust tests rebuild the crop from the navigator and run the
exported U-Net on it, and must match both.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from . import __version__
from .bundle import BundleError, MANIFEST, WEIGHTS, _unet_check, _unet_ops_and_weights, git_info, read_manifest
from .data import EYES, Sample, load_split
from .loop import load_model_state
from .train_eye_unet import eye_crop
from .unet import UNet, UNetConfig

FORMAT = "e3pose-eye-stage"
VERSION = 1
GOLDEN = "golden.safetensors"
CENTRE_BRAIN_COM = "brain_centre_of_mass"
GOLDEN_TOLERANCE = {"crop_atol": 1e-5, "probs_atol": 1e-4,
                    "note": "f32 engine vs f64 PyTorch; the crop is min-max scaled to [0, 1]"}


def export_eye_stage(out_dir, unet: UNet, model_id: str, *, spacing_mm: float, eye_threshold: float,
                     data: str = "unknown", metrics: dict | None = None, training: dict | None = None,
                     date: str | None = None, git: tuple[str, bool] | None = None) -> Path:
    """Write the eye stage directory (manifest and weights); returns its path."""
    unet = unet.eval()
    if not (math.isfinite(spacing_mm) and spacing_mm > 0):
        raise ValueError(f"spacing_mm must be positive, got {spacing_mm}")
    if not 0 < eye_threshold < 1:
        raise ValueError(f"eye_threshold must lie in (0, 1), got {eye_threshold}")
    section, weights = _unet_ops_and_weights(unet)
    commit, dirty = git if git is not None else git_info()
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "model_id": model_id,
        "weights": WEIGHTS,
        "dtype": "f32",
        "provenance": {
            "data": data,
            "git_commit": commit,
            "git_dirty": dirty,
            "date": date or _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
            "exporter": f"e3pose_train {__version__}, torch {torch.__version__.split('+')[0]}",
            "metrics": metrics,
            "training": training,
        },
        "crop": {
            "centre": CENTRE_BRAIN_COM,
            "grid": list(unet.config.input_grid),
            "spacing_mm": float(spacing_mm),
            "intensity_rescale": {"method": "minmax", "out_min": 0.0, "out_max": 1.0},
            "rescale_before_resample": True,
            "rescale_after_resample": True,
            "eye_class": EYES,
            "eye_threshold": float(eye_threshold),
        },
        "unet": section,
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_file(dict(weights), str(out / WEIGHTS), metadata={"format": f"{FORMAT}/{VERSION}"})
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return out


def load_eye_stage(path) -> tuple[dict, dict[str, torch.Tensor]]:
    """Read and validate an eye stage; returns (manifest, weights). Raises BundleError."""
    path = Path(path)
    manifest = read_manifest(path, FORMAT, (VERSION,), "eye stage")
    crop = manifest.get("crop")
    if not isinstance(crop, dict) or crop.get("centre") != CENTRE_BRAIN_COM:
        raise BundleError(f"eye stage crop {crop!r}: centre must be {CENTRE_BRAIN_COM!r}")
    if list(crop.get("grid", [])) != list(manifest["unet"]["input_grid"]):
        raise BundleError(f"crop grid {crop.get('grid')} differs from the U-Net's {manifest['unet']['input_grid']}")
    with safe_open(str(path / manifest.get("weights", WEIGHTS)), framework="pt") as f:
        W = {k: f.get_tensor(k) for k in f.keys()}
    for k, t in W.items():
        if t.dtype != torch.float32:
            raise BundleError(f"{k}: dtype {t.dtype}, expected torch.float32")
    _unet_check(manifest, W)
    return manifest, W


def golden_sample(samples: list[Sample]) -> Sample:
    """The first navigator of at least 5 mm whose crop holds both eyes (a small,
    realistic array)."""
    for s in samples:
        if s.spacing_mm >= 5.0 and int((s.labels == EYES).sum()) >= 2:
            return s
    raise SystemExit("--golden-data has no navigator of ≥ 5 mm with labelled eyes")


def write_golden(out_dir, unet: UNet, sample: Sample, spacing_mm: float, offset_mm=(4.0, -3.0, 2.5)) -> Path:
    """``golden.safetensors``: navigator, crop centre (index space, off the
    brain centre by ``offset_mm`` as a first stage's would be), the crop and
    the float64 PyTorch softmax on it."""
    grid = unet.config.input_grid[0]
    centre = sample.brain_com.double() + torch.tensor(offset_mm, dtype=torch.float64) / sample.spacing_mm
    crop = eye_crop(sample.image01, sample.spacing_mm, centre, grid, spacing_mm, sample.spacing_mm)
    ref = UNet(unet.config)
    ref.load_state_dict(unet.state_dict())
    ref = ref.double().eval()
    with torch.no_grad():
        probs = ref.predict(crop.double()[None, None])[0]
    values = {
        "navigator": sample.image.to(torch.float32).contiguous(),
        "centre_index": centre.contiguous(),
        "crop": crop.to(torch.float32).contiguous(),
        "probs": probs.to(torch.float32).contiguous(),
    }
    meta = {"frame_id": sample.frame_id, "voxel_mm": sample.spacing_mm, "tolerance": GOLDEN_TOLERANCE,
            "computed_in": "crop in float32 as the trainer builds it; softmax in float64, stored f32"}
    out = Path(out_dir) / GOLDEN
    save_file(values, str(out), metadata={"golden": json.dumps(meta, sort_keys=True)})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, type=Path, help="train_eye_unet checkpoint (file or directory)")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--model-id", required=True)
    ap.add_argument("--golden-data", required=True, type=Path, help="dataset whose val split supplies the golden")
    ap.add_argument("--metrics", type=Path, help="JSON of validation metrics to record in the manifest")
    ap.add_argument("--data-note", default="simulated fetal MRI (e3pose-sim dataset)")
    args = ap.parse_args(argv)
    ck = load_model_state(args.checkpoint)
    meta = ck.get("meta", {})
    if meta.get("stage") != "eyes":
        raise SystemExit(f"{args.checkpoint} is not an eye-stage checkpoint (train_eye_unet writes stage='eyes')")
    unet = UNet(UNetConfig(**meta["config"]))
    unet.load_state_dict(ck["model"])
    training = {"steps": ck["step"], "wall_minutes": round(ck["elapsed_s"] / 60, 1), "args": meta["args"],
                **({"bn_calibration": meta["bn_calibration"]} if "bn_calibration" in meta else {})}
    metrics = json.loads(args.metrics.read_text()) if args.metrics else None
    out = export_eye_stage(args.out, unet, args.model_id, spacing_mm=float(meta["spacing_mm"]),
                           eye_threshold=float(meta["eye_threshold"]), data=args.data_note, metrics=metrics,
                           training=json.loads(json.dumps(training, default=str)))
    write_golden(out, unet, golden_sample(load_split(args.golden_data, "val", None)), float(meta["spacing_mm"]))
    load_eye_stage(out)  # the exporter's own validation
    size = sum(p.stat().st_size for p in out.iterdir() if p.is_file())
    print(f"wrote {out} ({size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    main()
