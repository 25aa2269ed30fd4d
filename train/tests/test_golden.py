"""The committed golden fixtures: loadable, self-consistent, reproducible."""

import json
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from conftest import rel_err
from e3pose_train import golden, reference as ref
from e3pose_train.bundle import load_bundle, load_torch_models

GOLDEN = Path(__file__).resolve().parents[1] / "fixtures" / "golden"
TINY = GOLDEN / "tiny"        # format version 2, with the golden values
TINY_V1 = GOLDEN / "tiny-v1"  # the same weights, format version 1


@pytest.fixture(scope="module")
def fixture():
    manifest, W = load_bundle(TINY)
    G = load_file(str(TINY / "golden.safetensors"))
    with safe_open(str(TINY / "golden.safetensors"), framework="pt") as f:
        meta = json.loads(f.metadata()["golden"])
    return manifest, W, G, meta


def test_fixture_size_budget():
    total = sum(p.stat().st_size for p in GOLDEN.rglob("*") if p.is_file())
    assert total < 3 * 2**20, total


def test_keys_cover_every_e3cnn_value_and_unet_blocks(fixture):
    manifest, _, G, _ = fixture
    e3_values = ["input"] + [op["output"] for op in manifest["e3cnn"]["ops"]]
    # (safetensors stores tensors sorted by name: compare as sets)
    assert {k for k in G if k.startswith("e3cnn.")} == {f"e3cnn.{v}" for v in e3_values} | {"e3cnn.rotation"}
    u_values = {op["output"] for op in manifest["unet"]["ops"]} | {"input"}
    for k in golden.UNET_KEEP:
        assert k in u_values and f"unet.{k}" in G
    assert all(t.dtype == torch.float32 for t in G.values())


def test_every_irrep_type_and_op_is_exercised(fixture):
    manifest, *_ = fixture
    hidden = "+".join(manifest["e3cnn"]["hidden_irreps"])
    for ir in ("0e", "0o", "1e", "1o", "2e", "2o"):
        assert ir in hidden
    types = {op["type"] for op in manifest["e3cnn"]["ops"]}
    assert types == {"e3conv", "e3norm", "gate", "e3pool", "output_heads"}


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-4), (torch.float64, 2e-6)])
def test_interpreter_reproduces_golden(fixture, dtype, tol):
    """What the Rust engine must do: run the bundle (f32) and match every value."""
    manifest, W, G, meta = fixture
    tolerance = json.loads(meta["tolerance"])
    vu = ref.run_unet(manifest, W, G["unet.input"].to(dtype))
    ve = ref.run_e3cnn(manifest, W, G["e3cnn.input"].to(dtype))
    ve["rotation"] = ref.rotation(ve["vectors"])
    for net, v in (("unet", vu), ("e3cnn", ve)):
        for k, want in G.items():
            if not k.startswith(net + "."):
                continue
            got = v[k[len(net) + 1:]].float()
            assert got.shape == want.shape, k
            assert rel_err(got, want) < tol, k
            if dtype == torch.float32:
                assert torch.allclose(got, want, atol=tolerance["atol"], rtol=tolerance["rtol"]), k


def test_eager_e3nn_from_torch_state_reproduces_golden(fixture):
    _, _, G, _ = fixture
    unet, e3 = load_torch_models(TINY)
    with torch.no_grad():
        assert rel_err(e3(G["e3cnn.input"]), G["e3cnn.vectors"]) < 1e-5
        assert rel_err(torch.softmax(unet(G["unet.input"]), 1), G["unet.probs"]) < 1e-5


def test_argmax_margins_are_comfortable(fixture):
    *_, meta = fixture
    assert float(meta["min_argmax_margin"]) >= golden.MIN_MARGIN


def test_regeneration_is_reproducible(tmp_path):
    d = golden.generate(tmp_path)
    for new_dir, old_dir, files in ((d, TINY, ("weights.safetensors", "golden.safetensors")),
                                    (tmp_path / "tiny-v1", TINY_V1, ("weights.safetensors",))):
        new_manifest = json.loads((new_dir / "manifest.json").read_text())
        assert new_manifest == json.loads((old_dir / "manifest.json").read_text())
        for f in files:
            new, old = load_file(str(new_dir / f)), load_file(str(old_dir / f))
            assert set(new) == set(old)
            for k in old:
                assert new[k].dtype == old[k].dtype, (f, k)
                assert torch.allclose(new[k], old[k], rtol=1e-6, atol=1e-7), (f, k)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in GOLDEN.iterdir())
    assert (tmp_path / "README.md").read_text() == (GOLDEN / "README.md").read_text()


def test_versions_of_the_fixture():
    assert json.loads((TINY / "manifest.json").read_text())["version"] == 2
    assert json.loads((TINY_V1 / "manifest.json").read_text())["version"] == 1


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-4), (torch.float64, 2e-6)])
def test_v1_fixture_reproduces_golden(fixture, dtype, tol):
    """The version-1 sibling (dense kernels) meets the same golden values."""
    *_, G, meta = fixture
    manifest, W = load_bundle(TINY_V1)
    ve = ref.run_e3cnn(manifest, W, G["e3cnn.input"].to(dtype))
    for k, want in G.items():
        if k.startswith("e3cnn.") and k != "e3cnn.rotation":
            assert rel_err(ve[k[len("e3cnn."):]].float(), want) < tol, k
