"""Reference interpreter of a model bundle, written from BUNDLE.md alone.

Plain ``torch`` tensor ops only (``conv3d`` for the convolutions); no e3nn and
no code from ``unet.py`` / ``e3cnn.py``. The tests run it on exported bundles
against the e3nn models: that proves both the dense export and the spec's
formulas. It is also the "same weights as Rust" PyTorch path in the bench.
Compact (version-2) e3conv kernels are assembled here from the bundle's
radial weights, instructions and basis tensors (BUNDLE.md 5.5), in float64,
then rounded once to f32 like the Rust loader does.
"""

from __future__ import annotations

import copy
import re
from collections import OrderedDict

import torch
import torch.nn.functional as F

_IRREP = re.compile(r"^\s*(\d+)\s*x\s*(\d+)\s*([eo])\s*$")


def parse_irreps(s: str) -> list[tuple[int, int, int]]:
    """"2x0e+1x1o" -> [(mul, l, parity)], parity +1 for e, -1 for o."""
    out = []
    for part in s.split("+"):
        part = part.strip()
        if not part:
            continue
        m = _IRREP.match(part if "x" in part else "1x" + part)
        if not m:
            raise ValueError(f"bad irrep {part!r} in {s!r}")
        out.append((int(m.group(1)), int(m.group(2)), 1 if m.group(3) == "e" else -1))
    return out


def irreps_dim(s: str) -> int:
    return sum(m * (2 * l + 1) for m, l, _ in parse_irreps(s))


# ------------------------------------------------------------------ U-Net ops

def _upsample_axis(x: torch.Tensor, axis: int) -> torch.Tensor:
    n = x.shape[axis]
    t = torch.arange(2 * n, dtype=torch.float64)
    s = ((t + 0.5) / 2 - 0.5).clamp_min(0.0)
    i0 = s.floor().long()
    i1 = (i0 + 1).clamp_max(n - 1)
    lam = (s - i0).to(x.dtype)
    shape = [1] * x.ndim
    shape[axis] = 2 * n
    lam = lam.reshape(shape)
    return x.index_select(axis, i0) * (1 - lam) + x.index_select(axis, i1) * lam


def upsample2(x: torch.Tensor) -> torch.Tensor:
    for ax in (2, 3, 4):
        x = _upsample_axis(x, ax)
    return x


def maxpool2(x: torch.Tensor) -> torch.Tensor:
    B, C, X, Y, Z = x.shape
    return x.reshape(B, C, X // 2, 2, Y // 2, 2, Z // 2, 2).amax(dim=(3, 5, 7))


def run_unet(manifest: dict, W: dict, x: torch.Tensor) -> OrderedDict[str, torch.Tensor]:
    dt = x.dtype
    w = lambda name: W[name].to(dt)  # noqa: E731
    v: OrderedDict[str, torch.Tensor] = OrderedDict(input=x)
    for op in manifest["unet"]["ops"]:
        t = op["type"]
        a = v[op["inputs"][0]]
        if t == "conv3d":
            b = w(op["bias"]) if op.get("bias") else None
            y = F.conv3d(a, w(op["weight"]), b, padding=op["padding"])
        elif t == "elu":
            y = torch.where(a > 0, a, op["alpha"] * torch.expm1(a))
        elif t == "channel_affine":
            y = a * w(op["scale"])[None, :, None, None, None] + w(op["shift"])[None, :, None, None, None]
        elif t == "maxpool":
            assert op["size"] == 2
            y = maxpool2(a)
        elif t == "upsample":
            assert op["scale"] == 2 and op["mode"] == "trilinear" and op["align_corners"] is False
            y = upsample2(a)
        elif t == "concat":
            y = torch.cat([v[i] for i in op["inputs"]], dim=1)
        elif t == "softmax":
            e = torch.exp(a - a.amax(dim=1, keepdim=True))
            y = e / e.sum(dim=1, keepdim=True)
        else:
            raise ValueError(f"unknown op {t}")
        v[op["output"]] = y
    return v


# ------------------------------------------------------------------ E3CNN ops

def assemble_kernel(op: dict, W: dict) -> torch.Tensor:
    """Dense ``[C_out, C_in, k, k, k]`` float64 kernel of a compact e3conv op
    (BUNDLE.md 5.5): for each instruction (i_in, l_sh, i_out, path_weight)
    with its ``mul_in x mul_out`` slice of the radial weights,

        rho[u, w, t] = sum_r Wr[r, off + u*mul_out + w] * E[r, t]
        K[out_off + w*d_out + m_out, in_off + u*d_in + m_in, t]
            += path_weight * rho[u, w, t] * A_(l_in, l_sh, l_out)[m_out, m_in, t]
    """
    ir_in, ir_out = parse_irreps(op["irreps_in"]), parse_irreps(op["irreps_out"])
    off_in = [sum(m * (2 * l + 1) for m, l, _ in ir_in[:j]) for j in range(len(ir_in))]
    off_out = [sum(m * (2 * l + 1) for m, l, _ in ir_out[:j]) for j in range(len(ir_out))]
    k = op["kernel_size"]
    Wr = W[op["radial_weights"]].to(torch.float64)  # [R, weight_numel]
    E = W["e3cnn.basis.radial"].to(torch.float64)   # [R, k, k, k]
    K = torch.zeros(irreps_dim(op["irreps_out"]), irreps_dim(op["irreps_in"]), k, k, k, dtype=torch.float64)
    woff = 0
    for ins in op["instructions"]:
        mi, li, _ = ir_in[ins["i_in"]]
        mo, lo, _ = ir_out[ins["i_out"]]
        di, do = 2 * li + 1, 2 * lo + 1
        A = W[f"e3cnn.basis.angular.{li}.{ins['l_sh']}.{lo}"].to(torch.float64)  # [d_out, d_in, k, k, k]
        w = Wr[:, woff : woff + mi * mo].reshape(-1, mi, mo)
        woff += mi * mo
        rho = torch.einsum("ruw,rabc->uwabc", w, E)
        blk = ins["path_weight"] * torch.einsum("uwabc,oiabc->wouiabc", rho, A)
        so, si = off_out[ins["i_out"]], off_in[ins["i_in"]]
        K[so : so + mo * do, si : si + mi * di] += blk.reshape(mo * do, mi * di, k, k, k)
    if woff != Wr.shape[1]:
        raise ValueError(f"{op['output']}: instructions use {woff} radial weights, tensor has {Wr.shape[1]}")
    return K


def dense_kernel_name(op: dict) -> str:
    return f"e3cnn.{op['output']}.kernel"


def with_dense_kernels(manifest: dict, W: dict) -> tuple[dict, dict]:
    """A copy of (manifest, W) where every compact e3conv names a dense f32
    kernel (assembled in float64, rounded once), as in version 1."""
    m = copy.deepcopy(manifest)
    W2 = dict(W)
    for op in m["e3cnn"]["ops"]:
        if op["type"] == "e3conv" and "kernel" not in op:
            name = dense_kernel_name(op)
            if name in W2:
                raise ValueError(f"{name} already exists")
            W2[name] = assemble_kernel(op, W).to(torch.float32)
            op["kernel"] = name
    return m, W2


def e3conv(x, K, S, padding):
    y = F.conv3d(x, K, padding=padding)
    return y + torch.einsum("oi,bixyz->boxyz", S, x)


def e3norm(x, irreps, weight, bias, eps):
    B, C = x.shape[:2]
    flat = x.reshape(B, C, -1)
    out = torch.empty_like(flat)
    off = iw = ib = 0
    for mul, l, p in parse_irreps(irreps):
        d = 2 * l + 1
        for u in range(mul):
            f = flat[:, off + u * d : off + (u + 1) * d]  # [B, d, N]
            if l == 0 and p == 1:
                f = f - f.mean(dim=2, keepdim=True)
            var = f.pow(2).mean(dim=(1, 2), keepdim=True)  # mean over components and voxels
            y = f * (weight[iw] / torch.sqrt(var + eps))
            if l == 0 and p == 1:
                y = y + bias[ib]
                ib += 1
            iw += 1
            out[:, off + u * d : off + (u + 1) * d] = y
        off += mul * d
    assert off == C
    return out.reshape(x.shape)


def gate(x, op, consts):
    acts = {
        "relu": lambda t: consts["relu"] * torch.clamp_min(t, 0.0),
        "tanh": lambda t: consts["tanh"] * torch.tanh(t),
    }
    sig = lambda t: consts["sigmoid"] / (1 + torch.exp(-t))  # noqa: E731
    B, _, X, Y, Z = x.shape
    y = x.new_zeros(B, irreps_dim(op["irreps_out"]), X, Y, Z)
    filled = torch.zeros(y.shape[1], dtype=torch.bool)
    for s in op["segments"]:
        if s["kind"] == "scalar":
            i, o, n = s["in_start"], s["out_start"], s["count"]
            y[:, o : o + n] = acts[s["act"]](x[:, i : i + n])
            filled[o : o + n] = True
        elif s["kind"] == "gated":
            d = 2 * s["l"] + 1
            i, o, g = s["in_start"], s["out_start"], s["gate_start"]
            for u in range(s["mul"]):
                y[:, o + u * d : o + (u + 1) * d] = x[:, i + u * d : i + (u + 1) * d] * sig(x[:, g + u : g + u + 1])
            filled[o : o + s["mul"] * d] = True
        else:
            raise ValueError(s["kind"])
    assert bool(filled.all()), "gate segments do not cover the output"
    return y


def e3pool(x, irreps):
    """Running best over the 8 window offsets in row-major order; strict '>'
    keeps the first maximum."""
    B, C, X, Y, Z = x.shape
    views = [x[:, :, dx::2, dy::2, dz::2] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
    out = []
    off = 0
    for mul, l, p in parse_irreps(irreps):
        d = 2 * l + 1
        for u in range(mul):
            sl = slice(off + u * d, off + (u + 1) * d)
            if l == 0 and p == 1:
                best = views[0][:, sl]
                for vv in views[1:]:
                    best = torch.maximum(best, vv[:, sl])
            else:
                best = views[0][:, sl]
                bn = best.pow(2).sum(1, keepdim=True)
                for vv in views[1:]:
                    cand = vv[:, sl]
                    cn = cand.pow(2).sum(1, keepdim=True)
                    take = cn > bn
                    best = torch.where(take, cand, best)
                    bn = torch.where(take, cn, bn)
            out.append(best)
        off += mul * d
    return torch.cat(out, dim=1)


def heads(x, op):
    B = x.shape[0]
    eps = op["eps"]
    rows = []
    for r, h in enumerate(op["heads"]):
        v = x[:, 3 * r : 3 * r + 3].reshape(B, 3, -1)  # [B, 3, N], voxels row-major
        if h["pool"] == "norm_max":
            n2 = v.pow(2).sum(1)
            rows.append(torch.stack([v[b, :, int(n2[b].argmax())] for b in range(B)]))
        elif h["pool"] == "mean_unit":
            nrm = torch.sqrt(v.pow(2).sum(1, keepdim=True))
            rows.append((v / torch.clamp_min(nrm, eps)).mean(-1))
        else:
            raise ValueError(h["pool"])
    return torch.stack(rows, dim=1)


def run_e3cnn(manifest: dict, W: dict, x: torch.Tensor) -> OrderedDict[str, torch.Tensor]:
    if any(op["type"] == "e3conv" and "kernel" not in op for op in manifest["e3cnn"]["ops"]):
        manifest, W = with_dense_kernels(manifest, W)  # per call: for speed, convert once beforehand
    e = manifest["e3cnn"]
    dt = x.dtype
    w = lambda name: W[name].to(dt)  # noqa: E731
    v: OrderedDict[str, torch.Tensor] = OrderedDict(input=x)
    for op in e["ops"]:
        t = op["type"]
        a = v[op["inputs"][0]]
        if t == "e3conv":
            y = e3conv(a, w(op["kernel"]), w(op["self_connection"]), op["padding"])
        elif t == "e3norm":
            assert op["normalization"] == "component" and op["reduce"] == "mean"
            y = e3norm(a, op["irreps"], w(op["weight"]), w(op["bias"]), op["eps"])
        elif t == "gate":
            y = gate(a, op, e["act_constants"])
        elif t == "e3pool":
            assert op["size"] == 2
            y = e3pool(a, op["irreps"])
        elif t == "output_heads":
            y = heads(a, op)
        else:
            raise ValueError(f"unknown op {t}")
        v[op["output"]] = y
    return v


def rotation(vectors: torch.Tensor) -> torch.Tensor:
    """svd_pseudovector_sign (BUNDLE.md 5.4), float64 numpy-free version."""
    M = (vectors / vectors.norm(dim=-1, keepdim=True)).transpose(-1, -2)
    U, _, Vh = torch.linalg.svd(M)
    R = U @ Vh
    if R.ndim == 2:
        R = R[None]
    R = R.clone()
    for b in range(R.shape[0]):
        if torch.linalg.det(R[b]) < 0:
            R[b, :, 0] = -R[b, :, 0]
    return R if vectors.ndim == 3 else R[0]
