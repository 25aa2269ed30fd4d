"""Bundle format version 2: compact E3CNN kernels (BUNDLE.md 5.5).

The assembly from (radial weights, instructions, basis) must be e3nn's dense
kernel in float64; the version-1 and version-2 exports of the same weights
must give the same f32 kernels; the loader must refuse a malformed compact
encoding; the preprocessing grid and spacing are export parameters."""

import json
import math
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from conftest import rel_err
from e3pose_train import reference as ref
from e3pose_train.bundle import (
    BundleError,
    _e3cnn_ops_and_weights,
    angular_basis,
    clone_e3cnn,
    export_bundle,
    load_bundle,
)
from e3pose_train.e3cnn import E3CNN, E3CNNConfig
from e3pose_train.unet import UNet, UNetConfig
from test_golden import TINY, TINY_V1


def _conv_ops(section):
    return [op for op in section["ops"] if op["type"] == "e3conv"]


@pytest.mark.parametrize("config", ["tiny", "light"])
def test_compact_assembly_equals_e3nn_dense_kernels_f64(config):
    """The spec's assembly (plain torch, from the exported tensors) is e3nn's
    tp.right kernel: only float64 summation order separates them."""
    torch.manual_seed(3)
    e3 = E3CNN(getattr(E3CNNConfig, config)())
    section, W = _e3cnn_ops_and_weights(e3, compact=True)
    e3d = clone_e3cnn(e3, torch.float64)
    ops = _conv_ops(section)
    convs = list(e3d.convs())
    assert len(ops) == len(convs) == 2 * e3.config.levels + 1
    for op, conv in zip(ops, convs, strict=True):
        with torch.no_grad():
            want = conv.kernel()
        got = ref.assemble_kernel(op, W)
        assert got.dtype == torch.float64 and got.shape == want.shape, op["output"]
        assert rel_err(got, want) < 1e-12, op["output"]
        # exact zeros outside the instructions' block pairs, as in e3nn (the engine skips them)
        pairs = {(i["i_in"], i["i_out"]) for i in op["instructions"]}
        for ji, si in enumerate(conv.irreps_in.slices()):
            for jo, so in enumerate(conv.irreps_out.slices()):
                if (ji, jo) not in pairs:
                    assert not got[so, si].any() and not want[so, si].any(), (op["output"], ji, jo)


def test_assembly_is_sensitive_to_each_part():
    """Mutation checks: a wrong path weight, a transposed angular basis or a
    shifted weight slice all break the equality above."""
    torch.manual_seed(4)
    section, W = _e3cnn_ops_and_weights(E3CNN(E3CNNConfig.tiny()), compact=True)
    op = next(o for o in _conv_ops(section) if o["output"] == "l1.conv2")
    want = ref.assemble_kernel(op, W)
    bad_pw = json.loads(json.dumps(op))
    bad_pw["instructions"][0]["path_weight"] *= 1.01
    bad_order = json.loads(json.dumps(op))
    ins = bad_order["instructions"]
    ins[0], ins[1] = ins[1], ins[0]
    Wt = dict(W)
    name = "e3cnn.basis.angular.1.1.1"
    Wt[name] = W[name].transpose(0, 1).contiguous()
    for got in (ref.assemble_kernel(bad_pw, W), ref.assemble_kernel(bad_order, W), ref.assemble_kernel(op, Wt)):
        assert rel_err(got, want) > 1e-4


def test_angular_basis_values():
    """Two values an implementer can check by hand: l=0 x Y0 -> l=0 is 1 at
    every tap (component normalisation, C = 1); 0e x Y1 -> 1: A[m, 0, delta]
    is the unit offset times sqrt(3) (Y1 component-normalised) times C = 1/sqrt(3)."""
    A = angular_basis(0, 0, 0, 5)
    assert A.shape == (1, 1, 5, 5, 5) and torch.allclose(A, torch.ones_like(A), atol=1e-15)
    A = angular_basis(0, 1, 1, 5)
    d = torch.tensor([1.0, -2.0, 2.0], dtype=torch.float64)  # tap (3, 0, 4)
    assert torch.allclose(A[:, 0, 3, 0, 4], d / d.norm(), atol=1e-15)
    assert torch.equal(A[:, :, 2, 2, 2], torch.zeros(3, 1, dtype=torch.float64))  # Y1(0) = 0


def test_v1_and_v2_fixtures_hold_the_same_dense_kernels():
    m2, W2 = load_bundle(TINY)
    m1, W1 = load_bundle(TINY_V1)
    assert (m1["version"], m2["version"]) == (1, 2)
    dm, dW = ref.with_dense_kernels(m2, W2)
    for op1, op2 in zip(_conv_ops(m1["e3cnn"]), _conv_ops(dm["e3cnn"]), strict=True):
        k1, k2 = W1[op1["kernel"]], dW[op2["kernel"]]
        assert k2.dtype == torch.float32
        # both are the float64 kernel rounded once: equal to one f32 ulp (noise-level entries aside)
        assert torch.allclose(k2, k1, rtol=2**-23, atol=1e-14 * float(k1.abs().max())), op1["output"]
        assert torch.equal(W1[op1["self_connection"]], W2[op2["self_connection"]])
    for k, v in W1.items():
        if not k.endswith(".kernel"):
            assert torch.equal(v, W2[k]), k


def test_v2_is_much_smaller_and_the_default(tiny_bundle):
    d, m, W = tiny_bundle
    assert m["version"] == 2 and all("radial_weights" in op and "kernel" not in op for op in _conv_ops(m["e3cnn"]))
    assert (TINY / "weights.safetensors").stat().st_size < 0.4 * (TINY_V1 / "weights.safetensors").stat().st_size


def test_light_bundle_fits_the_repository_budget(tmp_path):
    """The default light model (U-Net on 64^3, E3CNN 32^3) must stay under ~20 MB."""
    torch.manual_seed(0)
    d = export_bundle(tmp_path / "light", UNet(UNetConfig.light(64)), E3CNN(E3CNNConfig.light()), "light",
                      unet_spacing_mm=6.0, git=("unknown", False))
    size = sum(p.stat().st_size for p in d.iterdir())
    assert size < 20e6, size
    m, _ = load_bundle(d)
    assert m["preprocessing"]["unet_spacing_mm"] == 6.0 and m["unet"]["input_grid"] == [64, 64, 64]


# ------------------------------------------------------------ preprocessing

def test_unet_grid_and_spacing_are_export_parameters(tmp_path, tiny_models):
    unet, e3 = tiny_models
    d = export_bundle(tmp_path / "b", unet, e3, "grid", unet_grid=[32, 16, 24], unet_spacing_mm=6.0,
                      include_torch_state=False, git=("unknown", False))
    m, W = load_bundle(d)
    assert m["preprocessing"]["unet_grid"] == [32, 16, 24] == m["unet"]["input_grid"]
    assert m["preprocessing"]["unet_spacing_mm"] == 6.0
    x = torch.rand(1, 1, 32, 16, 24, dtype=torch.float64)
    assert ref.run_unet(m, W, x)["probs"].shape == (1, 3, 32, 16, 24)
    with pytest.raises(ValueError, match="divisible"):
        export_bundle(tmp_path / "c", unet, e3, "x", unet_grid=[15, 16, 16])
    with pytest.raises(ValueError, match="positive"):
        export_bundle(tmp_path / "c", unet, e3, "x", unet_spacing_mm=0.0)
    with pytest.raises(ValueError, match="differ from the networks"):
        export_bundle(tmp_path / "c", unet, e3, "x", preprocessing={"unet_grid": [64, 64, 64]})


# ------------------------------------------------------------ refusals

def _copy(tmp_path, name):
    d = tmp_path / name
    shutil.copytree(TINY, d)
    (d / "golden.safetensors").unlink()
    return d


def _edit_conv(d, output, fn):
    m = json.loads((d / "manifest.json").read_text())
    fn(next(op for op in m["e3cnn"]["ops"] if op.get("output") == output))
    (d / "manifest.json").write_text(json.dumps(m))


def _first_of(op, l_sh):
    return next(i for i in op["instructions"] if i["l_sh"] == l_sh)


@pytest.mark.parametrize("edit, message", [
    (lambda op: op["instructions"][0].update(i_in=99), "block index out of range"),
    (lambda op: op["instructions"][0].update(i_out=-1), "block index out of range"),
    (lambda op: op["instructions"][0].update(l_sh=5), "l_sh 5 outside"),
    # l0.conv2: 0e (block 0 of its input) x Y1 -> 1o is allowed; x Y1 -> 1e is not (parity)
    (lambda op: _first_of(op, 1).update(i_out=3), "violates parity|not in nonzero_blocks"),
    (lambda op: op["instructions"][0].update(path_weight=float("inf")), "not a finite number"),
    (lambda op: op["instructions"].append(dict(op["instructions"][0])), "duplicate"),
    (lambda op: op["instructions"].pop(), "shape"),
    (lambda op: op.update(instructions=[]), "non-empty list"),
    (lambda op: op.update(kernel="e3cnn.l0.conv2.kernel"), "has both"),
    (lambda op: op.pop("radial_weights"), "has neither"),
    (lambda op: op.update(kernel_encoding="something"), "kernel_encoding"),
    (lambda op: op.update(nonzero_blocks=op["nonzero_blocks"][1:]), "not in nonzero_blocks"),
])
def test_loader_refuses_bad_compact_encoding(tmp_path, edit, message):
    d = _copy(tmp_path, "b")
    _edit_conv(d, "l0.conv2", edit)
    with pytest.raises(BundleError, match=message):
        load_bundle(d)


def test_parity_rule_is_checked_on_its_own(tmp_path):
    """An instruction breaking only the parity rule (triangle fine, pair listed)."""
    d = _copy(tmp_path, "b")
    m = json.loads((d / "manifest.json").read_text())
    op = next(o for o in m["e3cnn"]["ops"] if o.get("output") == "l0.conv2")
    # irreps_in 2x0e+1x0o+...: 0e x Y0 -> 0e is allowed; retarget it to 0o (block 0 of irreps_out)
    from e3nn import o3
    ir_out = o3.Irreps(op["irreps_out"])
    j_0o = next(j for j, (_, ir) in enumerate(ir_out) if str(ir) == "0o")
    ins = next(i for i in op["instructions"] if i["l_sh"] == 0 and i["i_in"] == 0)
    ins["i_out"] = j_0o
    op["nonzero_blocks"].append([0, j_0o])
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="violates parity"):
        load_bundle(d)


@pytest.mark.parametrize("edit, message", [
    (lambda w: w.pop("e3cnn.basis.angular.1.1.1"), "missing tensor e3cnn.basis.angular.1.1.1"),
    (lambda w: w.pop("e3cnn.basis.radial"), "missing tensor e3cnn.basis.radial"),
    (lambda w: w.update({"e3cnn.basis.angular.1.1.1": w["e3cnn.basis.angular.1.1.1"][:, :, :4].clone()}), "shape"),
    (lambda w: w.update({"e3cnn.basis.radial": w["e3cnn.basis.radial"].float()}), "expected torch.float64"),
    (lambda w: w.update({"e3cnn.l0.conv1.radial_weights": w["e3cnn.l0.conv1.radial_weights"].double()}),
     "expected torch.float32"),
    (lambda w: w.update({"e3cnn.l0.conv1.radial_weights": w["e3cnn.l0.conv1.radial_weights"][:, 1:].clone()}),
     "shape"),
])
def test_loader_refuses_bad_basis_or_weights(tmp_path, edit, message):
    d = _copy(tmp_path, "b")
    W = load_file(str(d / "weights.safetensors"))
    edit(W)
    save_file(W, str(d / "weights.safetensors"))
    with pytest.raises(BundleError, match=message):
        load_bundle(d)


def test_path_weights_round_trip_through_json():
    m = json.loads((TINY / "manifest.json").read_text())
    pws = [i["path_weight"] for op in _conv_ops(m["e3cnn"]) for i in op["instructions"]]
    assert all(math.isfinite(p) and p > 0 for p in pws) and len(set(pws)) > 3
