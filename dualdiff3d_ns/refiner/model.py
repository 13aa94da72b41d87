"""The DualDiff refiner (paper §DualDiff): structure + appearance SD-Turbo UNets, shared VAE encoder, one step.

A rendered novel view is encoded by the frozen VAE encoder, its latent sampled from the posterior (K samples,
optionally with forward-process noise), denoised in one step at the fixed timestep t by the structure UNet whose
self-attention reads the appearance UNet's tokens of the reference view (SAA), and decoded by the skip + LoRA VAE
decoder. Difix-mode runs the structure branch alone (optionally with Difix's joint-view reference mixing).
"""

from __future__ import annotations

import contextlib
import math
import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers import DDPMScheduler, UNet2DConditionModel
from diffusers.models.autoencoders.vae import DiagonalGaussianDistribution
from diffusers.utils.torch_utils import randn_tensor
from torch import nn

from dualdiff3d_ns.errors import DualDiff3DError
from .attention import SAAStore, attn1_layers, set_saa_processors
from .config import DualDiffConfig
from .cuda_graphs import UNetGraphs
from .tiny_autoencoder import TINY_AUTOENCODER_CLASS, TinySkipAutoencoder
from .vae import SkipAutoencoder, init_kwargs

PROMPT_TOKENS = 77  # CLIP context length: Difix pads/truncates its prompt to 77 tokens


class RefinerInputError(DualDiff3DError, ValueError):
    """Images passed to the refiner have the wrong shape, batch or value range."""


@dataclass
class AppearanceFeatures:
    """Appearance-branch tokens H_app of `num_refs` reference views, one (num_refs, n, d) tensor per attn1 layer.

    Computed once per reference by `DualDiffRefiner.cache_appearance` and reused for all K samples and all views
    that share the reference.
    """

    tokens: dict[str, torch.Tensor]
    num_refs: int


def _check_images(name: str, images: torch.Tensor) -> None:
    if not torch.is_tensor(images) or images.ndim != 4 or images.shape[1] != 3:
        shape = tuple(images.shape) if torch.is_tensor(images) else type(images).__name__
        raise RefinerInputError(f"{name} must be a float tensor [B, 3, H, W] in [0, 1], got {shape}")
    if not images.is_floating_point():
        raise RefinerInputError(f"{name} must be a float tensor in [0, 1], got dtype {images.dtype}")
    if images.shape[0] == 0 or images.shape[2] == 0 or images.shape[3] == 0:
        raise RefinerInputError(f"{name} is empty: shape {tuple(images.shape)}")


class DualDiffRefiner(nn.Module):
    """Two-branch one-step refiner; `refine(rendered, refs, num_samples=K, generator=g) -> [B, K, 3, H, W]`.

    Modules: `structure_unet`, `appearance_unet` (None when built in Difix-mode), `vae` (SkipAutoencoder);
    buffer `prompt_embeds` (1, 77, cross_attention_dim), the cached embedding of the fixed prompt.
    Construct weights through `dualdiff3d_ns.refiner.load_refiner` / `build_refiner`.
    """

    def __init__(self, config: DualDiffConfig, prompt_embeds: torch.Tensor | None = None) -> None:
        super().__init__()
        self.config = config
        unet_kwargs = init_kwargs(UNet2DConditionModel, config.unet_layout)
        self.structure_unet = UNet2DConditionModel(**unet_kwargs)
        self.appearance_unet = UNet2DConditionModel(**unet_kwargs) if config.mode == "dualdiff" else None
        vae_layout = config.vae_layout
        autoencoder = TinySkipAutoencoder if vae_layout.get("_class_name") == TINY_AUTOENCODER_CLASS else SkipAutoencoder
        self.vae = autoencoder(
            vae_layout,
            gamma=config.gamma,
            skip_init=config.skip_init,
            ignore_skip=config.ignore_skip,
            lora_rank=config.lora_rank,
            lora_alpha=config.lora_alpha,
            lora_targets=config.lora_targets,
        )
        if prompt_embeds is None:
            # Random stand-in for the CLIP embedding (random-weight models); real ones come from the loaders.
            generator = torch.Generator(device="cpu").manual_seed(0)
            shape = (1, PROMPT_TOKENS, self.structure_unet.config.cross_attention_dim)
            prompt_embeds = torch.randn(shape, generator=generator, device="cpu").to(torch.empty(0).device)
        self.register_buffer("prompt_embeds", prompt_embeds)
        with torch.device("cpu"):  # the scheduler's tables are host tensors, also when modules are built on meta
            self.scheduler = DDPMScheduler(**init_kwargs(DDPMScheduler, config.scheduler_layout))
        # Custom timesteps: the step goes from t straight to x0 (previous timestep -1 => abar_prev = 1).
        self.scheduler.set_timesteps(timesteps=[config.timestep])
        self.store = SAAStore()
        set_saa_processors(self.structure_unet, self.store, "structure")
        if self.appearance_unet is not None:
            set_saa_processors(self.appearance_unet, self.store, "appearance")
        self._timesteps: dict[torch.device, torch.Tensor] = {}
        self._graphs = UNetGraphs() if config.cuda_graph else None
        self.requires_grad_(False)
        self.eval()

    # ------------------------------------------------------------------ properties and set-up
    @property
    def device(self) -> torch.device:
        return self.prompt_embeds.device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.structure_unet.parameters()).dtype

    @property
    def image_multiple(self) -> int:
        """Processed H and W are padded to a multiple of this (pad_multiple and the VAE factor)."""
        return math.lcm(self.config.pad_multiple, self.vae.downsample_factor)

    def finalize(self, device: torch.device | str | None = None) -> "DualDiffRefiner":
        """Merge LoRA (if configured), move to `device` in the configured weight dtype, set memory format."""
        device = torch.device(device) if device is not None else self.device
        if self.config.merge_lora:
            self.vae.merge_lora()
        self.to(device=device, dtype=self.config.torch_dtype(device))
        if self.config.channels_last:
            self.to(memory_format=torch.channels_last)
        self.reset_cuda_graphs()
        return self

    def merge_lora(self) -> None:
        """Fold the decoder LoRA into its base weights (faster decode; the model can no longer be saved)."""
        self.vae.merge_lora()

    def reset_cuda_graphs(self) -> None:
        """Drop captured graphs (needed after replacing parameter tensors, e.g. loading other weights)."""
        self._graphs = UNetGraphs() if self.config.cuda_graph else None

    # ------------------------------------------------------------------ contexts
    def _autocast(self):
        if self.device.type == "cuda" and self.config.autocast:
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _sdpa(self):
        if not self.config.sdpa_backends:
            return contextlib.nullcontext()
        from torch.nn.attention import SDPBackend, sdpa_kernel

        return sdpa_kernel([getattr(SDPBackend, name) for name in self.config.sdpa_backends])

    def _timestep(self, device: torch.device) -> torch.Tensor:
        # Kept on the device: no host->device copy per call (and none inside a CUDA-graph capture).
        if device not in self._timesteps:
            self._timesteps[device] = torch.tensor([self.config.timestep], device=device)
        return self._timesteps[device]

    def _memory_format(self, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.config.channels_last else x

    # ------------------------------------------------------------------ pre/post-processing
    def _process_hw(self, images: torch.Tensor) -> tuple[int, int]:
        return tuple(self.config.process_size) if self.config.process_size else tuple(images.shape[-2:])

    def _to_model_input(self, images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """[0, 1] images -> resized to `size` if needed, [-1, 1], padded to `image_multiple`, model dtype/device."""
        x = images.to(device=self.device, dtype=torch.float32)
        if tuple(x.shape[-2:]) != tuple(size):
            x = F.interpolate(x, size=size, mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
        x = x * 2 - 1
        m = self.image_multiple
        pad_h, pad_w = -x.shape[-2] % m, -x.shape[-1] % m
        if pad_h or pad_w:
            # Reflection keeps image statistics at the border (zeros would read as a dark frame to the VAE).
            mode = "reflect" if pad_h < x.shape[-2] and pad_w < x.shape[-1] else "replicate"
            x = F.pad(x, (0, pad_w, 0, pad_h), mode=mode)
        return self._memory_format(x.to(self.dtype))

    def _to_images(self, decoded: torch.Tensor, size: tuple[int, int], out_hw: tuple[int, int]) -> torch.Tensor:
        x = decoded[..., : size[0], : size[1]].float()
        if tuple(size) != tuple(out_hw):
            x = F.interpolate(x, size=out_hw, mode="bicubic", align_corners=False, antialias=True)
        return (x.clamp(-1, 1) + 1) / 2

    # ------------------------------------------------------------------ stages
    def encode(self, x: torch.Tensor, keep_skips: bool = True):
        """Model-input images -> (VAE posterior, encoder skip activations)."""
        return self.vae.encode(x, keep_skips=keep_skips)

    def _scale(self, latents: torch.Tensor) -> torch.Tensor:
        return (latents - self.vae.shift_factor) * self.vae.scaling_factor

    def decode_step(self, eps: torch.Tensor, latents: torch.Tensor, skips) -> torch.Tensor:
        """The one denoising step and the decoder: eps at timestep t -> x0 (scheduler step, or the skip-connected
        step of `config.latent_skip`) -> decoded [-1, 1]."""
        if self.config.latent_skip:
            abar = self.scheduler.alphas_cumprod[self.config.timestep].item()
            x0 = latents - math.sqrt((1 - abar) / abar) * eps.float()
        else:
            x0 = self.scheduler.step(eps.float(), self.config.timestep, latents).pred_original_sample
        x0 = x0 / self.vae.scaling_factor + self.vae.shift_factor
        return self.vae.decode(self._memory_format(x0.to(self.dtype)), skips)

    def residual_base(self, x: torch.Tensor, latents: torch.Tensor, skips) -> torch.Tensor:
        """`config.image_residual`: x − D(x_t) for the K noised latents x_t of each image (decoded by the same one-step
        path with ε = 0); added to the decoded step it gives x + D(x0) − D(x_t), what the UNet's ε changed."""
        num_samples = latents.shape[0] // x.shape[0]
        x = x.float().repeat_interleave(num_samples, dim=0) if num_samples > 1 else x.float()
        return x - self.decode_step(torch.zeros_like(latents), latents, skips).float()

    def sample_latents(self, posterior, num_samples: int, generator=None) -> torch.Tensor:
        """K scaled posterior samples per image, sample-major within an image: (B * K, c, h, w) in fp32."""
        params = posterior.parameters.float()
        if num_samples > 1:
            params = params.repeat_interleave(num_samples, dim=0)
        return self._scale(DiagonalGaussianDistribution(params).sample(generator=generator))

    def add_noise(self, latents: torch.Tensor, generator=None) -> torch.Tensor:
        """x_t = z + s (sqrt(abar_t) z + sqrt(1 - abar_t) eps - z), s = noise_strength (s = 0: Difix's x_t = z)."""
        strength = self.config.noise_strength
        if strength == 0:
            return latents
        noise = randn_tensor(latents.shape, generator=generator, device=latents.device, dtype=latents.dtype)
        noisy = self.scheduler.add_noise(latents, noise, self._timestep(latents.device))
        return latents + strength * (noisy - latents)

    def _unet_forward(self, unet: nn.Module, latents: torch.Tensor, timestep: torch.Tensor) -> torch.Tensor:
        prompt = self.prompt_embeds.to(latents.dtype).expand(latents.shape[0], -1, -1)
        with self._sdpa():
            return unet(latents, timestep, encoder_hidden_states=prompt, return_dict=False)[0]

    def _structure_eps(self, latents, mode: str, tokens=None, num_views: int = 2) -> torch.Tensor:
        latents = self._memory_format(latents.to(self.dtype))
        timestep = self._timestep(latents.device)

        def run(lat, toks):
            with self.store.attend(mode, toks, num_views):
                return self._unet_forward(self.structure_unet, lat, timestep)

        if self._graphs is not None and latents.is_cuda:
            try:
                return self._graphs.run(run, latents, tokens, tag=(mode, num_views))
            except Exception as err:  # capture can fail on exotic setups: fall back to eager, say so once
                warnings.warn(f"CUDA-graph capture of the structure UNet failed ({err!r}); running eagerly")
                self._graphs = None
        return run(latents, tokens)

    def cache_appearance(self, refs: torch.Tensor) -> AppearanceFeatures:
        """Run the appearance branch once on reference views [B_ref, 3, H', W'] in [0, 1]; reusable features.

        The reference latent is the posterior mean at timestep t without noise, so the features do not depend on
        a sample and serve all K samples (and every view sharing the reference).
        """
        if self.appearance_unet is None:
            raise RefinerInputError("this refiner was built in Difix-mode (no appearance branch): "
                                    "load it with mode='dualdiff' for DualDiff refinement")
        _check_images("refs", refs)
        with torch.no_grad(), self._autocast():
            x = self._to_model_input(refs, self._process_hw(refs))
            posterior, _ = self.encode(x, keep_skips=False)
            latents = self._memory_format(self._scale(posterior.mode().float()).to(self.dtype))
            with self.store.record() as tokens:
                self._unet_forward(self.appearance_unet, latents, self._timestep(latents.device))
        missing = set(attn1_layers(self.structure_unet)) - set(tokens)
        if missing:
            raise RuntimeError(f"appearance pass produced no tokens for {sorted(missing)[:4]}")
        return AppearanceFeatures(tokens=dict(tokens), num_refs=refs.shape[0])

    # ------------------------------------------------------------------ the refinement
    @torch.no_grad()
    def refine(
        self,
        rendered: torch.Tensor,
        refs: torch.Tensor | None = None,
        num_samples: int | None = None,
        generator: torch.Generator | None = None,
        *,
        appearance: AppearanceFeatures | None = None,
        mode: str | None = None,
    ) -> torch.Tensor:
        """Refine rendered novel views [B, 3, H, W] in [0, 1] with their closest real views.

        refs: [B or 1, 3, H', W'] in [0, 1] (DualDiff: any size; Difix reference mixing: resized to the view's).
        num_samples: K (default `config.num_samples`); the K samples of a view run as one batch and differ by the
            posterior sample and the forward noise (seeded by `generator` -> reproducible).
        appearance: features from `cache_appearance(refs)` to reuse instead of `refs` (DualDiff-mode).
        mode: "dualdiff" | "difix" for this call (default `config.mode`).
        Returns [B, K, 3, H, W] in [0, 1], float32, on `rendered`'s device.
        """
        _check_images("rendered", rendered)
        mode = mode or self.config.mode
        num_samples = int(num_samples or self.config.num_samples)
        if num_samples < 1:
            raise RefinerInputError(f"num_samples must be >= 1, got {num_samples}")
        batch, out_hw = rendered.shape[0], tuple(rendered.shape[-2:])
        if refs is not None:
            _check_images("refs", refs)
            if refs.shape[0] not in (1, batch):
                raise RefinerInputError(f"refs batch must be 1 or {batch} (rendered batch), got {refs.shape[0]}")
        if mode == "dualdiff":
            if appearance is None:
                if refs is None:
                    raise RefinerInputError("DualDiff-mode needs reference views (refs) or cached appearance features")
                appearance = self.cache_appearance(refs)
            if appearance.num_refs not in (1, batch):
                raise RefinerInputError(f"appearance features of {appearance.num_refs} refs for {batch} views")
        elif mode == "difix":
            if self.config.difix_reference and refs is None:
                raise RefinerInputError("Difix reference mixing (difix_reference=True) needs reference views")
        else:
            raise RefinerInputError(f"mode must be 'dualdiff' or 'difix', got {mode!r}")

        size = self._process_hw(rendered)
        with self._autocast():
            x = self._to_model_input(rendered, size)
            posterior, skips = self.encode(x)
            latents = self.add_noise(self.sample_latents(posterior, num_samples, generator), generator)
            if mode == "dualdiff":
                eps = self._structure_eps(latents, "saa", appearance.tokens)
            elif self.config.difix_reference:
                eps = self._difix_reference_eps(latents, refs, x.shape[-2:], size, num_samples, generator)
            else:
                eps = self._structure_eps(latents, "self")
            decoded = self.decode_step(eps, latents, skips)
            if self.config.image_residual:
                decoded = decoded.float() + self.residual_base(x, latents, skips)
        images = self._to_images(decoded, size, out_hw)
        return images.view(batch, num_samples, *images.shape[1:]).to(rendered.device)

    def _difix_reference_eps(self, latents, refs, padded_hw, size, num_samples, generator) -> torch.Tensor:
        # Difix mv_unet: each sample is the pair (view, reference) b-major; attn1 attends over both, the rest
        # runs per view; only the view's prediction is kept. The reference latent is sampled like Difix does.
        batch = latents.shape[0] // num_samples
        x_ref = self._to_model_input(refs, size)
        if tuple(x_ref.shape[-2:]) != tuple(padded_hw):
            raise RefinerInputError(f"reference padded to {tuple(x_ref.shape[-2:])}, view to {tuple(padded_hw)}")
        ref_posterior, _ = self.encode(x_ref, keep_skips=False)
        ref_params = ref_posterior.parameters
        if ref_params.shape[0] == 1 and batch > 1:
            ref_params = ref_params.expand(batch, *ref_params.shape[1:])
        ref_latents = self.sample_latents(DiagonalGaussianDistribution(ref_params), num_samples, generator)
        pairs = torch.stack([latents, ref_latents], dim=1).flatten(0, 1)
        eps = self._structure_eps(pairs, "joint", num_views=2)
        return eps.unflatten(0, (latents.shape[0], 2))[:, 0]
