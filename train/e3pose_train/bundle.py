"""Export / load the e3pose model bundle (spec: train/BUNDLE.md, versions 1 and 2).

A bundle is a directory with ``manifest.json`` and ``weights.safetensors``
(little-endian). Version 2 (written by default) stores each E3CNN conv
compactly (BUNDLE.md section 5.5): the learned radial weights, the e3nn
tensor-product instruction list with its path weights, and a few shared
float64 basis tensors (radial embedding and CG-contracted spherical
harmonics of the lattice offsets), from which a loader assembles the dense
kernel. Version 1 (``format_version=1``) stores the dense kernels
``[C_out, C_in, k, k, k]`` f32. Either way the engine needs no
Clebsch-Gordan or spherical-harmonics code.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import subprocess
from collections import OrderedDict
from pathlib import Path

import torch
from e3nn import o3
from e3nn.math import soft_one_hot_linspace
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from . import __version__
from .e3cnn import E3CNN, E3CNNConfig, HEAD_NAMES, OUTPUT_IRREPS, UNIT_EPS, act_constants
from .unet import BN_EPS, CLASSES, SKIP_CONCAT_ORDER, UNet, UNetConfig, UPSAMPLE_ALIGN_CORNERS

FORMAT = "e3pose-bundle"
VERSION = 2                 # what the exporter writes by default
READABLE_VERSIONS = (1, 2)  # what load_bundle accepts
MANIFEST = "manifest.json"
WEIGHTS = "weights.safetensors"
TORCH_STATE = "torch_state.safetensors"
BASIS_PREFIX = "e3cnn.basis."
RADIAL_BASIS = BASIS_PREFIX + "radial"
KERNEL_ENCODING = "e3nn_radial_tp"


class BundleError(ValueError):
    """A bundle that must be refused."""


def default_preprocessing(unet_cfg: UNetConfig, e3_cfg: E3CNNConfig, *, unet_grid=None,
                          unet_spacing_mm: float = 3.0) -> dict:
    """Pipeline parameters (BUNDLE.md section 3). ``unet_grid`` (default: the
    U-Net config's input grid) is the grid the navigator is resampled to, at
    ``unet_spacing_mm`` isotropic spacing, and the grid the U-Net runs on."""
    grid = list(unet_cfg.input_grid if unet_grid is None else unet_grid)
    return {
        "unet_grid": grid,
        "unet_spacing_mm": float(unet_spacing_mm),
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
        commit = subprocess.run(["git", "-C", path, "rev-parse", "HEAD"],
                                capture_output=True, text=True, check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", path, "status", "--porcelain"],
                                    capture_output=True, text=True, check=True).stdout.strip())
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


@contextlib.contextmanager
def _default_dtype(dtype):
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


def angular_basis_name(l_in: int, l_sh: int, l_out: int) -> str:
    return f"{BASIS_PREFIX}angular.{l_in}.{l_sh}.{l_out}"


def lattice_offsets(kernel_size: int) -> torch.Tensor:
    """``[k, k, k, 3]`` float64 offsets, tap [a,b,c] <-> (a-s, b-s, c-s) (as VoxelConv)."""
    s = kernel_size // 2
    r1 = torch.arange(-s, s + 1, dtype=torch.float64)
    return torch.stack(torch.meshgrid(r1, r1, r1, indexing="ij"), dim=-1)


def radial_basis(kernel_size: int, num_radial_basis: int) -> torch.Tensor:
    """``[R, k, k, k]`` float64: e3nn's radial embedding of |delta| divided by
    the number of taps k^3 (VoxelConv's ``emb / num_lattice_points``)."""
    with _default_dtype(torch.float64):  # e3nn's basis constants follow the default dtype
        lat = lattice_offsets(kernel_size)
        emb = soft_one_hot_linspace(lat.norm(dim=-1), start=0.0, end=kernel_size / 2, number=num_radial_basis,
                                    basis="smooth_finite", cutoff=False)
    return (emb / kernel_size**3).permute(3, 0, 1, 2).contiguous()


def angular_basis(l_in: int, l_sh: int, l_out: int, kernel_size: int) -> torch.Tensor:
    """``[2 l_out + 1, 2 l_in + 1, k, k, k]`` float64:
    ``A[m_out, m_in, delta] = sum_j C[m_in, j, m_out] Y_{l_sh, j}(delta)`` with
    e3nn's Wigner-3j ``C`` and its component-normalised real spherical
    harmonics of the normalised offset (``Y(0) = (1, 0, ...)``). Depends only
    on the degrees: parity enters through the selection rule alone."""
    with _default_dtype(torch.float64):
        lat = lattice_offsets(kernel_size)
        sh = o3.spherical_harmonics(l_sh, lat, normalize=True, normalization="component")  # [k,k,k,2l_sh+1]
        C = o3.wigner_3j(l_in, l_sh, l_out, dtype=torch.float64)  # [2l_in+1, 2l_sh+1, 2l_out+1]
    return torch.einsum("ijo,abcj->oiabc", C, sh).contiguous()


def compact_encoding(conv) -> tuple[torch.Tensor, list[dict]]:
    """(radial weights ``[R, weight_numel]``, instruction list) of a VoxelConv:
    the learned parameters as they are, and e3nn's tensor-product
    instructions with their normalised path weights (BUNDLE.md 5.5)."""
    tp = conv.tp
    sh = o3.Irreps(tp.irreps_in2)
    if [(m, ir.l, ir.p) for m, ir in sh] != [(1, l, (-1) ** l) for l in range(len(sh))]:
        raise AssertionError(f"spherical-harmonics irreps {sh} are not 1x0e+1x1o+1x2e+...")
    instructions = []
    for ins in tp.instructions:
        if ins.connection_mode != "uvw" or not ins.has_weight:
            raise AssertionError(f"unsupported tensor-product instruction {ins}")
        instructions.append({"i_in": ins.i_in1, "l_sh": sh[ins.i_in2].ir.l, "i_out": ins.i_out,
                             "path_weight": float(ins.path_weight)})
    return conv.weight.detach(), instructions


def _e3cnn_ops_and_weights(e3: E3CNN, *, compact: bool = True):
    """E3CNN section and tensors. ``compact``: version-2 e3conv encoding
    (section 5.5) plus the shared basis tensors (float64); else dense kernels
    (section 5.2, versions 1 and 2)."""
    cfg = e3.config
    # kernels from float64 parameters, rounded once to f32 at the end
    e3d = clone_e3cnn(e3, torch.float64)
    ops, W = [], OrderedDict()
    triples: set[tuple[int, int, int]] = set()

    def conv_op(name: str, conv, inp: str):
        with torch.no_grad():
            S = conv.self_connection_matrix()
        sn = f"e3cnn.{name}.self_connection"
        op = {"type": "e3conv", "inputs": [inp], "output": name}
        instructions = None
        if compact:
            rw, instructions = compact_encoding(conv)
            rn = f"e3cnn.{name}.radial_weights"
            W[rn] = _t(rw)
            op.update({"kernel_encoding": KERNEL_ENCODING, "radial_weights": rn})
            for ins in instructions:
                triples.add((conv.irreps_in[ins["i_in"]].ir.l, ins["l_sh"], conv.irreps_out[ins["i_out"]].ir.l))
        else:
            kn = f"e3cnn.{name}.kernel"
            with torch.no_grad():
                W[kn] = _t(conv.kernel())
            op["kernel"] = kn
        W[sn] = _t(S)
        op.update({"self_connection": sn, "kernel_size": conv.kernel_size, "padding": conv.padding,
                   "irreps_in": str(conv.irreps_in), "irreps_out": str(conv.irreps_out),
                   "nonzero_blocks": conv.nonzero_blocks()})
        if instructions is not None:
            op["instructions"] = instructions
        ops.append(op)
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
    if compact:
        # float64, so that the assembled kernel is the float64 e3nn kernel up to
        # summation order before its single rounding to f32
        W[RADIAL_BASIS] = radial_basis(cfg.kernel_size, cfg.num_radial_basis)
        for t in sorted(triples):
            W[angular_basis_name(*t)] = angular_basis(*t, cfg.kernel_size)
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
                  date: str | None = None, git: tuple[str, bool] | None = None,
                  unet_grid=None, unet_spacing_mm: float = 3.0, format_version: int = VERSION,
                  rotation_rule: str = "svd_pseudovector_sign") -> Path:
    """Write a bundle directory; returns its path.

    ``unet_grid`` (default: ``unet.config.input_grid``) is the grid the U-Net
    runs on (it is fully convolutional), written both as
    ``preprocessing.unet_grid`` and ``unet.input_grid``; ``unet_spacing_mm``
    the isotropic spacing of that grid. ``format_version`` 2 (default) writes
    compact E3CNN kernels, 1 dense ones."""
    if format_version not in READABLE_VERSIONS:
        raise ValueError(f"format_version must be one of {READABLE_VERSIONS}, got {format_version!r}")
    unet = unet.eval()
    e3cnn = e3cnn.eval()
    grid = [int(g) for g in (unet.config.input_grid if unet_grid is None else unet_grid)]
    div = 2 ** (unet.config.levels - 1)
    if len(grid) != 3 or any(g <= 0 or g % div for g in grid):
        raise ValueError(f"unet_grid {grid} must be three positive sizes divisible by {div}")
    if not (math.isfinite(unet_spacing_mm) and unet_spacing_mm > 0):
        raise ValueError(f"unet_spacing_mm must be positive, got {unet_spacing_mm}")
    usec, uw = _unet_ops_and_weights(unet)
    usec["input_grid"] = grid
    if rotation_rule not in ROTATION_RULES:
        raise ValueError(f"rotation_rule must be one of {sorted(ROTATION_RULES)}, got {rotation_rule!r}")
    esec, ew = _e3cnn_ops_and_weights(e3cnn, compact=format_version >= 2)
    esec["output_convention"]["rotation"] = rotation_rule
    weights = OrderedDict(list(uw.items()) + list(ew.items()))
    commit, dirty = git if git is not None else git_info()
    prep = default_preprocessing(unet.config, e3cnn.config, unet_grid=grid, unet_spacing_mm=unet_spacing_mm)
    if preprocessing:
        prep.update(preprocessing)
    if list(prep["unet_grid"]) != grid or list(prep["e3cnn_input"]) != list(esec["input_grid"]):
        raise ValueError(f"preprocessing grids {prep['unet_grid']} / {prep['e3cnn_input']} differ from the "
                         f"networks' {grid} / {esec['input_grid']} (pass unet_grid= instead)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest = {
        "format": FORMAT,
        "version": format_version,
        "model_id": model_id,
        "weights": WEIGHTS,
        "dtype": "f32",
        "provenance": {
            "data": data,
            "git_commit": commit,
            "git_dirty": dirty,
            "date": date or _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
            "exporter": f"e3pose_train {__version__}, torch {torch.__version__.split('+')[0]}, "
                        f"e3nn {__import__('e3nn').__version__}",
            "metrics": metrics,
            "training": training,
        },
        "preprocessing": prep,
        "unet": usec,
        "e3cnn": esec,
    }
    save_file(dict(weights), str(out / WEIGHTS), metadata={"format": f"{FORMAT}/{format_version}"})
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

def _e3conv_encoding(op: dict, version: int) -> str:
    """'dense' or 'compact'; refuses an op with both, neither, or compact in version 1."""
    has_k, has_r = "kernel" in op, "radial_weights" in op
    if has_k == has_r:
        raise BundleError(f"e3conv {op.get('output')!r}: needs exactly one of 'kernel' (dense) and "
                          f"'radial_weights' (compact), has {'both' if has_k else 'neither'}")
    if has_k:
        return "dense"
    if version < 2:
        raise BundleError(f"e3conv {op.get('output')!r}: the compact encoding needs bundle version 2")
    if op.get("kernel_encoding") != KERNEL_ENCODING:
        raise BundleError(f"e3conv {op.get('output')!r}: kernel_encoding {op.get('kernel_encoding')!r} "
                          f"is not {KERNEL_ENCODING!r}")
    return "compact"


def check_instructions(op: dict, sh_lmax: int) -> int:
    """Validates a compact e3conv's instruction list (BUNDLE.md 5.5); returns weight_numel."""
    name = op.get("output")
    ir_in, ir_out = o3.Irreps(op["irreps_in"]), o3.Irreps(op["irreps_out"])
    instructions = op.get("instructions")
    if not isinstance(instructions, list) or not instructions:
        raise BundleError(f"e3conv {name!r}: 'instructions' must be a non-empty list")
    seen = set()
    numel = 0
    for n, ins in enumerate(instructions):
        try:
            i, l_sh, o, pw = ins["i_in"], ins["l_sh"], ins["i_out"], ins["path_weight"]
        except (TypeError, KeyError) as err:
            raise BundleError(f"e3conv {name!r} instruction {n}: missing {err}") from err
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (i, l_sh, o)):
            raise BundleError(f"e3conv {name!r} instruction {n}: i_in, l_sh, i_out must be integers")
        if not 0 <= i < len(ir_in) or not 0 <= o < len(ir_out):
            raise BundleError(f"e3conv {name!r} instruction {n}: block index out of range "
                              f"(i_in {i} of {len(ir_in)} irreps_in blocks, "
                              f"i_out {o} of {len(ir_out)} irreps_out blocks)")
        if not 0 <= l_sh <= sh_lmax:
            raise BundleError(f"e3conv {name!r} instruction {n}: l_sh {l_sh} outside 0..{sh_lmax}")
        (mi, a), (mo, c) = ir_in[i], ir_out[o]
        if not abs(a.l - c.l) <= l_sh <= a.l + c.l:
            raise BundleError(f"e3conv {name!r} instruction {n}: {a} x Y{l_sh} -> {c} violates the triangle rule")
        if a.p * (-1) ** l_sh != c.p:
            raise BundleError(f"e3conv {name!r} instruction {n}: {a} x Y{l_sh} -> {c} violates parity")
        if not isinstance(pw, (int, float)) or isinstance(pw, bool) or not math.isfinite(pw):
            raise BundleError(f"e3conv {name!r} instruction {n}: path_weight {pw!r} is not a finite number")
        if (i, l_sh, o) in seen:
            raise BundleError(f"e3conv {name!r} instruction {n}: duplicate of ({i}, {l_sh}, {o})")
        seen.add((i, l_sh, o))
        nz = op.get("nonzero_blocks")
        if nz is not None and [i, o] not in nz:
            raise BundleError(f"e3conv {name!r} instruction {n}: block pair [{i}, {o}] not in nonzero_blocks")
        numel += mi * mo
    return numel


def expected_shapes(manifest: dict) -> dict[str, tuple[int, ...]]:
    """E3CNN tensor name -> shape implied by the ops' irreps (BUNDLE.md 5.2, 5.5).
    (U-Net shapes are checked by chaining channel counts in ``_unet_check``.)"""
    shapes: dict[str, tuple[int, ...]] = {}
    e = manifest["e3cnn"]
    version = manifest.get("version", 1)
    for op in e["ops"]:
        t = op["type"]
        if t == "e3conv":
            ir_in, ir_out, k = o3.Irreps(op["irreps_in"]), o3.Irreps(op["irreps_out"]), op["kernel_size"]
            if _e3conv_encoding(op, version) == "dense":
                shapes[op["kernel"]] = (ir_out.dim, ir_in.dim, k, k, k)
            else:
                if k != e["kernel_size"]:
                    raise BundleError(f"e3conv {op['output']!r}: kernel_size {k} differs from the basis' "
                                      f"{e['kernel_size']}")
                numel = check_instructions(op, e["sh_lmax"])
                R = e.get("num_radial_basis")
                if not isinstance(R, int) or isinstance(R, bool) or R <= 0:
                    raise BundleError(f"e3cnn.num_radial_basis {R!r} must be a positive integer")
                shapes[op["radial_weights"]] = (R, numel)
                shapes[RADIAL_BASIS] = (R, k, k, k)
                for ins in op["instructions"]:
                    li, lo = ir_in[ins["i_in"]].ir.l, ir_out[ins["i_out"]].ir.l
                    shapes[angular_basis_name(li, ins["l_sh"], lo)] = (2 * lo + 1, 2 * li + 1, k, k, k)
            shapes[op["self_connection"]] = (ir_out.dim, ir_in.dim)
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


# How the three output rows become a rotation (BUNDLE.md 5.4); the names of
# e3pose_core::RotationRule, and the rule of evaluate.py / train_e3cnn.py
# each stands for.
ROTATION_RULES = {"svd_pseudovector_sign": "svd", "svd_cross_vectors": "cross"}
MANIFEST_RULE_NAMES = {short: name for name, short in ROTATION_RULES.items()}


def rotation_rule_of(manifest: dict) -> str:
    """The bundle's rotation rule as evaluate.py names it ("svd" or "cross")."""
    conv = manifest["e3cnn"].get("output_convention", {})
    if not isinstance(conv, dict):
        raise BundleError(f"e3cnn.output_convention must be an object, got {conv!r}")
    name = conv.get("rotation", "svd_pseudovector_sign")
    if not isinstance(name, str) or name not in ROTATION_RULES:
        raise BundleError(f"unknown rotation rule {name!r} (known: {', '.join(sorted(ROTATION_RULES))})")
    return ROTATION_RULES[name]


def read_manifest(path: Path, fmt: str, versions, noun: str) -> dict:
    """``path/manifest.json``, its format and version checked before anything
    else (``noun`` names the kind of directory in the messages)."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise BundleError(f"{path / MANIFEST}: {err}") from err
    if manifest.get("format") != fmt:
        raise BundleError(f"not an e3pose {noun} (format={manifest.get('format')!r})")
    if manifest.get("version") not in versions:
        raise BundleError(f"{noun} version {manifest.get('version')!r} unsupported "
                          f"(this reader: {', '.join(map(str, versions))})")
    return manifest


def load_bundle(path) -> tuple[dict, dict[str, torch.Tensor]]:
    """Read and validate a bundle; returns (manifest, weights). Raises BundleError."""
    path = Path(path)
    manifest = read_manifest(path, FORMAT, READABLE_VERSIONS, "bundle")
    version = manifest["version"]
    try:
        expected_shapes(manifest)  # structure (e3conv encodings, instructions) before reading tensors
    except (KeyError, TypeError, ValueError) as err:
        if isinstance(err, BundleError):
            raise
        raise BundleError(f"malformed e3cnn section: {err!r}") from err
    wpath = path / manifest.get("weights", WEIGHTS)
    with safe_open(str(wpath), framework="pt") as f:
        W = {}
        for k in f.keys():
            t = f.get_tensor(k)
            # version 2: the shared kernel basis is float64, everything else f32
            want = torch.float64 if version >= 2 and k.startswith(BASIS_PREFIX) else torch.float32
            if t.dtype != want:
                raise BundleError(f"{k}: dtype {t.dtype}, expected {want}")
            W[k] = t
    _unet_check(manifest, W)
    _e3cnn_check(manifest, W)
    rotation_rule_of(manifest)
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
