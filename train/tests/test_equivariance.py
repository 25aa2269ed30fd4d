"""Pins the l=1 axis convention and O(3) equivariance with exact lattice maps.

Convention found (e3nn 0.6, lattice built with meshgrid indexing="ij"): for a
``[B, C, X, Y, Z]`` tensor, component k of an l=1 output lies along tensor
axis 2+k. Under a signed permutation R of the voxel lattice (acting on centred
index coordinates), ``f'(a) = f(R^-1 a)`` gives 1o outputs ``R v`` and the 1e
output ``det(R) R v``; hidden features transform by e3nn's ``D(R)`` per irrep.
"""


import pytest
import torch
from e3nn import o3

from conftest import rel_err
from e3pose_train import e3cnn as e3mod
from e3pose_train.bundle import clone_e3cnn
from e3pose_train.e3cnn import E3CNN, E3CNNConfig

CASES = {
    # name: R (rows = new axes), all signed permutation matrices
    "rot90_z": [[0, -1, 0], [1, 0, 0], [0, 0, 1]],
    "rot90_x": [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
    "cycle_xyz": [[0, 0, 1], [1, 0, 0], [0, 1, 0]],
    "flip_x": [[-1, 0, 0], [0, 1, 0], [0, 0, 1]],
    "swap_xy": [[0, 1, 0], [1, 0, 0], [0, 0, 1]],          # det -1
    "inversion": [[-1, 0, 0], [0, -1, 0], [0, 0, -1]],
    "swap_xz_neg": [[0, 0, -1], [0, 1, 0], [-1, 0, 0]],    # det -1
    "perm_flip": [[0, -1, 0], [0, 0, 1], [-1, 0, 0]],       # det +1, 3-cycle with sign flips
}


def R_of(name, dtype=torch.float64):
    return torch.tensor(CASES[name], dtype=dtype)


def transform_volume(x: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """y[a] = x[R^-1 (a - c) + c] on a cubic grid, c the grid centre, by
    explicit index arithmetic (independent of permute/flip semantics)."""
    n = x.shape[-1]
    assert x.shape[-3:] == (n, n, n)
    idx = torch.arange(n, dtype=torch.float64)
    a = torch.stack(torch.meshgrid(idx, idx, idx, indexing="ij"), -1)  # [n,n,n,3]
    c = (n - 1) / 2
    src = (a - c) @ torch.linalg.inv(R.double()).T + c
    src = src.round().long()
    assert src.min() >= 0 and src.max() < n
    return x[..., src[..., 0], src[..., 1], src[..., 2]]


def D_of(irreps: str, R: torch.Tensor) -> torch.Tensor:
    """Block-diagonal representation matrix, fitted exactly from the spherical
    harmonics (Y_l(R x) = D_l(R) Y_l(x)) rather than e3nn's Euler-angle route,
    which loses ~1e-7 at the gimbal-locked 90-degree maps used here. Parity:
    D_{l,p}(R) = D_l(R) * (p (-1)^l)^[det R < 0]."""
    R = R.double()
    pts = torch.randn(64, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    det = torch.linalg.det(R)
    blocks = []
    for mul, ir in o3.Irreps(irreps):
        Y = o3.spherical_harmonics(ir.l, pts, normalize=False)
        YR = o3.spherical_harmonics(ir.l, pts @ R.T, normalize=False)
        Dl = torch.linalg.lstsq(Y, YR).solution.T  # YR^T = Dl Y^T
        if det < 0:
            Dl = Dl * (ir.p * (-1) ** ir.l)
        blocks += [Dl] * mul
    return torch.block_diag(*blocks)


def transform_field(f: torch.Tensor, irreps: str, R: torch.Tensor) -> torch.Tensor:
    """Transform a feature field: move voxels and apply D(R) per irrep block."""
    D = D_of(irreps, R).to(f.dtype)
    g = transform_volume(f, R)
    return torch.einsum("ij,bj...->bi...", D, g)


def expected_vectors(v: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """rows: e_x (1e) -> det(R) R e_x; e_y, e_z (1o) -> R e."""
    R = R.to(v.dtype)
    out = v @ R.T
    out[0] *= torch.linalg.det(R)
    return out


@pytest.fixture(scope="module")
def models(e3_f64):
    torch.manual_seed(11)
    e3_3lvl = E3CNN(E3CNNConfig(input_grid=[16] * 3, hidden=[
        "2x0e+1x0o+1x1e+1x1o+1x2e+1x2o", "2x0e+2x0o+1x1e+2x1o+1x2e+1x2o", "3x0e+1x0o+2x1e+1x1o+1x2e+2x2o"]))
    return {"tiny": (e3_f64, 12), "three_levels": (clone_e3cnn(e3_3lvl, torch.float64), 16)}


def test_e3nn_l1_representation_is_R():
    """The e3nn fact the convention rests on: D^1o(R) = R, D^1e(R) = det(R) R, (x, y, z) order."""
    torch.manual_seed(0)
    Q = o3.rand_matrix(dtype=torch.float64)  # generic rotation: e3nn's D is exact to ~1e-15 there
    for R in (Q, -Q):
        assert torch.allclose(o3.Irrep("1o").D_from_matrix(R), R, atol=1e-12)
        assert torch.allclose(o3.Irrep("1e").D_from_matrix(R), torch.linalg.det(R) * R, atol=1e-12)
        assert torch.allclose(o3.Irreps("1x2e+1x2o").D_from_matrix(R), D_of("1x2e+1x2o", R), atol=1e-10)
    for name in CASES:  # lattice maps: e3nn's Euler route is only good to ~1e-7 here
        R = R_of(name)
        assert torch.allclose(o3.Irrep("1o").D_from_matrix(R), R, atol=1e-6), name
        assert torch.allclose(o3.Irrep("1e").D_from_matrix(R), torch.linalg.det(R) * R, atol=1e-6), name
        assert torch.allclose(D_of("1x1o+1x1e", R), torch.block_diag(R, torch.linalg.det(R) * R), atol=1e-12)
    # spherical harmonics l=1 of a lattice offset are its (x, y, z) coordinates (component normalization)
    v = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    assert torch.allclose(o3.spherical_harmonics(1, v, normalize=False, normalization="component"),
                          3**0.5 * v)


def test_transform_volume_in_torch_terms():
    """The lattice maps in plain tensor operations (for readers reproducing the test)."""
    x = torch.rand(1, 2, 6, 6, 6, dtype=torch.float64)
    assert torch.equal(transform_volume(x, R_of("rot90_z")), x.flip(3).transpose(2, 3))  # y[i,j,k] = x[j,n-1-i,k]
    assert torch.equal(transform_volume(x, R_of("flip_x")), x.flip(2))
    assert torch.equal(transform_volume(x, R_of("swap_xy")), x.transpose(2, 3))
    assert torch.equal(transform_volume(x, R_of("cycle_xyz")), x.permute(0, 1, 4, 2, 3))  # y[i,j,k] = x[j,k,i]
    assert torch.equal(transform_volume(x, R_of("inversion")), x.flip(2, 3, 4))


@pytest.mark.parametrize("model", ["tiny", "three_levels"])
@pytest.mark.parametrize("case", list(CASES))
def test_output_vectors_rotate_f64(models, model, case):
    net, n = models[model]
    R = R_of(case)
    torch.manual_seed(list(CASES).index(case))
    x = torch.rand(1, 1, n, n, n, dtype=torch.float64)
    with torch.no_grad():
        v = net(x)[0]
        v_rot = net(transform_volume(x, R))[0]
    assert rel_err(v_rot, expected_vectors(v, R)) < 1e-9, (case, v, v_rot)


def test_output_vectors_rotate_f32(tiny_models):
    _, e3 = tiny_models
    torch.manual_seed(3)
    x = torch.rand(1, 1, 12, 12, 12)
    with torch.no_grad():
        v = e3(x)[0]
        for case in ("cycle_xyz", "perm_flip", "inversion"):
            R = R_of(case, torch.float32)
            assert rel_err(e3(transform_volume(x, R))[0], expected_vectors(v, R)) < 1e-5, case


@pytest.mark.parametrize("case", ["cycle_xyz", "flip_x", "perm_flip"])
def test_hidden_features_transform_by_D(e3_f64, case):
    """Every hidden value (all irrep types, incl. 2e/2o) transforms by D(R)."""
    R = R_of(case)
    torch.manual_seed(1)
    x = torch.rand(1, 1, 12, 12, 12, dtype=torch.float64)
    with torch.no_grad():
        a = e3_f64.forward_values(x)
        b = e3_f64.forward_values(transform_volume(x, R))
    hidden = e3_f64.config.hidden
    for key, irreps in [("l0.conv1", str(e3_f64.blocks[0].gate1.irreps_in)), ("l0.gate1", hidden[0]),
                        ("l0.norm2", str(e3_f64.blocks[0].gate2.irreps_in)), ("l1.pool", hidden[0]),
                        ("l1.gate2", hidden[1]), ("out.conv", "1x1e+2x1o")]:
        assert rel_err(b[key], transform_field(a[key], irreps, R)) < 1e-9, key


def test_wrong_axis_convention_is_detected(e3_f64):
    """Negative control: reading component k along axis 4-k (z, y, x) fails."""
    P = torch.tensor([[0, 0, 1], [0, 1, 0], [1, 0, 0]], dtype=torch.float64)  # axis reversal
    R = R_of("cycle_xyz")
    torch.manual_seed(2)
    x = torch.rand(1, 1, 12, 12, 12, dtype=torch.float64)
    with torch.no_grad():
        v = e3_f64(x)[0]
        v_rot = e3_f64(transform_volume(x, R))[0]
    # if the true components were (z, y, x), the prediction would be P R P applied in our reading
    wrong = expected_vectors(v @ P.T, R) @ P.T
    assert rel_err(v_rot, wrong) > 1e-2


def test_pseudovector_parity_is_detected(e3_f64):
    """Negative control: under a reflection, treating e_x as a plain vector fails."""
    R = R_of("flip_x")
    x = torch.rand(1, 1, 12, 12, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        v = e3_f64(x)[0]
        v_rot = e3_f64(transform_volume(x, R))[0]
    assert rel_err(v_rot[0], v[0] @ R.T) > 1e-1          # as a vector: wrong
    assert rel_err(v_rot[0], -(v[0] @ R.T)) < 1e-9       # as a pseudovector: right


def test_pooling_pseudoscalars_by_value_breaks_reflections(models, monkeypatch):
    """Why 0o is pooled by |value|: with max-by-value the flip test fails.
    (Needs 3 levels: from a 0e input, 0o channels are exactly zero through
    level 0, so only the level 1 -> 2 pool sees pseudoscalars.)"""
    net, n = models["three_levels"]
    real_pool = e3mod.equivariant_max_pool

    def by_value_for_0o(x, irreps, size=2):
        y = real_pool(x, irreps, size)
        off = 0
        for mul, ir in o3.Irreps(irreps):
            if ir.l == 0 and ir.p == -1:
                y[:, off:off + mul] = torch.nn.functional.max_pool3d(x[:, off:off + mul], size)
            off += mul * ir.dim
        return y

    R = R_of("flip_x")
    x = torch.rand(1, 1, n, n, n, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        ok = rel_err(net(transform_volume(x, R))[0], expected_vectors(net(x)[0], R))
        monkeypatch.setattr(e3mod, "equivariant_max_pool", by_value_for_0o)
        bad = rel_err(net(transform_volume(x, R))[0], expected_vectors(net(x)[0], R))
    assert ok < 1e-9, ok
    print("0o-by-value flip error", bad)
    assert bad > 1e-3, bad


def test_rotation_matrix_is_equivariant(e3_f64):
    """End to end, through the SVD + pseudovector-sign rule: for any lattice map R,
    R_hat(f') = R R_hat(f) diag(det R, 1, 1) (det +1 in every case). This is
    also the voxel-to-world rule of BUNDLE.md 5.4 when D is improper."""
    from e3pose_train.e3cnn import rotation_from_vectors
    x = torch.rand(1, 1, 12, 12, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        Rh = rotation_from_vectors(e3_f64(x))[0]
        for case in CASES:
            R = R_of(case)
            Rh2 = rotation_from_vectors(e3_f64(transform_volume(x, R)))[0]
            D = torch.diag(torch.stack([torch.linalg.det(R), torch.tensor(1.0).double(), torch.tensor(1.0).double()]))
            assert torch.allclose(Rh2, R @ Rh @ D, atol=1e-9), case
            assert abs(torch.linalg.det(Rh2).item() - 1) < 1e-12
