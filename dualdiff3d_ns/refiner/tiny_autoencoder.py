"""A pretrained tiny image autoencoder (TAESD layout, e.g. TAEF2) as the refiner's VAE (paper §DualDiff Overview).

The layout is TAESD's (madebyollin/taesd, MIT): 3x3 convs of width 64, residual blocks of three convs, stride-2
convs down, nearest x2 upsampling + conv up, a soft clamp tanh(x/3)*3 on the latent; TAEF2 (32 latent channels at
1/8) adds a "pool" branch to the three blocks at the lowest resolution of encoder and decoder (1x1 conv 64->256, no
bias, GroupNorm(4, 256), ReLU, 1x1 conv 256->64, no bias, added to the block input). diffusers 0.43's
`AutoencoderTiny` has no such branch, so it cannot hold these weights; this module keeps the original
`nn.Sequential` indices under `encoder.layers.*` / `decoder.layers.*`, so the released state dicts load strictly.

`TinySkipAutoencoder` has the interface of `vae.SkipAutoencoder` (encode -> (posterior, skips), decode(latents,
skips), scaling/shift factors, decoder LoRA): the refiner's structure branch decodes through zero-initialised 1x1
skip convs from the encoder's four resolutions (so decoder(encoder(x)) is the pretrained reconstruction at
initialisation) and a peft LoRA on the decoder convs. The encoder is deterministic: its "posterior" has zero
variance (log-variance -30, as diffusers clamps it), so the K samples of a view differ by the forward noise alone.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from diffusers.models.autoencoders.vae import DiagonalGaussianDistribution
from torch import nn

from dualdiff3d_ns.errors import DualDiff3DError
from .vae import DecoderLoRA, _add_per_group

TINY_AUTOENCODER_CLASS = "TinyAutoencoder"
"""`_class_name` of a vae_config that selects this autoencoder (diffusers' configs name their class the same way)."""
ENCODER_FILE = "taef2_encoder.pth"
DECODER_FILE = "taef2_decoder.pth"
DETERMINISTIC_LOGVAR = -30.0  # diffusers clamps log-variances to [-30, 20]: std = exp(-15), i.e. none
POOL_BLOCKS = {"encoder": (11, 12, 13), "decoder": (3, 4, 5)}
"""Sequential indices of the blocks with TAEF2's pool branch (the three at 1/8 resolution)."""


class TinyAutoencoderWeightsError(DualDiff3DError, ValueError):
    """A tiny-autoencoder weights file is missing, unreadable or not of the expected layout (the message says which)."""


class Clamp(nn.Module):
    """TAESD's soft clamp of the latent: tanh(x / 3) * 3."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x / 3) * 3


class Block(nn.Module):
    """TAESD's residual block: relu(conv3(relu(conv2(relu(conv1(x))))) + x), with TAEF2's optional pool branch
    x <- x + pool(x) before it."""

    def __init__(self, channels: int, pool: bool = False, pool_channels: int = 256, pool_groups: int = 4) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1),
        )
        self.pool = nn.Sequential(
            nn.Conv2d(channels, pool_channels, 1, bias=False), nn.GroupNorm(pool_groups, pool_channels), nn.ReLU(),
            nn.Conv2d(pool_channels, channels, 1, bias=False),
        ) if pool else None
        self.fuse = nn.ReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.pool is not None:
            x = x + self.pool(x)
        return self.fuse(self.conv(x) + x)


def _conv(c_in: int, c_out: int, **kwargs) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 3, padding=1, **kwargs)


class TinyEncoder(nn.Module):
    """[0, 1] images [B, 3, H, W] -> latents [B, c, H/8, W/8]; `forward` also returns the activations after the
    blocks of each resolution (1, 1/2, 1/4, 1/8), the decoder skips' inputs."""

    SKIP_AFTER = (1, 5, 9, 13)  # layer index whose output is the skip activation of resolution 1, 1/2, 1/4, 1/8

    def __init__(self, latent_channels: int = 32, width: int = 64) -> None:
        super().__init__()
        pool = POOL_BLOCKS["encoder"]
        layers: list[nn.Module] = [_conv(3, width), Block(width)]
        for start in (2, 6, 10):
            layers.append(_conv(width, width, stride=2, bias=False))
            layers += [Block(width, pool=start + 1 + i in pool) for i in range(3)]
        layers.append(_conv(width, latent_channels))
        self.layers = nn.Sequential(*layers)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        skips = []
        x = images
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i in self.SKIP_AFTER:
                skips.append(x)
        return x, skips


class TinyDecoder(nn.Module):
    """Latents -> [0, 1]-range images (TAESD's decoder), plus bias-free 1x1 skip convs `skip_conv_{1..4}` that add
    the encoder's activations at resolutions 1/8, 1/4, 1/2, 1 before the decoder's blocks there (Difix's wiring)."""

    SKIP_BEFORE = (3, 8, 13, 18)  # layer index before which skip_conv_{j+1} adds the encoder's resolution-j input

    def __init__(self, latent_channels: int = 32, width: int = 64, gamma: float = 1.0, skip_init: float = 0.0) -> None:
        super().__init__()
        pool = POOL_BLOCKS["decoder"]
        layers: list[nn.Module] = [Clamp(), _conv(latent_channels, width), nn.ReLU()]
        layers += [Block(width, pool=3 + i in pool) for i in range(3)]
        for _ in range(2):
            layers += [nn.Upsample(scale_factor=2), _conv(width, width, bias=False)]
            layers += [Block(width) for _ in range(3)]
        layers += [nn.Upsample(scale_factor=2), _conv(width, width, bias=False), Block(width), _conv(width, 3)]
        self.layers = nn.Sequential(*layers)
        for j in range(len(self.SKIP_BEFORE)):
            conv = nn.Conv2d(width, width, kernel_size=1, bias=False)
            nn.init.constant_(conv.weight, skip_init)
            self.add_module(f"skip_conv_{j + 1}", conv)
        self.gamma = gamma

    def forward(self, latents: torch.Tensor, skips: list[torch.Tensor] | None = None) -> torch.Tensor:
        x = latents
        for i, layer in enumerate(self.layers):
            if skips is not None and i in self.SKIP_BEFORE:
                j = self.SKIP_BEFORE.index(i)
                # skips are ordered finest first (encoder order); decoder stage j is resolution 1/8, 1/4, 1/2, 1.
                x = _add_per_group(x, getattr(self, f"skip_conv_{j + 1}")(skips[len(skips) - 1 - j] * self.gamma))
            x = layer(x)
        return x


class TinySkipAutoencoder(DecoderLoRA, nn.Module):
    """Tiny pretrained autoencoder with decoder skips and LoRA, behind `SkipAutoencoder`'s interface.

    Images cross this module in the refiner's [-1, 1] convention; TAESD works on [0, 1] internally.
    """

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
        latent = int(vae_config.get("latent_channels", 32))
        width = int(vae_config.get("width", 64))
        self.encoder = TinyEncoder(latent, width)
        self.decoder = TinyDecoder(latent, width, gamma, skip_init)
        self.quant_conv = None
        self.post_quant_conv = None
        self.scaling_factor = float(vae_config.get("scaling_factor", 1.0))
        self.shift_factor = float(vae_config.get("shift_factor", 0.0))
        self.downsample_factor = 8
        self.ignore_skip = ignore_skip
        self.lora_targets: list[str] = []
        if lora_rank > 0:
            self.inject_lora(default_lora_targets(self) if lora_targets is None else list(lora_targets), lora_rank,
                             lora_alpha)

    def encode(self, images: torch.Tensor, keep_skips: bool = True):
        """Images in [-1, 1] -> (zero-variance posterior over the latents, skip activations or None)."""
        latents, skips = self.encoder((images + 1) / 2)
        logvar = torch.full_like(latents, DETERMINISTIC_LOGVAR)
        return DiagonalGaussianDistribution(torch.cat([latents, logvar], dim=1)), (skips if keep_skips else None)

    def decode(self, latents: torch.Tensor, skips: list[torch.Tensor] | None) -> torch.Tensor:
        """Latents -> images in about [-1, 1] (through the skips of the encoded images unless ignore_skip)."""
        return self.decoder(latents, None if self.ignore_skip else skips) * 2 - 1

    def load_pretrained(self, folder: str | os.PathLike) -> "TinySkipAutoencoder":
        """Load `taef2_encoder.pth` / `taef2_decoder.pth` from `folder` strictly (skip convs and LoRA untouched)."""
        folder = Path(folder)
        for part, file in (("encoder", ENCODER_FILE), ("decoder", DECODER_FILE)):
            state = read_pretrained_state(folder / file, part)
            layers = getattr(self, part).layers
            expected = _base_state(layers)
            _check_layout(state, expected, folder / file, part)
            with torch.no_grad():
                for key, value in state.items():
                    expected[key].copy_(value.to(expected[key].dtype))
        return self


def _base_state(layers: nn.Module) -> dict[str, torch.Tensor]:
    """State of `layers` under the released file's keys (peft's `.base_layer.` removed, LoRA tensors left out)."""
    return {k.replace(".base_layer.", "."): v for k, v in layers.state_dict(keep_vars=True).items() if ".lora_" not in k}


def read_pretrained_state(path: Path, part: str) -> dict[str, torch.Tensor]:
    """The tensors of a released TAESD-layout `.pth` (a plain state dict, read weights-only)."""
    if not path.is_file():
        raise TinyAutoencoderWeightsError(f"{path}: tiny autoencoder {part} weights not found (expected {ENCODER_FILE} "
                                          f"and {DECODER_FILE} in that folder, e.g. TAEF2 of madebyollin/taesd)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many types for a damaged or foreign file
        raise TinyAutoencoderWeightsError(f"{path}: not a readable PyTorch state dict ({type(err).__name__}: "
                                          f"{str(err).splitlines()[0][:200]})") from None
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        raise TinyAutoencoderWeightsError(f"{path}: expected a state dict of tensors, got {type(state).__name__}")
    return state


def _check_layout(state: dict[str, torch.Tensor], expected: dict[str, torch.Tensor], path: Path, part: str) -> None:
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
              for k in sorted(set(state) & set(expected)) if state[k].shape != expected[k].shape]
    if missing or unexpected or shapes:
        # The two released files differ in their first/last keys: say so when the other one was given.
        swapped = {"encoder": "19.weight", "decoder": "14.weight"}[part] in state
        hint = f" (this looks like the {'decoder' if part == 'encoder' else 'encoder'} file)" if swapped else ""
        parts = [f"{len(x)} {what} {x[:4]}" for what, x in (("missing key(s)", missing), ("unexpected key(s)", unexpected),
                                                              ("shape mismatch(es)", shapes)) if x]
        raise TinyAutoencoderWeightsError(f"{path}: not a TAEF2-layout {part}{hint}: " + "; ".join(parts))


def default_lora_targets(module: nn.Module) -> list[str]:
    """Every conv of the decoder (3x3 and the skip 1x1s) gets LoRA, as Difix's rule does for the SD decoder."""
    return [name for name, m in module.named_modules() if name.startswith("decoder.") and isinstance(m, nn.Conv2d)]
