"""The training pipeline: dataset reading, the crop geometry and its targets,
resampling against the Rust rules, the losses, and a few real training steps
of tiny models exported to a bundle the Rust engine loads."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch
from scipy import ndimage

from e3pose_train import data as D
from e3pose_train.augment import IntensityAug, apply_intensity, band_factor, bias_field
from e3pose_train.train_e3cnn import (
    CropAug,
    axis_errors_deg,
    rotation_crop,
    rotation_cross,
    rotation_loss,
    rotation_svd,
)
from e3pose_train.train_unet import GridAug, segmentation_loss, unet_view

REPO = Path(__file__).resolve().parents[2]


def random_rotation_np(seed: int) -> np.ndarray:
    return D.random_rotation(torch.Generator().manual_seed(seed)).numpy()


def write_head_dataset(root: Path, n: int = 6, shape=(28, 30, 26), spacing=6.0, seed: int = 0) -> None:
    """Ellipsoid "heads" (brain + two eyes in front of it) under random poses, in
    the dataset layout; the pose CSV is derived from the geometry we drew."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    header = ["frame_id", "rot_x", "rot_y", "rot_z", "ga_weeks", "voxel_mm", "kind", "split"]
    rows = []
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).astype(float)
    for i in range(n):
        m = random_rotation_np(100 + i)
        centre = np.array(shape) / 2 + rng.uniform(-2, 2, 3)
        head = (idx - centre) @ m  # head-frame coordinates (voxels)
        brain = ((head / np.array([7.0, 9.0, 6.5])) ** 2).sum(-1) <= 1
        labels = brain.astype(np.uint8)
        for side in (-1, 1):
            eye = head - np.array([side * 3.5, 9.5, -2.5])
            labels[(eye**2).sum(-1) <= 2.2**2] = 2
        image = np.where(labels == 1, 0.8, np.where(labels == 2, 1.0, 0.2)) + rng.normal(0, 0.02, shape)
        affine = np.diag([spacing, spacing, spacing, 1.0])
        fid = f"h{i:03d}"
        nib.save(nib.Nifti1Image(image.astype(np.float32), affine), str(root / "images" / f"{fid}.nii.gz"))
        nib.save(nib.Nifti1Image(labels, affine), str(root / "labels" / f"{fid}.nii.gz"))
        ax, ay, az = euler_xyz_deg(m)
        rows.append({"frame_id": fid, "rot_x": ax, "rot_y": ay, "rot_z": az, "ga_weeks": 30, "voxel_mm": spacing,
                     "kind": "navigator", "split": "val" if i == n - 1 else "train"})
    for name, sel in [("poses", rows), ("train", [r for r in rows if r["split"] == "train"]),
                      ("val", [r for r in rows if r["split"] == "val"])]:
        with open(root / f"{name}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=header)
            w.writeheader()
            w.writerows(sel)


def euler_xyz_deg(m: np.ndarray):
    """Inverse of ``M = Rz·Ry·Rx`` (no gimbal lock in the tests' random rotations)."""
    b = math.asin(-m[2, 0])
    a = math.atan2(m[2, 1], m[2, 2])
    c = math.atan2(m[1, 0], m[0, 0])
    return math.degrees(a), math.degrees(b), math.degrees(c)


@pytest.fixture(scope="module")
def heads(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("heads")
    write_head_dataset(root)
    return root


def test_euler_convention_round_trips():
    for seed in range(5):
        m = random_rotation_np(seed)
        np.testing.assert_allclose(D.rotation_from_euler_xyz_deg(euler_xyz_deg(m)), m, atol=1e-9)


def test_dataset_axes_match_the_drawn_anatomy(heads):
    for s in D.load_split(heads, "all"):
        lab = s.labels.numpy()
        brain = np.array(ndimage.center_of_mass(lab == 1))
        eyes = np.array(ndimage.center_of_mass(lab == 2))
        forward = (eyes - brain) / np.linalg.norm(eyes - brain)
        # the eyes sit in front (+e_y) and below (−e_z) of the brain centre
        m = s.axes.numpy()
        assert forward @ m[:, 1] > 0.9
        assert forward @ m[:, 2] < -0.1
        np.testing.assert_allclose(s.brain_com.numpy(), brain, atol=1e-9)


def test_unreadable_or_inconsistent_datasets_are_refused(tmp_path, heads):
    bad = tmp_path / "bad"
    shutil.copytree(heads, bad)
    with open(bad / "train.csv", "w") as f:
        f.write("frame_id,rot_x\nh000,1\n")
    with pytest.raises(D.DatasetError, match="needs columns"):
        D.load_split(bad, "train")
    with open(bad / "train.csv", "w") as f:
        f.write("frame_id,rot_x,rot_y,rot_z\nmissing,0,0,0\n")
    with pytest.raises(D.DatasetError, match="missing"):
        D.load_split(bad, "train")
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.float32), np.diag([1.0, 2.0, 1.0, 1.0])),
             str(bad / "images" / "h000.nii.gz"))
    with open(bad / "train.csv", "w") as f:
        f.write("frame_id,rot_x,rot_y,rot_z\nh000,0,0,0\n")
    with pytest.raises(D.DatasetError, match="isotropic"):
        D.load_split(bad, "train")


def rust_smoothing(a: np.ndarray, sigma: float) -> np.ndarray:
    """``gaussian_smooth_voxels`` written out naively (clamped edges, ceil(3σ) taps)."""
    r = int(math.ceil(3 * sigma))
    x = np.arange(-r, r + 1)
    taps = np.exp(-(x * x) / (2 * sigma * sigma))
    taps /= taps.sum()
    out = a.astype(np.float64)
    for axis in range(3):
        n = out.shape[axis]
        acc = np.zeros_like(out)
        for k, w in enumerate(taps):
            acc += w * np.take(out, np.clip(np.arange(n) + k - r, 0, n - 1), axis=axis)
        out = acc
    return out


def test_smoothing_and_trilinear_follow_the_rust_rules():
    g = torch.Generator().manual_seed(3)
    v = torch.rand((9, 11, 7), generator=g)
    for sigma in (0.04, 0.7, 1.6):
        want = v.numpy() if sigma < 0.05 else rust_smoothing(v.numpy(), sigma)
        np.testing.assert_allclose(D.gaussian_smooth(v, sigma).numpy(), want, atol=2e-6)
    pts = torch.rand((50, 3), generator=g, dtype=torch.float64) * torch.tensor([10.0, 12.0, 8.0]) - 0.5
    got = D.sample_trilinear(v, pts).numpy()
    want = ndimage.map_coordinates(v.numpy().astype(np.float64), pts.numpy().T, order=1, mode="constant", cval=0.0)
    inside = ((pts.numpy() >= 0) & (pts.numpy() <= np.array([8, 10, 6]))).all(1)
    np.testing.assert_allclose(got[inside], want[inside], atol=1e-5)
    assert (got[~inside] == 0).all() and (~inside).any()
    # a hair outside the hull (float32-rounded affines) reads the edge voxel
    edge = torch.tensor([[8 + 4e-7, 0.0, 6.0], [-4e-7, 10.0, -2e-4], [8.01, 0.0, 0.0]], dtype=torch.float64)
    np.testing.assert_allclose(D.sample_trilinear(v, edge).numpy(), [v[8, 0, 6], v[0, 10, 0], 0.0], atol=1e-6)


def test_crop_geometry_and_target_agree():
    """A bright blob at a known offset from the brain centre must appear in the
    rotated crop where Qᵀ maps that offset, the same Qᵀ that makes the target."""
    shape = (40, 40, 40)
    labels = torch.zeros(shape, dtype=torch.uint8)
    labels[14:26, 14:26, 14:26] = 1
    image = torch.zeros(shape)
    image[27, 20, 20] = 1.0  # 7 voxels along +i from the brain centre (19.5)
    s = D.Sample("blob", image, labels, 5.0, torch.eye(3, dtype=torch.float64), 30.0, "navigator", 5.0)
    s.image01, s.brain_voxels = D.minmax(image), torch.nonzero(labels == 1)
    s.brain_com = s.brain_voxels.double().mean(0)
    s.brain_extent = torch.full((3,), 12.0, dtype=torch.float64)
    for seed in range(4):
        crop, target, q = rotation_crop(s, 32, CropAug.none(), torch.Generator().manual_seed(seed))
        np.testing.assert_allclose((target @ target.T).numpy(), np.eye(3), atol=1e-12)
        np.testing.assert_allclose(target.numpy(), q.T.numpy(), atol=1e-12)
        step = 12 * 5.0 / 0.6 / 32 / 5.0  # crop voxel in source voxels
        expect = (q.T @ torch.tensor([7.5, 0.5, 0.5], dtype=torch.float64)) / step + 15.5
        got = torch.tensor(np.unravel_index(int(crop.argmax()), crop.shape), dtype=torch.float64)
        assert (got - expect).abs().max() <= 1.0, (seed, got, expect)


def test_axis_errors_ignore_only_the_pseudovector_sign():
    t = torch.from_numpy(np.stack([random_rotation_np(i) for i in range(4)]))  # columns e_x, e_y, e_z
    rows = t.transpose(-1, -2).clone()
    np.testing.assert_allclose(axis_errors_deg(rows * 2.5, t).numpy(), 0.0, atol=1e-5)
    flipped = rows.clone()
    flipped[:, 0] *= -1  # the pseudovector's sign is not an error
    np.testing.assert_allclose(axis_errors_deg(flipped, t).numpy(), 0.0, atol=1e-5)
    flipped[:, 1] *= -1  # a vector's is: 180°
    np.testing.assert_allclose(axis_errors_deg(flipped, t)[:, 1].numpy(), 180.0, atol=1e-3)
    swapped = rows[:, [0, 2, 1]]  # e_y and e_z exchanged: both off by 90°
    np.testing.assert_allclose(axis_errors_deg(swapped, t)[:, 1:].numpy(), 90.0, atol=1e-5)


def test_losses_vanish_at_the_truth_and_ignore_the_pseudovector_sign():
    t = torch.from_numpy(np.stack([random_rotation_np(i) for i in range(3)]))
    rows = t.transpose(-1, -2).float()
    for kind in ("paper", "half", "geodesic"):
        assert float(rotation_loss(rows, t, kind)) < 1e-3
    flipped = rows.clone()
    flipped[:, 0] *= -1
    assert float(rotation_loss(flipped, t, "paper")) < 1e-3
    assert float(rotation_loss(flipped, t, "half")) > 0.5
    off = torch.roll(rows, 1, dims=1)
    assert float(rotation_loss(off, t, "paper")) > 1.0
    # both inference rules recover the rotation from exact rows
    np.testing.assert_allclose(rotation_svd(rows).numpy(), t.numpy(), atol=1e-6)
    np.testing.assert_allclose(rotation_cross(rows).numpy(), t.numpy(), atol=1e-6)


def test_intensity_augmentations_stay_finite_and_bounded():
    g = torch.Generator().manual_seed(0)
    v = torch.rand((16, 16, 16), generator=g)
    for _ in range(10):
        out = D.minmax(apply_intensity(v, IntensityAug(), g))
        assert torch.isfinite(out).all() and out.min() >= 0 and out.max() <= 1
    f = bias_field((8, 8, 8), 3, 0.5, g)
    assert (f > 0).all()
    pts = torch.zeros((1, 3), dtype=torch.float64)
    assert abs(float(band_factor(pts, pts[0], torch.tensor([1.0, 0, 0]), 2.0, 0.6)) - 0.4) < 1e-9


def test_unet_view_is_the_pipeline_grid(heads):
    s = D.load_split(heads, "train", limit=1)[0]
    image, labels = unet_view(s, 16, 12.0, GridAug.none(), torch.Generator())
    assert image.shape == (16, 16, 16) and labels.shape == (16, 16, 16)
    assert float(image.min()) == 0.0 and float(image.max()) == 1.0
    assert (labels == 1).any() and (labels == 2).any()
    logits = torch.zeros((1, 3, 16, 16, 16), requires_grad=True)
    loss = segmentation_loss(logits, labels[None])
    loss.backward()
    assert torch.isfinite(loss) and logits.grad.abs().sum() > 0


def test_a_heavier_eye_weight_pulls_harder_on_eye_voxels():
    labels = torch.zeros((1, 8, 8, 8), dtype=torch.long)
    labels[0, 2, 2, 2] = 2
    labels[0, 4:6, 4:6, 4:6] = 1
    grads = []
    for eye_weight in (2.0, 200.0):
        logits = torch.zeros((1, 3, 8, 8, 8), requires_grad=True)
        segmentation_loss(logits, labels, (1.0, 8.0, eye_weight)).backward()
        grads.append(-float(logits.grad[0, 2, 2, 2, 2]))
    assert 0 < grads[0] < grads[1]


def test_unet_fine_tune_starts_from_init_and_refuses_a_mismatch(heads, tmp_path):
    from e3pose_train import train_unet
    common = ["--data", str(heads), "--config", "tiny", "--grid", "16", "--spacing-mm", "12", "--patch", "16",
              "--val-n", "1", "--batch", "1", "--calibration-views", "1"]
    train_unet.main(common + ["--out", str(tmp_path / "base"), "--steps", "2", "--val-every", "2"])
    # zero steps from --init: the learned weights are the init's (BatchNorm statistics are recalibrated)
    train_unet.main(common + ["--out", str(tmp_path / "tuned"), "--steps", "0", "--init", str(tmp_path / "base"),
                              "--class-weights", "1", "8", "100"])
    base = torch.load(tmp_path / "base" / "checkpoint.pt", weights_only=False)
    tuned = torch.load(tmp_path / "tuned" / "checkpoint.pt", weights_only=False)
    learned = [k for k in base["model"] if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert learned and all(torch.equal(base["model"][k], tuned["model"][k]) for k in learned)
    assert tuned["meta"]["args"]["class_weights"] == [1.0, 8.0, 100.0]
    with pytest.raises(SystemExit, match="config"):
        train_unet.main(["--data", str(heads), "--config", "tiny", "--grid", "32", "--spacing-mm", "12",
                         "--out", str(tmp_path / "bad"), "--steps", "0", "--init", str(tmp_path / "base")])
    with pytest.raises(SystemExit, match="cannot read"):
        train_unet.main(common + ["--out", str(tmp_path / "bad"), "--steps", "0", "--init", str(tmp_path / "none")])
    with pytest.raises(SystemExit, match="class-weights"):
        train_unet.main(common + ["--out", str(tmp_path / "bad"), "--steps", "0", "--class-weights", "1", "0", "2"])


def test_e3cnn_fine_tune_starts_from_init_and_refuses_a_mismatch(heads, tmp_path):
    from e3pose_train import train_e3cnn
    common = ["--data", str(heads), "--val-n", "1", "--batch", "1", "--val-every", "2"]
    train_e3cnn.main(common + ["--config", "tiny", "--out", str(tmp_path / "base"), "--steps", "2"])
    train_e3cnn.main(common + ["--config", "tiny", "--out", str(tmp_path / "tuned"), "--steps", "0",
                               "--init", str(tmp_path / "base")])
    base = torch.load(tmp_path / "base" / "checkpoint.pt", weights_only=False)
    tuned = torch.load(tmp_path / "tuned" / "checkpoint.pt", weights_only=False)
    assert base["model"].keys() == tuned["model"].keys()
    assert all(torch.equal(base["model"][k], tuned["model"][k]) for k in base["model"])
    assert tuned["step"] == 0
    with pytest.raises(SystemExit, match="config"):
        train_e3cnn.main(common + ["--config", "light", "--out", str(tmp_path / "bad"), "--steps", "0",
                                   "--init", str(tmp_path / "base")])
    with pytest.raises(SystemExit, match="cannot read"):
        train_e3cnn.main(common + ["--config", "tiny", "--out", str(tmp_path / "bad"), "--steps", "0",
                                   "--init", str(tmp_path / "none")])


def test_a_front_back_flip_is_the_true_head_turned_about_e_z():
    from e3pose_train.data import random_rotation
    from e3pose_train.evaluate import HALF_TURN_Z, is_front_back_flip
    gen = torch.Generator().manual_seed(3)
    for _ in range(8):
        truth = random_rotation(gen).double()
        assert is_front_back_flip(truth @ HALF_TURN_Z, truth)
        assert not is_front_back_flip(truth, truth)
        # turned about e_x or e_y instead: a gross error, but not this one
        assert not is_front_back_flip(truth @ torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)), truth)


def angle_between_rotations_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(a.T @ b) - 1.0) / 2.0))))


def e3pose_binary() -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    exe = target / "debug" / "e3pose"
    if not exe.exists():
        subprocess.run(["cargo", "build", "-p", "e3pose-server", "--bin", "e3pose"], cwd=REPO, check=True)
    return exe


def test_tiny_models_train_export_and_load_in_rust(heads, tmp_path, monkeypatch):
    from e3pose_train import train_e3cnn, train_unet
    from e3pose_train.bundle import load_bundle

    train_unet.main(["--data", str(heads), "--out", str(tmp_path / "unet"), "--config", "tiny", "--grid", "16",
                     "--spacing-mm", "12", "--patch", "16", "--steps", "3", "--val-every", "3", "--val-n", "1",
                     "--batch", "1"])
    unet_ck = torch.load(tmp_path / "unet" / "checkpoint.pt", weights_only=False)
    assert unet_ck["meta"]["bn_calibration"]["at_step"] == 3
    # recalibrating a checkpoint changes BatchNorm's statistics and nothing else
    from e3pose_train import calibrate_unet
    calibrate_unet.main(["--data", str(heads), "--unet", str(tmp_path / "unet"), "--out", str(tmp_path / "unet-cal"),
                         "--views", "2", "--val-n", "1", "--source", "augmented"])
    cal_ck = torch.load(tmp_path / "unet-cal" / "checkpoint.pt", weights_only=False)
    changed = {k for k, v in unet_ck["model"].items() if not torch.equal(v, cal_ck["model"][k])}
    assert changed and all(k.endswith(("running_mean", "running_var", "num_batches_tracked")) for k in changed)
    assert cal_ck["optimizer"]["param_groups"] == unet_ck["optimizer"]["param_groups"] and cal_ck["step"] == 3
    train_e3cnn.main(["--data", str(heads), "--out", str(tmp_path / "e3"), "--config", "tiny", "--steps", "3",
                      "--val-every", "2", "--val-n", "1"])
    # resuming continues from the checkpoint, not from zero
    train_e3cnn.main(["--data", str(heads), "--out", str(tmp_path / "e3"), "--config", "tiny", "--steps", "4",
                      "--val-every", "2", "--val-n", "1", "--resume"])
    log = [json.loads(line) for line in (tmp_path / "e3" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert "val" in log[1] and math.isfinite(log[1]["val"]["svd_mean"])

    from e3pose_train import export_trained
    bundle = tmp_path / "bundle"
    export_trained.main(["--unet", str(tmp_path / "unet-cal"), "--e3cnn", str(tmp_path / "e3"), "--out", str(bundle),
                         "--model-id", "tiny-trained", "--data-note", "test heads"])
    manifest, _ = load_bundle(bundle)
    assert manifest["preprocessing"]["unet_spacing_mm"] == 12.0
    assert manifest["preprocessing"]["unet_grid"] == [16, 16, 16]
    assert manifest["provenance"]["training"]["e3cnn"]["steps"] == 4
    assert manifest["provenance"]["training"]["unet"]["bn_calibration"]["views"] == 2

    # the evaluation runs end to end on the exported bundle, with an ablation
    # beside it on the same crops, and writes every report file
    train_e3cnn.main(["--data", str(heads), "--out", str(tmp_path / "cnn"), "--model", "cnn", "--config", "tiny",
                      "--steps", "2", "--val-every", "2", "--val-n", "1"])
    from e3pose_train import evaluate
    evaluate.main(["--data", str(heads), "--split", "all", "--bundle", str(bundle), "--out", str(tmp_path / "eval")])
    per_volume = json.loads((tmp_path / "eval" / "per_volume.json").read_text())
    assert len(per_volume) == 6 and {r["status"] for r in per_volume} <= {"ok", "no_brain"}
    for name in ("metrics.md", "per_volume.csv", "errors.png", "segmentation.png"):
        assert (tmp_path / "eval" / name).stat().st_size > 0, name

    # a 3-step U-Net finds no brain, so the rotation half of the evaluation runs
    # here on the true brain mask (as a perfect U-Net would give it)
    def true_brain(self, sample):
        brain, labels, probs = real_segment(self, sample)
        return (labels == D.BRAIN).numpy(), labels, probs
    real_segment = evaluate.Pipeline.segment
    monkeypatch.setattr(evaluate.Pipeline, "segment", true_brain)
    evaluate.main(["--data", str(heads), "--split", "all", "--bundle", str(bundle), "--out", str(tmp_path / "oracle"),
                   "--ablation", f"cnn={tmp_path / 'cnn'}"])
    per_volume = json.loads((tmp_path / "oracle" / "per_volume.json").read_text())
    assert [r["status"] for r in per_volume] == ["ok"] * 6
    assert all(r["dice_brain"] == 1.0 for r in per_volume)
    assert all(isinstance(r["flip"], bool) for r in per_volume)
    assert (tmp_path / "oracle" / "worst_cases.png").stat().st_size > 0
    assert "Front/back flips" in (tmp_path / "oracle" / "metrics.md").read_text()
    # The errors reported are those of the estimate each row holds, against
    # its volume's true axes (poses.csv), recomputed here in numpy: the angle
    # of R_est^T R_true, the angle between matching columns, and a flip when
    # the estimate is within 30° of the truth turned 180° about e_z.
    truth = {s.frame_id: s.axes.numpy() for s in D.load_split(heads, "all")}
    half_turn_z = np.diag([-1.0, -1.0, 1.0])
    for row in per_volume:
        r, t = np.asarray(row["rotation_index"]).reshape(3, 3), truth[row["frame_id"]]
        assert row["rot_err_deg[default]"] == pytest.approx(angle_between_rotations_deg(r, t), abs=1e-6)
        cos = (r * t).sum(0) / (np.linalg.norm(r, axis=0) * np.linalg.norm(t, axis=0))
        assert row["axis_err_deg[default]"] == pytest.approx(np.degrees(np.arccos(np.clip(cos, -1, 1))), abs=1e-6)
        assert row["flip"] == (angle_between_rotations_deg(r, t @ half_turn_z) < 30)
        # two models on the same crop give different poses
        assert row["rot_err_deg[default]"] != row["rot_err_deg[cnn]"]
    metrics = (tmp_path / "oracle" / "metrics.md").read_text()
    assert "| cnn |" in metrics and "| e_x ° | e_y ° | e_z ° |" in metrics

    # Known answers, whatever the trained weights: a network that outputs the
    # true axes (as rows, e_x signed for the file's handedness, which the
    # rotation rule then applies) scores 0° on the rotation and on every axis,
    # under both rules; the ablation, made to output the truth turned 180°
    # about e_z, scores 180°, axes (180°, 180°, 0°), and a front/back flip.
    def noting_segment(self, sample):
        self.sample = sample
        return true_brain(self, sample)

    def known_rows(self, crop, model=None):
        t = self.sample.axes.double()
        if model is not None and model is not self.e3cnn:
            t = t @ torch.from_numpy(half_turn_z)
        t = t.clone()
        t[:, 0] *= float(torch.sign(torch.linalg.det(t)))
        return t.T.contiguous()
    monkeypatch.setattr(evaluate.Pipeline, "segment", noting_segment)
    monkeypatch.setattr(evaluate.Pipeline, "rows", known_rows)
    evaluate.main(["--data", str(heads), "--split", "all", "--bundle", str(bundle), "--out", str(tmp_path / "known"),
                   "--ablation", f"cnn={tmp_path / 'cnn'}"])
    per_volume = json.loads((tmp_path / "known" / "per_volume.json").read_text())
    assert [r["status"] for r in per_volume] == ["ok"] * 6
    for row in per_volume:
        both_rules = [k for k in row if k.startswith("rot_err_deg[default")]
        assert len(both_rules) == 2 and all(row[k] == pytest.approx(0, abs=1e-4) for k in both_rules), row
        assert row["axis_err_deg[default]"] == pytest.approx([0, 0, 0], abs=1e-4)
        assert row["flip"] is False
        assert row["rot_err_deg[cnn]"] == pytest.approx(180, abs=1e-4)
        assert row["axis_err_deg[cnn]"] == pytest.approx([180, 180, 0], abs=1e-4)
        assert row["flip[cnn]"] is True

    out = subprocess.run([str(e3pose_binary()), "estimate", "--model", str(bundle), "--backend", "cpu",
                          str(heads / "images" / "h000.nii.gz")], capture_output=True, text=True, timeout=300)
    # the engine loaded the bundle and ran: a record comes back naming the model
    # (a 4-step model may find no brain; that is a per-file ERROR, not a load failure)
    records = json.loads(out.stdout)
    assert records[0]["model_id"] == "tiny-trained", out.stderr
    assert records[0]["status"] in ("OK", "LOW_CONFIDENCE") or "brain" in records[0]["reason"], records[0]


def test_fast_kernel_assembly_equals_e3nn_and_its_gradient():
    from e3pose_train.e3cnn import E3CNN, E3CNNConfig
    torch.manual_seed(0)
    model = E3CNN(E3CNNConfig.tiny())
    for conv in model.convs():
        with torch.no_grad():
            conv.weight.normal_()
        fast, ref = conv.fast_kernel(), conv.e3nn_kernel()
        assert fast.shape == ref.shape
        scale = float(ref.abs().max())
        assert float((fast - ref).abs().max()) <= 1e-5 * scale
        probe = torch.randn_like(ref)
        g_fast, = torch.autograd.grad((fast * probe).sum(), conv.weight)
        g_ref, = torch.autograd.grad((ref * probe).sum(), conv.weight)
        assert float((g_fast - g_ref).abs().max()) <= 1e-4 * float(g_ref.abs().max())
    # training mode uses the fast path, eval mode e3nn's
    conv = next(model.convs())
    model.train()
    assert torch.equal(conv.kernel(), conv.fast_kernel())
    model.eval()
    assert torch.equal(conv.kernel(), conv.e3nn_kernel())


def test_fit_probe_reports_the_fit_and_validation(heads, tmp_path):
    from e3pose_train import fit_probe

    out = tmp_path / "probe.json"
    lines = fit_probe.main(["--data", str(heads), "--config", "tiny", "--limit", "2", "--steps", "3", "--every", "2",
                            "--val-every", "3", "--out", str(out)])
    assert [r["step"] for r in lines] == [2, 3]
    assert "val_cross_mean" not in lines[0] and "val_cross_mean" in lines[1]
    assert all(math.isfinite(r["running_loss"]) and 0 <= r["fit_cross_mean"] <= 180 for r in lines)
    assert json.loads(out.read_text())["lines"] == lines


def test_axis_errors_name_the_axis_that_moved():
    from e3pose_train.evaluate import axis_errors_deg, geodesic_deg
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    about_z = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    assert np.allclose(axis_errors_deg(about_z, eye), [30.0, 30.0, 0.0], atol=1e-6)
    assert math.isclose(geodesic_deg(about_z, eye), 30.0, abs_tol=1e-6)
    # e_x reversed (what a model that cannot give e_x its sign gets wrong): 180° on e_x only
    flipped = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    assert np.allclose(axis_errors_deg(flipped, eye), [180.0, 0.0, 0.0], atol=1e-6)


def test_eye_stage_trains_exports_with_its_golden_and_refuses_bad_input(heads, tmp_path):
    from safetensors.torch import load_file

    from e3pose_train import eye_stage, train_eye_unet, train_unet
    from e3pose_train.bundle import BundleError
    from e3pose_train.unet import UNet, UNetConfig

    train_unet.main(["--data", str(heads), "--out", str(tmp_path / "first"), "--config", "tiny", "--grid", "16",
                     "--spacing-mm", "12", "--patch", "16", "--steps", "1", "--val-n", "1", "--batch", "1",
                     "--calibration-views", "1"])
    common = ["--data", str(heads), "--config", "tiny", "--grid", "16", "--spacing-mm", "4", "--val-n", "1",
              "--batch", "1", "--calibration-views", "1", "--val-every", "2"]
    # the eye stage may start from the first stage's weights although its grid differs
    train_eye_unet.main(common + ["--out", str(tmp_path / "eyes"), "--steps", "2", "--init", str(tmp_path / "first"),
                                  "--eye-threshold", "0.4"])
    ck = torch.load(tmp_path / "eyes" / "checkpoint.pt", weights_only=False)
    assert ck["meta"]["stage"] == "eyes" and ck["meta"]["config"]["input_grid"] == [16, 16, 16]
    log = [json.loads(line) for line in (tmp_path / "eyes" / "metrics.jsonl").read_text().splitlines()]
    v = log[1]["val"]["all"]
    assert v["n"] == 1 and 0.0 <= v["peak_median"] <= 1.0 and 0.0 <= v["dice_eyes_mean"] <= 1.0

    out = tmp_path / "stage"
    eye_stage.main(["--checkpoint", str(tmp_path / "eyes"), "--out", str(out), "--model-id", "tiny-eyes",
                    "--golden-data", str(heads)])
    manifest, W = eye_stage.load_eye_stage(out)
    assert manifest["crop"] == {"centre": "brain_centre_of_mass", "grid": [16, 16, 16], "spacing_mm": 4.0,
                                "intensity_rescale": {"method": "minmax", "out_min": 0.0, "out_max": 1.0},
                                "rescale_before_resample": True, "rescale_after_resample": True, "eye_class": 2,
                                "eye_threshold": 0.4}
    assert manifest["provenance"]["training"]["steps"] == 2
    # the golden's softmax is the trained network's on the golden's crop
    g = load_file(str(out / eye_stage.GOLDEN))
    net = UNet(UNetConfig(**ck["meta"]["config"]))
    net.load_state_dict(ck["model"])
    with torch.no_grad():
        probs = net.eval().predict(g["crop"][None, None])[0]
    torch.testing.assert_close(probs, g["probs"], atol=1e-5, rtol=0)
    assert g["crop"].min() == 0.0 and g["crop"].max() == 1.0 and g["navigator"].ndim == 3

    # refusals name the problem
    bad = json.loads((out / "manifest.json").read_text())
    for key, value, match in [("format", "e3pose-bundle", "not an e3pose eye stage"), ("version", 2, "version"),
                              ("crop", {**manifest["crop"], "grid": [32, 32, 32]}, "differs")]:
        d = tmp_path / f"bad-{key}"
        d.mkdir()
        (d / "weights.safetensors").write_bytes((out / "weights.safetensors").read_bytes())
        (d / "manifest.json").write_text(json.dumps({**bad, key: value}))
        with pytest.raises(BundleError, match=match):
            eye_stage.load_eye_stage(d)
    with pytest.raises(SystemExit, match="not an eye-stage checkpoint"):
        eye_stage.main(["--checkpoint", str(tmp_path / "first"), "--out", str(tmp_path / "x"), "--model-id", "x",
                        "--golden-data", str(heads)])
    with pytest.raises(SystemExit, match="config"):
        train_eye_unet.main(["--data", str(heads), "--config", "light", "--grid", "16", "--out", str(tmp_path / "y"),
                             "--steps", "0", "--init", str(tmp_path / "first")])
    with pytest.raises(SystemExit, match="eye-threshold"):
        train_eye_unet.main(common + ["--out", str(tmp_path / "z"), "--steps", "0", "--eye-threshold", "1"])
