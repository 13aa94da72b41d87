"""Offline LPIPS: the hub cache seeded from ../shared/weights reproduces upstream's reference distances."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from dualdiff3d_ns import perceptual
from tests.conftest import shared_path


def _load(path) -> torch.Tensor:
    return torch.from_numpy(np.asarray(Image.open(path).convert("RGB")).copy()).permute(2, 0, 1)[None].float() / 255.0


@pytest.fixture(scope="module")
def seeded(lpips_weights_dir):
    perceptual.ensure_backbone("alexnet", lpips_weights_dir)
    return lpips_weights_dir


def test_seeded_cache_is_a_strict_torchvision_state_dict(seeded):
    import torchvision

    path = perceptual.hub_checkpoint_path("alexnet")
    assert path.is_file() and path.stat().st_size < 12 * 2**20  # classifier placeholders take no space
    model = torchvision.models.alexnet()
    model.load_state_dict(torch.load(path), strict=True)
    with np.load(seeded / "lpips_alexnet.npz") as data:
        assert torch.equal(model.features[0].weight, torch.from_numpy(data["features.0.weight"]))


@pytest.mark.parametrize("backend", ["lpips", "torchmetrics"])
def test_lpips_alex_reproduces_reference_pair(seeded, backend):
    ex = shared_path("data", "lpips_examples")
    ref, p0, p1 = (_load(ex / f"ex_{n}.png") for n in ("ref", "p0", "p1"))
    if backend == "lpips":
        import lpips

        net = lpips.LPIPS(net="alex", verbose=False)
        d0, d1 = (net(ref * 2 - 1, p * 2 - 1).item() for p in (p0, p1))
    else:
        from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

        metric = LearnedPerceptualImagePatchSimilarity(net_type="alex", normalize=True)
        d0, d1 = (metric(ref, p).item() for p in (p0, p1))
    assert d0 == pytest.approx(0.722, abs=0.005)
    assert d1 == pytest.approx(0.138, abs=0.005)


def test_missing_weights_give_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty-home"))
    monkeypatch.setenv(perceptual.WEIGHTS_ENV, str(tmp_path / "nowhere"))
    monkeypatch.setattr(perceptual, "_candidate_weight_dirs", lambda weights_dir: iter([tmp_path / "nowhere"]))
    with pytest.raises(perceptual.MissingWeightsError) as err:
        perceptual.ensure_backbone("vgg16")
    message = str(err.value)
    assert "vgg16-397923af.pth" in message and "lpips_vgg16.npz" in message and perceptual.WEIGHTS_ENV in message
    assert perceptual.main(["--backbones", "vgg16"]) == 2  # the console script reports it without a traceback


def test_vgg16_features_load_for_the_gram_loss(lpips_weights_dir, tmp_path, monkeypatch):
    import torchvision

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "home"))
    perceptual.ensure_backbone("vgg16", lpips_weights_dir)
    model = torchvision.models.vgg16(weights=torchvision.models.VGG16_Weights.IMAGENET1K_V1)
    with np.load(lpips_weights_dir / "lpips_vgg16.npz") as data:
        assert torch.equal(model.features[28].weight, torch.from_numpy(data["features.28.weight"]))
