import sys
from pathlib import Path

import pytest
import torch

TRAIN = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TRAIN))

from e3pose_train.bundle import clone_e3cnn, export_bundle, load_bundle  # noqa: E402
from e3pose_train.e3cnn import E3CNN, E3CNNConfig  # noqa: E402
from e3pose_train.unet import UNet, UNetConfig, randomize_batchnorm  # noqa: E402

torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture(scope="session")
def tiny_models():
    """Random tiny U-Net (with non-trivial BN) and tiny E3CNN, f32, eval."""
    torch.manual_seed(123)
    unet = UNet(UNetConfig.tiny(16))
    randomize_batchnorm(unet, torch.Generator().manual_seed(7))
    e3 = E3CNN(E3CNNConfig.tiny())
    return unet.eval(), e3.eval()


@pytest.fixture(scope="session")
def tiny_bundle(tiny_models, tmp_path_factory):
    unet, e3 = tiny_models
    d = export_bundle(tmp_path_factory.mktemp("bundle") / "tiny", unet, e3, "test-tiny")
    manifest, W = load_bundle(d)
    return d, manifest, W


@pytest.fixture(scope="session")
def e3_f64(tiny_models):
    return clone_e3cnn(tiny_models[1], torch.float64)


@pytest.fixture(scope="session")
def unet_f64(tiny_models):
    u = UNet(tiny_models[0].config)
    u.load_state_dict(tiny_models[0].state_dict())
    return u.double().eval()


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a-b| / max(max |b|, tiny)."""
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))
