"""DualDiff refiner configuration (paper §DualDiff): one dataclass plus the SD-Turbo and tiny layouts.

The SD-Turbo dicts are the diffusers configs of `stabilityai/sd-turbo` (SD 2.1 layout, see
the model cards of stabilityai/sd-turbo and nvidia/difix), embedded so that random full-size models can be built offline.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, Literal

import torch

from dualdiff3d_ns.errors import DualDiff3DError
from dualdiff3d_ns.paper import NUM_REFINE_SAMPLES, REFINER_MODES, RefinerMode

EMBEDDED = "embedded"
"""The weights name of the refiner shipped in the package (what load_refiner("embedded") and load_refiner(None) load;
its folder: loading.EMBEDDED_WEIGHTS_DIR)."""
EMBEDDED_PURPOSE = "a demo for procedural scenes"
"""What the embedded refiner is good for, in five words every message about it uses."""

# diffusers `UNet2DConditionModel` config of sd-turbo (= SD 2.1 layout; `attention_head_dim` holds head counts).
SD_TURBO_UNET_CONFIG: dict[str, Any] = {
    "sample_size": 64,
    "in_channels": 4,
    "out_channels": 4,
    "center_input_sample": False,
    "flip_sin_to_cos": True,
    "freq_shift": 0,
    "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
    "mid_block_type": "UNetMidBlock2DCrossAttn",
    "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
    "only_cross_attention": False,
    "block_out_channels": [320, 640, 1280, 1280],
    "layers_per_block": 2,
    "downsample_padding": 1,
    "mid_block_scale_factor": 1,
    "act_fn": "silu",
    "norm_num_groups": 32,
    "norm_eps": 1e-05,
    "cross_attention_dim": 1024,
    "attention_head_dim": [5, 10, 20, 20],
    "use_linear_projection": True,
    "dual_cross_attention": False,
    "upcast_attention": False,
    "num_class_embeds": None,
    "resnet_time_scale_shift": "default",
}

# diffusers `AutoencoderKL` config of sd-turbo (the SD VAE, 8x down-sampling).
SD_TURBO_VAE_CONFIG: dict[str, Any] = {
    "in_channels": 3,
    "out_channels": 3,
    "down_block_types": ["DownEncoderBlock2D"] * 4,
    "up_block_types": ["UpDecoderBlock2D"] * 4,
    "block_out_channels": [128, 256, 512, 512],
    "layers_per_block": 2,
    "act_fn": "silu",
    "latent_channels": 4,
    "norm_num_groups": 32,
    "sample_size": 768,
    "scaling_factor": 0.18215,
    "force_upcast": True,
}

# sd-turbo's scheduler file (written for Euler) as Difix loads it: into a `DDPMScheduler`.
SD_TURBO_SCHEDULER_CONFIG: dict[str, Any] = {
    "num_train_timesteps": 1000,
    "beta_start": 0.00085,
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "prediction_type": "epsilon",
    "timestep_spacing": "trailing",
    "steps_offset": 1,
    "clip_sample": False,
    "set_alpha_to_one": False,
}

# Same block types as SD-Turbo, small widths: CPU tests run in milliseconds. Two cross-attention down/up blocks
# keep attn1 layers in down, mid and up blocks; three VAE blocks with distinct widths exercise the skip wiring.
TINY_UNET_CONFIG: dict[str, Any] = {
    **SD_TURBO_UNET_CONFIG,
    "sample_size": 8,
    "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D"],
    "up_block_types": ["CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
    "block_out_channels": [32, 64],
    "layers_per_block": 1,
    "cross_attention_dim": 32,
    "attention_head_dim": [2, 4],
}

TINY_VAE_CONFIG: dict[str, Any] = {
    **SD_TURBO_VAE_CONFIG,
    "down_block_types": ["DownEncoderBlock2D"] * 3,
    "up_block_types": ["UpDecoderBlock2D"] * 3,
    "block_out_channels": [16, 32, 64],
    "layers_per_block": 1,
    "norm_num_groups": 8,
    "sample_size": 32,
}

# The `small` layout (issue 6; the embedded refiner until 2026-12-21): SD-Turbo's block types at CPU-trainable widths,
# 1.49 M params per UNet.
# Three UNet levels (attention at the two finest, as SD's three of four), one layer per block; a 4x VAE keeps
# the latent of a 160x120 view at 40x30 so SAA attends over enough tokens to copy reference detail.
SMALL_UNET_CONFIG: dict[str, Any] = {
    **SD_TURBO_UNET_CONFIG,
    "sample_size": 32,
    "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
    "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
    "block_out_channels": [32, 64, 64],
    "layers_per_block": 1,
    "norm_num_groups": 16,
    "cross_attention_dim": 64,
    "attention_head_dim": [2, 4, 4],
}

SMALL_VAE_CONFIG: dict[str, Any] = {
    **SD_TURBO_VAE_CONFIG,
    "down_block_types": ["DownEncoderBlock2D"] * 3,
    "up_block_types": ["UpDecoderBlock2D"] * 3,
    "block_out_channels": [32, 64, 64],
    "layers_per_block": 1,
    "norm_num_groups": 16,
    "sample_size": 128,
}

# The TAEF2 layout (issue 11): the pretrained tiny autoencoder of madebyollin/taesd (TAESD layout + TAEF2's pool
# branch, 32 latent channels at 1/8, 1.34 M parameters per half; `tiny_autoencoder.py`) with the small UNets at 32
# latent channels. Latent scale and shift: TAEF2's latents on 12 LLFF frames (6 fern, 6 flower) have mean 0.056 and
# std 0.862, so (z - 0.056) * 1.16 has zero mean and unit variance, the scale the forward noise assumes.
TAEF2_UNET_CONFIG: dict[str, Any] = {**SMALL_UNET_CONFIG, "in_channels": 32, "out_channels": 32}
TAEF2_VAE_CONFIG: dict[str, Any] = {
    "_class_name": "TinyAutoencoder",
    "latent_channels": 32,
    "width": 64,
    "scaling_factor": 1.16,
    "shift_factor": 0.056,
}

SIZE_PRESETS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "sd-turbo": (SD_TURBO_UNET_CONFIG, SD_TURBO_VAE_CONFIG),
    "small": (SMALL_UNET_CONFIG, SMALL_VAE_CONFIG),
    "taef2": (TAEF2_UNET_CONFIG, TAEF2_VAE_CONFIG),
    "tiny": (TINY_UNET_CONFIG, TINY_VAE_CONFIG),
}

MODES = REFINER_MODES
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
WeightDtype = Literal["auto", "float32", "bfloat16", "float16"]
"""DualDiffConfig.dtype: "auto" or a DTYPES name (the type lists them for the CLI's choices)."""


RUNTIME_FIELDS: tuple[str, ...] = ("timestep", "noise_strength", "gamma", "ignore_skip", "process_size", "pad_multiple",
                                   "dtype", "autocast", "merge_lora", "sdpa_backends", "channels_last", "cuda_graph")
"""DualDiffConfig fields that may differ from what the weights were trained or saved with (load_refiner overrides
them); the others are the layout (size, UNet / VAE configs, LoRA, prompt, the step's form) and must match the weights.
The RRO loop's rro.refiner options are these fields (dualdiff3d_ns.rro.config.RefinerOptions)."""


class RefinerConfigError(DualDiff3DError, ValueError):
    """A DualDiffConfig field (or a config.json written from one) has a value the refiner cannot use."""


@dataclass
class DualDiffConfig:
    """DualDiff refiner (paper §DualDiff). Defaults are the paper's / Difix's released settings."""

    mode: RefinerMode = "dualdiff"
    """"dualdiff": structure + appearance branch joined by SAA; "difix": the structure branch alone (ablation)."""
    difix_reference: bool = False
    """Difix-mode only: mix the reference by joint self-attention over both views, as Difix's mv_unet
    (`nvidia/difix_ref` weights) does; False = no reference (`nvidia/difix`)."""
    timestep: int = 199
    """Fixed denoising timestep t of the single step (Difix uses 199; the paper writes 200)."""
    noise_strength: float = 0.1
    """Forward-process noise added at t, in [0, 1]: 0 = Difix (the clean latent is x_t), 1 = full
    x_t = sqrt(abar_t) z + sqrt(1 - abar_t) eps. Makes the K samples differ beyond the VAE posterior sample
    (CDW's variance). Provisional: not yet measured with trained weights."""
    num_samples: int = NUM_REFINE_SAMPLES
    """Default K: refinements per view (paper K = 3), run as one batch."""
    gamma: float = 1.0
    """Scale of the encoder activations fed to the VAE skip convs (Difix gamma = 1)."""
    skip_init: float = 0.0
    """Constant initial weight of the skip 1x1 convs when built from scratch (paper: zero; Difix used 1e-5)."""
    ignore_skip: bool = False
    """Decode without the encoder->decoder skips (Difix `ignore_skip`)."""
    lora_rank: int = 4
    """Rank r of the VAE-decoder LoRA (Difix `lora_rank_vae`)."""
    lora_alpha: float = 8.0
    """LoRA alpha; scale = alpha / r = 2.0 as in Difix (peft's default alpha of 8 with r = 4)."""
    lora_targets: list[str] | None = None
    """Full module names of the decoder LoRA targets; None = Difix's rule (43 modules in the SD VAE)."""
    prompt: str = "remove degradation"
    """Fixed text prompt; its CLIP embedding is computed once when converting weights and stored."""
    size: str = "sd-turbo"
    """Layout preset for unet_config/vae_config left as None: "sd-turbo" (866 M + 84 M params), "small" (1.49 M per
    UNet + 1.01 M VAE, trained from scratch), "taef2" (the small UNets on the pretrained TAEF2 autoencoder, 2.68 M)
    or "tiny" (tests)."""
    unet_config: dict[str, Any] | None = None
    """diffusers UNet2DConditionModel config (both branches); None = the size preset's."""
    vae_config: dict[str, Any] | None = None
    """diffusers AutoencoderKL config; None = the size preset's."""
    scheduler_config: dict[str, Any] | None = None
    """diffusers DDPMScheduler config; None = sd-turbo's."""
    pad_multiple: int = 8
    """Inputs are reflect-padded to a multiple of this (at least the VAE factor) and cropped back."""
    process_size: list[int] | None = None
    """(H, W) to resize inputs to before refining and back afterwards (Difix's script: 576x1024);
    None = refine at the input resolution."""
    dtype: WeightDtype = "auto"
    """Weight dtype: "auto" = bfloat16 on CUDA, float32 on CPU; or "float32" / "bfloat16" / "float16"."""
    autocast: bool = True
    """Run under bf16 autocast on CUDA (never on CPU, where everything is fp32)."""
    merge_lora: bool = True
    """Fold the decoder LoRA into its base weights after loading (inference only; a merged model can't be saved)."""
    sdpa_backends: list[str] | None = None
    """SDPA kernels allowed in the UNets, by torch.nn.attention.SDPBackend name ("FLASH_ATTENTION",
    "EFFICIENT_ATTENTION", "CUDNN_ATTENTION", "MATH"); None = PyTorch's choice."""
    channels_last: bool = False
    """Keep UNet/VAE convolutions in channels_last memory format."""
    cuda_graph: bool = False
    """Replay the structure UNet from captured CUDA graphs (one per input shape); CUDA only."""
    latent_skip: bool = False
    """The one step as x0 = x_t − √((1−ᾱ_t)/ᾱ_t)·ε_θ (a skip-connected step: a UNet that predicts ε = 0 returns its
    input latent) instead of DDPM's x0 = (x_t − √(1−ᾱ_t)·ε_θ)/√ᾱ_t. For from-scratch UNets on a pretrained
    autoencoder (size "taef2"): with zero-initialised UNet outputs the untrained refiner is the autoencoder itself."""
    image_residual: bool = False
    """Return the input plus what the UNet's ε changed in image space: x + D(x0) − D(x_t), with x_t the step's
    (noised) input latent decoded through the same decoder and skips. With latent_skip and zero UNet outputs the
    untrained refiner returns its input unchanged at any noise_strength, so an autoencoder that costs PSNR (TAEF2:
    −0.1…−0.3 dB on LLFF renders) no longer bounds the refiner, and the K samples differ only where the UNet
    responds to the noise. Costs one more decoder pass per sample."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise RefinerConfigError(f"DualDiffConfig.mode must be one of {MODES}, got {self.mode!r}")
        if self.size not in SIZE_PRESETS:
            raise RefinerConfigError(f"DualDiffConfig.size must be one of {tuple(SIZE_PRESETS)}, got {self.size!r}")
        steps = SD_TURBO_SCHEDULER_CONFIG["num_train_timesteps"]
        if not (isinstance(self.timestep, int) and 0 <= self.timestep < steps):
            raise RefinerConfigError(
                f"DualDiffConfig.timestep must be an integer in [0, {steps - 1}], got {self.timestep}")
        if not (math.isfinite(self.gamma) and self.gamma >= 0.0):
            raise RefinerConfigError(f"DualDiffConfig.gamma must be a finite number >= 0, got {self.gamma}")
        if not 0.0 <= self.noise_strength <= 1.0:
            raise RefinerConfigError(f"DualDiffConfig.noise_strength must be in [0, 1], got {self.noise_strength}")
        if self.num_samples < 1:
            raise RefinerConfigError(f"DualDiffConfig.num_samples must be >= 1, got {self.num_samples}")
        if self.dtype != "auto" and self.dtype not in DTYPES:
            raise RefinerConfigError(
                f"DualDiffConfig.dtype must be 'auto' or one of {tuple(DTYPES)}, got {self.dtype!r}")
        if self.pad_multiple < 1:
            raise RefinerConfigError(f"DualDiffConfig.pad_multiple must be >= 1, got {self.pad_multiple}")
        if self.process_size is not None:
            if len(self.process_size) != 2 or min(self.process_size) < 1:
                raise RefinerConfigError(f"DualDiffConfig.process_size must be (H, W), got {self.process_size}")
            self.process_size = [int(s) for s in self.process_size]
        if self.lora_targets is not None:
            self.lora_targets = list(self.lora_targets)
        if self.sdpa_backends is not None:
            from torch.nn.attention import SDPBackend

            self.sdpa_backends = list(self.sdpa_backends)
            bad = [b for b in self.sdpa_backends if not hasattr(SDPBackend, b)]
            if bad:
                raise RefinerConfigError(f"DualDiffConfig.sdpa_backends: unknown SDPBackend name(s) {bad}")

    @property
    def unet_layout(self) -> dict[str, Any]:
        """The UNet config in effect (unet_config, else the size preset's); a copy."""
        return json.loads(json.dumps(self.unet_config or SIZE_PRESETS[self.size][0]))

    @property
    def vae_layout(self) -> dict[str, Any]:
        """The VAE config in effect (vae_config, else the size preset's); a copy."""
        return json.loads(json.dumps(self.vae_config or SIZE_PRESETS[self.size][1]))

    @property
    def scheduler_layout(self) -> dict[str, Any]:
        """The scheduler config in effect (scheduler_config, else sd-turbo's); a copy."""
        return dict(self.scheduler_config or SD_TURBO_SCHEDULER_CONFIG)

    def torch_dtype(self, device: torch.device | str) -> torch.dtype:
        """Weight dtype on `device` ("auto": bf16 on CUDA, fp32 elsewhere)."""
        if self.dtype == "auto":
            return torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32
        return DTYPES[self.dtype]

    def to_dict(self) -> dict[str, Any]:
        """All fields, with the layouts resolved (a saved checkpoint does not depend on future presets)."""
        data = dataclasses.asdict(self)
        data.update(unet_config=self.unet_layout, vae_config=self.vae_layout, scheduler_config=self.scheduler_layout)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> "DualDiffConfig":
        """Build from a dict (e.g. our config.json); unknown fields are an error naming them and `source`."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise RefinerConfigError(f"{source}: unknown DualDiffConfig field(s) {unknown}; known: {sorted(names)}")
        return cls(**data)

    def replace(self, **changes: Any) -> "DualDiffConfig":
        """A copy with some fields changed (validated like a new config)."""
        data = dataclasses.asdict(self)
        data.update(changes)
        return DualDiffConfig.from_dict(data, source="DualDiffConfig.replace")
