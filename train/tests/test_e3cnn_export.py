"""Dense-kernel export of the E3CNN: the bundle, run by the spec-only
interpreter (plain conv3d on the dense kernels, hand-written norm / gate /
pool / heads), must reproduce the e3nn model's forward."""


import pytest
import torch
import torch.nn.functional as F
from e3nn import o3
from e3nn.nn import BatchNorm

from conftest import rel_err
from e3pose_train import reference as ref
from e3pose_train.bundle import gate_segments
from e3pose_train.e3cnn import VoxelConv, equivariant_max_pool, make_gate, output_heads, rotation_from_vectors

ALL_IRREPS = "2x0e+1x0o+1x1e+2x1o+1x2e+1x2o"


def test_dense_kernel_reproduces_eager_voxel_conv_f64():
    torch.manual_seed(0)
    conv = VoxelConv(ALL_IRREPS, "1x0o+3x0e+1x1o+2x1e+2x2o+1x2e").double()
    x = torch.randn(2, conv.irreps_in.dim, 7, 8, 9, dtype=torch.float64)
    with torch.no_grad():
        y = conv(x)
        K, S = conv.kernel(), conv.self_connection_matrix()
        y2 = F.conv3d(x, K, padding=2) + torch.einsum("oi,bixyz->boxyz", S, x)
    assert K.shape == (conv.irreps_out.dim, conv.irreps_in.dim, 5, 5, 5)
    assert rel_err(y2, y) < 1e-12
    # the self-connection is not negligible (else the test would not see it)
    assert rel_err(F.conv3d(x, K, padding=2), y) > 1e-2


def test_nonzero_blocks_cover_kernel_and_rest_is_zero():
    torch.manual_seed(1)
    conv = VoxelConv(ALL_IRREPS, ALL_IRREPS).double()
    with torch.no_grad():
        K, S = conv.kernel(), conv.self_connection_matrix()
    nz = {tuple(p) for p in conv.nonzero_blocks()}
    offs_in = [(o, m * ir.dim) for o, (m, ir) in zip(conv.irreps_in.slices(), conv.irreps_in, strict=True)]
    offs_out = [(o, m * ir.dim) for o, (m, ir) in zip(conv.irreps_out.slices(), conv.irreps_out, strict=True)]
    n_zero = 0
    for ji, (si, _) in enumerate(offs_in):
        for jo, (so, _) in enumerate(offs_out):
            blk = K[so, si]
            if (ji, jo) in nz:
                assert blk.abs().max() > 0
            else:
                n_zero += 1
                assert blk.abs().max() == 0 and S[so, si].abs().max() == 0
    # parity selection rules do forbid some blocks here (e.g. 0e -> 1e with sh 1o)
    assert n_zero > 0


def test_cached_kernels_match_eager(tiny_models):
    _, e3 = tiny_models
    x = torch.rand(1, 1, 12, 12, 12)
    with torch.no_grad():
        y0 = e3(x)
        with e3.cached_kernels():
            y1 = e3(x)
            assert all(c._cached is not None for c in e3.convs())
        assert all(c._cached is None for c in e3.convs())
    assert rel_err(y1, y0) < 1e-5


def test_bundle_round_trip_all_values_f64(tiny_bundle, e3_f64):
    _, manifest, W = tiny_bundle
    torch.manual_seed(5)
    x = torch.rand(1, 1, 12, 12, 12, dtype=torch.float64)
    with torch.no_grad():
        want = e3_f64.forward_values(x)
        got = ref.run_e3cnn(manifest, W, x)
    assert list(got) == list(want), "value names / op order differ from the model"
    for k in want:
        assert got[k].shape == want[k].shape, k
        # only the f32 rounding of the exported kernels separates them
        assert rel_err(got[k], want[k]) < 5e-6, k


def test_bundle_round_trip_batch2_f32(tiny_bundle, tiny_models):
    _, manifest, W = tiny_bundle
    _, e3 = tiny_models
    x = torch.rand(2, 1, 12, 12, 12)
    with torch.no_grad():
        want = e3(x)
        got = ref.run_e3cnn(manifest, W, x)["vectors"]
    assert rel_err(got, want) < 1e-4


@pytest.mark.parametrize("hidden", [
    "2x0e+1x0o+1x1e+1x1o+1x2e+1x2o",
    "8x0e+8x0o+4x1e+4x1o+2x2e+2x2o",          # paper level 0
    "4x0e+4x0o+2x1e+2x1o+1x2e+1x2o",          # light level 0
    "3x0e+2x1o+1x2e",                          # no 0o, no 1e: gates directly after 0e scalars
    "1x0o+2x1e",                               # no 0e scalars at all
])
def test_gate_segments_match_e3nn(hidden):
    g = make_gate(hidden).double()
    g_in, segs = gate_segments(hidden)
    assert o3.Irreps(g_in) == g.irreps_in
    x = torch.randn(3, 4, 4, 4, g.irreps_in.dim, dtype=torch.float64)
    want = g(x)
    from e3pose_train.e3cnn import act_constants
    consts = act_constants()
    op = {"irreps_in": g_in, "irreps_out": hidden, "segments": segs}
    got = ref.gate(x.permute(0, 4, 1, 2, 3), op, consts).permute(0, 2, 3, 4, 1)
    assert rel_err(got, want) < 1e-12


def test_gate_layout_is_not_the_naive_one():
    """A reader that ignored e3nn's sort (scalars, gates, gated in hidden
    order) would misread the channels: the layouts differ."""
    g_in, _ = gate_segments("2x0e+1x0o+1x1e+1x1o+1x2e+1x2o")
    assert g_in == "1x0o+6x0e+1x1o+1x1e+1x2o+1x2e"
    naive = "2x0e+1x0o+4x0e+1x1e+1x1o+1x2e+1x2o"  # scalars + gates + gated, unsorted
    assert o3.Irreps(g_in).dim == o3.Irreps(naive).dim and g_in != naive


def test_act_constants_are_e3nn_normalize2mom():
    from e3pose_train.e3cnn import act_constants
    c = act_constants()
    z = torch.randn(2_000_000, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    for name, f in (("relu", torch.relu), ("tanh", torch.tanh), ("sigmoid", torch.sigmoid)):
        assert abs(c[name] - f(z).pow(2).mean().rsqrt().item()) < 3e-3
    assert abs(c["relu"] - 2**0.5) > 1e-4  # e3nn's Monte-Carlo value, not sqrt(2): export the digits


@pytest.mark.parametrize("irreps", ["1x0o+6x0e+1x1o+1x1e+1x2o+1x2e", "3x0e+2x0o+2x1e+1x1o+2x2e+1x2o"])
def test_instance_norm_formula_matches_e3nn(irreps):
    torch.manual_seed(2)
    bn = BatchNorm(irreps, instance=True).double()
    with torch.no_grad():
        bn.weight.copy_(0.5 + torch.rand_like(bn.weight))
        bn.bias.copy_(torch.randn_like(bn.bias))
    x = 2 + torch.randn(2, 5, 4, 6, o3.Irreps(irreps).dim, dtype=torch.float64)  # non-zero means everywhere
    want = bn(x)
    bn.eval()
    assert torch.allclose(bn(x), want)  # instance norm: no train/eval difference
    got = ref.e3norm(x.permute(0, 4, 1, 2, 3), irreps, bn.weight, bn.bias, bn.eps).permute(0, 2, 3, 4, 1)
    assert rel_err(got, want) < 1e-12


def test_instance_norm_does_not_centre_pseudoscalars():
    """Mutation check: centring 0o like 0e (a tempting mistake) disagrees with e3nn."""
    bn = BatchNorm("3x0o", instance=True).double()
    x = 2 + torch.randn(1, 4, 4, 4, 3, dtype=torch.float64)
    want = bn(x)
    xt = x.permute(0, 4, 1, 2, 3)
    right = ref.e3norm(xt, "3x0o", bn.weight, torch.zeros(0, dtype=torch.float64), bn.eps)
    wrong = ref.e3norm(xt, "3x0e", bn.weight, torch.zeros(3, dtype=torch.float64), bn.eps)
    assert rel_err(right.permute(0, 2, 3, 4, 1), want) < 1e-12
    assert rel_err(wrong.permute(0, 2, 3, 4, 1), want) > 1e-1


def test_pool_reference_matches_model_and_picks_whole_irreps():
    torch.manual_seed(4)
    irreps = ALL_IRREPS
    x = torch.randn(2, o3.Irreps(irreps).dim, 4, 6, 8, dtype=torch.float64)
    y = equivariant_max_pool(x, irreps)
    assert torch.equal(ref.e3pool(x, irreps), y)
    # each pooled l>0 copy equals the input copy at some voxel of its window (never mixed)
    off = o3.Irreps(irreps).slices()[3].start  # 2x1o block
    v = x[:, off:off + 3].reshape(2, 3, 2, 2, 3, 2, 4, 2).permute(0, 1, 2, 4, 6, 3, 5, 7).reshape(2, 3, 2, 3, 4, 8)
    d = (v - y[:, off:off + 3, ..., None]).abs().sum(1).min(-1).values
    assert d.max() == 0
    # ties: the first maximum in window order wins
    z = torch.zeros(1, 3, 2, 2, 2, dtype=torch.float64)
    z[0, 0, 0, 1, 1] = 1.0
    z[0, 1, 1, 0, 0] = -1.0  # same norm, later in window order
    assert torch.equal(equivariant_max_pool(z, "1x1o")[0, :, 0, 0, 0], torch.tensor([1.0, 0, 0], dtype=torch.float64))


def test_output_heads_definition():
    f = torch.zeros(1, 9, 2, 2, 2, dtype=torch.float64)
    f[0, 0:3, 1, 0, 1] = torch.tensor([0.0, -3.0, 4.0])  # largest pseudovector
    f[0, 0:3, 0, 0, 0] = torch.tensor([1.0, 1.0, 1.0])
    f[0, 3, ...] = 2.0          # e_y: +x everywhere with varying norm -> mean unit = +x
    f[0, 4, 0, 0, 0] = 100.0    # one voxel pointing along y, 1/8 weight despite its norm
    f[0, 6:9, ...] = 0.0        # e_z: zero field -> 0 (eps guard)
    v = output_heads(f)
    assert torch.allclose(v[0, 0], torch.tensor([0.0, -3.0, 4.0], dtype=torch.float64))
    u = torch.tensor([2.0, 100.0, 0.0], dtype=torch.float64)
    assert torch.allclose(v[0, 1], (7 * torch.tensor([1.0, 0, 0], dtype=torch.float64) + u / u.norm()) / 8)
    assert torch.equal(v[0, 2], torch.zeros(3, dtype=torch.float64))
    op = {"eps": 1e-12, "heads": [{"pool": "norm_max"}, {"pool": "mean_unit"}, {"pool": "mean_unit"}]}
    assert torch.allclose(ref.heads(f, op), v)


def test_rotation_rule():
    torch.manual_seed(6)
    R0 = o3.rand_matrix(dtype=torch.float64)
    v = (R0.T * torch.tensor([2.0, 0.5, 3.0], dtype=torch.float64)[:, None])  # rows = scaled columns of R0
    noisy = v + 1e-3 * torch.randn(3, 3, dtype=torch.float64)
    for vv, tol in ((v, 1e-12), (noisy, 1e-2)):
        R = rotation_from_vectors(vv[None])[0]
        assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
        assert abs(torch.linalg.det(R).item() - 1) < 1e-12
        assert (R - R0).abs().max() < tol
    # the pseudovector sign is free: -e_x gives the same rotation
    flipped = v.clone()
    flipped[0] = -flipped[0]
    assert torch.allclose(rotation_from_vectors(flipped[None])[0], R0, atol=1e-12)
    assert torch.allclose(ref.rotation(flipped[None])[0], R0, atol=1e-12)


def test_train_mode_drops_cache(tiny_models):
    _, e3 = tiny_models
    e3.cache_kernels()
    try:
        e3.train()
        assert all(c._cached is None for c in e3.convs())
    finally:
        e3.eval()
        e3.clear_kernel_cache()
