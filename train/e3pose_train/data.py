"""Training data: the dataset layout, and the geometry the pipeline applies.

A dataset directory (the layout ``e3pose-sim dataset`` writes, and the one the
E(3)-Pose reference implementation reads, so users can bring their own data):

    images/<frame_id>.nii.gz    intensity volume (any float/int type)
    labels/<frame_id>.nii.gz    0 background, 1 brain, 2 eyes
    poses.csv / train.csv / val.csv / test.csv
        frame_id, rot_x, rot_y, rot_z (degrees), ... , voxel_mm, kind, ...

``rot_*`` are extrinsic x-y-z Euler angles of ``M = Rz·Ry·Rx``, the rotation
from the stored array's voxel axes to the head frame: the columns of ``M`` are
e_x, e_y, e_z along the array's index axes (i, j, k). Only ``frame_id`` and
``rot_*`` are required; ``ga_weeks``, ``voxel_mm`` and ``kind`` are used for
reporting when present.

Everything here works in *index space* of the stored array (isotropic voxels
are required, as an MRI navigator's are), which is why the world affine's
handedness never matters: a direction in index space is the same physical
direction whatever RAS/LPS convention the file uses.

The resampling rules mirror ``e3pose_core`` exactly (``Grid::centred``,
``trilinear`` with 0 outside, ``gaussian_smooth_voxels`` with a clamped
``ceil(3σ)`` kernel, ``resample_antialiased``'s σ = √(t² − s²)/2.355), so a
crop made here is the crop the Rust pipeline makes.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import nibabel as nib
import numpy as np
import torch
import torch.nn.functional as F

FWHM = 2.355
BRAIN, EYES = 1, 2


class DatasetError(ValueError):
    """A dataset that cannot be read, with the file and the reason."""


def rotation_from_euler_xyz_deg(angles) -> np.ndarray:
    """``M = Rz(c)·Ry(b)·Rx(a)`` (extrinsic x, then y, then z)."""
    a, b, c = (math.radians(float(v)) for v in angles)
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass
class Sample:
    frame_id: str
    image: torch.Tensor  # [X, Y, Z] float32, as stored
    labels: torch.Tensor  # [X, Y, Z] uint8
    spacing_mm: float
    axes: torch.Tensor  # [3, 3] float64, columns e_x, e_y, e_z in index space
    ga_weeks: float
    kind: str
    voxel_mm: float
    # derived once at load: the image min-max rescaled, the brain voxels, and
    # the brain's centre of mass and bounding-box extent (voxels)
    image01: torch.Tensor | None = None
    brain_voxels: torch.Tensor | None = None
    brain_com: torch.Tensor | None = None
    brain_extent: torch.Tensor | None = None


def read_rows(csv_path: Path) -> list[dict]:
    try:
        with open(csv_path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise DatasetError(f"{csv_path}: {e}") from e
    need = {"frame_id", "rot_x", "rot_y", "rot_z"}
    if rows and not need <= set(rows[0]):
        raise DatasetError(f"{csv_path}: needs columns {sorted(need)}, has {sorted(rows[0])}")
    return rows


def load_sample(root: Path, row: dict) -> Sample:
    fid = row["frame_id"]
    paths = [root / "images" / f"{fid}.nii.gz", root / "labels" / f"{fid}.nii.gz"]
    try:
        img = nib.load(str(paths[0]))
        lab = nib.load(str(paths[1]))
    except Exception as e:  # nibabel raises many types for bad files
        raise DatasetError(f"{fid}: cannot read image/labels: {e}") from e
    zooms = [float(z) for z in img.header.get_zooms()[:3]]
    if max(zooms) - min(zooms) > 1e-3 * max(zooms):
        raise DatasetError(f"{fid}: voxels must be isotropic, got {zooms} mm")
    image = np.asarray(img.dataobj, dtype=np.float32)
    labels = np.asarray(lab.dataobj).astype(np.uint8)
    if image.ndim != 3 or labels.shape != image.shape:
        raise DatasetError(f"{fid}: image {image.shape} and labels {labels.shape} must be the same 3D shape")
    if not np.isfinite(image).all():
        raise DatasetError(f"{fid}: image has non-finite values")
    try:
        m = rotation_from_euler_xyz_deg([row["rot_x"], row["rot_y"], row["rot_z"]])
    except ValueError as e:
        raise DatasetError(f"{fid}: bad rotation angles: {e}") from e
    sample = Sample(
        frame_id=fid,
        image=torch.from_numpy(np.ascontiguousarray(image)),
        labels=torch.from_numpy(np.ascontiguousarray(labels)),
        spacing_mm=zooms[0],
        axes=torch.from_numpy(m),
        ga_weeks=float(row.get("ga_weeks") or "nan"),
        kind=row.get("kind") or "unknown",
        voxel_mm=float(row.get("voxel_mm") or zooms[0]),
    )
    sample.image01 = minmax(sample.image)
    sample.brain_voxels = torch.nonzero(sample.labels == BRAIN)
    if sample.brain_voxels.shape[0] == 0:
        raise DatasetError(f"{fid}: the label volume has no brain (label {BRAIN})")
    sample.brain_com = sample.brain_voxels.to(torch.float64).mean(0)
    sample.brain_extent = (sample.brain_voxels.max(0).values - sample.brain_voxels.min(0).values + 1).to(torch.float64)
    return sample


def load_split(root, split: str, limit: int | None = None, progress=None) -> list[Sample]:
    """Reads ``<split>.csv`` (or ``poses.csv`` for ``all``) and every volume it names."""
    root = Path(root)
    rows = read_rows(root / ("poses.csv" if split == "all" else f"{split}.csv"))
    if limit is not None:
        rows = rows[:limit]
    out = []
    for row in rows:
        out.append(load_sample(root, row))
        if progress is not None:
            progress(1)
    return out


# ---- geometry that mirrors e3pose_core ------------------------------------

def gaussian_smooth(vol: torch.Tensor, sigma_vox: float) -> torch.Tensor:
    """Separable Gaussian along every axis, edge samples clamped (``gaussian_smooth_voxels``)."""
    if sigma_vox < 0.05:
        return vol
    radius = int(math.ceil(3.0 * sigma_vox))
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    taps = torch.exp(-(x * x) / (2 * sigma_vox * sigma_vox))
    taps = (taps / taps.sum()).to(vol.dtype).reshape(1, 1, -1)
    out = vol
    for axis in range(3):
        moved = out.movedim(axis, -1)
        shape = moved.shape
        lanes = moved.reshape(-1, 1, shape[-1])
        lanes = torch.nn.functional.pad(lanes, (radius, radius), mode="replicate")
        out = F.conv1d(lanes, taps).reshape(shape).movedim(-1, axis)
    return out.contiguous()


def antialias_sigma(target_mm: float, source_mm: float) -> float:
    """σ in source voxels that takes resolution ``source_mm`` to ``target_mm``."""
    return math.sqrt(max(target_mm**2 - source_mm**2, 0.0)) / FWHM / source_mm


# Points this far (voxels) outside the hull of voxel centres still read the
# edge: NIfTI affines are float32, so an exact grid stepped across a stored
# 5.9999998 mm spacing lands its outermost slices a hair outside.
EDGE_TOLERANCE = 1e-3


def sample_trilinear(vol: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Trilinear at fractional index ``points`` ``[..., 3]``, 0 outside ``[0, n-1]``
    (give or take ``EDGE_TOLERANCE``, where a point takes the edge value, as
    ``e3pose_core::resample::trilinear`` does)."""
    nx, ny, nz = vol.shape
    size = torch.tensor([nx, ny, nz], dtype=torch.float64)
    p = points.to(torch.float64)
    inside = ((p >= -EDGE_TOLERANCE) & (p <= size - 1 + EDGE_TOLERANCE)).all(-1)
    p = torch.minimum(p.clamp_min(0.0), size - 1)
    norm = 2.0 * p / (size - 1).clamp_min(1) - 1.0
    grid = norm.flip(-1).to(vol.dtype)  # grid_sample wants (z, y, x) ↔ (W, H, D)
    shape = points.shape[:-1]
    out = F.grid_sample(vol[None, None], grid.reshape(1, 1, 1, -1, 3), mode="bilinear",
                        padding_mode="zeros", align_corners=True)
    out = out.reshape(shape)
    return torch.where(inside, out, torch.zeros((), dtype=out.dtype))


def sample_nearest(vol: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    idx = points.round().long()
    n = torch.tensor(vol.shape)
    inside = ((idx >= 0) & (idx < n)).all(-1)
    idx = torch.minimum(idx.clamp_min(0), n - 1)
    out = vol[idx[..., 0], idx[..., 1], idx[..., 2]]
    return torch.where(inside, out, torch.zeros((), dtype=out.dtype))


def centred_points(n: int, centre_idx: torch.Tensor, step_vox: float,
                   rotation: torch.Tensor | None = None) -> torch.Tensor:
    """Index-space points of an ``n³`` grid of step ``step_vox`` (source voxels)
    centred at ``centre_idx``, its axes the columns of ``rotation`` (identity:
    aligned with the source, as ``Grid::centred`` with the source's direction)."""
    a = (torch.arange(n, dtype=torch.float64) - (n - 1) / 2.0) * step_vox
    offs = torch.stack(torch.meshgrid(a, a, a, indexing="ij"), dim=-1)  # [n, n, n, 3]
    if rotation is not None:
        offs = offs @ rotation.T.to(torch.float64)
    return offs + centre_idx.to(torch.float64)


def minmax(vol: torch.Tensor) -> torch.Tensor:
    lo, hi = vol.min(), vol.max()
    if not torch.isfinite(hi - lo) or hi <= lo:
        return torch.zeros_like(vol)
    return ((vol - lo) / (hi - lo)).clamp(0.0, 1.0)


def brain_stats(labels: torch.Tensor):
    """(centre of mass, bounding-box extent in voxels) of the brain label, or None."""
    idx = torch.nonzero(labels == BRAIN)
    if idx.shape[0] == 0:
        return None
    com = idx.to(torch.float64).mean(0)
    extent = (idx.max(0).values - idx.min(0).values + 1).to(torch.float64)
    return com, extent


def random_rotation(gen: torch.Generator) -> torch.Tensor:
    """Uniform on SO(3) (normalised Gaussian quaternion)."""
    q = torch.randn(4, generator=gen, dtype=torch.float64)
    q = q / q.norm()
    w, x, y, z = q
    return torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ], dtype=torch.float64)


def uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=gen, dtype=torch.float64))
