"""Cross-check an `e3pose-sim dataset` export from Python (nibabel + SciPy).

For every row of poses.csv: rebuild the head rotation in RAS world from the
Euler columns (scipy `from_euler("xyz")`, M = D^T R, so R = D M with D the
voxel-axis directions of the NIfTI affine), re-derive the head frame from the
exported label map with the E(3)-Pose annotation rule, and compare; check that
t_vox is the brain centre of mass of the labels and maps to t_lps (LPS -> RAS).

    python check_dataset.py OUT_DIR
"""

import csv
import sys

import nibabel as nib
import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation


def head_frame(brain_com, left, right):
    ex = (right - left) / np.linalg.norm(right - left)
    v = (left + right) / 2 - brain_com
    u = v - ex * (v @ ex)
    u /= np.linalg.norm(u)
    a = np.radians(25.0)
    ey = u * np.cos(a) + np.cross(ex, u) * np.sin(a)
    return np.stack([ex, ey, np.cross(ex, ey)], 1)


def main(out):
    worst = 0.0
    for r in csv.DictReader(open(f"{out}/poses.csv")):
        lab = nib.load(f"{out}/labels/{r['frame_id']}.nii.gz")
        labels = np.asarray(lab.dataobj).round().astype(int)
        aff = lab.affine
        d = aff[:3, :3] / np.linalg.norm(aff[:3, :3], axis=0)
        m = Rotation.from_euler("xyz", [float(r[k]) for k in ("rot_x", "rot_y", "rot_z")], degrees=True).as_matrix()
        r_world = d @ m
        world = lambda v: aff[:3, :3] @ v + aff[:3, 3]
        brain = np.argwhere(labels == 1).mean(0)
        t_vox = np.array([float(r[k]) for k in ("t_vox_i", "t_vox_j", "t_vox_k")])
        t_ras = np.array([float(r[k]) for k in ("t_lps_x", "t_lps_y", "t_lps_z")]) * [-1, -1, 1]
        comp, n = ndimage.label(labels == 2)
        msg = f"{r['frame_id']} {r['kind']:9s} {float(r['voxel_mm']):.1f} mm: |CoM - t_vox| {np.linalg.norm(brain - t_vox):.3f} vox, |t_vox - t_lps| {np.linalg.norm(world(t_vox) - t_ras):.4f} mm"
        if n < 2:
            print(msg + ", eyes not separable")
            continue
        sizes = ndimage.sum(np.ones_like(comp), comp, range(1, n + 1))
        eyes = [world(np.argwhere(comp == k).mean(0)) for k in np.argsort(sizes)[::-1][:2] + 1]
        c = world(brain)
        err = min(
            np.degrees(np.arccos(np.clip((np.trace(head_frame(c, a, b) @ r_world.T) - 1) / 2, -1, 1)))
            for a, b in (eyes, eyes[::-1])
        )
        worst = max(worst, err)
        print(msg + f", labels vs rot_*: {err:.2f} deg")
    print(f"worst rotation disagreement {worst:.2f} deg")


if __name__ == "__main__":
    main(sys.argv[1])
