"""The shipped model's Rust poses agree with the Python evaluation's, on every
navigator of both 240-navigator held-out sets (our family and the harmonic
family), within 0.5° and 0.05 voxel.

Both sides are committed outputs (regenerate them together):
- Python: ``python -m e3pose_train.evaluate --bundle ../models/default`` on each
  set, ``per_volume.json`` in ``docs/generalisation/p4-own`` and ``p4-harmonic``;
- Rust: ``e3pose estimate --backend cpu --format json`` on the same files,
  reduced to ``docs/generalisation/rust-poses/{own,harmonic}.json``.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

DOCS = Path(__file__).resolve().parents[2] / "docs" / "generalisation"
MODEL = Path(__file__).resolve().parents[2] / "models" / "default" / "manifest.json"


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


@pytest.mark.parametrize("family, python_dir", [("own", "p4-own"), ("harmonic", "p4-harmonic")])
def test_rust_and_python_poses_agree_on_every_navigator(family, python_dir):
    rust = json.loads((DOCS / "rust-poses" / f"{family}.json").read_text())
    assert rust["model_id"] == json.loads(MODEL.read_text())["model_id"], "poses of another model"
    by_id = {r["frame_id"]: r for r in rust["results"]}
    python = json.loads((DOCS / python_dir / "per_volume.json").read_text())
    assert len(python) == 240 and len(by_id) == 240
    compared, worst, worst_t = 0, 0.0, 0.0
    for row in python:
        r = by_id[row["frame_id"]]
        if row["status"] != "ok":
            # Python found no brain: Rust must not have invented one.
            assert r["pose_voxel"] is None, row["frame_id"]
            continue
        assert r["pose_voxel"] is not None, f"{row['frame_id']}: Python estimated it, Rust did not"
        pv = np.asarray(r["pose_voxel"], dtype=float)
        m = pv[:3, :3] / np.linalg.norm(pv[:3, :3], axis=0, keepdims=True)
        py = np.asarray(row["rotation_index"], dtype=float).reshape(3, 3)
        d = angle_deg(m, py)
        t = float(np.linalg.norm(pv[:3, 3] - np.asarray(row["com_index"], dtype=float)))
        assert d < 0.5, f"{family} {row['frame_id']}: Rust and Python differ by {d:.3f}°"
        assert t < 0.05, f"{family} {row['frame_id']}: centres differ by {t:.3f} voxel"
        compared += 1
        worst, worst_t = max(worst, d), max(worst_t, t)
    assert compared >= 235
