"""The shared frozen VAE encoder and the structure branch's decoder with skips and LoRA (paper §DualDiff Overview).

Built from diffusers' `AutoencoderKL`: its encoder/decoder children are re-hosted in two small modules whose
forward runs the same pieces but keeps each encoder down block's input and adds it, through a 1x1 conv scaled by
gamma, before the matching decoder up block (Difix's skip wiring, nv-tlabs/Difix3D src/model.py; docs/refiner.md). Module names
stay diffusers', so the state dict keys are Difix's: `encoder.*`, `decoder.*`, `decoder.skip_conv_{1..n}`,
`quant_conv`, `post_quant_conv`; LoRA (peft, adapter "vae_skip") renames each target's weight to
`<name>.base_layer.weight` and adds `<name>.lora_A.vae_skip.weight` / `<name>.lora_B.vae_skip.weight`.
"""

from __future__ import annotations

import inspect
from typing import Any

import torch
from diffusers import AutoencoderKL
from diffusers.models.autoencoders.vae import DiagonalGaussianDistribution
from peft import LoraConfig, inject_adapter_in_model
from peft.tuners.tuners_utils import BaseTunerLayer
from torch import nn

LORA_ADAPTER = "vae_skip"
# Difix's rule (src/model.py): decoder modules whose name ends with one of these get LoRA.
DIFIX_LORA_SUFFIXES = (
    "conv1", "conv2", "conv_in", "conv_shortcut", "conv", "conv_out",
    "skip_conv_1", "skip_conv_2", "skip_conv_3", "skip_conv_4",
    "to_k", "to_q", "to_v", "to_out.0",
)  # fmt: skip


def init_kwargs(cls: type, config: dict[str, Any]) -> dict[str, Any]:
    """The entries of a diffusers config dict that `cls.__init__` accepts (drops `_class_name`, Difix extras)."""
    params = inspect.signature(cls.__init__).parameters
    return {k: v for k, v in config.items() if k in params and k != "self"}


def skip_channels(block_out_channels: list[int]) -> list[tuple[int, int]]:
    """(in, out) channels of skip_conv_{j+1}: encoder down block n-1-j's input -> decoder up block j's input."""
    n = len(block_out_channels)
    encoder_in = [block_out_channels[0]] + list(block_out_channels[:-1])
    reversed_out = list(reversed(block_out_channels))
    decoder_in = [reversed_out[0]] + reversed_out[:-1]
    return [(encoder_in[n - 1 - j], decoder_in[j]) for j in range(n)]


def difix_lora_targets(module: nn.Module) -> list[str]:
    """Full names of the decoder modules Difix puts LoRA on (43 in the SD VAE, skip convs included)."""
    return [
        name
        for name, _ in module.named_modules()
        if "decoder" in name and any(name.endswith(suffix) for suffix in DIFIX_LORA_SUFFIXES)
    ]


class SkipEncoder(nn.Module):
    """diffusers `Encoder` pieces, run so that each down block's input is kept for the decoder skips."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.conv_in = encoder.conv_in
        self.down_blocks = encoder.down_blocks
        self.mid_block = encoder.mid_block
        self.conv_norm_out = encoder.conv_norm_out
        self.conv_act = encoder.conv_act
        self.conv_out = encoder.conv_out

    def forward(self, sample: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        sample = self.conv_in(sample)
        skips = []
        for down_block in self.down_blocks:
            skips.append(sample)
            sample = down_block(sample)
        sample = self.mid_block(sample)
        sample = self.conv_act(self.conv_norm_out(sample))
        return self.conv_out(sample), skips


class SkipDecoder(nn.Module):
    """diffusers `Decoder` pieces plus bias-free 1x1 skip convs added before each up block (Difix's decoder)."""

    def __init__(self, decoder: nn.Module, block_out_channels: list[int], gamma: float, skip_init: float) -> None:
        super().__init__()
        self.conv_in = decoder.conv_in
        self.up_blocks = decoder.up_blocks
        self.mid_block = decoder.mid_block
        self.conv_norm_out = decoder.conv_norm_out
        self.conv_act = decoder.conv_act
        self.conv_out = decoder.conv_out
        self.num_skips = len(block_out_channels)
        for j, (c_in, c_out) in enumerate(skip_channels(block_out_channels)):
            conv = nn.Conv2d(c_in, c_out, kernel_size=1, bias=False)
            nn.init.constant_(conv.weight, skip_init)
            self.add_module(f"skip_conv_{j + 1}", conv)
        self.gamma = gamma

    def forward(self, sample: torch.Tensor, skips: list[torch.Tensor] | None = None) -> torch.Tensor:
        """Decode latents (N, c, h, w); `skips` are the encoder activations of N / G images, shared by G samples."""
        sample = self.conv_in(sample)
        upscale_dtype = next(iter(self.up_blocks.parameters())).dtype
        sample = self.mid_block(sample, None).to(upscale_dtype)
        for j, up_block in enumerate(self.up_blocks):
            if skips is not None:
                skip = getattr(self, f"skip_conv_{j + 1}")(skips[self.num_skips - 1 - j] * self.gamma)
                sample = _add_per_group(sample, skip)
            sample = up_block(sample, None)
        sample = self.conv_act(self.conv_norm_out(sample))
        return self.conv_out(sample)


def _add_per_group(sample: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
    # The skip conv runs once per encoded image; its K samples share it (broadcast, no copy).
    if skip.shape[0] == sample.shape[0]:
        return sample + skip
    n, groups = sample.shape[0], skip.shape[0]
    if n % groups:
        raise ValueError(f"decoder: {n} latents cannot share skips of {groups} images")
    return (sample.view(groups, n // groups, *sample.shape[1:]) + skip[:, None]).reshape(sample.shape)


class DecoderLoRA:
    """The decoder LoRA of a skip autoencoder (peft adapter "vae_skip"): injection, the layers, merging."""

    def inject_lora(self, targets: list[str], lora_rank: int, lora_alpha: float) -> None:
        """LoRA of rank r on the named modules (zero-initialised B: the delta starts at zero)."""
        known = {name for name, _ in self.named_modules()}
        unknown = [t for t in targets if t not in known]
        if unknown:
            raise ValueError(f"VAE LoRA targets not in this VAE layout: {unknown[:8]}")
        config = LoraConfig(r=lora_rank, lora_alpha=lora_alpha, init_lora_weights="gaussian", target_modules=targets)
        inject_adapter_in_model(config, self, adapter_name=LORA_ADAPTER)
        self.lora_targets = list(targets)

    @property
    def lora_layers(self) -> list[BaseTunerLayer]:
        return [m for m in self.modules() if isinstance(m, BaseTunerLayer)]

    @property
    def lora_merged(self) -> bool:
        return any(layer.merged for layer in self.lora_layers)

    def merge_lora(self) -> None:
        """Fold the LoRA deltas into the base weights (inference: ~2x fewer decoder kernels)."""
        for layer in self.lora_layers:
            if not layer.merged:
                layer.merge()


class SkipAutoencoder(DecoderLoRA, nn.Module):
    """SD VAE with Difix's encoder->decoder skips and decoder LoRA; keys equal Difix's `vae.state_dict()`."""

    def __init__(
        self,
        vae_config: dict[str, Any],
        gamma: float = 1.0,
        skip_init: float = 0.0,
        ignore_skip: bool = False,
        lora_rank: int = 4,
        lora_alpha: float = 8.0,
        lora_targets: list[str] | None = None,
    ) -> None:
        super().__init__()
        base = AutoencoderKL(**init_kwargs(AutoencoderKL, vae_config))
        block_out_channels = list(base.config.block_out_channels)
        self.encoder = SkipEncoder(base.encoder)
        self.decoder = SkipDecoder(base.decoder, block_out_channels, gamma, skip_init)
        self.quant_conv = base.quant_conv
        self.post_quant_conv = base.post_quant_conv
        self.scaling_factor = float(base.config.scaling_factor)
        self.shift_factor = float(base.config.shift_factor or 0.0)
        self.downsample_factor = 2 ** (len(block_out_channels) - 1)
        self.ignore_skip = ignore_skip
        self.lora_targets: list[str] = []
        if lora_rank > 0:
            self.inject_lora(difix_lora_targets(self) if lora_targets is None else list(lora_targets), lora_rank,
                             lora_alpha)

    def encode(self, images: torch.Tensor, keep_skips: bool = True):
        """Images in [-1, 1] -> (posterior over unscaled latents, skip activations or None)."""
        moments, skips = self.encoder(images)
        if self.quant_conv is not None:
            moments = self.quant_conv(moments)
        return DiagonalGaussianDistribution(moments), (skips if keep_skips else None)

    def decode(self, latents: torch.Tensor, skips: list[torch.Tensor] | None) -> torch.Tensor:
        """Unscaled latents -> images in about [-1, 1]; skips of the encoded images (None: plain SD decoder)."""
        if self.post_quant_conv is not None:
            latents = self.post_quant_conv(latents)
        return self.decoder(latents, None if self.ignore_skip else skips)
