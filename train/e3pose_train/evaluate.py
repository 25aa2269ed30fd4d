"""Evaluate the whole pipeline on a held-out dataset split.

    python -m e3pose_train.evaluate --data DATASET --split test \\
        (--bundle DIR | --unet CKPT_DIR --e3cnn CKPT_DIR) [--ablation NAME=CKPT_DIR ...] \\
        [--rust-json estimate.json] --out REPORT_DIR

The pipeline here is the Rust pipeline's rules written in torch (the U-Net
view, 0.9 brain threshold, largest 26-connected component, centre of mass,
the 0.6 crop, the E3CNN, the SVD rule with the sign of e_x chosen for a
right-handed frame in world coordinates). It writes ``metrics.md`` (mean ± sd
and median of rotation error, translation error, AAD and brain Dice, overall,
per GA bin and per voxel size), ``per_volume.csv``, and PNG plots. With
``--rust-json`` (the output of ``e3pose estimate --format json`` on the same
files) it also reports how far the Rust poses are from these.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage
from tqdm import tqdm

from .bundle import MANIFEST_RULE_NAMES
from .data import BRAIN, Sample, antialias_sigma, centred_points, gaussian_smooth, load_split, minmax, sample_trilinear
from .e3cnn import rotation_from_vectors
from .loop import load_model_state
from .train_e3cnn import build_model, rotation_cross
from .train_unet import GridAug, dice_scores, unet_view
from .unet import UNet, UNetConfig

GA_BINS = [(20, 26), (26, 32), (32, 38.01)]


def handedness(root: Path, frame_id: str) -> float:
    import nibabel as nib
    a = nib.load(str(root / "images" / f"{frame_id}.nii.gz")).affine[:3, :3]
    return float(np.sign(np.linalg.det(a)))


def right_handed(rows: torch.Tensor, hand: float, rule: str = "svd") -> torch.Tensor:
    """Head axes (columns) in index space from raw rows, with e_x's sign chosen
    so the frame is right-handed in *world* (det = hand in index space)."""
    if rule == "cross":
        r = rotation_cross(rows[None])[0]
    else:
        r = rotation_from_vectors(rows[None].double())[0]
    if hand < 0:
        r = r.clone()
        r[:, 0] = -r[:, 0]
    return r


def largest_component(mask: np.ndarray) -> np.ndarray:
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3)))
    if n == 0:
        return mask
    sizes = ndimage.sum(mask, lab, range(1, n + 1))
    return lab == (1 + int(np.argmax(sizes)))


class Pipeline:
    def __init__(self, unet: UNet, e3cnn, prep: dict):
        self.unet, self.e3cnn = unet.eval(), e3cnn.eval()
        self.grid = int(prep["unet_grid"][0])
        self.spacing = float(prep["unet_spacing_mm"])
        self.threshold = float(prep["brain_threshold"])
        self.fraction = float(prep["crop_fraction"])
        self.n = int(prep["e3cnn_input"][0])

    @torch.no_grad()
    def segment(self, sample: Sample):
        image, labels = unet_view(sample, self.grid, self.spacing, GridAug.none(), torch.Generator())
        probs = self.unet.predict(image[None, None])[0]
        brain = largest_component((probs[1] > self.threshold).numpy())
        return brain, labels, probs

    @torch.no_grad()
    def crop_for(self, sample: Sample, brain: np.ndarray):
        """The E3CNN input for a U-Net brain mask, and the CoM (source index)."""
        idx = np.argwhere(brain)
        s = sample.spacing_mm
        centre_src = (torch.tensor(sample.image.shape, dtype=torch.float64) - 1) / 2
        com_u = torch.from_numpy(idx.mean(0))
        com = centre_src + (com_u - (self.grid - 1) / 2) * (self.spacing / s)
        extent_mm = float((idx.max(0) - idx.min(0) + 1).mean()) * self.spacing
        crop_mm = extent_mm / self.fraction / self.n
        vol = gaussian_smooth(sample.image01, antialias_sigma(crop_mm, s))
        crop = minmax(sample_trilinear(vol, centred_points(self.n, com, crop_mm / s))).float()
        return crop, com

    @torch.no_grad()
    def rows(self, crop: torch.Tensor, model=None) -> torch.Tensor:
        return (model or self.e3cnn)(crop[None, None])[0].double()


def acos_deg(c: float) -> float:
    """arccos in degrees, with the cosine clamped (rounding can take it past ±1)."""
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def geodesic_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    return acos_deg((float(torch.trace(a.T @ b)) - 1.0) / 2.0)


# The head turned 180° about its own e_z: front and back (and left and right) swapped.
HALF_TURN_Z = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
FLIP_WITHIN_DEG = 30.0


def is_front_back_flip(r_est: torch.Tensor, truth: torch.Tensor) -> bool:
    """Whether an estimate is the true head turned 180° about e_z (within
    ``FLIP_WITHIN_DEG``): the failure a network makes when it has found the
    head's long axis but takes its face for its back."""
    return geodesic_deg(r_est.double(), truth.double() @ HALF_TURN_Z) < FLIP_WITHIN_DEG


def axis_errors_deg(a: torch.Tensor, b: torch.Tensor) -> list[float]:
    """Angle between each pair of columns (e_x, e_y, e_z): which axis a model
    gets wrong, e.g. e_x for a network that cannot output a pseudovector."""
    cos = (a * b).sum(dim=0) / (a.norm(dim=0) * b.norm(dim=0))
    return [acos_deg(float(c)) for c in cos]


def surface_points(labels: torch.Tensor) -> torch.Tensor:
    brain = (labels == BRAIN).numpy()
    surf = brain & ~ndimage.binary_erosion(brain)
    return torch.from_numpy(np.argwhere(surf)).double()


def aad_mm(points_idx, s, r_true, t_true, r_est, t_est) -> float:
    p = points_idx * s
    head = (p - t_true * s) @ r_true  # rows: head-frame coordinates
    mapped = head @ r_est.T + t_est * s
    return float((mapped - p).norm(dim=1).mean())


def summary(v) -> dict:
    v = np.asarray(v, dtype=float)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "median": float(np.median(v))}


def fmt(s: dict, unit: str = "") -> str:
    if s.get("n", 0) == 0:
        return "–"
    return f"{s['mean']:.1f} ± {s['sd']:.1f} (median {s['median']:.1f}){unit}"


def load_models(args):
    if args.bundle:
        from .bundle import load_bundle, load_torch_models, rotation_rule_of
        manifest, _ = load_bundle(args.bundle)
        unet, e3 = load_torch_models(args.bundle)
        return unet, e3, {**manifest["preprocessing"], "rotation_rule": rotation_rule_of(manifest)}
    ck = load_model_state(args.unet)
    ucfg = UNetConfig(**ck["meta"]["config"])
    unet = UNet(ucfg)
    unet.load_state_dict(ck["model"])
    e3 = load_e3cnn(args.e3cnn)
    prep = {"unet_grid": ucfg.input_grid, "unet_spacing_mm": ck["meta"]["spacing_mm"], "brain_threshold": 0.9,
            "crop_fraction": 0.6, "e3cnn_input": e3.e3_input}
    return unet, e3, prep


def load_e3cnn(path):
    ck = load_model_state(path)
    meta = ck["meta"]
    model, cfg = build_model(meta["model"], meta["args"]["config"])
    model.load_state_dict(ck["model"])
    model.e3_input = cfg.input_grid
    model.e3_axes = meta["args"].get("axes", "xyz")
    model.eval()
    if hasattr(model, "cache_kernels"):
        model.cache_kernels()  # inference: build each e3nn kernel once, not per forward
    return model


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--bundle", type=Path)
    ap.add_argument("--unet", type=Path)
    ap.add_argument("--e3cnn", type=Path)
    ap.add_argument("--ablation", action="append", default=[], help="NAME=E3CNN_CKPT_DIR (same U-Net and crops)")
    ap.add_argument("--rust-json", type=Path, help="e3pose estimate --format json output on the same files")
    ap.add_argument("--rule", choices=sorted(MANIFEST_RULE_NAMES),
                    help="the model's rotation rule (default: the bundle's, else svd); "
                         "the other rule is reported beside it as default_<rule>")
    ap.add_argument("--limit", type=int)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--compare-only", type=Path,
                    help="per_volume.json of an earlier run: only compare --rust-json with it")
    args = ap.parse_args(argv)
    if args.compare_only:
        if not args.rust_json:
            raise SystemExit("--compare-only needs --rust-json")
        text = "\n".join(compare_rust(json.loads(args.compare_only.read_text()), args))
        args.out.mkdir(parents=True, exist_ok=True)
        header = "# Rust `e3pose estimate` against the Python evaluation\n\n"
        (args.out / "rust_vs_python.md").write_text(header + text + "\n")
        print(text)
        return
    if not args.bundle and not (args.unet and args.e3cnn):
        raise SystemExit("give --bundle, or --unet and --e3cnn")
    if args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    unet, e3, prep = load_models(args)
    if args.rule is None:
        args.rule = prep.get("rotation_rule", "svd")
    pipe = Pipeline(unet, e3, prep)
    ablations = {}
    for a in args.ablation:
        name, _, path = a.partition("=")
        ablations[name] = load_e3cnn(Path(path))

    with tqdm(desc=f"loading {args.split}", unit="vol") as bar:
        samples = load_split(args.data, args.split, args.limit, bar.update)
    rows = []
    for s in tqdm(samples, desc="evaluating", unit="vol"):
        hand = handedness(args.data, s.frame_id)
        brain, labels, _ = pipe.segment(s)
        row = {"frame_id": s.frame_id, "ga_weeks": s.ga_weeks, "voxel_mm": s.voxel_mm, "kind": s.kind}
        pred = np.zeros(labels.shape, dtype=np.int64)
        pred[brain] = 1
        row["dice_brain"] = dice_scores(torch.from_numpy(pred), labels, (1,))[0]
        if not brain.any():
            row["status"] = "no_brain"
            rows.append(row)
            continue
        crop, com = pipe.crop_for(s, brain)
        row["status"] = "ok"
        row["trans_err_mm"] = float(((com - s.brain_com) * s.spacing_mm).norm())
        surf = surface_points(s.labels)
        truth = s.axes
        models = {"default": e3, **ablations}
        for name, m in models.items():
            raw = pipe.rows(crop, m)
            if name == "default":
                rules = [args.rule, "cross" if args.rule == "svd" else "svd"]
            else:
                rules = ["cross" if getattr(m, "e3_axes", "xyz") == "yz" else "svd"]
            for rule in rules:
                r = right_handed(raw, hand, rule)
                key = name if rule == rules[0] else f"{name}_{rule}"
                row[f"rot_err_deg[{key}]"] = geodesic_deg(r, truth)
                if rule == rules[0]:
                    row[f"axis_err_deg[{key}]"] = axis_errors_deg(r, truth)
                    row[f"flip[{key}]"] = is_front_back_flip(r, truth)
                if key == "default":
                    row["flip"] = is_front_back_flip(r, truth)
                    row["aad_mm"] = aad_mm(surf, s.spacing_mm, truth, s.brain_com, r, com)
                    row["rotation_index"] = r.flatten().tolist()
                    row["com_index"] = com.tolist()
        rows.append(row)

    report(rows, args, ablations)
    segmentation_figure(pipe, samples, rows, args.out)
    worst_cases_figure(pipe, samples, rows, args.out)


def report(rows, args, ablations):
    ok = [r for r in rows if r["status"] == "ok"]
    keys = sorted({k for r in ok for k in r if k.startswith("rot_err_deg[")})
    lines = [f"# Evaluation: {args.data.name} / {args.split}", "",
             f"{len(rows)} volumes, {len(ok)} with a brain found "
             f"({len(rows) - len(ok)} without: counted as failures, not in the error statistics).", "",
             "| model / rule | rotation error ° (mean ± sd, median) | > 30° |", "|---|---|---|"]
    for k in keys:
        v = [r[k] for r in ok]
        lines.append(f"| {k[12:-1]} | {fmt(summary(v))} | {100 * np.mean(np.asarray(v) > 30):.0f}% |")
    lines += ["", "Per axis (the model's own rule; mean, median in brackets):", "",
              "| model | e_x ° | e_y ° | e_z ° |", "|---|---|---|---|"]
    for name in ["default", *ablations]:
        per_axis = np.asarray([r[f"axis_err_deg[{name}]"] for r in ok]).reshape(-1, 3)
        if len(per_axis):
            lines.append(f"| {name} | " + " | ".join(
                f"{per_axis[:, i].mean():.1f} ({np.median(per_axis[:, i]):.1f})" for i in range(3)) + " |")
    lines += ["", "| metric | value |", "|---|---|",
              f"| translation error mm | {fmt(summary([r['trans_err_mm'] for r in ok]))} |",
              f"| AAD mm | {fmt(summary([r['aad_mm'] for r in ok]))} |",
              f"| brain Dice | {fmt(summary([r['dice_brain'] for r in rows]))} |".replace("± 0.0", "± 0.0"), ""]
    failed = [r for r in ok if r["rot_err_deg[default]"] > 30]
    flips = sum(bool(r.get("flip")) for r in ok)
    lines += [f"Front/back flips (the estimate within {FLIP_WITHIN_DEG:.0f}° of the true head turned 180° about "
              f"e_z): {flips} of {len(ok)} ({100 * flips / max(len(ok), 1):.1f}%); the other "
              f"{len(failed) - flips} failures over 30° are not flips.", ""]
    for name in ablations:
        n = sum(bool(r.get(f"flip[{name}]")) for r in ok)
        lines += [f"{name}: {n} front/back flips of {len(ok)} ({100 * n / max(len(ok), 1):.1f}%).", ""]
    lines += [f"Of the {len(failed)} rotation failures (> 30°), {sum(r['dice_brain'] < 0.5 for r in failed)} have a "
              f"brain Dice below 0.5 (the U-Net's mask is off, so the crop is too); "
              f"{sum(r['dice_brain'] < 0.5 for r in ok)} of the {len(ok)} volumes do. "
              "`segmentation.png` shows the lowest-Dice volumes.", ""]
    lines += [f"## Per GA bin (default model, {args.rule} rule)", "",
              "| GA weeks | n | rotation ° | translation mm | AAD mm |", "|---|---|---|---|---|"]
    for lo, hi in GA_BINS:
        b = [r for r in ok if lo <= r["ga_weeks"] < hi]
        lines.append(f"| {lo}–{min(hi, 38):.0f} | {len(b)} | {fmt(summary([r['rot_err_deg[default]'] for r in b]))} | "
                     f"{fmt(summary([r['trans_err_mm'] for r in b]))} | {fmt(summary([r['aad_mm'] for r in b]))} |")
    lines += ["", "## Per voxel size", "", "| voxel mm | n | rotation ° | translation mm |", "|---|---|---|---|"]
    for vs in sorted({round(r["voxel_mm"]) for r in ok}):
        b = [r for r in ok if round(r["voxel_mm"]) == vs]
        lines.append(f"| {vs} | {len(b)} | {fmt(summary([r['rot_err_deg[default]'] for r in b]))} | "
                     f"{fmt(summary([r['trans_err_mm'] for r in b]))} |")
    if args.rust_json:
        lines += ["", "## Rust `e3pose estimate` against this evaluation", ""] + compare_rust(rows, args)
    (args.out / "metrics.md").write_text("\n".join(lines) + "\n")
    with open(args.out / "per_volume.csv", "w", newline="") as f:
        cols = sorted({k for r in rows for k in r if k not in ("rotation_index", "com_index")
                       and not k.startswith("axis_err_deg[")})
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    (args.out / "per_volume.json").write_text(json.dumps(rows, indent=1))
    plots(ok, keys, args.out)
    print("\n".join(lines))


def compare_rust(rows, args) -> list[str]:
    """Angle between each Rust pose and this evaluation's (both in voxel-index terms)."""
    data = json.loads(args.rust_json.read_text())
    results = data if isinstance(data, list) else data.get("results", [])
    by_id = {}
    for r in results:
        name = Path(r.get("input") or r.get("file") or "").name.split(".")[0]
        by_id[name] = r
    deltas, tdeltas, missing = [], [], 0
    for row in rows:
        r = by_id.get(row["frame_id"])
        if row["status"] != "ok" or r is None or r.get("pose_voxel") is None:
            missing += 1
            continue
        pv = np.asarray(r["pose_voxel"], dtype=float)
        m = pv[:3, :3]
        m = m / np.linalg.norm(m, axis=0, keepdims=True)
        py = np.asarray(row["rotation_index"]).reshape(3, 3)
        deltas.append(geodesic_deg(torch.from_numpy(m), torch.from_numpy(py)))
        tdeltas.append(float(np.linalg.norm(pv[:3, 3] - np.asarray(row["com_index"]))))
    d, t = summary(deltas), summary(tdeltas)
    out = [f"{d.get('n', 0)} volumes compared ({missing} not comparable).", ""]
    if d.get("n"):
        out += [f"- rotation difference: max {max(deltas):.3f}°, mean {d['mean']:.3f}°",
                f"- centre difference (voxels): max {max(tdeltas):.3f}, mean {t['mean']:.3f}"]
    return out


def segmentation_figure(pipe: Pipeline, samples, rows, out: Path, k: int = 6):
    """The ``k`` lowest-Dice volumes: the U-Net input through the true brain
    centre on its three axes, the true brain in green, the pipeline's mask
    (largest component over the threshold) in red."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    by_id = {s.frame_id: s for s in samples}
    worst = sorted(rows, key=lambda r: r["dice_brain"])[:k]
    if not worst:
        return
    fig, ax = plt.subplots(len(worst), 3, figsize=(8.4, 2.9 * len(worst)), squeeze=False)
    for i, row in enumerate(worst):
        sample = by_id[row["frame_id"]]
        brain, labels, _ = pipe.segment(sample)
        image, _ = unet_view(sample, pipe.grid, pipe.spacing, GridAug.none(), torch.Generator())
        truth = (labels == BRAIN).numpy()
        centre = np.argwhere(truth).mean(0).round().astype(int) if truth.any() else np.full(3, pipe.grid // 2)
        rot = row.get("rot_err_deg[default]")
        for a in range(3):
            sl = [slice(None)] * 3
            sl[a] = int(centre[a])
            sl = tuple(sl)
            ax[i, a].imshow(image.numpy()[sl].T, cmap="gray", origin="lower", vmin=0, vmax=1)
            for m, colour in ((truth, "lime"), (brain, "red")):
                if m[sl].any():
                    ax[i, a].contour(m[sl].T.astype(float), levels=[0.5], colors=colour, linewidths=1)
            ax[i, a].set_xticks([])
            ax[i, a].set_yticks([])
            shown = [b for b in range(3) if b != a]
            ax[i, a].set_xlabel(f"grid axis {shown[0]}", fontsize=7)
            ax[i, a].set_ylabel(f"grid axis {shown[1]}", fontsize=7)
        err = "no brain found" if rot is None else f"rotation error {rot:.0f}°"
        ax[i, 0].set_title(f"{row['frame_id']}, GA {row['ga_weeks']:.1f} wk: Dice {row['dice_brain']:.2f}, {err}",
                           fontsize=8, loc="left")
    fig.suptitle(f"Lowest brain Dice, on the U-Net's {pipe.grid}³ grid at {pipe.spacing:g} mm: true brain (green),\n"
                 "the pipeline's mask, threshold then largest component (red)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "segmentation.png", dpi=90)
    plt.close(fig)


def worst_cases_figure(pipe: Pipeline, samples, rows, out: Path, k: int = 6):
    """The ``k`` largest rotation errors: the E3CNN's crop through its centre
    on its three axes, the pipeline's brain mask (red contour, resampled into
    the crop), and the head axes projected on each slice: true (solid) and
    estimated (dashed), e_x red, e_y green, e_z blue."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    by_id = {s.frame_id: s for s in samples}
    ranked = sorted((r for r in rows if r["status"] == "ok"), key=lambda r: -r["rot_err_deg[default]"])[:k]
    if not ranked:
        return
    fig, ax = plt.subplots(len(ranked), 3, figsize=(8.4, 2.9 * len(ranked)), squeeze=False)
    colours = ("red", "lime", "deepskyblue")
    for i, row in enumerate(ranked):
        sample = by_id[row["frame_id"]]
        brain, _, _ = pipe.segment(sample)
        crop, com = pipe.crop_for(sample, brain)
        # The mask, mapped into the crop: crop voxel -> source index -> U-Net grid index.
        idx = np.argwhere(brain)
        extent_mm = float((idx.max(0) - idx.min(0) + 1).mean()) * pipe.spacing
        crop_mm = extent_mm / pipe.fraction / pipe.n
        pts = centred_points(pipe.n, com, crop_mm / sample.spacing_mm).reshape(-1, 3)
        centre_src = (torch.tensor(sample.image.shape, dtype=torch.float64) - 1) / 2
        grid_idx = ((pts - centre_src) * (sample.spacing_mm / pipe.spacing) + (pipe.grid - 1) / 2).round().long()
        inside = ((grid_idx >= 0) & (grid_idx < pipe.grid)).all(1)
        mask = np.zeros(len(pts), dtype=bool)
        gi = grid_idx[inside].numpy()
        mask[inside.numpy()] = brain[gi[:, 0], gi[:, 1], gi[:, 2]]
        mask = mask.reshape(pipe.n, pipe.n, pipe.n)
        truth = sample.axes.double()
        est = torch.tensor(row["rotation_index"], dtype=torch.float64).reshape(3, 3)
        c = pipe.n // 2
        for a in range(3):
            sl = [slice(None)] * 3
            sl[a] = c
            sl = tuple(sl)
            shown = [b for b in range(3) if b != a]
            ax[i, a].imshow(crop.numpy()[sl].T, cmap="gray", origin="lower", vmin=0, vmax=1)
            if mask[sl].any():
                ax[i, a].contour(mask[sl].T.astype(float), levels=[0.5], colors="red", linewidths=0.8)
            for axes, style in ((truth, "-"), (est, "--")):
                for j in range(3):
                    v = axes[:, j].numpy()
                    ax[i, a].plot([c, c + 0.4 * pipe.n * v[shown[0]]], [c, c + 0.4 * pipe.n * v[shown[1]]],
                                  style, color=colours[j], lw=1.5)
            ax[i, a].set_xlim(0, pipe.n - 1)
            ax[i, a].set_ylim(0, pipe.n - 1)
            ax[i, a].set_xticks([])
            ax[i, a].set_yticks([])
            ax[i, a].set_xlabel(f"crop axis {shown[0]}", fontsize=7)
            ax[i, a].set_ylabel(f"crop axis {shown[1]}", fontsize=7)
        flip = ", front/back flip" if row.get("flip") else ""
        ax[i, 0].set_title(f"{row['frame_id']}, GA {row['ga_weeks']:.1f} wk: rotation error "
                           f"{row['rot_err_deg[default]']:.0f}°{flip}, Dice {row['dice_brain']:.2f}",
                           fontsize=8, loc="left")
    fig.suptitle("Largest rotation errors: the E3CNN crop, the brain mask (red contour), head axes true (solid)\n"
                 "and estimated (dashed): e_x red, e_y green, e_z blue, projected on each central slice", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "worst_cases.png", dpi=90)
    plt.close(fig)


def plots(ok, keys, out: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for k in keys:
        v = np.sort([r[k] for r in ok])
        ax[0].plot(v, np.linspace(0, 1, len(v)), label=k[12:-1])
    ax[0].set_xlabel("rotation error (°)")
    ax[0].set_ylabel("fraction of volumes ≤ error")
    ax[0].set_title("Cumulative rotation error")
    ax[0].axvline(10, color="grey", ls=":", lw=1)
    if keys:
        ax[0].legend(fontsize=8)
    ga = [r["ga_weeks"] for r in ok]
    ax[1].scatter(ga, [r["rot_err_deg[default]"] for r in ok], s=8)
    ax[1].set_xlabel("gestational age (weeks)")
    ax[1].set_ylabel("rotation error (°), default model")
    ax[1].set_title("Rotation error against GA")
    ax[2].scatter(ga, [r["trans_err_mm"] for r in ok], s=8, color="tab:orange")
    ax[2].set_xlabel("gestational age (weeks)")
    ax[2].set_ylabel("translation error (mm)")
    ax[2].set_title("Translation error against GA")
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
