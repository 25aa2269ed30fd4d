"""U-Net sanity and export round trip; bundle manifest and loader refusals."""

import json
import shutil

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from conftest import rel_err
from e3pose_train import reference as ref
from e3pose_train.bundle import BundleError, FORMAT, VERSION, expected_shapes, load_bundle, load_torch_models
from e3pose_train.unet import (
    UNet,
    UNetConfig,
    batchnorm_layers_in_forward_order,
    randomize_batchnorm,
    recalibrate_batchnorm,
)


def test_unet_shapes_and_softmax():
    torch.manual_seed(0)
    for cfg in (UNetConfig.tiny(16), UNetConfig(levels=3, features=[2, 3, 5], input_grid=[8, 16, 12])):
        net = UNet(cfg).eval()
        x = torch.rand(2, 1, *cfg.input_grid)
        logits = net(x)
        assert logits.shape == (2, 3, *cfg.input_grid)
        p = net.predict(x)
        assert torch.allclose(p.sum(1), torch.ones(2, *cfg.input_grid), atol=1e-6)
        assert (p >= 0).all()
    with pytest.raises(ValueError):
        UNetConfig(levels=4, features=[16, 32, 64, 128], input_grid=[60, 64, 64])  # not divisible by 8


def test_batchnorm_calibration_gives_each_layer_the_statistics_of_its_inference_input():
    torch.manual_seed(3)
    cfg = UNetConfig(levels=3, features=[3, 4, 5], input_grid=[16, 16, 16])
    net = UNet(cfg)
    randomize_batchnorm(net, torch.Generator().manual_seed(4))
    views = [torch.rand(16, 16, 16) ** (1 + k) for k in range(3)]
    prefixes = [f"enc{n}" for n in range(3)] + [f"dec{n}" for n in (1, 0)]
    assert [m for m in batchnorm_layers_in_forward_order(net)] == \
        [(net.enc if p.startswith("enc") else net.dec)[int(p[3])].bn for p in prefixes]

    def input_stats(model):
        with torch.no_grad():
            vals = [model.eval().forward_values(v[None, None]) for v in views]
        out = {}
        for p in prefixes:
            x = torch.cat([v[p + ".elu2"].double().transpose(0, 1).reshape(v[p + ".elu2"].shape[1], -1)
                           for v in vals], dim=1)
            out[p] = (x.mean(1), x.var(1))
        return out

    def bn_of(model, p):
        return (model.enc if p.startswith("enc") else model.dec)[int(p[3])].bn

    stale = input_stats(net)
    assert not torch.allclose(bn_of(net, "enc0").running_mean.double(), stale["enc0"][0], atol=1e-3)
    recalibrate_batchnorm(net, views)
    assert not net.training
    # measured in eval mode afterwards: every layer normalises what it now receives
    for p, (mean, var) in input_stats(net).items():
        bn = bn_of(net, p)
        assert torch.allclose(bn.running_mean.double(), mean, rtol=1e-4, atol=1e-6), p
        assert torch.allclose(bn.running_var.double(), var, rtol=1e-4, atol=1e-7), p
    with pytest.raises(ValueError, match="at least one view"):
        recalibrate_batchnorm(net, [])


def test_unet_presets():
    assert UNetConfig.paper().features == [16, 32, 64, 128]
    assert UNetConfig.light().features == [8, 16, 32, 64]
    def block(ci, c):  # two 3x3x3 convs with bias + BN affine
        return 27 * ci * c + c + 27 * c * c + c + 2 * c
    f = [16, 32, 64, 128]
    want = block(1, 16) + sum(block(f[n - 1], f[n]) for n in range(1, 4))
    want += sum(block(f[n] + f[n + 1], f[n]) for n in range(3)) + 16 * 3 + 3
    n = sum(p.numel() for p in UNet(UNetConfig.paper()).parameters())
    assert n == want == 1460323


def test_upsample_formula_is_torch_trilinear_align_corners_false():
    x = torch.randn(2, 3, 3, 4, 5, dtype=torch.float64)
    want = F.interpolate(x, scale_factor=2, mode="trilinear", align_corners=False)
    assert rel_err(ref.upsample2(x), want) < 1e-14
    # and it is not the align_corners=True rule
    other = F.interpolate(x, scale_factor=2, mode="trilinear", align_corners=True)
    assert rel_err(ref.upsample2(x), other) > 1e-2


def test_unet_bundle_round_trip_all_values(tiny_bundle, unet_f64):
    _, manifest, W = tiny_bundle
    x = torch.rand(1, 1, 16, 16, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = unet_f64.forward_values(x)
    got = ref.run_unet(manifest, W, x)
    assert list(got) == list(want)
    for k in want:
        assert rel_err(got[k], want[k]) < 1e-6, k


def test_unet_concat_order_matters(tiny_bundle, unet_f64):
    """Mutation check: swapping the documented [skip, upsampled] order (12
    channels either way, so shapes still fit) breaks the round trip."""
    _, manifest, W = tiny_bundle
    m = json.loads(json.dumps(manifest))
    cat = next(op for op in m["unet"]["ops"] if op["type"] == "concat")
    assert cat["inputs"] == ["enc0", "dec0.up"]
    cat["inputs"] = cat["inputs"][::-1]
    x = torch.rand(1, 1, 16, 16, 16, dtype=torch.float64)
    with torch.no_grad():
        want = unet_f64(x)
    assert rel_err(ref.run_unet(manifest, W, x)["logits"], want) < 1e-6
    assert rel_err(ref.run_unet(m, W, x)["logits"], want) > 1e-2


def test_bn_folding_is_exercised(tiny_models, tiny_bundle):
    unet, _ = tiny_models
    _, _, W = tiny_bundle
    bn = unet.enc[0].bn
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    assert torch.allclose(W["unet.enc0.bn.scale"], scale)
    assert torch.allclose(W["unet.enc0.bn.shift"], bn.bias - bn.running_mean * scale)
    assert (W["unet.enc0.bn.scale"] - 1).abs().max() > 0.05  # not an identity BN


def test_manifest_contents(tiny_bundle):
    _, m, W = tiny_bundle
    assert m["format"] == FORMAT and m["version"] == VERSION
    for key in ("data", "git_commit", "date", "metrics", "exporter"):
        assert key in m["provenance"]
    p = m["preprocessing"]
    assert (p["brain_threshold"], p["eye_threshold"], p["crop_fraction"]) == (0.9, 0.8, 0.6)
    assert p["unet_grid"] == [16, 16, 16] and p["e3cnn_input"] == [12, 12, 12] and p["unet_spacing_mm"] == 3.0
    e = m["e3cnn"]
    assert e["output_convention"]["rows"] == ["e_x", "e_y", "e_z"]
    assert e["output_convention"]["row_irreps"] == ["1e", "1o", "1o"]
    types = [op["type"] for op in e["ops"]]
    assert types.count("e3pool") == 1 and types.count("gate") == 4 and types.count("e3norm") == 4
    assert types[-2:] == ["e3conv", "output_heads"]
    names = set()
    for net in ("unet", "e3cnn"):
        for op in m[net]["ops"]:
            for k in ("weight", "bias", "scale", "shift", "kernel", "radial_weights", "self_connection"):
                if isinstance(op.get(k), str):
                    names.add(op[k])
    basis = {k for k in W if k.startswith("e3cnn.basis.")}
    assert names == set(W) - basis, "every non-basis tensor is named by exactly the ops"
    assert basis == set(expected_shapes(m)) - names, "the basis tensors are exactly those the instructions need"
    assert all(t.dtype == (torch.float64 if k in basis else torch.float32) for k, t in W.items())


def _copy(tmp_path, src, name="b"):
    d = tmp_path / name
    shutil.copytree(src, d)
    return d


def _edit_manifest(d, fn):
    m = json.loads((d / "manifest.json").read_text())
    fn(m)
    (d / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize("mutation, message", [
    (lambda m: m.update(format="something-else"), "not an e3pose bundle"),
    (lambda m: m.update(version=3), "version 3 unsupported"),
    (lambda m: m.update(version=1), "compact encoding needs bundle version 2"),
    (lambda m: m["e3cnn"]["ops"].insert(3, {"type": "e3dropout", "inputs": ["l0.conv1"], "output": "x"}),
     "unknown e3cnn op type"),
    (lambda m: m["unet"]["ops"].__setitem__(0, {**m["unet"]["ops"][0], "kernel_size": 5}), "does not fit"),
    (lambda m: m["e3cnn"]["ops"][0].update(irreps_out="1x0e"), "irreps"),
    (lambda m: m["e3cnn"]["output_convention"].update(rotation="svd"), "unknown rotation rule 'svd'"),
    (lambda m: m["e3cnn"]["output_convention"].update(rotation=["svd_cross_vectors"]), "unknown rotation rule"),
    (lambda m: m["e3cnn"].update(output_convention="svd_cross_vectors"), "output_convention must be an object"),
])
def test_loader_refuses_bad_manifest(tmp_path, tiny_bundle, mutation, message):
    d = _copy(tmp_path, tiny_bundle[0])
    _edit_manifest(d, mutation)
    with pytest.raises(BundleError, match=message):
        load_bundle(d)


def test_loader_refuses_bad_tensors(tmp_path, tiny_bundle):
    src = tiny_bundle[0]
    W = load_file(str(src / "weights.safetensors"))
    for name, edit, message in [
        ("missing", lambda w: w.pop("e3cnn.l1.conv2.radial_weights"), "missing tensor"),
        ("f64", lambda w: w.update({"unet.head.bias": w["unet.head.bias"].double()}), "expected torch.float32"),
        ("shape", lambda w: w.update({"e3cnn.l0.norm1.weight": w["e3cnn.l0.norm1.weight"][:-1].clone()}), "shape"),
    ]:
        d = _copy(tmp_path, src, name)
        w = dict(W)
        edit(w)
        save_file(w, str(d / "weights.safetensors"))
        with pytest.raises(BundleError, match=message):
            load_bundle(d)


def test_torch_state_round_trip(tiny_bundle, tiny_models):
    d, _, _ = tiny_bundle
    unet, e3 = tiny_models
    u2, e2 = load_torch_models(d)
    x = torch.rand(1, 1, 16, 16, 16)
    xe = torch.rand(1, 1, 12, 12, 12)
    with torch.no_grad():
        assert torch.equal(u2(x), unet(x))
        assert torch.equal(e2(xe), e3(xe))


def test_the_rotation_rule_travels_in_the_manifest(tmp_path, tiny_models):
    from e3pose_train.bundle import export_bundle, rotation_rule_of
    unet, e3 = tiny_models
    d = export_bundle(tmp_path / "cross", unet, e3, "test-cross", rotation_rule="svd_cross_vectors")
    manifest, _ = load_bundle(d)
    assert manifest["e3cnn"]["output_convention"]["rotation"] == "svd_cross_vectors"
    assert rotation_rule_of(manifest) == "cross"
    with pytest.raises(ValueError, match="rotation_rule"):
        export_bundle(tmp_path / "bad", unet, e3, "test-bad", rotation_rule="cross")
