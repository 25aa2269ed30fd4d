"""reference_outputs: the fixture it writes, the reference JSON and the golden
(on the random tiny models; the shipped model's run is the Rust tests' input)."""

import json

import nibabel as nib
import numpy as np
import torch
from safetensors import safe_open

from conftest import TRAIN
from e3pose_train.bundle import export_bundle
from e3pose_train.evaluate import geodesic_deg
from e3pose_train.reference_outputs import main

FIXTURE = TRAIN.parent / "server" / "tests" / "fixtures" / "heldout-6mm"
FRAMES = ["sim000001", "sim000094"]


def test_reference_outputs_writes_the_fixture_the_reference_and_a_golden(tiny_models, tmp_path):
    unet, e3 = tiny_models
    # threshold 0: the random U-Net's "brain" is its whole grid, so every stage runs
    bundle = export_bundle(tmp_path / "bundle", unet, e3, "test-reference", preprocessing={"brain_threshold": 0.0})
    data, out, golden = tmp_path / "data", tmp_path / "reference.json", tmp_path / "golden.safetensors"
    main(["--bundle", str(bundle), "--data", str(data), "--out", str(out), "--golden", str(golden),
          "--golden-frame", FRAMES[1], "--subset-from", str(FIXTURE), "--frames", ",".join(FRAMES)])

    # the fixture: int16 images that decode to exactly the committed values
    # (re-encoding the committed int16 images is the identity), rows in order
    for f in FRAMES:
        a = nib.load(str(data / "images" / f"{f}.nii.gz"))
        b = nib.load(str(FIXTURE / "images" / f"{f}.nii.gz"))
        assert a.get_data_dtype() == np.int16
        assert np.array_equal(np.asarray(a.dataobj, dtype=np.float32), np.asarray(b.dataobj, dtype=np.float32))
        assert np.array_equal(a.affine, b.affine)
    rows = (data / "poses.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == FRAMES
    assert rows[0] == (FIXTURE / "poses.csv").read_text().splitlines()[0]

    doc = json.loads(out.read_text())
    assert doc["model_id"] == "test-reference"
    frames = doc["frames"]
    assert [f["frame_id"] for f in frames] == FRAMES
    for f in frames:
        assert f["status"] == "ok"
        r = torch.tensor(f["rotation_index"], dtype=torch.float64)
        assert torch.allclose(r.T @ r, torch.eye(3, dtype=torch.float64), atol=1e-9)
        truth = torch.tensor(f["truth_rotation_index"], dtype=torch.float64)
        assert abs(geodesic_deg(r, truth) - f["rotation_error_deg"]) < 1e-9
        for k in ("e_x", "e_y", "e_z"):
            a, b = np.asarray(f["raw_axes"][k]), np.asarray(f["raw_axes_f64"][k])
            assert np.linalg.norm(a - b) <= 1e-4 * np.linalg.norm(b)
        assert f["brain_voxels"] == 16 ** 3
        assert 0 <= f["pool_margin"] and 0 <= f["ex_head_margin"]

    assert doc["golden"]["frame_id"] == FRAMES[1]
    with safe_open(str(golden), framework="pt") as g:
        keys = set(g.keys())
        meta = json.loads(g.metadata()["golden"])
        assert g.get_tensor("unet.input").shape == (16, 16, 16)
        assert g.get_tensor("e3cnn.input").shape == (12, 12, 12)
        assert g.get_tensor("e3cnn.vectors").shape == (3, 3)
    # tiny: 2-level U-Net (bottleneck enc1, first up block dec0), 2-level E3CNN
    assert keys == {"unet.input", "unet.probs_brain", "unet.dec0", "unet.enc1", "e3cnn.input",
                    "e3cnn.l1.gate2", "e3cnn.vectors"}
    assert meta["frame_id"] == doc["golden"]["frame_id"]
