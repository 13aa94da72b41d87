"""Differentiable one-step refinement for training the DualDiff refiner (paper §DualDiff, §Loss Function).

`DualDiffRefiner.refine` is inference-only (no_grad, appearance features cached without gradients). Training needs
gradients through both branches, so this module runs the same stages of the refiner, in the same order, with
autograd on: encode -> posterior sample (+ forward noise) -> appearance pass recording H_app -> SAA structure pass
-> one DDPM step to x0 -> skip decoder. No stage is re-implemented here.
"""

from __future__ import annotations

import torch
from torch import nn

from ..model import DualDiffRefiner, _check_images


def refine_for_training(
    refiner: DualDiffRefiner, rendered: torch.Tensor, refs: torch.Tensor | None, generator=None
) -> torch.Tensor:
    """One refinement per view with gradients: rendered [B,3,H,W], refs [B,3,H',W'] in [0, 1] -> [B,3,H,W] in [0,1].

    DualDiff-mode: the reference goes through the appearance branch (posterior mean, t, no noise, as in
    `cache_appearance`), whose attn1 inputs feed SAA. Difix-mode: the structure branch alone.
    `generator` may be a list of B generators, one per view (diffusers' randn_tensor): view i's posterior and
    forward noise then come from generator i alone, whatever else is in the batch (what data-parallel training needs).
    """
    _check_images("rendered", rendered)
    size, out_hw = refiner._process_hw(rendered), tuple(rendered.shape[-2:])
    x = refiner._to_model_input(rendered, size)
    posterior, skips = refiner.encode(x)
    latents = refiner.add_noise(refiner.sample_latents(posterior, 1, generator), generator)
    if refiner.config.mode == "dualdiff":
        if refs is None:
            raise ValueError("DualDiff-mode training needs the closest training view of every triplet (refs)")
        _check_images("refs", refs)
        x_ref = refiner._to_model_input(refs, refiner._process_hw(refs))
        ref_posterior, _ = refiner.encode(x_ref, keep_skips=False)
        ref_latents = refiner._memory_format(refiner._scale(ref_posterior.mode().float()).to(refiner.dtype))
        with refiner.store.record() as tokens:
            refiner._unet_forward(refiner.appearance_unet, ref_latents, refiner._timestep(ref_latents.device))
        eps = refiner._structure_eps(latents, "saa", dict(tokens))
    else:
        eps = refiner._structure_eps(latents, "self")
    decoded = refiner.decode_step(eps, latents, skips)
    if refiner.config.image_residual:
        decoded = decoded.float() + refiner.residual_base(x, latents, skips)
    return refiner._to_images(decoded, size, out_hw)


class TrainableRefiner(nn.Module):
    """The refiner as one module whose forward is `refine_for_training` (what DDP wraps)."""

    def __init__(self, refiner: DualDiffRefiner) -> None:
        super().__init__()
        self.refiner = refiner

    def forward(self, rendered: torch.Tensor, refs: torch.Tensor | None, generator=None) -> torch.Tensor:
        return refine_for_training(self.refiner, rendered, refs, generator)


def autoencode_for_training(refiner: DualDiffRefiner, images: torch.Tensor, generator=None):
    """The VAE alone, with gradients: images [B,3,H,W] in [0, 1] -> (reconstruction [B,3,H,W] in [0, 1], mean KL).

    The autoencoder stage of a from-scratch refiner (see RefinerTrainConfig.stage). The latent goes the refiner's
    own one-step path with a zero-initialised UNet (eps = 0): posterior sample, forward noise, x0 = x_t / sqrt(abar_t),
    decoder without skips (they are trained later). So the decoder learns to decode exactly what the untrained
    refiner hands it, and the refiner stage starts at the autoencoder's quality instead of a latent scaled by
    1 / sqrt(abar_t) (about 1.09 at t = 199).
    """
    _check_images("images", images)
    size = tuple(images.shape[-2:])
    x = refiner._to_model_input(images, size)
    posterior, _ = refiner.encode(x, keep_skips=False)
    latents = refiner.add_noise(refiner.sample_latents(posterior, 1, generator), generator)
    decoded = refiner.decode_step(torch.zeros_like(latents), latents, None)
    return refiner._to_images(decoded, size, size), posterior.kl().mean()


class TrainableAutoencoder(nn.Module):
    """The refiner's VAE as one module whose forward is `autoencode_for_training` (what DDP wraps)."""

    def __init__(self, refiner: DualDiffRefiner) -> None:
        super().__init__()
        self.refiner = refiner

    def forward(self, images: torch.Tensor, generator=None):
        return autoencode_for_training(self.refiner, images, generator)
