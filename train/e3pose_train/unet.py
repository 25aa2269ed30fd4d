"""Segmentation 3D U-Net (background / brain / eyes).

Architecture (see BUNDLE.md section 4 for the exact math and value names):

* encoder level n: conv3x3x3(pad 1) -> ELU -> conv3x3x3(pad 1) -> ELU -> BatchNorm3d,
  preceded (n > 0) by a 2x max-pool;
* decoder level n (L-2 .. 0): trilinear x2 upsample (``align_corners=False``)
  of the level below, concatenation ``[skip, upsampled]`` along channels
  (skip first), then the same block shape as the encoder;
* head: 1x1x1 conv to ``classes`` logits (with bias); softmax at inference.

Tensors are ``[B, C, X, Y, Z]``.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

CLASSES = ("background", "brain", "eyes")
UPSAMPLE_ALIGN_CORNERS = False
SKIP_CONCAT_ORDER = ("skip", "upsampled")
BN_EPS = 1e-5


@dataclass
class UNetConfig:
    levels: int = 4
    features: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    in_channels: int = 1
    classes: int = 3
    input_grid: list[int] = field(default_factory=lambda: [128, 128, 128])

    def __post_init__(self):
        self.features = list(self.features)
        self.input_grid = list(self.input_grid)
        if len(self.features) != self.levels:
            raise ValueError(f"features {self.features} must have one entry per level ({self.levels})")
        div = 2 ** (self.levels - 1)
        if any(s % div for s in self.input_grid):
            raise ValueError(f"input grid {self.input_grid} must be divisible by {div}")

    @staticmethod
    def paper(grid: int = 128) -> UNetConfig:
        return UNetConfig(levels=4, features=[16, 32, 64, 128], input_grid=[grid] * 3)

    @staticmethod
    def light(grid: int = 128) -> UNetConfig:
        return UNetConfig(levels=4, features=[8, 16, 32, 64], input_grid=[grid] * 3)

    @staticmethod
    def tiny(grid: int = 16) -> UNetConfig:
        return UNetConfig(levels=2, features=[4, 8], input_grid=[grid] * 3)

    def to_dict(self) -> dict:
        return asdict(self)


class ConvBlock(nn.Module):
    """conv3 -> ELU -> conv3 -> ELU -> BatchNorm (BN at the end of the block)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv1 = nn.Conv3d(c_in, c_out, 3, padding=1)
        self.conv2 = nn.Conv3d(c_out, c_out, 3, padding=1)
        self.bn = nn.BatchNorm3d(c_out, eps=BN_EPS)

    def forward(self, x, values=None, prefix=""):
        x = self.conv1(x)
        if values is not None:
            values[prefix + ".conv1"] = x
        x = F.elu(x)
        if values is not None:
            values[prefix + ".elu1"] = x
        x = self.conv2(x)
        if values is not None:
            values[prefix + ".conv2"] = x
        x = F.elu(x)
        if values is not None:
            values[prefix + ".elu2"] = x
        x = self.bn(x)
        if values is not None:
            values[prefix] = x
        return x


class UNet(nn.Module):
    def __init__(self, config: UNetConfig):
        super().__init__()
        self.config = config
        f = config.features
        L = config.levels
        self.enc = nn.ModuleList(
            [ConvBlock(config.in_channels if n == 0 else f[n - 1], f[n]) for n in range(L)]
        )
        # dec[n] is decoder level n (n = 0 .. L-2); it receives f[n] skip + f[n+1] upsampled.
        self.dec = nn.ModuleList([ConvBlock(f[n] + f[n + 1], f[n]) for n in range(L - 1)])
        self.head = nn.Conv3d(f[0], config.classes, 1)

    def forward_values(self, x: torch.Tensor) -> OrderedDict[str, torch.Tensor]:
        """All named intermediate values (names as in BUNDLE.md section 4.2)."""
        v: OrderedDict[str, torch.Tensor] = OrderedDict()
        v["input"] = x
        self._run(x, v)
        return v

    def _run(self, x, v=None):
        L = self.config.levels
        skips = []
        h = x
        for n in range(L):
            if n > 0:
                h = F.max_pool3d(h, 2)
                if v is not None:
                    v[f"enc{n}.pool"] = h
            h = self.enc[n](h, v, f"enc{n}")
            skips.append(h)
        for n in range(L - 2, -1, -1):
            h = F.interpolate(h, scale_factor=2, mode="trilinear", align_corners=UPSAMPLE_ALIGN_CORNERS)
            if v is not None:
                v[f"dec{n}.up"] = h
            h = torch.cat([skips[n], h], dim=1)  # [skip, upsampled]
            if v is not None:
                v[f"dec{n}.cat"] = h
            h = self.dec[n](h, v, f"dec{n}")
        logits = self.head(h)
        if v is not None:
            v["logits"] = logits
            v["probs"] = torch.softmax(logits, dim=1)
        return logits

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, classes, X, Y, Z]``."""
        return self._run(x)

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Class posteriors (softmax over channels)."""
        return torch.softmax(self._run(x), dim=1)


@torch.no_grad()
def randomize_batchnorm(model: nn.Module, generator: torch.Generator) -> None:
    """Give every BatchNorm non-trivial affine parameters and running stats
    (for fixtures: an identity BN would not test the export)."""
    for m in model.modules():
        if isinstance(m, nn.BatchNorm3d):
            c = m.num_features
            m.weight.copy_(0.5 + torch.rand(c, generator=generator))
            m.bias.copy_(0.1 * torch.randn(c, generator=generator))
            m.running_mean.copy_(0.2 * torch.randn(c, generator=generator))
            m.running_var.copy_(0.5 + 1.5 * torch.rand(c, generator=generator))


class _StopForward(Exception):
    """Raised by a calibration hook once the layer it measures has its input:
    the rest of the forward pass would be wasted work."""


def batchnorm_layers_in_forward_order(model: UNet) -> list[nn.BatchNorm3d]:
    """The BatchNorm layers in the order a forward pass reaches them (the
    decoder runs from the deepest level up, which ``modules()`` does not)."""
    order: list[nn.BatchNorm3d] = []
    hooks = [m.register_forward_pre_hook(lambda m, _inp: order.append(m))
             for m in model.modules() if isinstance(m, nn.BatchNorm3d)]
    was_training = model.training
    smallest = [2 ** (model.config.levels - 1)] * len(model.config.input_grid)  # one voxel at the deepest level
    try:
        with torch.no_grad():
            model.eval()(torch.zeros(1, model.config.in_channels, *smallest))
    finally:
        for h in hooks:
            h.remove()
        model.train(was_training)
    return order


@torch.no_grad()
def recalibrate_batchnorm(model: UNet, views: list[torch.Tensor]) -> None:
    """Set each BatchNorm's running mean and variance to the exact per-channel
    statistics of its input over ``views`` (``[X, Y, Z]`` inputs in [0, 1]).

    Training normalises each batch (two patches) by its own statistics, and
    the running averages kept on the way are an exponential mean of the last
    few dozen small batches, not of the full views the pipeline segments.
    Layers are calibrated one at a time in forward order, with those before
    already calibrated and in eval mode, so every layer's statistics are of
    the activations it receives at inference. The model is left in eval mode.
    """
    if not views:
        raise ValueError("BatchNorm calibration needs at least one view")
    model.eval()
    for bn in batchnorm_layers_in_forward_order(model):
        acc = {"n": 0, "sum": None, "sumsq": None}

        def measure(_m, inp, acc=acc):
            x = inp[0].double()
            dims = [0] + list(range(2, x.dim()))
            s, ss = x.sum(dims), (x * x).sum(dims)
            acc["n"] += x.numel() // x.shape[1]
            acc["sum"] = s if acc["sum"] is None else acc["sum"] + s
            acc["sumsq"] = ss if acc["sumsq"] is None else acc["sumsq"] + ss
            raise _StopForward

        hook = bn.register_forward_pre_hook(measure)
        try:
            for v in views:
                try:
                    model(v[None, None].float())
                except _StopForward:
                    pass
        finally:
            hook.remove()
        n = acc["n"]
        mean = acc["sum"] / n
        var = (acc["sumsq"] / n - mean * mean).clamp_min(0.0) * (n / max(n - 1, 1))
        bn.running_mean.copy_(mean.to(bn.running_mean.dtype))
        bn.running_var.copy_(var.to(bn.running_var.dtype))
        bn.num_batches_tracked.fill_(len(views))
