"""The refiner's training loss (paper §Loss Function): L = L_Recon (L2) + L_LPIPS + λ0 · L_Gram, λ0 = 0.1.

L_Gram compares Gram matrices of ImageNet VGG16 features at relu1_2 / relu2_2 / relu3_3 / relu4_3 / relu5_3 with
Difix's per-layer weights (difix_facts.md §4). Both backbones (LPIPS-vgg and the Gram VGG16) load torchvision's
ImageNet weights offline through `dualdiff3d_ns.perceptual.ensure_backbone`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dualdiff3d_ns.perceptual import ensure_backbone

VGG16_GRAM_LAYERS: Dict[str, int] = {"relu1_2": 3, "relu2_2": 8, "relu3_3": 15, "relu4_3": 22, "relu5_3": 29}
"""Index in torchvision `vgg16().features` of each ReLU whose output feeds the Gram loss (Difix's layers)."""
DIFIX_GRAM_WEIGHTS: List[float] = [1 / 2.6, 1 / 4.8, 1 / 3.7, 1 / 5.6, 10 / 1.5]
"""Difix's per-layer weights, in the order of VGG16_GRAM_LAYERS."""
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def gram_matrices(features: torch.Tensor) -> torch.Tensor:
    """Per-image Gram matrices G = F Fᵀ of features [B, d, h, w] -> [B, d, d] (F viewed as [d, h·w])."""
    flat = features.flatten(2).float()
    return flat @ flat.transpose(1, 2)


def gram_loss_from_features(
    pred: Sequence[torch.Tensor], target: Sequence[torch.Tensor], weights: Sequence[float]
) -> torch.Tensor:
    """Σ_l w_l · mean((G_l(pred) − G_l(target))²) / (d_l · h_l · w_l), Difix's normalisation per layer."""
    if not (len(pred) == len(target) == len(weights)):
        raise ValueError(f"gram loss: {len(pred)} predicted, {len(target)} target feature maps, {len(weights)} weights")
    total = pred[0].new_zeros((), dtype=torch.float32)
    for fp, ft, w in zip(pred, target, weights):
        d, h, wd = fp.shape[1:]
        diff = gram_matrices(fp) - gram_matrices(ft)
        total = total + w * diff.pow(2).mean() / (d * h * wd)
    return total


class VGG16Features(nn.Module):
    """Frozen ImageNet VGG16 `features` up to relu5_3, returning the Gram layers' activations for [0, 1] images."""

    def __init__(self, layers: Sequence[int] = tuple(VGG16_GRAM_LAYERS.values())) -> None:
        super().__init__()
        from torchvision.models import VGG16_Weights, vgg16

        ensure_backbone("vgg16")  # torchvision then finds the weights in its hub cache, offline
        self.layers = sorted(int(i) for i in layers)
        self.features = vgg16(weights=VGG16_Weights.IMAGENET1K_V1).features[: self.layers[-1] + 1]
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()

    def forward(self, images: torch.Tensor) -> List[torch.Tensor]:
        x = (images - self.mean) / self.std
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self.layers:
                out.append(x)
        return out


@dataclass
class RefinerLossConfig:
    """Weights of the refiner's training loss (paper: 1 · L2 + 1 · LPIPS + 0.1 · Gram)."""

    lambda_l2: float = 1.0
    """Weight of L_Recon = mean squared error between refined view and ground truth, on [-1, 1] images (Difix)."""
    lambda_lpips: float = 1.0
    """Weight of L_LPIPS (LPIPS-vgg, the lpips package, on [-1, 1] images as in Difix)."""
    lambda_gram: float = 0.1
    """λ0: weight of L_Gram (paper 0.1; Difix used 1)."""
    gram_weights: List[float] = field(default_factory=lambda: list(DIFIX_GRAM_WEIGHTS))
    """Per-layer Gram weights for relu1_2, relu2_2, relu3_3, relu4_3, relu5_3 (Difix's)."""
    gram_crop: int = 400
    """Side (px) of the random square crop, the same for prediction and target, the Gram loss sees (Difix: 400);
    images smaller than this are used whole."""
    gram_warmup_steps: int = 0
    """Gram loss off for the first steps (the paper says nothing: 0; Difix: 2000)."""


class RefinerLoss(nn.Module):
    """L = λ_l2 · L2 + λ_lpips · LPIPS + λ0 · Gram; `forward(refined, target, step, generator)` -> (loss, terms)."""

    def __init__(self, config: RefinerLossConfig) -> None:
        super().__init__()
        if len(config.gram_weights) != len(VGG16_GRAM_LAYERS):
            raise ValueError(f"RefinerLossConfig.gram_weights: need {len(VGG16_GRAM_LAYERS)} weights "
                             f"({list(VGG16_GRAM_LAYERS)}), got {len(config.gram_weights)}")
        self.config = config
        self.lpips = None
        if config.lambda_lpips > 0:
            import lpips

            ensure_backbone("vgg16")
            self.lpips = lpips.LPIPS(net="vgg", verbose=False)
            self.lpips.requires_grad_(False).eval()
        self.vgg = VGG16Features() if config.lambda_gram > 0 else None

    def _crop(self, refined, target, generator):
        size = self.config.gram_crop
        h, w = refined.shape[-2:]
        if h <= size and w <= size:
            return refined, target
        ch, cw = min(size, h), min(size, w)
        top = int(torch.randint(0, h - ch + 1, (1,), generator=generator))
        left = int(torch.randint(0, w - cw + 1, (1,), generator=generator))
        sl = (..., slice(top, top + ch), slice(left, left + cw))
        return refined[sl], target[sl]

    def forward(self, refined: torch.Tensor, target: torch.Tensor, step: int = 0,
                generator: torch.Generator | None = None):
        """refined, target: [B, 3, H, W] in [0, 1]. Returns (total loss, dict of the unweighted terms, detached)."""
        cfg = self.config
        refined, target = refined.float(), target.float()
        terms: Dict[str, torch.Tensor] = {}
        total = refined.new_zeros(())
        if cfg.lambda_l2 > 0:
            terms["l2"] = F.mse_loss(refined * 2 - 1, target * 2 - 1)
            total = total + cfg.lambda_l2 * terms["l2"]
        if self.lpips is not None:
            terms["lpips"] = self.lpips(refined * 2 - 1, target * 2 - 1).mean()
            total = total + cfg.lambda_lpips * terms["lpips"]
        if self.vgg is not None and step >= cfg.gram_warmup_steps:
            pred_c, target_c = self._crop(refined, target, generator)
            terms["gram"] = gram_loss_from_features(self.vgg(pred_c), self.vgg(target_c), cfg.gram_weights)
            total = total + cfg.lambda_gram * terms["gram"]
        return total, {k: v.detach() for k, v in terms.items()}
