"""The confidence calibration: its fit, its threshold rule, its scoring, and
that it reads what the Rust side writes."""

import csv
import json
import math

import numpy as np
import pytest

from e3pose_train import confidence as conf
from e3pose_train.data import rotation_from_euler_xyz_deg


def test_the_logistic_fit_recovers_known_weights():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4000, 2))
    true_b, true_w = -0.5, np.array([2.0, -1.0])
    p = 1 / (1 + np.exp(-(true_b + x @ true_w)))
    y = (rng.random(4000) < p).astype(float)
    b, w = conf.fit_logistic(x, y, l2=1e-6)
    assert abs(b - true_b) < 0.15
    assert np.abs(w - true_w).max() < 0.15


def test_auroc_counts_pairs_and_ties():
    score = np.array([0.1, 0.4, 0.35, 0.8])
    positive = np.array([False, False, True, True])
    # pairs (pos > neg): 0.35>0.1, 0.8>0.1, 0.8>0.4 -> 3 of 4
    assert conf.auroc(score, positive) == pytest.approx(0.75)
    assert conf.auroc(np.array([0.5, 0.5]), np.array([True, False])) == pytest.approx(0.5)
    assert math.isnan(conf.auroc(score, np.zeros(4, bool)))


def test_the_threshold_catches_every_miss_unless_that_flags_too_many_good():
    err = np.array([5, 5, 5, 5, 5, 5, 5, 5, 5, 5, 40, 50.0])
    p30 = np.array([0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.10, 0.5, 0.6])
    t, counts = conf.choose_threshold(p30, err, max_false_flag=0.10)
    assert 0.10 <= t < 0.5
    assert counts["ok_over_30"] == 0 and counts["flagged_under_15"] == 0
    # A miss that looks good: catching it would flag 90% of the good ones.
    p30[10] = 0.015
    t, counts = conf.choose_threshold(p30, err, max_false_flag=0.10)
    assert counts["flagged_under_15"] <= 1
    assert counts["ok_over_30"] == 1


def test_features_follow_the_rust_names_and_logs():
    signals = {"view_spread_median_deg": 3.0, "view_spread_max_deg": 9.0, "norms": [2.0, 0.5, 0.25],
               "min_vector_norm": 0.2, "orthogonality_residual": 0.1, "eyes_found": True,
               "eye_direction_error_deg": 12.0, "brain_volume_ml": 150.0,
               "brain_axis_angle_deg": 20.0, "brain_elongation": 1.5}
    v = dict(zip(conf.FEATURES, (conf.feature_value(signals, n) for n in conf.FEATURES), strict=True))
    assert v["log_norm_ex"] == pytest.approx(math.log(2.0))
    assert v["log_min_vector_norm"] == pytest.approx(math.log(0.2))
    assert v["eyes_found"] == 1.0 and v["eye_direction_error_deg"] == 12.0
    assert v["log_brain_volume_ml"] == pytest.approx(math.log(150.0))
    assert v["brain_axis_angle_x_elongation"] == pytest.approx(10.0)
    # The names are the Rust enum's (engine/src/confidence.rs, serde snake_case).
    rust = (conf.Path(__file__).resolve().parents[2] / "engine/src/confidence.rs").read_text()
    for name in conf.FEATURES:
        camel = "".join(part.capitalize() for part in name.split("_"))
        assert f"Feature::{camel}" in rust, name


def write_set(tmp_path, truth_angles, est_rotations):
    data = tmp_path / "data"
    data.mkdir()
    with open(data / "poses.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame_id", "rot_x", "rot_y", "rot_z", "t_vox_i", "t_vox_j", "t_vox_k", "voxel_mm"])
        for k, a in enumerate(truth_angles):
            w.writerow([f"sim{k:06d}", *a, 10, 11, 12, 6.0])
    records = []
    for k, r in enumerate(est_rotations):
        m = np.eye(4)
        m[:3, :3] = r / 6.0  # head mm -> voxels of 6 mm
        m[:3, 3] = [10, 11, 13]
        signals = {"views": 2, "view_spread_median_deg": 1.0, "view_spread_max_deg": 2.0, "norms": [1, 1, 1],
                   "min_vector_norm": 1.0, "orthogonality_residual": 0.0, "eyes_found": False,
                   "eye_direction_error_deg": 0.0, "brain_volume_ml": 200.0,
                   "brain_axis_angle_deg": 5.0, "brain_elongation": 1.2}
        records.append({"file": f"x/images/sim{k:06d}.nii.gz", "status": "OK", "reason": "",
                        "pose_voxel": m.tolist(),
                        "confidence": {"p_error_over_30": 0.2, "p_error_over_15": 0.3, "signals": signals}})
    records.append({"file": "x/images/sim000099.nii.gz", "status": "ERROR", "reason": "no brain",
                    "pose_voxel": None, "confidence": None})
    with open(data / "poses.csv", "a", newline="") as f:
        csv.writer(f).writerow(["sim000099", 0, 0, 0, 0, 0, 0, 6.0])
    est = tmp_path / "est.json"
    est.write_text(json.dumps(records))
    return data, est


def test_a_rust_estimate_file_is_scored_against_the_truth(tmp_path):
    truth = [(10.0, 20.0, 30.0), (0.0, 0.0, 0.0)]
    r0 = rotation_from_euler_xyz_deg(truth[0])
    turned = rotation_from_euler_xyz_deg(truth[1]) @ np.diag([-1.0, -1.0, 1.0])  # a front/back flip
    data, est = write_set(tmp_path, truth, [r0, turned])
    rows = conf.load_set(data, est)
    assert [r["estimated"] for r in rows] == [True, True, False]
    assert rows[0]["rotation_error_deg"] == pytest.approx(0.0, abs=1e-6)
    assert not rows[0]["flip"]
    assert rows[1]["rotation_error_deg"] == pytest.approx(180.0)
    assert rows[1]["flip"]
    assert rows[0]["translation_error_mm"] == pytest.approx(6.0)
    assert rows[0]["p_error_over_30"] == 0.2


def test_fit_refuses_estimates_made_with_another_view_count(tmp_path):
    data, est = write_set(tmp_path, [(0.0, 0.0, 0.0)], [np.eye(3)])
    args = conf.argparse.Namespace(set=[(str(data), str(est))], views=4, l2=1.0, max_false_flag=0.1,
                                   out=tmp_path / "c.json")
    with pytest.raises(SystemExit, match="ran \\[2\\] views"):
        conf.fit(args)


def test_fit_names_the_eye_stage_the_estimates_used_and_refuses_a_mix(tmp_path):
    truth = [(0.0, 0.0, float(a)) for a in range(0, 180, 12)]
    # Half the estimates right, half turned 180° about e_z: both classes.
    est = [rotation_from_euler_xyz_deg(t) @ (np.diag([-1.0, -1.0, 1.0]) if k % 2 else np.eye(3))
           for k, t in enumerate(truth)]
    data, path = write_set(tmp_path, truth, est)
    records = json.loads(path.read_text())
    for k, r in enumerate(records[:-1]):
        r["eye_stage"] = "eyes-test"
        r["confidence"]["signals"]["eyes_found"] = True
        r["confidence"]["signals"]["eye_direction_error_deg"] = 150.0 if k % 2 else 10.0
    path.write_text(json.dumps(records))
    out = tmp_path / "c.json"
    args = conf.argparse.Namespace(set=[(str(data), str(path))], views=2, l2=1.0, max_false_flag=0.1,
                                   out=out, without=[], table=None)
    conf.fit(args)
    fitted = json.loads(out.read_text())
    assert fitted["eye_stage"] == "eyes-test"
    assert "eye_direction_error_deg" in [t["feature"] for t in fitted["miss_30"]["terms"]]
    records[0]["eye_stage"] = None
    path.write_text(json.dumps(records))
    with pytest.raises(SystemExit, match="different eye stages"):
        conf.fit(args)
