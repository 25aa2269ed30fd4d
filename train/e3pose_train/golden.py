"""Golden fixtures for the Rust kernels: ``python -m e3pose_train.golden [OUT_DIR]``.

Writes ``<OUT_DIR>/tiny/`` (default OUT_DIR: ``train/fixtures/golden``): a
complete random-weight bundle, format version 2 (tiny U-Net on 16^3, tiny
E3CNN on 12^3), plus ``golden.safetensors`` with the inputs and intermediate
values; ``<OUT_DIR>/tiny-v1/``: the same weights as a version-1 bundle
(dense E3CNN kernels; manifest and weights only, so that loaders prove they
still read version 1 and assemble the same kernels); and a README.md. Seeded and byte-reproducible (fixed date/commit
fields; the test suite regenerates and compares).

Values are computed by the e3nn/PyTorch models in float64 from the f32
weights and the f32 input, then stored as f32. The seeds are chosen so that
every norm-based argmax (e3pool windows, the e_x head) wins by a relative
margin of at least ``MIN_MARGIN``: an f32 engine then picks the same voxel.
"""

from __future__ import annotations

import json
import sys
from collections import OrderedDict
from pathlib import Path

import torch
from safetensors.torch import save_file

from .bundle import VERSION, clone_e3cnn, export_bundle
from .e3cnn import E3CNN, E3CNNConfig, rotation_from_vectors
from .unet import UNet, UNetConfig, randomize_batchnorm

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "fixtures" / "golden"
BASE_SEED = 20261215
MIN_MARGIN = 1e-3
FIXED_DATE = "2026-12-15T00:00:00Z"
FIXTURE_GIT = ("n/a: golden fixture, regenerate with `python -m e3pose_train.golden`", False)

# U-Net values kept (all would be ~1 MB): block outputs, first conv, up path.
UNET_KEEP = ("input", "enc0.conv1", "enc0.elu1", "enc0", "enc1.pool", "enc1", "dec0.up", "dec0.conv1", "dec0",
             "logits", "probs")
TOLERANCE = {"atol": 1e-4, "rtol": 1e-4, "note": "f32 engine vs f64 reference; |a-b| <= atol + rtol*|b|"}


def _pool_margin(x: torch.Tensor, irreps: str) -> float:
    """Smallest relative gap between the best and second-best squared norm in
    any 2x2x2 window of any 0o / l>0 irrep copy (ties among exact zeros ignored)."""
    from .reference import parse_irreps

    B, C, X, Y, Z = x.shape
    w = x.reshape(B, C, X // 2, 2, Y // 2, 2, Z // 2, 2).permute(0, 1, 2, 4, 6, 3, 5, 7).reshape(B, C, -1, 8)
    worst = float("inf")
    off = 0
    for mul, l, p in parse_irreps(irreps):
        d = 2 * l + 1
        if not (l == 0 and p == 1):
            n2 = w[:, off : off + mul * d].reshape(B, mul, d, -1, 8).pow(2).sum(2)
            top = n2.topk(2, dim=-1).values
            ok = top[..., 0] > 1e-20
            gap = ((top[..., 0] - top[..., 1]) / top[..., 0].clamp_min(1e-30))[ok]
            if gap.numel():
                worst = min(worst, float(gap.min()))
        off += mul * d
    return worst


def _head_margin(field: torch.Tensor) -> float:
    n2 = field[:, 0:3].pow(2).sum(1).reshape(field.shape[0], -1)
    top = n2.topk(2, dim=-1).values
    return float(((top[:, 0] - top[:, 1]) / top[:, 0]).min())


def build(seed: int):
    torch.manual_seed(seed)
    unet = UNet(UNetConfig.tiny(16))
    randomize_batchnorm(unet, torch.Generator().manual_seed(seed + 1))
    unet.eval()
    e3 = E3CNN(E3CNNConfig.tiny()).eval()
    g = torch.Generator().manual_seed(seed + 2)
    x_u = torch.rand(1, 1, 16, 16, 16, generator=g)
    x_e = torch.rand(1, 1, 12, 12, 12, generator=g)
    return unet, e3, x_u, x_e


@torch.no_grad()
def compute(unet: UNet, e3: E3CNN, x_u: torch.Tensor, x_e: torch.Tensor):
    ud = UNet(unet.config)
    ud.load_state_dict(unet.state_dict())
    ud = ud.double().eval()
    vu = ud.forward_values(x_u.double())
    ed = clone_e3cnn(e3, torch.float64)
    ve = ed.forward_values(x_e.double())
    ve["rotation"] = rotation_from_vectors(ve["vectors"])
    margin = min([_pool_margin(ve[f"l{n - 1}.gate2"], e3.config.hidden[n - 1]) for n in range(1, e3.config.levels)]
                 + [_head_margin(ve["out.conv"])])
    return vu, ve, margin


def generate(out_dir: Path = DEFAULT_OUT, name: str = "tiny") -> Path:
    for attempt in range(50):
        seed = BASE_SEED + 10 * attempt
        unet, e3, x_u, x_e = build(seed)
        vu, ve, margin = compute(unet, e3, x_u, x_e)
        if margin >= MIN_MARGIN:
            break
    else:
        raise RuntimeError("no seed with a comfortable argmax margin")
    d = Path(out_dir) / name
    common = dict(data="random init (golden fixture)", date=FIXED_DATE, git=FIXTURE_GIT,
                  training={"seed": seed, "generator": "e3pose_train.golden"})
    export_bundle(d, unet, e3, model_id=f"golden-{name}", format_version=VERSION, **common)
    export_bundle(Path(out_dir) / f"{name}-v1", unet, e3, model_id=f"golden-{name}-v1", format_version=1,
                  include_torch_state=False, **common)
    values = OrderedDict()
    for k in UNET_KEEP:
        values[f"unet.{k}"] = vu[k]
    for k, v in ve.items():
        values[f"e3cnn.{k}"] = v
    values = OrderedDict((k, v.detach().to(torch.float32).contiguous()) for k, v in values.items())
    meta = {"seed": str(seed), "min_argmax_margin": f"{margin:.6g}", "tolerance": json.dumps(TOLERANCE),
            "computed_in": "float64 from the f32 weights and f32 inputs, stored f32"}
    # a single metadata key: safetensors writes metadata in hash order
    save_file(dict(values), str(d / "golden.safetensors"), metadata={"golden": json.dumps(meta, sort_keys=True)})
    _write_readme(Path(out_dir), name, values, seed, margin)
    return d


def _write_readme(out_dir: Path, name: str, values, seed: int, margin: float) -> None:
    lines = [
        "# Golden fixtures",
        "",
        "Generated by `python -m e3pose_train.golden` (from `train/`); do not edit by hand.",
        "The test suite regenerates them and fails if they differ. Format: `train/BUNDLE.md`.",
        "",
        f"## `{name}/`",
        "",
        (f"A complete bundle, format version {VERSION} (`manifest.json`, `weights.safetensors`, "
         "`torch_state.safetensors`) with"),
        "random weights: U-Net 2 levels, features 4/8, 16^3 input, BatchNorm with random",
        "running statistics; E3CNN 2 levels on 12^3, hidden `" + "`, `".join(E3CNNConfig.tiny().hidden) + "`",
        "(every irrep type 0e, 0o, 1e, 1o, 2e, 2o; pool between levels; gate, norm, output heads).",
        "",
        f"`golden.safetensors` (f32, batch 1; seed {seed}; smallest relative argmax margin {margin:.3g}):",
        "value names are those of BUNDLE.md sections 4.2 and 5.3, prefixed `unet.` / `e3cnn.`.",
        "Compare with `|a - b| <= 1e-4 + 1e-4 |b|` (values are O(1–10)).",
        "",
        "| key | shape |",
        "|---|---|",
    ]
    for k, v in values.items():
        lines.append(f"| `{k}` | {list(v.shape)} |")
    lines += [
        "",
        "`e3cnn.rotation` is the `svd_pseudovector_sign` rotation of `e3cnn.vectors` (BUNDLE.md 5.4),",
        "columns e_x, e_y, e_z. The U-Net keeps a subset of its values (all would be ~1 MB): the",
        "first conv/ELU, the block outputs, the upsampled tensor, the first decoder conv, logits, probs.",
        "",
        f"## `{name}-v1/`",
        "",
        f"The same weights as `{name}/`, exported as a format-version-1 bundle (dense E3CNN kernels;",
        "`manifest.json` and `weights.safetensors` only). Its dense kernels equal the ones a loader",
        f"assembles from `{name}/` (to f32 rounding), so `{name}/golden.safetensors` holds for it too.",
        "",
    ]
    (out_dir / "README.md").write_text("\n".join(lines))


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_OUT
    print(generate(out))
