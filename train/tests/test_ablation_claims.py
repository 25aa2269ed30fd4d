"""The model card's ablation statistics, recomputed from the committed
per-navigator evaluation (``models/default/evaluation/ablations/per_volume.json``,
written by ``python -m e3pose_train.evaluate ... --ablation ...``; the command
is in train/README.md, "Ablations"). A claim in the card that the file does
not support fails here."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import wilcoxon

ROOT = Path(__file__).resolve().parents[2]
PER_VOLUME = ROOT / "models/default/evaluation/ablations/per_volume.json"


@pytest.fixture(scope="module")
def found():
    rows = json.loads(PER_VOLUME.read_text())
    assert len(rows) == 240
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 239
    return ok


def rotation(rows, model):
    return np.array([r[f"rot_err_deg[{model}]"] for r in rows])


def axis(rows, model, i):
    return np.array([r[f"axis_err_deg[{model}]"][i] for r in rows])


def test_without_the_pseudovector_the_network_is_worse_overall(found):
    v, c = rotation(found, "vector-2500"), rotation(found, "e3cnn-2500")
    assert int((v > c).sum()) == 136
    assert wilcoxon(v, c).pvalue == pytest.approx(0.0065, abs=5e-5)
    good = np.array([r["dice_brain"] >= 0.5 for r in found])
    assert int(good.sum()) == 229 and int((v[good] > c[good]).sum()) == 130
    assert wilcoxon(v[good], c[good]).pvalue == pytest.approx(0.008, abs=5e-4)


def test_and_the_difference_is_in_e_x_the_axis_the_pseudovector_carries(found):
    good = np.array([r["dice_brain"] >= 0.5 for r in found])
    a, b = axis(found, "vector-2500", 0), axis(found, "e3cnn-2500", 0)
    assert int((a > b).sum()) == 140
    assert wilcoxon(a, b).pvalue == pytest.approx(0.0015, abs=5e-5)
    assert wilcoxon(a[good], b[good]).pvalue == pytest.approx(0.0006, abs=5e-5)
    p_y = wilcoxon(axis(found, "vector-2500", 1), axis(found, "e3cnn-2500", 1)).pvalue
    p_z = wilcoxon(axis(found, "vector-2500", 2), axis(found, "e3cnn-2500", 2)).pvalue
    assert p_y == pytest.approx(0.045, abs=5e-4)
    assert p_z == pytest.approx(0.12, abs=5e-3) and p_z > 0.05


@pytest.mark.parametrize("model, table", [
    ("default", [(6.9, 2.0), (8.0, 3.4), (6.7, 3.2)]),
    ("e3cnn-2500", [(9.7, 3.2), (11.2, 4.2), (8.1, 3.6)]),
    ("vector-2500", [(10.3, 4.1), (10.6, 4.7), (8.9, 4.2)]),
])
def test_the_per_axis_table(found, model, table):
    for i, (mean, median) in enumerate(table):
        e = axis(found, model, i)
        assert round(float(e.mean()), 1) == mean, (model, i)
        assert round(float(np.median(e)), 1) == median, (model, i)


def test_the_standard_cnn_is_at_chance_per_axis(found):
    got = [round(float(axis(found, "cnn-2500", i).mean())) for i in range(3)]
    assert got == [85, 83, 35]
