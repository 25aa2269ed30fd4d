"""Front/back arbitration by the eye stage, offline (issue 26): turn the pose
180 degrees about its own e_z when the eye stage found eyes more than T degrees
from where the pose puts them. T is chosen on the calibration sets (our own
family) by the lowest mean rotation error, then both held-out families are
scored once with it.

    python -m e3pose_train.eye_arbitration --calibration DATA EST.json [--calibration ...] \\
        --held-out NAME DATA EST.json [--held-out ...]

EST.json is `e3pose estimate --eye-stage ... --format json` on DATA/images
(docs/confidence/README.md makes them).
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from .confidence import HALF_TURN_Z, geodesic_deg
from .data import rotation_from_euler_xyz_deg


def load(data: Path, estimates: Path) -> np.ndarray:
    """Per estimated navigator: error, error of the half-turned pose, eyes found, eye direction error."""
    with open(data / "poses.csv", newline="") as f:
        truth = {r["frame_id"]: r for r in csv.DictReader(f)}
    out = []
    for rec in json.loads(estimates.read_text()):
        if rec.get("pose_voxel") is None or rec.get("confidence") is None:
            continue
        fid = Path(rec["file"]).name.split(".")[0]
        row = truth.get(fid)
        if row is None:
            raise ValueError(f"{estimates}: {fid} is not in {data / 'poses.csv'}")
        pv = np.asarray(rec["pose_voxel"], dtype=float)
        r = pv[:3, :3] / np.linalg.norm(pv[:3, :3], axis=0)
        r_true = rotation_from_euler_xyz_deg([row["rot_x"], row["rot_y"], row["rot_z"]])
        s = rec["confidence"]["signals"]
        out.append((geodesic_deg(r, r_true), geodesic_deg(r @ HALF_TURN_Z, r_true),
                    float(bool(s["eyes_found"])), float(s["eye_direction_error_deg"])))
    return np.array(out, dtype=float)


def arbitrate(a: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    turned = (a[:, 2] > 0) & (a[:, 3] > threshold)
    return np.where(turned, a[:, 1], a[:, 0]), turned


def line(err: np.ndarray, turned: np.ndarray) -> str:
    return (f"mean {err.mean():.1f}°, median {np.median(err):.1f}°, > 30° {(err > 30).sum()}, "
            f"turned {turned.sum()}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calibration", nargs=2, action="append", required=True, metavar=("DATA", "EST"))
    ap.add_argument("--held-out", nargs=3, action="append", default=[], metavar=("NAME", "DATA", "EST"))
    args = ap.parse_args(argv)
    cal = np.vstack([load(Path(d), Path(e)) for d, e in args.calibration])
    print(f"calibration, {len(cal)} navigators, no rule: {line(cal[:, 0], np.zeros(len(cal), bool))}")
    best = None
    for t in range(60, 181, 5):
        err, turned = arbitrate(cal, t)
        print(f"  T = {t}°: {line(err, turned)}")
        if best is None or err.mean() < best[1]:
            best = (t, err.mean())
    t = best[0]
    print(f"chosen on the calibration sets: T = {t}°")
    for name, d, e in args.held_out:
        a = load(Path(d), Path(e))
        err, turned = arbitrate(a, t)
        worse = turned & (a[:, 1] > a[:, 0])
        print(f"{name} ({len(a)}): without: {line(a[:, 0], np.zeros(len(a), bool))}; "
              f"with: {line(err, turned)}; turned for the worse {worse.sum()}")


if __name__ == "__main__":
    main()
