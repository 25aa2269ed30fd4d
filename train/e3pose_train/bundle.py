"""Export / load the e3pose model bundle (spec: train/BUNDLE.md, version 1).

A bundle is a directory with ``manifest.json`` and ``weights.safetensors``
(f32, little-endian). E3CNN kernels are exported dense
``[C_out, C_in, k, k, k]`` (computed in float64 from the e3nn parameters,
then rounded once to f32) so the engine needs no Clebsch-Gordan code.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import subprocess
from collections import OrderedDict
from pathlib import Path

import torch
from e3nn import o3
from safetensors import safe_open
from safetensors.torch import save_file, load_file

from . import __version__
from .e3cnn import E3CNN, E3CNNConfig, OUTPUT_IRREPS, HEAD_NAMES, UNIT_EPS, act_constants
from .unet import UNet, UNetConfig, CLASSES, BN_EPS, UPSAMPLE_ALIGN_CORNERS, SKIP_CONCAT_ORDER

FORMAT = "e3pose-bundle"
VERSION = 1
MANIFEST = "manifest.json"
WEIGHTS = "weights.safetensors"
TORCH_STATE = "torch_state.safetensors"


class BundleError(ValueError):
    """A bundle that must be refused."""


def default_preprocessing(unet_cfg: UNetConfig, e3_cfg: E3CNNConfig) -> dict:
    return {
        "unet_grid": list(unet_cfg.input_grid),
        "unet_spacing_mm": 3.0,
        "intensity_rescale": {"method": "minmax", "out_min": 0.0, "out_max": 1.0},
        "rescale_before_resample": True,
        "rescale_after_resample": True,
        "brain_class": 1,
        "eye_class": 2,
        "brain_threshold": 0.9,
        "eye_threshold": 0.8,
        "brain_largest_component": True,
        "component_connectivity": 26,
        "crop_fraction": 0.6,
        "e3cnn_input": list(e3_cfg.input_grid),
        "e3cnn_rescale_after_crop": True,
    }


def git_info(path: str | os.PathLike | None = None) -> tuple[str, bool]:
    path = str(path or Path(__file__).resolve().parent)
    try:
        commit = subprocess.run(["git", "-C", path, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", path, "status", "--porcelain"], capture_output=True, text=True, check=True).stdout.strip())
        return commit, dirty
    except (OSError, subprocess.CalledProcessError):
        return "unknown", False


# ---------------------------------------------------------------- gate layout

def gate_segments(hidden: str) -> tuple[str, list[dict]]:
    """Channel map of e3nn's Gate for hidden irreps ``hidden`` (scalars first).

    Returns (irreps_in, segments): irreps_in is e3nn's sorted layout
    sort(scalars + gates + gated) with adjacent equal irreps merged; segments
    as in BUNDLE.md section 5.2. Computed here independently of e3nn's
    internals; tests check it against e3nn's Gate.
    """
    H = o3.Irreps(hidden)
    scalars = [(m, ir) for m, ir in H if ir.l == 0]
    gated = [(m, ir) for m, ir in H if ir.l > 0]
    n_gates = sum(m for m, _ in gated)
    pieces = [("scalar", m, ir) for m, ir in scalars]
    if n_gates:
        pieces.append(("gates", n_gates, o3.Irrep("0e")))
    pieces += [("gated", m, ir) for m, ir in gated]
    # e3nn sorts (irrep, original index); stable for equal irreps
    order = sorted(range(len(pieces)), key=lambda i: (pieces[i][2], i))
    in_off = {}
    off = 0
    for i in order:
        in_off[i] = off
        off += pieces[i][1] * pieces[i][2].dim
    irreps_in = o3.Irreps([(pieces[i][1], pieces[i][2]) for i in order]).simplify()

    segs = []
    out = 0
    gate_base = next((in_off[i] for i, p in enumerate(pieces) if p[0] == "gates"), None)
    gcount = 0
    for i, (kind, m, ir) in enumerate(pieces):
        if kind == "scalar":
            segs.append({"kind": "scalar", "act": "relu" if ir.p == 1 else "tanh",
                         "in_start": in_off[i], "out_start": out, "count": m})
            out += m
        elif kind == "gated":
            segs.append({"kind": "gated", "l": ir.l, "mul": m, "in_start": in_off[i],
                         "gate_start": gate_base + gcount, "out_start": out})
            gcount += m
            out += m * ir.dim
    assert out == H.dim
    return str(irreps_in), segs


# ---------------------------------------------------------------- export

def _t(x: torch.Tensor) -> torch.Tensor:
    return x.detach().to(torch.float32).contiguous().cpu()


def _unet_ops_and_weights(unet: UNet):
    cfg = unet.config
    L = cfg.levels
    ops, W = [], OrderedDict()

    def block(name: str, mod, inp: str):
        for i, conv in ((1, mod.conv1), (2, mod.conv2)):
            wn, bn = f"unet.{name}.conv{i}.weight", f"unet.{name}.conv{i}.bias"
            W[wn], W[bn] = _t(conv.weight), _t(conv.bias)
            ops.append({"type": "conv3d", "inputs": [inp], "output": f"{name}.conv{i}",
                        "weight": wn, "bias": bn, "kernel_size": 3, "padding": 1})
            ops.append({"type": "elu", "inputs": [f"{name}.conv{i}"], "output": f"{name}.elu{i}", "alpha": 1.0})
            inp = f"{name}.elu{i}"
        bnm = mod.bn
        with torch.no_grad():
            scale = bnm.weight.double() / torch.sqrt(bnm.running_var.double() + bnm.eps)
            shift = bnm.bias.double() - bnm.running_mean.double() * scale
        W[f"unet.{name}.bn.scale"], W[f"unet.{name}.bn.shift"] = _t(scale), _t(shift)
        ops.append({"type": "channel_affine", "inputs": [inp], "output": name,
                    "scale": f"unet.{name}.bn.scale", "shift": f"unet.{name}.bn.shift"})
        return name

    prev = "input"
    for n in range(L):
        if n > 0:
            ops.append({"type": "maxpool", "inputs": [prev], "output": f"enc{n}.pool", "size": 2})
            prev = f"enc{n}.pool"
        prev = block(f"enc{n}", unet.enc[n], prev)
    for n in range(L - 2, -1, -1):
        ops.append({"type": "upsample", "inputs": [prev], "output": f"dec{n}.up",
                    "mode": "trilinear", "scale": 2, "align_corners": UPSAMPLE_ALIGN_CORNERS})
        ops.append({"type": "concat", "inputs": [f"enc{n}", f"dec{n}.up"], "output": f"dec{n}.cat"})
        prev = block(f"dec{n}", unet.dec[n], f"dec{n}.cat")
    W["unet.head.weight"], W["unet.head.bias"] = _t(unet.head.weight), _t(unet.head.bias)
    ops.append({"type": "conv3d", "inputs": [prev], "output": "logits", "weight": "unet.head.weight",
                "bias": "unet.head.bias", "kernel_size": 1, "padding": 0})
    ops.append({"type": "softmax", "inputs": ["logits"], "output": "probs"})

    section = {
        "in_channels": cfg.in_channels,
        "classes": list(CLASSES[: cfg.classes]),
        "levels": L,
        "features": list(cfg.features),
        "input_grid": list(cfg.input_grid),
        "batchnorm_folded_eps": BN_EPS,
        "upsample": {"mode": "trilinear", "scale": 2, "align_corners": UPSAMPLE_ALIGN_CORNERS},
        "skip_concat_order": list(SKIP_CONCAT_ORDER),
        "input": "input",
        "outputs": {"logits": "logits", "probs": "probs"},
        "ops": ops,
    }
    return section, W


def clone_e3cnn(e3: E3CNN, dtype=torch.float64) -> E3CNN:
    """A copy in ``dtype`` (e3nn's compiled modules do not deepcopy).

    Built with ``dtype`` as the default dtype so that e3nn's constant buffers
    (Clebsch-Gordan coefficients, lattice harmonics, radial embedding) are
    computed in that precision, not computed in f32 and cast: f32 buffers
    break exact lattice equivariance at the 1e-8 level."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        c = E3CNN(E3CNNConfig(**e3.config.to_dict()))
    finally:
        torch.set_default_dtype(old)
    # parameters only: e3nn's persistent buffers (e.g. the Wigner-3j constants of
    # the compiled tensor products) would carry the source model's f32 rounding
    params = dict(e3.named_parameters())
    missing, unexpected = c.load_state_dict({k: v for k, v in params.items()}, strict=False)
    if unexpected or set(missing) & set(dict(c.named_parameters())):
        raise AssertionError(f"clone mismatch: missing {missing}, unexpected {unexpected}")
    return c.to(dtype).eval()


def _e3cnn_ops_and_weights(e3: E3CNN):
    cfg = e3.config
    # kernels from float64 parameters, rounded once to f32 at the end
    e3d = clone_e3cnn(e3, torch.float64)
    ops, W = [], OrderedDict()

    def conv_op(name: str, conv, inp: str):
        with torch.no_grad():
            K = conv.kernel()
            S = conv.self_connection_matrix()
        kn, sn = f"e3cnn.{name}.kernel", f"e3cnn.{name}.self_connection"
        W[kn], W[sn] = _t(K), _t(S)
        ops.append({"type": "e3conv", "inputs": [inp], "output": name, "kernel": kn, "self_connection": sn,
                    "kernel_size": conv.kernel_size, "padding": conv.padding,
                    "irreps_in": str(conv.irreps_in), "irreps_out": str(conv.irreps_out),
                    "nonzero_blocks": conv.nonzero_blocks()})
        return name

    prev = "input"
    for n, blk in enumerate(e3d.blocks):
        if n > 0:
            ops.append({"type": "e3pool", "inputs": [prev], "output": f"l{n}.pool",
                        "irreps": cfg.hidden[n - 1], "size": 2})
            prev = f"l{n}.pool"
        g_in, segs = gate_segments(cfg.hidden[n])
        if o3.Irreps(g_in) != blk.gate1.irreps_in:
            raise AssertionError(f"gate layout {g_in} != e3nn {blk.gate1.irreps_in}")
        for i, (conv, norm) in ((1, (blk.conv1, blk.norm1)), (2, (blk.conv2, blk.norm2))):
            prev = conv_op(f"l{n}.conv{i}", conv, prev)
            wn, bn = f"e3cnn.l{n}.norm{i}.weight", f"e3cnn.l{n}.norm{i}.bias"
            W[wn], W[bn] = _t(norm.weight), _t(norm.bias)
            ops.append({"type": "e3norm", "inputs": [prev], "output": f"l{n}.norm{i}", "irreps": g_in,
                        "eps": float(norm.eps), "normalization": "component", "reduce": "mean",
                        "weight": wn, "bias": bn})
            ops.append({"type": "gate", "inputs": [f"l{n}.norm{i}"], "output": f"l{n}.gate{i}",
                        "irreps_in": g_in, "irreps_out": cfg.hidden[n], "segments": segs})
            prev = f"l{n}.gate{i}"
    prev = conv_op("out.conv", e3d.out, prev)
    ops.append({"type": "output_heads", "inputs": [prev], "output": "vectors", "irreps": OUTPUT_IRREPS,
                "eps": UNIT_EPS, "heads": [
                    {"name": HEAD_NAMES[0], "irrep": "1e", "pool": "norm_max"},
                    {"name": HEAD_NAMES[1], "irrep": "1o", "pool": "mean_unit"},
                    {"name": HEAD_NAMES[2], "irrep": "1o", "pool": "mean_unit"}]})
    section = {
        "input_grid": list(cfg.input_grid),
        "irreps_in": str(o3.Irreps(cfg.irreps_in)),
        "levels": cfg.levels,
        "hidden_irreps": list(cfg.hidden),
        "sh_lmax": cfg.lmax,
        "kernel_size": cfg.kernel_size,
        "num_radial_basis": cfg.num_radial_basis,
        "radial_basis": "smooth_finite",
        "radial_cutoff": False,
        "act_constants": act_constants(),
        "input": "input",
        "output": "vectors",
        "output_convention": {
            "value": "vectors", "shape": ["B", 3, 3],
            "rows": list(HEAD_NAMES), "row_irreps": ["1e", "1o", "1o"],
            "component_axis": "component k of each row lies along tensor axis 2+k "
                              "(voxel index axis k of the E3CNN input)",
            "rotation": "svd_pseudovector_sign",
        },
        "ops": ops,
    }
    return section, W


def export_bundle(out_dir, unet: UNet, e3cnn: E3CNN, model_id: str, *, data: str = "unknown",
                  metrics: dict | None = None, training: dict | None = None,
                  preprocessing: dict | None = None, include_torch_state: bool = True,
                  date: str | None = None, git: tuple[str, bool] | None = None) -> Path:
    """Write a bundle directory; returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    unet = unet.eval()
    e3cnn = e3cnn.eval()
    usec, uw = _unet_ops_and_weights(unet)
    esec, ew = _e3cnn_ops_and_weights(e3cnn)
    weights = OrderedDict(list(uw.items()) + list(ew.items()))
    commit, dirty = git if git is not None else git_info()
    prep = default_preprocessing(unet.config, e3cnn.config)
    if preprocessing:
        prep.update(preprocessing)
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
            "date": date or _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
            "exporter": f"e3pose_train {__version__}, torch {torch.__version__.split('+')[0]}, "
                        f"e3nn {__import__('e3nn').__version__}",
            "metrics": metrics,
            "training": training,
        },
        "preprocessing": prep,
        "unet": usec,
        "e3cnn": esec,
    }
    save_file(dict(weights), str(out / WEIGHTS), metadata={"format": f"{FORMAT}/{VERSION}"})
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    if include_torch_state:
        st = {f"unet/{k}": _t(v) if v.is_floating_point() else v.detach().contiguous().cpu()
              for k, v in unet.state_dict().items()}
        st.update({f"e3cnn/{k}": v.detach().to(torch.float32).contiguous().cpu()
                   for k, v in e3cnn.state_dict().items()})
        # one metadata key only: safetensors writes metadata in hash order
        save_file(st, str(out / TORCH_STATE), metadata={"configs": json.dumps(
            {"unet": unet.config.to_dict(), "e3cnn": e3cnn.config.to_dict()}, sort_keys=True)})
    return out


# ---------------------------------------------------------------- load

def expected_shapes(manifest: dict) -> dict[str, tuple[int, ...]]:
    """E3CNN tensor name -> shape implied by the ops' irreps (BUNDLE.md 5.2).
    (U-Net shapes are checked by chaining channel counts in ``_unet_check``.)"""
    shapes: dict[str, tuple[int, ...]] = {}
    e = manifest["e3cnn"]
    for op in e["ops"]:
        t = op["type"]
        if t == "e3conv":
            ci, co, k = o3.Irreps(op["irreps_in"]).dim, o3.Irreps(op["irreps_out"]).dim, op["kernel_size"]
            shapes[op["kernel"]] = (co, ci, k, k, k)
            shapes[op["self_connection"]] = (co, ci)
        elif t == "e3norm":
            irr = o3.Irreps(op["irreps"])
            shapes[op["weight"]] = (irr.num_irreps,)
            shapes[op["bias"]] = (sum(m for m, ir in irr if ir.l == 0 and ir.p == 1),)
    return shapes


def _unet_check(manifest: dict, W: dict) -> None:
    u = manifest["unet"]
    ch = {"input": u["in_channels"]}
    for op in u["ops"]:
        t, ins, out = op["type"], op["inputs"], op["output"]
        for i in ins:
            if i not in ch:
                raise BundleError(f"unet op {out}: input {i!r} undefined")
        if t == "conv3d":
            w = W.get(op["weight"])
            if w is None:
                raise BundleError(f"missing tensor {op['weight']}")
            k = op["kernel_size"]
            if w.ndim != 5 or tuple(w.shape[1:]) != (ch[ins[0]], k, k, k):
                raise BundleError(f"{op['weight']}: shape {tuple(w.shape)} does not fit C_in={ch[ins[0]]}, k={k}")
            if op.get("bias") is not None:
                b = W.get(op["bias"])
                if b is None or tuple(b.shape) != (w.shape[0],):
                    raise BundleError(f"{op['bias']}: missing or not [{w.shape[0]}]")
            ch[out] = w.shape[0]
        elif t == "channel_affine":
            for key in ("scale", "shift"):
                x = W.get(op[key])
                if x is None or tuple(x.shape) != (ch[ins[0]],):
                    raise BundleError(f"{op[key]}: missing or not [{ch[ins[0]]}]")
            ch[out] = ch[ins[0]]
        elif t == "concat":
            ch[out] = sum(ch[i] for i in ins)
        elif t in ("elu", "maxpool", "upsample", "softmax"):
            ch[out] = ch[ins[0]]
        else:
            raise BundleError(f"unknown unet op type {t!r}")


def _e3cnn_check(manifest: dict, W: dict) -> None:
    e = manifest["e3cnn"]
    shapes = expected_shapes(manifest)
    irr = {"input": o3.Irreps(e["irreps_in"])}
    for op in e["ops"]:
        t, ins, out = op["type"], op["inputs"], op["output"]
        if ins[0] not in irr:
            raise BundleError(f"e3cnn op {out}: input {ins[0]!r} undefined")
        cur = irr[ins[0]]
        if t == "e3conv":
            if o3.Irreps(op["irreps_in"]) != cur:
                raise BundleError(f"{out}: irreps_in {op['irreps_in']} but input is {cur}")
            irr[out] = o3.Irreps(op["irreps_out"])
        elif t in ("e3norm", "e3pool"):
            if o3.Irreps(op["irreps"]) != cur:
                raise BundleError(f"{out}: irreps {op['irreps']} but input is {cur}")
            irr[out] = cur
        elif t == "gate":
            if o3.Irreps(op["irreps_in"]) != cur:
                raise BundleError(f"{out}: irreps_in {op['irreps_in']} but input is {cur}")
            irr[out] = o3.Irreps(op["irreps_out"])
        elif t == "output_heads":
            if cur != o3.Irreps(OUTPUT_IRREPS):
                raise BundleError(f"output heads need {OUTPUT_IRREPS}, got {cur}")
            irr[out] = None
        else:
            raise BundleError(f"unknown e3cnn op type {t!r}")
    for name, shape in shapes.items():
        if name not in W:
            raise BundleError(f"missing tensor {name}")
        if tuple(W[name].shape) != shape:
            raise BundleError(f"{name}: shape {tuple(W[name].shape)}, expected {shape}")


def load_bundle(path) -> tuple[dict, dict[str, torch.Tensor]]:
    """Read and validate a bundle; returns (manifest, weights). Raises BundleError."""
    path = Path(path)
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise BundleError(f"{path / MANIFEST}: {err}") from err
    if manifest.get("format") != FORMAT:
        raise BundleError(f"not an e3pose bundle (format={manifest.get('format')!r})")
    if manifest.get("version") != VERSION:
        raise BundleError(f"bundle version {manifest.get('version')!r} unsupported (this reader: {VERSION})")
    wpath = path / manifest.get("weights", WEIGHTS)
    with safe_open(str(wpath), framework="pt") as f:
        W = {}
        for k in f.keys():
            t = f.get_tensor(k)
            if t.dtype != torch.float32:
                raise BundleError(f"{k}: dtype {t.dtype}, bundles hold f32 only")
            W[k] = t
    _unet_check(manifest, W)
    _e3cnn_check(manifest, W)
    return manifest, W


def load_torch_models(path) -> tuple[UNet, E3CNN]:
    """Rebuild the eager PyTorch/e3nn models from a bundle's torch_state.safetensors."""
    path = Path(path)
    with safe_open(str(path / TORCH_STATE), framework="pt") as f:
        cfgs = json.loads(f.metadata()["configs"])
    st = load_file(str(path / TORCH_STATE))
    unet = UNet(UNetConfig(**cfgs["unet"]))
    e3 = E3CNN(E3CNNConfig(**cfgs["e3cnn"]))
    unet.load_state_dict({k[5:]: v for k, v in st.items() if k.startswith("unet/")})
    e3.load_state_dict({k[6:]: v for k, v in st.items() if k.startswith("e3cnn/")})
    return unet.eval(), e3.eval()
