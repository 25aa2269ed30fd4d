"""E(3)-equivariant CNN for head rotation (e3nn 0.6).

Structure (BUNDLE.md section 5 has the exact math and value names):

    level n: [pool] -> conv -> norm -> gate -> conv -> norm -> gate
    out.conv (to 1x1e+2x1o) -> output heads (pseudovector by norm-max,
    vectors by the mean of their unit-normalised values)

Conventions, pinned by ``tests/test_equivariance.py``:

* tensors are ``[B, C, X, Y, Z]``; channels follow the irreps string in the
  written order, each block mul-major (copy u, component m at off + u*(2l+1) + m);
* the lattice offsets are built with ``meshgrid(indexing="ij")`` so their first
  coordinate runs along X; hence the l=1 component k lies along tensor axis 2+k
  and, under an orthogonal lattice map R, a 1o output transforms by R and the
  1e output by det(R) R.

Kernels: in eager mode (the e3nn way) every forward rebuilds each kernel
from the learned radial weights through ``tp.right``; ``cache_kernels()``
builds them once (and folds the self-connection into the centre tap), which is
what an inference engine does.
"""

from __future__ import annotations

import contextlib
from collections import OrderedDict
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from e3nn import o3
from e3nn.math import soft_one_hot_linspace
from e3nn.nn import BatchNorm, Gate
from torch import nn

OUTPUT_IRREPS = "1x1e+2x1o"
# The "no pseudovector" ablation: e_x regressed as a vector (training only; not exportable).
ABLATION_VECTOR_IRREPS = "3x1o"
HEAD_NAMES = ("e_x", "e_y", "e_z")
UNIT_EPS = 1e-12
NORM_EPS = 1e-5


def hidden_irreps(mult0e: int, mult0o: int, mult1e: int, mult1o: int, mult2e: int, mult2o: int) -> str:
    return f"{mult0e}x0e+{mult0o}x0o+{mult1e}x1e+{mult1o}x1o+{mult2e}x2e+{mult2o}x2o"


@dataclass
class E3CNNConfig:
    input_grid: list[int] = field(default_factory=lambda: [64, 64, 64])
    hidden: list[str] = field(default_factory=list)
    irreps_in: str = "1x0e"
    irreps_out: str = OUTPUT_IRREPS
    lmax: int = 4
    kernel_size: int = 5  # = filter diameter in pixels of the level
    num_radial_basis: int = 5
    norm_eps: float = NORM_EPS

    def __post_init__(self):
        self.input_grid = list(self.input_grid)
        self.hidden = [str(o3.Irreps(h)) for h in self.hidden]
        if not self.hidden:
            raise ValueError("at least one level")
        div = 2 ** (self.levels - 1)
        if any(s % div for s in self.input_grid):
            raise ValueError(f"input grid {self.input_grid} must be divisible by {div}")
        if self.kernel_size % 2 != 1:
            raise ValueError("odd kernel size")
        for h in self.hidden:
            ls = [ir.l for _, ir in o3.Irreps(h)]
            if ls != sorted(ls):
                raise ValueError(f"hidden irreps {h} must be ordered by l (scalars first)")

    @property
    def levels(self) -> int:
        return len(self.hidden)

    @staticmethod
    def scaled(grid: int, levels: int, base: tuple[int, ...]) -> E3CNNConfig:
        hidden = [hidden_irreps(*[b * 2**n for b in base]) for n in range(levels)]
        return E3CNNConfig(input_grid=[grid] * 3, hidden=hidden)

    @staticmethod
    def paper() -> E3CNNConfig:
        """64^3, 5 levels, (8,8,4,4,2,2) * 2^n."""
        return E3CNNConfig.scaled(64, 5, (8, 8, 4, 4, 2, 2))

    @staticmethod
    def light() -> E3CNNConfig:
        """32^3, 4 levels, half the paper multiplicities."""
        return E3CNNConfig.scaled(32, 4, (4, 4, 2, 2, 1, 1))

    @staticmethod
    def tiny() -> E3CNNConfig:
        """Golden-fixture size: 12^3, 2 levels, every irrep type, e/o multiplicities
        deliberately unequal so a swapped block shows up."""
        return E3CNNConfig(
            input_grid=[12, 12, 12],
            hidden=["2x0e+1x0o+1x1e+1x1o+1x2e+1x2o", "3x0e+2x0o+2x1e+1x1o+1x2e+1x2o"],
        )

    def to_dict(self) -> dict:
        return asdict(self)


def make_gate(hidden: str) -> Gate:
    """Gate whose output is exactly ``hidden``: 0e -> ReLU, 0o -> tanh, and one
    sigmoid-activated 0e gate per l>0 irrep copy (all e3nn-normalised)."""
    H = o3.Irreps(hidden)
    scalars = o3.Irreps([(m, ir) for m, ir in H if ir.l == 0])
    gated = o3.Irreps([(m, ir) for m, ir in H if ir.l > 0])
    acts = []
    for _, ir in scalars:
        acts.append(torch.relu if ir.p == 1 else torch.tanh)
    gate = Gate(scalars, acts, f"{gated.num_irreps}x0e", [torch.sigmoid], gated)
    if gate.irreps_out.simplify() != H.simplify():
        raise ValueError(f"gate output {gate.irreps_out} != hidden {H}")
    return gate


class VoxelConv(nn.Module):
    """e3nn voxel convolution: equivariant kernel (TP of the input irreps with
    spherical harmonics of the lattice offsets, weights from a radial basis)
    + an equivariant self-connection (o3.Linear)."""

    def __init__(self, irreps_in, irreps_out, lmax: int = 4, kernel_size: int = 5, num_radial_basis: int = 5):
        super().__init__()
        self.irreps_in = o3.Irreps(irreps_in)
        self.irreps_out = o3.Irreps(irreps_out)
        self.irreps_sh = o3.Irreps.spherical_harmonics(lmax)  # 0e+1o+2e+3o+4e (parity -1 convention)
        self.kernel_size = kernel_size
        self.padding = kernel_size // 2
        self.radius = kernel_size / 2  # diameter = kernel_size pixels

        self.sc = o3.Linear(self.irreps_in, self.irreps_out)

        s = self.padding
        r1 = torch.arange(-s, s + 1.0)
        lattice = torch.stack(torch.meshgrid(r1, r1, r1, indexing="ij"), dim=-1)  # [x, y, z, 3]; coord 0 along X
        self.register_buffer("lattice", lattice, persistent=False)
        emb = soft_one_hot_linspace(
            lattice.norm(dim=-1), start=0.0, end=self.radius, number=num_radial_basis,
            basis="smooth_finite", cutoff=False,
        )
        self.register_buffer("emb", emb, persistent=False)  # [x, y, z, num_radial_basis]
        sh = o3.spherical_harmonics(self.irreps_sh, lattice, normalize=True, normalization="component")
        self.register_buffer("sh", sh, persistent=False)  # [x, y, z, sh_dim]

        self.tp = o3.FullyConnectedTensorProduct(
            self.irreps_in, self.irreps_sh, self.irreps_out,
            shared_weights=False, compile_left_right=False, compile_right=True,
        )
        self.weight = nn.Parameter(torch.randn(num_radial_basis, self.tp.weight_numel))
        self._cached: torch.Tensor | None = None

    @property
    def num_lattice_points(self) -> int:
        return self.kernel_size**3

    def kernel(self) -> torch.Tensor:
        """Dense kernel ``[C_out, C_in, k, k, k]`` (tap [a,b,c] <-> offset (a-s, b-s, c-s)).

        In training mode (float32) it is assembled from a basis probed once
        (:meth:`fast_kernel`), several times cheaper than e3nn's ``tp.right``
        forward and backward; otherwise e3nn builds it (exports, goldens)."""
        if self.training and self.weight.dtype == torch.float32:
            return self.fast_kernel()
        return self.e3nn_kernel()

    def e3nn_kernel(self) -> torch.Tensor:
        w = self.emb.to(self.weight.dtype) @ self.weight / self.num_lattice_points  # [x, y, z, weight_numel]
        k = self.tp.right(self.sh.to(self.weight.dtype), w)  # [x, y, z, C_in, C_out]
        return k.permute(4, 3, 0, 1, 2).contiguous()

    # The kernel is linear in ``weight``: for instruction i (input block j_in,
    # harmonic l, output block j_out) and copies (v in, u out), its
    # [d_out, d_in, k, k, k] sub-block is Σ_r weight[r, off_i + v·mul_out + u]
    # · B_i[r], with B_i independent of (u, v). B_i is read off e3nn itself
    # (a one-hot weight per instruction), so no Clebsch-Gordan code is
    # repeated here; ``tests/test_training.py`` checks the assembly against
    # ``e3nn_kernel`` for random weights.
    @torch.no_grad()
    def _probe_basis(self):
        k = self.kernel_size
        sh = self.sh.to(torch.float32)
        emb = self.emb.to(torch.float32).reshape(-1, self.emb.shape[-1])  # [k³, R]
        in_slices, out_slices = self.irreps_in.slices(), self.irreps_out.slices()
        plan, offset = [], 0
        for ins in self.tp.instructions:
            mul_in, mul_sh, mul_out = ins.path_shape
            if mul_sh != 1 or ins.connection_mode != "uvw":
                raise ValueError(f"unexpected instruction {ins}")
            d_in = self.irreps_in[ins.i_in1].ir.dim
            d_out = self.irreps_out[ins.i_out].ir.dim
            onehot = torch.zeros(self.tp.weight_numel)
            onehot[offset] = 1.0  # copy v = 0 in, u = 0 out
            unit = self.tp.right(sh, onehot.expand(*sh.shape[:3], -1))  # [x, y, z, C_in, C_out]
            i0, o0 = in_slices[ins.i_in1].start, out_slices[ins.i_out].start
            blk = unit[..., i0:i0 + d_in, o0:o0 + d_out].reshape(k**3, d_in, d_out)
            # B[r, m_out, m_in, δ] = emb_r(δ) / k³ · blk[δ, m_in, m_out]
            basis = torch.einsum("dr,dnm->rmnd", emb, blk) / self.num_lattice_points
            plan.append((offset, mul_in, mul_out, d_in, d_out, in_slices[ins.i_in1], out_slices[ins.i_out],
                         basis.reshape(emb.shape[1], d_out * d_in * k**3).contiguous()))
            offset += mul_in * mul_out
        if offset != self.tp.weight_numel:
            raise ValueError(f"instruction weights {offset} != weight_numel {self.tp.weight_numel}")
        return plan

    def fast_kernel(self) -> torch.Tensor:
        if getattr(self, "_basis_plan", None) is None:
            self._basis_plan = self._probe_basis()
        k = self.kernel_size
        blocks: dict[tuple[int, int], torch.Tensor] = {}
        for off, mul_in, mul_out, d_in, d_out, si, so, basis in self._basis_plan:
            w = self.weight[:, off:off + mul_in * mul_out]  # [R, v·u]
            blk = (w.T @ basis).reshape(mul_in, mul_out, d_out, d_in, k, k, k)
            blk = blk.permute(1, 2, 0, 3, 4, 5, 6).reshape(mul_out * d_out, mul_in * d_in, k, k, k)
            key = (so.start, si.start)
            blocks[key] = blocks[key] + blk if key in blocks else blk
        # assembled by concatenation: in-place slice writes would make autograd
        # copy the whole kernel gradient once per instruction
        rows = []
        for so in self.irreps_out.slices():
            cols = [blocks.get((so.start, si.start)) for si in self.irreps_in.slices()]
            cols = [c if c is not None else self.weight.new_zeros(so.stop - so.start, si.stop - si.start, k, k, k)
                    for c, si in zip(cols, self.irreps_in.slices(), strict=True)]
            rows.append(torch.cat(cols, dim=1))
        return torch.cat(rows, dim=0)

    def self_connection_matrix(self) -> torch.Tensor:
        """Dense self-connection ``[C_out, C_in]``: ``y = S @ x`` per voxel."""
        eye = torch.eye(self.irreps_in.dim, dtype=self.weight.dtype, device=self.weight.device)
        return self.sc(eye).T.contiguous()

    def nonzero_blocks(self) -> list[list[int]]:
        """Block pairs [j_in, j_out] that the TP or the self-connection can connect."""
        pairs = {(ins.i_in1, ins.i_out) for ins in self.tp.instructions}
        pairs |= {(ins.i_in, ins.i_out) for ins in self.sc.instructions}
        return [list(p) for p in sorted(pairs)]

    @torch.no_grad()
    def cache(self) -> None:
        k = self.kernel()
        s = self.padding
        k[:, :, s, s, s] += self.self_connection_matrix()
        self._cached = k

    def uncache(self) -> None:
        self._cached = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self._cached is not None:
            return F.conv3d(x, self._cached.to(x.dtype), padding=self.padding)
        sc = self.sc(x.transpose(1, 4)).transpose(1, 4)
        return sc + F.conv3d(x, self.kernel(), padding=self.padding)


def _irrep_blocks(irreps: o3.Irreps):
    """(offset, mul, l, p) for every block in written order."""
    off = 0
    for mul, ir in irreps:
        yield off, mul, ir.l, ir.p
        off += mul * ir.dim


def equivariant_max_pool(x: torch.Tensor, irreps, size: int = 2) -> torch.Tensor:
    """Equivariant max-pool on ``[B, C, X, Y, Z]``.

    0e copies by value; 0o and l>0 copies by their squared norm, the whole
    irrep copied from the winning voxel (first maximum in window order
    (dx, dy, dz) row-major). 0o is pooled by |value| because max-by-value does
    not commute with the reflection sign of a pseudoscalar.
    """
    irreps = o3.Irreps(irreps)
    B, C, X, Y, Z = x.shape
    if C != irreps.dim:
        raise ValueError(f"{C} channels for irreps {irreps} (dim {irreps.dim})")
    if X % size or Y % size or Z % size:
        raise ValueError(f"pool {size} needs sizes divisible by it, got {(X, Y, Z)}")
    s = size
    # [B, C, X/s, s, Y/s, s, Z/s, s] -> [B, C, X/s, Y/s, Z/s, s^3] (window index dx*s*s + dy*s + dz)
    w = x.reshape(B, C, X // s, s, Y // s, s, Z // s, s).permute(0, 1, 2, 4, 6, 3, 5, 7)
    w = w.reshape(B, C, X // s, Y // s, Z // s, s**3)
    out = []
    for off, mul, l, p in _irrep_blocks(irreps):
        d = 2 * l + 1
        blk = w[:, off : off + mul * d]
        if l == 0 and p == 1:
            out.append(blk.max(dim=-1).values)
            continue
        blk = blk.reshape(B, mul, d, X // s, Y // s, Z // s, s**3)
        n2 = blk.pow(2).sum(dim=2)  # [B, mul, x, y, z, win]
        idx = n2.argmax(dim=-1, keepdim=True)  # first maximum
        idx = idx.unsqueeze(2).expand(B, mul, d, X // s, Y // s, Z // s, 1)
        out.append(torch.gather(blk, -1, idx).squeeze(-1).reshape(B, mul * d, X // s, Y // s, Z // s))
    return torch.cat(out, dim=1)


def output_heads(field: torch.Tensor, eps: float = UNIT_EPS) -> torch.Tensor:
    """``[B, 9, X, Y, Z]`` (1x1e+2x1o) -> ``[B, 3, 3]`` rows (e_x, e_y, e_z).

    e_x (pseudovector): the value at the first voxel (row-major) of maximal norm.
    e_y, e_z (vectors): mean over voxels of v / max(|v|, eps).
    """
    B, C = field.shape[:2]
    if C != 9:
        raise ValueError(f"output field must have 9 channels, got {C}")
    f = field.reshape(B, 3, 3, -1)  # [B, head, comp, voxel]
    ex = f[:, 0]
    idx = ex.pow(2).sum(1).argmax(dim=-1)  # [B]
    ex = ex[torch.arange(B), :, idx]  # [B, 3]
    vs = f[:, 1:]
    vs = (vs / vs.norm(dim=2, keepdim=True).clamp_min(eps)).mean(dim=-1)  # [B, 2, 3]
    return torch.cat([ex[:, None], vs], dim=1)


def rotation_from_vectors(v: torch.Tensor) -> torch.Tensor:
    """``[..., 3(rows e_x,e_y,e_z), 3]`` -> rotation ``[..., 3, 3]`` with columns
    the head axes: SVD orthonormalisation, e_x sign chosen so det = +1."""
    cols = (v / v.norm(dim=-1, keepdim=True).clamp_min(UNIT_EPS)).transpose(-1, -2)
    U, _, Vh = torch.linalg.svd(cols)
    R = U @ Vh
    neg = torch.linalg.det(R) < 0
    R = R.clone()
    R[..., :, 0] = torch.where(neg[..., None], -R[..., :, 0], R[..., :, 0])
    return R


class Block(nn.Module):
    def __init__(self, irreps_in: str, hidden: str, cfg: E3CNNConfig):
        super().__init__()
        self.gate1 = make_gate(hidden)
        self.gate2 = make_gate(hidden)
        g = self.gate1.irreps_in
        kw = dict(lmax=cfg.lmax, kernel_size=cfg.kernel_size, num_radial_basis=cfg.num_radial_basis)
        self.conv1 = VoxelConv(irreps_in, g, **kw)
        self.norm1 = BatchNorm(g, instance=True, eps=cfg.norm_eps)
        self.conv2 = VoxelConv(hidden, g, **kw)
        self.norm2 = BatchNorm(g, instance=True, eps=cfg.norm_eps)
        self.hidden = o3.Irreps(hidden)

    def forward(self, x, values=None, prefix=""):
        for i, (conv, norm, gate) in enumerate(
            [(self.conv1, self.norm1, self.gate1), (self.conv2, self.norm2, self.gate2)], start=1
        ):
            x = conv(x)
            h = x.permute(0, 2, 3, 4, 1)  # channels last for e3nn's norm and gate
            n = norm(h)
            g = gate(n)
            x = g.permute(0, 4, 1, 2, 3).contiguous()
            if values is not None:
                values[f"{prefix}.conv{i}"] = h.permute(0, 4, 1, 2, 3)
                values[f"{prefix}.norm{i}"] = n.permute(0, 4, 1, 2, 3)
                values[f"{prefix}.gate{i}"] = x
        return x


class E3CNN(nn.Module):
    def __init__(self, config: E3CNNConfig):
        super().__init__()
        self.config = config
        blocks = []
        irr = config.irreps_in
        for h in config.hidden:
            blocks.append(Block(irr, h, config))
            irr = h
        self.blocks = nn.ModuleList(blocks)
        self.out = VoxelConv(
            irr, config.irreps_out, lmax=config.lmax, kernel_size=config.kernel_size,
            num_radial_basis=config.num_radial_basis,
        )
        if o3.Irreps(config.irreps_out) not in (o3.Irreps(OUTPUT_IRREPS), o3.Irreps(ABLATION_VECTOR_IRREPS)):
            raise ValueError(f"output irreps must be {OUTPUT_IRREPS} (or {ABLATION_VECTOR_IRREPS} for the ablation)")

    def convs(self):
        for b in self.blocks:
            yield b.conv1
            yield b.conv2
        yield self.out

    def _run(self, x, v=None):
        for n, blk in enumerate(self.blocks):
            if n > 0:
                x = equivariant_max_pool(x, self.blocks[n - 1].hidden)
                if v is not None:
                    v[f"l{n}.pool"] = x
            x = blk(x, v, f"l{n}")
        field = self.out(x)
        vec = output_heads(field)
        if v is not None:
            v["out.conv"] = field
            v["vectors"] = vec
        return vec

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, 1, X, Y, Z]`` -> pooled vectors ``[B, 3, 3]`` (rows e_x, e_y, e_z)."""
        return self._run(x)

    def forward_values(self, x: torch.Tensor) -> OrderedDict[str, torch.Tensor]:
        v: OrderedDict[str, torch.Tensor] = OrderedDict()
        v["input"] = x
        self._run(x, v)
        return v

    # ---- cached-kernel inference mode -------------------------------------
    @torch.no_grad()
    def cache_kernels(self) -> None:
        """Build every conv kernel once (self-connection folded into the centre
        tap); forwards then skip the tensor-product kernel construction."""
        for c in self.convs():
            c.cache()

    def clear_kernel_cache(self) -> None:
        for c in self.convs():
            c.uncache()

    @contextlib.contextmanager
    def cached_kernels(self):
        self.cache_kernels()
        try:
            yield self
        finally:
            self.clear_kernel_cache()

    def train(self, mode: bool = True):
        if mode:
            self.clear_kernel_cache()  # a cache would go stale under training
        return super().train(mode)


def act_constants() -> dict[str, float]:
    """e3nn's normalize2mom constants for the activations used by the gates."""
    g = make_gate("1x0e+1x0o+1x1e")
    c = {}
    for name, a in zip(("relu", "tanh"), g.act_scalars.acts, strict=True):
        c[name] = 1.0 if a._is_id else float(a.cst)
    a = g.act_gates.acts[0]
    c["sigmoid"] = 1.0 if a._is_id else float(a.cst)
    return c
