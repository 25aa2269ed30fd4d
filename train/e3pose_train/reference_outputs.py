"""Per-navigator reference of the Python evaluation on a bundle, for the Rust tests.

    python -m e3pose_train.reference_outputs --bundle ../models/default \\
        --data ../server/tests/fixtures/heldout-6mm \\
        --out ../server/tests/fixtures/heldout-6mm/reference.json \\
        --golden ../models/default/golden.safetensors --threads 2

For every navigator in ``DATA/poses.csv`` this runs ``evaluate.py``'s
``Pipeline`` on the bundle's PyTorch/e3nn models in float32, as
``evaluate --bundle`` does. It writes ``--out``, a JSON file. Per navigator
it holds:

- the status (``ok`` or ``no_brain``) and the brain mask on the U-Net grid
  (largest component over the threshold): voxel count and volume;
- the pose: ``rotation_index``, whose columns are e_x, e_y, e_z in the file's
  voxel-index axes (right-handed in world), and ``com_index``, the brain
  centre in voxels;
- ``raw_axes``, the E3CNN's three pooled outputs before orthonormalisation
  (e_x is the pseudovector, e_y and e_z the vectors). Component k lies along
  the crop's axis k, which is also the file's index axis k. ``raw_axes_f64``
  is the same crop through the float64 E3CNN, to show how far f32 rounding
  alone moves them;
- ``ex_head_margin``, the relative gap between the largest and the second
  largest e_x norm in the output field. The e_x head takes the voxel with the
  largest norm, so where this margin is small an f32 engine may pick another
  voxel. ``pool_margin`` is the same gap for the e3pool windows: the
  smallest over every window and channel;
- the truth from ``poses.csv`` and the errors against it (rotation, per axis,
  translation).

``--golden`` also writes the bundle's golden file (BUNDLE.md section 6), as
the eye stage has one. It takes one navigator of DATA (``--golden-frame``;
by default, of those with a rotation error under 10°, the one whose smallest
argmax margin is the widest, in the e3pool windows or the e_x head). It holds
the U-Net input and the float64 PyTorch U-Net values on it, and the E3CNN crop
and the float64 e3nn values on it. The U-Net's brain probability, two of its
block outputs, the E3CNN's deepest gate and its pooled vectors are kept; all of
them would take over 100 MB.

``--subset-from DATASET --frames ID,ID,...`` first writes DATA itself:
``poses.csv`` with those rows, their labels as they are, and their images
re-encoded as int16 with a power-of-two ``scl_slope``. The images then take
half the space, and the float32 values that every reader decodes are exact.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
from collections import OrderedDict
from pathlib import Path

import nibabel as nib
import numpy as np
import torch
from safetensors.torch import save_file

from .bundle import clone_e3cnn, load_bundle
from .data import BRAIN, load_split, read_rows
from .evaluate import Pipeline, axis_errors_deg, geodesic_deg, handedness, load_models, right_handed
from .golden import _head_margin, _pool_margin
from .train_unet import GridAug, dice_scores, unet_view
from .unet import UNet


def golden_unet_keep(levels: int) -> tuple[str, ...]:
    """U-Net values the golden keeps (names as in BUNDLE.md 4.2), beside the
    input and the brain channel of ``probs``: the first block on the up path
    (the light model's ``dec2`` at 16³, whose BatchNorm has channels of
    variance ~1e-10), and the bottleneck."""
    return (f"dec{levels - 2}", f"enc{levels - 1}")

GOLDEN_TOLERANCE = {"metric": "max |a - b| / max |b| per tensor (as kernels/tests/golden.rs)", "max_rel": 1e-4,
                    "input_atol": 1e-5,
                    "note": "f32 engine vs float64 PyTorch/e3nn from the f32 weights and the f32 inputs"}


def write_fixture(src: Path, dst: Path, frames: list[str]) -> None:
    """Copy ``frames`` of dataset ``src`` to ``dst`` (images as exact int16)."""
    rows = {r["frame_id"]: r for r in read_rows(src / "poses.csv")}
    missing = [f for f in frames if f not in rows]
    if missing:
        raise SystemExit(f"{src / 'poses.csv'} has no rows {missing}")
    (dst / "images").mkdir(parents=True, exist_ok=True)
    (dst / "labels").mkdir(parents=True, exist_ok=True)
    worst = 0.0
    for f in frames:
        img = nib.load(str(src / "images" / f"{f}.nii.gz"))
        a = np.asarray(img.dataobj, dtype=np.float64)
        peak = float(np.abs(a).max())
        k = math.floor(math.log2(32767 / peak)) if peak > 0 else 0
        q = np.round(a * 2.0**k).astype(np.int16)
        hdr = img.header.copy()
        hdr.set_data_dtype(np.int16)
        out = nib.Nifti1Image(q, img.affine, hdr)
        out.header.set_slope_inter(2.0**-k, 0.0)
        path = dst / "images" / f"{f}.nii.gz"
        nib.save(out, str(path))
        back = np.asarray(nib.load(str(path)).dataobj, dtype=np.float32)
        if not np.array_equal(back, (q.astype(np.float64) * 2.0**-k).astype(np.float32)):
            raise AssertionError(f"{f}: int16 values do not decode exactly")
        worst = max(worst, float(np.abs(back - a).max()) / peak)
        shutil.copy(src / "labels" / f"{f}.nii.gz", dst / "labels" / f"{f}.nii.gz")
    with open(src / "poses.csv", newline="") as fin:
        header = next(csv.reader(fin))
    with open(dst / "poses.csv", "w", newline="") as fout:
        w = csv.DictWriter(fout, fieldnames=header, lineterminator="\n")
        w.writeheader()
        w.writerows(rows[f] for f in frames)
    print(f"wrote {len(frames)} navigators to {dst} (int16 re-encoding: at most {worst:.1e} of each peak)")


def unet_input(pipe: Pipeline, sample) -> torch.Tensor:
    """The U-Net input ``Pipeline.segment`` builds (f32, [g, g, g])."""
    image, _ = unet_view(sample, pipe.grid, pipe.spacing, GridAug.none(), torch.Generator())
    return image


def lps_pose(root: Path, frame_id: str, rotation_index: torch.Tensor, com_index: torch.Tensor) -> list:
    """Head frame (mm) to world LPS (mm), 4x4, from the file's affine (RAS on disk)."""
    a = nib.load(str(root / "images" / f"{frame_id}.nii.gz")).affine
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    m = flip @ a
    direction = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0, keepdims=True)
    pose = np.eye(4)
    pose[:3, :3] = direction @ rotation_index.numpy()
    pose[:3, 3] = (m @ np.append(com_index.numpy(), 1.0))[:3]
    return pose.tolist()


def rows3(v: torch.Tensor) -> dict:
    return {name: [float(x) for x in v[i]] for i, name in enumerate(("e_x", "e_y", "e_z"))}


@torch.no_grad()
def reference(pipe: Pipeline, e3_f64, samples, root: Path, rule: str):
    frames, extras = [], {}
    for s in samples:
        brain, labels, _ = pipe.segment(s)
        pred = np.zeros(labels.shape, dtype=np.int64)
        pred[brain] = 1
        row = {"frame_id": s.frame_id, "ga_weeks": s.ga_weeks,
               "brain_voxels": int(brain.sum()),
               "brain_volume_ml": float(brain.sum()) * pipe.spacing**3 / 1000.0,
               "dice_brain": dice_scores(torch.from_numpy(pred), labels, (BRAIN,))[0],
               "truth_rotation_index": s.axes.tolist()}
        if not brain.any():
            row["status"] = "no_brain"
            frames.append(row)
            continue
        crop, com = pipe.crop_for(s, brain)
        values = pipe.e3cnn.forward_values(crop[None, None])
        raw = values["vectors"][0].double()
        raw64 = e3_f64(crop.double()[None, None])[0]
        r = right_handed(raw, handedness(root, s.frame_id), rule)
        hidden = pipe.e3cnn.config.hidden
        pool = min(_pool_margin(values[f"l{n - 1}.gate2"], hidden[n - 1]) for n in range(1, len(hidden)))
        row.update({
            "status": "ok",
            "com_index": com.tolist(),
            "rotation_index": r.tolist(),
            "pose_world_lps": lps_pose(root, s.frame_id, r, com),
            "raw_axes": rows3(raw),
            "raw_axes_f64": rows3(raw64),
            "ex_head_margin": _head_margin(values["out.conv"]),
            "pool_margin": pool,
            "rotation_error_deg": geodesic_deg(r, s.axes),
            "axis_errors_deg": axis_errors_deg(r, s.axes),
            "translation_error_mm": float(((com - s.brain_com) * s.spacing_mm).norm()),
        })
        extras[s.frame_id] = (crop, values)
        frames.append(row)
        print(f"{s.frame_id}: rotation error {row['rotation_error_deg']:.2f}°, "
              f"{row['brain_voxels']} brain voxels, e_x margin {row['ex_head_margin']:.1e}, pool margin {pool:.1e}")
    return frames, extras


@torch.no_grad()
def write_golden(path: Path, pipe: Pipeline, e3_f64, sample, crop: torch.Tensor, data: Path) -> dict:
    """The golden file for ``sample`` (see the module doc); returns its metadata."""
    x_u = unet_input(pipe, sample)
    u64 = UNet(pipe.unet.config)
    u64.load_state_dict(pipe.unet.state_dict())
    u64 = u64.double().eval()
    vu = u64.forward_values(x_u.double()[None, None])
    ve = e3_f64.forward_values(crop.double()[None, None])
    hidden = e3_f64.config.hidden
    margin = min([_pool_margin(ve[f"l{n - 1}.gate2"], hidden[n - 1]) for n in range(1, e3_f64.config.levels)]
                 + [_head_margin(ve["out.conv"])])
    deepest = f"l{e3_f64.config.levels - 1}.gate2"
    values = OrderedDict()
    values["unet.input"] = x_u
    values["unet.probs_brain"] = vu["probs"][0, BRAIN]
    for k in golden_unet_keep(pipe.unet.config.levels):
        values[f"unet.{k}"] = vu[k][0]
    values["e3cnn.input"] = crop
    values[f"e3cnn.{deepest}"] = ve[deepest][0]
    values["e3cnn.vectors"] = ve["vectors"][0]
    values = OrderedDict((k, v.detach().to(torch.float32).contiguous()) for k, v in values.items())
    meta = {"frame_id": sample.frame_id, "data": str(data), "voxel_mm": sample.spacing_mm,
            "min_argmax_margin": margin, "tolerance": GOLDEN_TOLERANCE,
            "computed_in": "inputs in float32 as the evaluation builds them; values in float64, stored f32",
            "keys": {"unet.probs_brain": "channel 1 (brain) of the softmax `probs`",
                     "other keys": "the named values of BUNDLE.md 4.2 / 5.3, batch dropped"}}
    save_file(dict(values), str(path), metadata={"golden": json.dumps(meta, sort_keys=True)})
    size = path.stat().st_size
    print(f"wrote {path} ({size / 2**20:.2f} MiB): {sample.frame_id}, smallest argmax margin {margin:.2e}")
    return meta


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True, type=Path)
    ap.add_argument("--data", required=True, type=Path, help="dataset directory (its poses.csv: every row)")
    ap.add_argument("--out", required=True, type=Path, help="the reference JSON to write")
    ap.add_argument("--golden", type=Path, help="also write the bundle's golden file here")
    ap.add_argument("--golden-frame", help="the navigator for the golden (default: see above)")
    ap.add_argument("--subset-from", type=Path, help="first write DATA from this dataset (needs --frames)")
    ap.add_argument("--frames", help="comma-separated frame ids for --subset-from")
    ap.add_argument("--threads", type=int)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.subset_from:
        if not args.frames:
            raise SystemExit("--subset-from needs --frames")
        write_fixture(args.subset_from, args.data, [f.strip() for f in args.frames.split(",") if f.strip()])

    manifest, _ = load_bundle(args.bundle)
    unet, e3, prep = load_models(argparse.Namespace(bundle=args.bundle))
    rule = prep["rotation_rule"]
    pipe = Pipeline(unet, e3, prep)
    e3_f64 = clone_e3cnn(e3, torch.float64)
    samples = load_split(args.data, "all")
    frames, extras = reference(pipe, e3_f64, samples, args.data, rule)

    doc = {
        "generator": "python -m e3pose_train.reference_outputs (train/README.md)",
        "model_id": manifest["model_id"],
        "data": args.data.name,
        "rotation_rule": rule,
        "computed_in": "float32 PyTorch/e3nn, as `evaluate --bundle` "
                       "(raw_axes_f64: the float64 E3CNN on the same crop)",
        "frames_note": "rotation_index: columns e_x, e_y, e_z in voxel-index axes (row-major lists); "
                       "raw_axes: E3CNN rows before orthonormalisation, component k along index axis k",
        "frames": frames,
    }
    if args.golden:
        by_id = {s.frame_id: s for s in samples}
        if args.golden_frame:
            if args.golden_frame not in extras:
                raise SystemExit(f"--golden-frame {args.golden_frame}: no such navigator with a brain found")
            fid = args.golden_frame
        else:
            # a typical success whose argmaxes (e3pool windows, the e_x head)
            # are least close to a tie, so that an f32 engine picks the same voxels
            fit = [f for f in frames if f["status"] == "ok" and f["rotation_error_deg"] < 10]
            if not fit:
                raise SystemExit("no navigator fits the golden (give --golden-frame)")
            fid = max(fit, key=lambda f: min(f["pool_margin"], f["ex_head_margin"]))["frame_id"]
        meta = write_golden(args.golden, pipe, e3_f64, by_id[fid], extras[fid][0], args.data)
        doc["golden"] = {"frame_id": fid, "file": args.golden.name, "min_argmax_margin": meta["min_argmax_margin"]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    ok = [f for f in frames if f["status"] == "ok"]
    err = [f["rotation_error_deg"] for f in ok]
    print(f"wrote {args.out}: {len(frames)} navigators, {len(ok)} with a brain; rotation error mean "
          f"{np.mean(err):.2f}°, median {np.median(err):.2f}°")


if __name__ == "__main__":
    main()
