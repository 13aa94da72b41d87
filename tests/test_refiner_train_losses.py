"""The refiner's training loss (paper §Loss Function): L2 + LPIPS + 0.1 · Gram on VGG16 features."""

from __future__ import annotations

import pytest
import torch

from dualdiff3d_ns.refiner.train import (
    DIFIX_GRAM_WEIGHTS,
    VGG16_GRAM_LAYERS,
    RefinerLoss,
    RefinerLossConfig,
    VGG16Features,
    gram_loss_from_features,
)

torch.set_num_threads(1)


def test_gram_loss_equals_a_hand_computation_on_random_features():
    g = torch.Generator().manual_seed(0)
    shapes = [(2, 3, 4, 5), (2, 6, 2, 3)]
    pred = [torch.randn(s, generator=g) for s in shapes]
    target = [torch.randn(s, generator=g) for s in shapes]
    weights = [0.7, 2.0]
    expected = 0.0
    for fp, ft, w in zip(pred, target, weights):
        b, d, h, wd = fp.shape
        layer = 0.0
        for n in range(b):
            for i in range(d):
                for j in range(d):
                    gp = sum(float(fp[n, i].flatten()[k] * fp[n, j].flatten()[k]) for k in range(h * wd))
                    gt = sum(float(ft[n, i].flatten()[k] * ft[n, j].flatten()[k]) for k in range(h * wd))
                    layer += (gp - gt) ** 2
        expected += w * layer / (b * d * d) / (d * h * wd)
    assert float(gram_loss_from_features(pred, target, weights)) == pytest.approx(expected, rel=1e-5)


def test_gram_loss_is_zero_for_equal_features_and_rejects_mismatched_lists():
    f = [torch.randn(1, 4, 3, 3)]
    assert float(gram_loss_from_features(f, f, [1.0])) == 0.0
    with pytest.raises(ValueError, match="weights"):
        gram_loss_from_features(f, f, [1.0, 2.0])


def test_vgg16_features_are_difix_layers_from_offline_imagenet_weights(lpips_weights_dir):
    vgg = VGG16Features()
    assert vgg.layers == [3, 8, 15, 22, 29] and list(VGG16_GRAM_LAYERS) == [
        "relu1_2", "relu2_2", "relu3_3", "relu4_3", "relu5_3"]
    feats = vgg(torch.rand(1, 3, 32, 32))
    assert [f.shape[1] for f in feats] == [64, 128, 256, 512, 512]
    assert [f.shape[-1] for f in feats] == [32, 16, 8, 4, 2]
    assert all(float(f.min()) >= 0 for f in feats)  # ReLU outputs
    # Real ImageNet weights, not a random init: the first conv equals the shipped backbone tensor.
    import numpy as np

    with np.load(lpips_weights_dir / "lpips_vgg16.npz") as data:
        assert torch.equal(vgg.features[0].weight, torch.from_numpy(data["features.0.weight"]))


def test_loss_is_l2_plus_lpips_plus_a_tenth_of_gram(lpips_weights_dir):
    loss_fn = RefinerLoss(RefinerLossConfig())
    assert loss_fn.config.lambda_gram == 0.1 and loss_fn.config.gram_weights == DIFIX_GRAM_WEIGHTS
    g = torch.Generator().manual_seed(0)
    target = torch.rand(2, 3, 32, 32, generator=g)
    refined = (target + 0.2 * torch.randn(2, 3, 32, 32, generator=g)).clamp(0, 1)
    total, terms = loss_fn(refined, target)
    assert set(terms) == {"l2", "lpips", "gram"} and all(float(v) > 0 for v in terms.values())
    assert float(total) == pytest.approx(float(terms["l2"] + terms["lpips"] + 0.1 * terms["gram"]), rel=1e-5)
    assert float(terms["l2"]) == pytest.approx(float(((refined * 2 - 1) - (target * 2 - 1)).pow(2).mean()), rel=1e-6)
    same, _ = loss_fn(target, target)
    assert float(same) == pytest.approx(0.0, abs=1e-6)
    # Warm-up: the Gram term is off before gram_warmup_steps.
    warm = RefinerLoss(RefinerLossConfig(lambda_lpips=0.0, gram_warmup_steps=10))
    assert set(warm(refined, target, step=3)[1]) == {"l2"} and set(warm(refined, target, step=10)[1]) == {"l2", "gram"}
