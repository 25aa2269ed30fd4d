"""Training augmentations of the method (see the method facts, "Augmentation").

Written here on plain torch rather than TorchIO: every transform works on a
single ``[X, Y, Z]`` tensor in index space with an explicit generator, so a
sample is reproducible from (seed, step), and the spin-history band needs the
head geometry that TorchIO transforms do not see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .data import uniform


@dataclass
class IntensityAug:
    """Ranges of the intensity augmentations (defaults: the E3CNN's)."""

    log_gamma: tuple[float, float] = (-2.0, 0.1)
    noise_sigma: tuple[float, float] = (0.0, 0.03)
    bias_coefficient: float = 0.5
    bias_order: int = 3
    p_bias: float = 0.8
    p_gamma: float = 0.5
    p_noise: float = 0.8

    @staticmethod
    def unet() -> IntensityAug:
        return IntensityAug(log_gamma=(-0.8, 0.0))


def gamma(vol: torch.Tensor, g: float) -> torch.Tensor:
    """``v^γ`` on a [0, 1] volume."""
    return vol.clamp_min(0.0).pow(g)


def gaussian_noise(vol: torch.Tensor, sigma: float, gen: torch.Generator) -> torch.Tensor:
    return vol + sigma * torch.randn(vol.shape, generator=gen, dtype=vol.dtype)


def bias_field(shape, order: int, max_coefficient: float, gen: torch.Generator) -> torch.Tensor:
    """``exp(Σ c_ijk x^i y^j z^k)``, ``i + j + k ≤ order``, coordinates in [−1, 1],
    coefficients uniform in ``[−max, max]`` (a smooth multiplicative field, as
    TorchIO's RandomBiasField)."""
    axes = [torch.linspace(-1.0, 1.0, n, dtype=torch.float32) for n in shape]
    x, y, z = torch.meshgrid(*axes, indexing="ij")
    log_field = torch.zeros(shape, dtype=torch.float32)
    for i in range(order + 1):
        for j in range(order + 1 - i):
            for k in range(order + 1 - i - j):
                c = uniform(gen, -max_coefficient, max_coefficient)
                log_field += c * x**i * y**j * z**k
    return torch.exp(log_field)


def spin_history(vol: torch.Tensor, centre_idx: torch.Tensor, normal: torch.Tensor, sigma_vox: float,
                 alpha: float) -> torch.Tensor:
    """``f(x)·(1 − α·exp(−((x − c)·n)² / 2σ²))``: the saturated band a previous
    slice leaves (index space; σ in voxels)."""
    axes = [torch.arange(n, dtype=torch.float32) for n in vol.shape]
    x, y, z = torch.meshgrid(*axes, indexing="ij")
    c = centre_idx.to(torch.float32)
    n = normal.to(torch.float32)
    d = (x - c[0]) * n[0] + (y - c[1]) * n[1] + (z - c[2]) * n[2]
    return vol * (1.0 - alpha * torch.exp(-(d * d) / (2.0 * sigma_vox**2)))


def band_factor(points: torch.Tensor, centre_idx: torch.Tensor, normal: torch.Tensor, sigma_vox: float,
                alpha: float) -> torch.Tensor:
    """The same band's multiplicative factor at arbitrary index-space ``points`` ``[..., 3]``."""
    d = (points - centre_idx.to(points.dtype)) @ normal.to(points.dtype)
    return 1.0 - alpha * torch.exp(-(d * d) / (2.0 * sigma_vox**2))


def random_unit_vector(gen: torch.Generator) -> torch.Tensor:
    v = torch.randn(3, generator=gen, dtype=torch.float64)
    return v / v.norm().clamp_min(1e-12)


def apply_intensity(vol: torch.Tensor, aug: IntensityAug, gen: torch.Generator) -> torch.Tensor:
    """Bias, gamma, noise on a [0, 1] volume (the caller min-max rescales after)."""
    if uniform(gen, 0, 1) < aug.p_bias:
        vol = vol * bias_field(vol.shape, aug.bias_order, aug.bias_coefficient, gen)
        hi = vol.max()
        if hi > 0:
            vol = vol / hi
    if uniform(gen, 0, 1) < aug.p_gamma:
        vol = gamma(vol, math.exp(uniform(gen, *aug.log_gamma)))
    if uniform(gen, 0, 1) < aug.p_noise:
        vol = gaussian_noise(vol, uniform(gen, *aug.noise_sigma), gen)
    return vol
