"""Training the DualDiff refiner on triplets (paper §Loss Function, §Implementation Details): `dualdiff3d-train-refiner`.

Adam (lr 2e-5, batch 8, 10k iterations: the paper's), loss L2 + LPIPS + 0.1 · Gram, bf16 autocast on CUDA,
checkpoints in our `save_refiner` format plus optimizer/step state, exact resume, tensorboard curves and sample
grids. Runs unchanged under `torchrun` (DDP over NCCL on CUDA, gloo on CPU): WORLD_SIZE > 1 starts a process group,
every rank takes its contiguous share of each global step's batch, rank 0 writes. Which triplet, crop and noise a
sample gets depends only on (seed, step, its place in the global batch), so G ranks train exactly as one process.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional

import torch
import torch.distributed as dist
import tyro

from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.paper import REFINER_TRAIN_STEPS, RefinerMode
from dualdiff3d_ns.seeding import derive_seed
from dualdiff3d_ns.torch_utils import default_device
from .. import DualDiffConfig, build_refiner, load_refiner, save_refiner
from ..model import DualDiffRefiner
from .forward import TrainableAutoencoder, TrainableRefiner
from .losses import RefinerLoss, RefinerLossConfig
from .triplets import TripletDataset, TripletsError

STATE_FILE = "trainer_state.pt"
REFINER_DIR = "refiner"
CHECKPOINTS_DIR = "checkpoints"
"""Folder of a run's checkpoints, one checkpoint_folder per saved step."""


def checkpoint_folder(output_dir: Path, step: int) -> Path:
    """The checkpoint of step `step` in a refiner training run: ``checkpoints/step-0000250/`` holding refiner/ (the
    weights, save_refiner format) and trainer_state.pt (written last: it marks a complete checkpoint)."""
    return Path(output_dir) / CHECKPOINTS_DIR / f"step-{int(step):07d}"


class TrainConfigError(DualDiff3DError, ValueError):
    """A RefinerTrainConfig field or a checkpoint to resume from is unusable (the message names it)."""


@dataclass
class RefinerTrainConfig:
    """Train the DualDiff refiner on triplets made by `dualdiff3d-make-triplets`."""

    triplets: Path = Path("triplets")
    """Triplet folder (or its manifest.json); the "train" triplets are used, "eval" ones only for sample grids."""
    output_dir: Path = Path("outputs/refiner")
    """Run folder: checkpoints/step-NNNNNNN/, tensorboard/, final/ (the last weights in our format)."""
    init_weights: Optional[Path] = None
    """Start from these weights (Difix folder / .pkl / our checkpoint, as load_refiner reads them; paper: Difix);
    None = a random-weight refiner of `size` (from scratch)."""
    size: Literal["sd-turbo", "small", "taef2", "tiny"] = "sd-turbo"
    """Layout of a from-scratch refiner (ignored with init_weights). "taef2": the embedded refiner's, small UNets on
    the pretrained TAEF2 autoencoder (needs autoencoder_weights; the one step is skip-connected, `latent_skip`)."""
    autoencoder_weights: Optional[Path] = None
    """size "taef2" from scratch: folder holding taef2_encoder.pth and taef2_decoder.pth (madebyollin/taesd, MIT),
    loaded strictly into the frozen encoder and the decoder's base weights."""
    image_residual: Optional[bool] = None
    """Set the refiner's `image_residual` (output = input + what the step changed in image space; with the
    untrained TAEF2 layout the refiner is then the identity, not the autoencoder); None = keep the loaded
    checkpoint's value (False from scratch)."""
    stage: Literal["refiner", "autoencoder"] = "refiner"
    """"refiner": the paper's training (UNets, decoder LoRA + skips; encoder frozen). "autoencoder": the VAE alone
    as an image autoencoder (encoder + decoder base, no skips) on the triplets' ground truth and renders, then its
    latent scaling factor calibrated to unit std (as SD's 0.18215 was): for a from-scratch layout this stands in
    for SD's pretrained VAE; pass its final/ as init_weights of the refiner stage."""
    zero_init_unet_out: bool = True
    """From scratch: zero both UNets' output convs, so the untrained refiner predicts eps = 0 and decodes its own
    input latent (x0 = x_t / sqrt(abar_t)): training starts near the autoencoder, not from noise (the zero-conv
    idea of ControlNet and of Difix's skips). No effect with init_weights."""
    kl_weight: float = 1e-6
    """Autoencoder stage: weight of the posterior's KL divergence to N(0, I) (SD's VAE: 1e-6)."""
    mode: RefinerMode = "dualdiff"
    """Train both branches with SAA (dualdiff) or the structure branch alone (difix, ablation)."""
    base_model: Optional[Path] = None
    """sd-turbo folder, needed when init_weights is a Difix training .pkl."""
    lr: float = 2e-5
    """Adam learning rate (paper 2e-5, constant)."""
    skip_lr_scale: float = 1.0
    """Learning-rate multiplier of the decoder's skip convs. They start at zero and Adam moves a weight by about lr
    per step, so at a fine-tuning lr they stay near zero for thousands of steps (Difix trains 10k); from scratch,
    with few steps, a larger rate lets the render's detail reach the decoder."""
    lr_schedule: Literal["constant", "cosine"] = "constant"
    """Learning rate over the steps: "constant" (the paper's), or "cosine" from lr at the first step down to
    lr · lr_final_ratio at the last (a function of the step and max_steps: a run resumed with the same max_steps
    follows the same curve; a larger max_steps stretches it)."""
    lr_final_ratio: float = 0.1
    """"cosine": the learning rate of the last step as a fraction of lr (and of the skip convs' lr)."""
    weight_decay: float = 0.0
    """Decoupled weight decay of AdamW (paper: plain Adam = 0; Difix: 1e-2)."""
    betas: List[float] = field(default_factory=lambda: [0.9, 0.999])
    """Adam betas."""
    grad_clip: float = 1.0
    """Max global gradient norm (Difix: 1.0); <= 0 disables clipping."""
    batch_size: int = 8
    """Global batch size (paper 8), split evenly over the DDP ranks."""
    max_steps: int = REFINER_TRAIN_STEPS
    """Optimizer steps (paper 10k); 0 writes the initial refiner to final/ (e.g. the untrained TAEF2 layout, which
    is its pretrained autoencoder: the "autoencoder-only" row of an evaluation)."""
    crop_size: int = 512
    """Side (px) of the random square crop taken at the same place from rendered view, ground truth and reference
    (so triplets of any size batch together); clamped to the smallest triplet."""
    flip: bool = True
    """Random horizontal flips of each training sample (render, ground truth and reference together)."""
    color_jitter: float = 0.0
    """Per-sample random colour change applied alike to render, ground truth and reference: an RGB channel
    permutation and per-channel gains in [1 - c, 1 + c] (0 = off). Few training scenes carry their own colour
    statistics, which an unaugmented refiner learns as a global colour shift (measured: fern refined greener after
    training on flower + lego); with this, colour can only come from the render and the reference."""
    train_vae_base: bool = False
    """Also train the VAE decoder's base weights (from scratch they are random; with Difix weights only the
    decoder LoRA and skip convs are trained, as in Difix). The encoder is always frozen."""
    loss: RefinerLossConfig = field(default_factory=RefinerLossConfig)
    """Loss weights (paper: 1 · L2 + 1 · LPIPS + 0.1 · Gram)."""
    mixed_precision: bool = True
    """bf16 autocast on CUDA with fp32 master weights (no effect on CPU)."""
    final_dtype: Literal["float32", "float16"] = "float32"
    """Storage dtype of the weights written to final/ (checkpoints keep float32): float16 halves the file (the
    embedded refiner's 11.7 MB instead of 23 MB); the load casts them back."""
    steps_per_save: int = 1000
    """Write a checkpoint every this many steps (and at the end)."""
    steps_per_log: int = 20
    """Log the loss terms to tensorboard every this many steps."""
    steps_per_image: int = 500
    """Write a sample grid (rendered | refined | ground truth | reference) every this many steps; 0 = never."""
    resume: Optional[Path] = None
    """Checkpoint folder to resume from (checkpoints/step-N), or "latest" = the newest in output_dir."""
    seed: int = 0
    """Seed of the initial weights, the data order, the crops and the posterior/forward noise."""
    device: Optional[str] = None
    """Torch device; None = this rank's CUDA device if available, else the CPU."""

    def __post_init__(self) -> None:
        for name in ("batch_size", "crop_size", "steps_per_save", "steps_per_log"):
            if getattr(self, name) < 1:
                raise TrainConfigError(f"RefinerTrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_steps < 0:
            raise TrainConfigError(f"RefinerTrainConfig.max_steps must be >= 0, got {self.max_steps}")
        if self.size == "taef2" and self.init_weights is None and self.resume is None and self.autoencoder_weights is None:
            raise TrainConfigError("RefinerTrainConfig.size=taef2 from scratch needs autoencoder_weights: a folder with "
                                   "taef2_encoder.pth and taef2_decoder.pth")
        if not 0.0 <= self.lr_final_ratio <= 1.0:
            raise TrainConfigError(f"RefinerTrainConfig.lr_final_ratio must be in [0, 1], got {self.lr_final_ratio}")
        if self.lr <= 0 or self.skip_lr_scale <= 0:
            raise TrainConfigError(f"RefinerTrainConfig.lr and skip_lr_scale must be > 0, got {self.lr}, "
                                   f"{self.skip_lr_scale}")


# ---------------------------------------------------------------------------------------------- distributed
@dataclass
class DistInfo:
    """This process's place in the (possibly single-process) job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Start a process group when launched by torchrun (WORLD_SIZE > 1): NCCL on CUDA, gloo on CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    info = DistInfo(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        if torch.cuda.is_available():
            torch.cuda.set_device(info.local_rank)
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return info


# ---------------------------------------------------------------------------------------------- trainer
def trainable_parameters(refiner: DualDiffRefiner, train_vae_base: bool,
                         stage: str = "refiner") -> Dict[str, torch.nn.Parameter]:
    """What training updates, by name (stable order: the optimizer state is matched by position on resume).

    Refiner stage: both UNets in full (Difix fine-tunes its UNet fully); the decoder's LoRA and skip convs; the
    decoder's base weights only when `train_vae_base`. The VAE encoder stays frozen (Difix, paper).
    Autoencoder stage: the VAE's base weights (encoder, quant convs, decoder), not its LoRA or skip convs.
    """
    params: Dict[str, torch.nn.Parameter] = {}
    for name, p in refiner.named_parameters():
        if stage == "autoencoder":
            if name.startswith("vae.") and "lora_" not in name and "skip_conv" not in name:
                params[name] = p
        elif name.startswith(("structure_unet.", "appearance_unet.")):
            params[name] = p
        elif name.startswith("vae.decoder.") or name.startswith("vae.post_quant_conv."):
            if "lora_" in name or "skip_conv" in name or train_vae_base:
                params[name] = p
    return params


def find_latest_checkpoint(output_dir: Path) -> Optional[Path]:
    folders = sorted((Path(output_dir) / CHECKPOINTS_DIR).glob("step-*"))
    folders = [f for f in folders if (f / STATE_FILE).is_file() and (f / REFINER_DIR).is_dir()]
    return folders[-1] if folders else None


def augment(images: Dict[str, torch.Tensor], gen: torch.Generator, flip: bool, color_jitter: float
            ) -> Dict[str, torch.Tensor]:
    """One sample's render / ground truth / reference, flipped (with probability 1/2 when `flip`) and colour-jittered
    (a channel permutation and per-channel gains in 1 ± `color_jitter`) alike: one draw from `gen` for all."""
    flip = flip and bool(torch.rand((), generator=gen) < 0.5)
    perm = gains = None
    if color_jitter > 0:
        perm = torch.randperm(3, generator=gen)
        gains = 1 + color_jitter * (2 * torch.rand(3, 1, 1, generator=gen) - 1)
    out = {}
    for key, image in images.items():
        if flip:
            image = image.flip(-1)
        if perm is not None:
            image = (image[perm] * gains).clamp(0, 1)
        out[key] = image
    return out


class RefinerTrainer:
    """Owns the refiner, optimizer, loss, data and step; `train()` runs to `config.max_steps`."""

    def __init__(self, config: RefinerTrainConfig, dist_info: Optional[DistInfo] = None) -> None:
        self.config = config
        self.dist = dist_info or init_distributed()
        if config.batch_size % self.dist.world_size:
            raise TrainConfigError(f"RefinerTrainConfig.batch_size {config.batch_size} is not divisible by the "
                                   f"{self.dist.world_size} ranks")
        self.device = torch.device(config.device) if config.device is not None else default_device(self.dist.local_rank)
        self.dataset = TripletDataset(config.triplets, "train")
        try:
            self.eval_dataset: Optional[TripletDataset] = TripletDataset(config.triplets, "eval")
        except TripletsError:
            self.eval_dataset = None
        self.crop = min(config.crop_size, *self.dataset.min_size)
        self.step = 0
        resume = self._resume_path()
        self.refiner = self._load_refiner(resume)
        self.params = trainable_parameters(self.refiner, config.train_vae_base, config.stage)
        for p in self.params.values():
            p.requires_grad_(True)
        skips = [p for n, p in self.params.items() if "skip_conv" in n]
        others = [p for n, p in self.params.items() if "skip_conv" not in n]
        groups = [{"params": others}] + ([{"params": skips, "lr": config.lr * config.skip_lr_scale}] if skips else [])
        self.optimizer = torch.optim.AdamW(groups, lr=config.lr, betas=tuple(config.betas),
                                           weight_decay=config.weight_decay)
        self.base_lrs = [group["lr"] for group in self.optimizer.param_groups]
        if resume is not None:
            self._load_state(resume)
        self.loss = RefinerLoss(config.loss).to(self.device)
        self.module = TrainableAutoencoder(self.refiner) if config.stage == "autoencoder" else TrainableRefiner(self.refiner)
        self.model: torch.nn.Module = self.module
        if self.dist.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel

            # The appearance UNet's layers after its last attn1 feed nothing (its output is discarded).
            self.model = DistributedDataParallel(
                self.module, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=self.refiner.appearance_unet is not None and config.stage == "refiner")
        self.writer = None
        if self.dist.is_main:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(Path(config.output_dir) / "tensorboard"))

    # ------------------------------------------------------------------ set-up
    def _resume_path(self) -> Optional[Path]:
        resume = self.config.resume
        if resume is None:
            return None
        if str(resume) == "latest":
            found = find_latest_checkpoint(self.config.output_dir)
            if found is None and self.dist.is_main:
                print(f"dualdiff3d-train-refiner: no checkpoint in {self.config.output_dir}/checkpoints: starting fresh",
                      file=sys.stderr)
            return found
        resume = Path(resume)
        if not (resume / STATE_FILE).is_file() or not (resume / REFINER_DIR).is_dir():
            raise TrainConfigError(f"resume={resume}: not a checkpoint folder (expected {STATE_FILE} and {REFINER_DIR}/)")
        return resume

    def _load_refiner(self, resume: Optional[Path]) -> DualDiffRefiner:
        cfg = self.config
        # fp32 master weights (autocast does the bf16 compute); LoRA unmerged so it trains and saves.
        common = dict(device=self.device, mode=cfg.mode, merge_lora=False, dtype="float32", cuda_graph=False)
        if resume is not None:
            return load_refiner(resume / REFINER_DIR, **common)
        if cfg.image_residual is not None:
            common["image_residual"] = cfg.image_residual
        if cfg.init_weights is not None:
            return load_refiner(cfg.init_weights, base_model=cfg.base_model, **common)
        # On the pretrained TAEF2 autoencoder the step is skip-connected: zero UNet outputs = the autoencoder itself.
        refiner = build_refiner(DualDiffConfig(size=cfg.size, latent_skip=cfg.size == "taef2"), seed=cfg.seed, **common)
        if cfg.size == "taef2":
            refiner.vae.load_pretrained(cfg.autoencoder_weights)
        if cfg.zero_init_unet_out:
            for unet in (refiner.structure_unet, refiner.appearance_unet):
                if unet is not None:
                    torch.nn.init.zeros_(unet.conv_out.weight)
                    torch.nn.init.zeros_(unet.conv_out.bias)
        return refiner

    def _load_state(self, resume: Path) -> None:
        state = torch.load(resume / STATE_FILE, map_location=self.device, weights_only=False)
        if state.get("param_names") != list(self.params):
            raise TrainConfigError(f"{resume / STATE_FILE}: trained parameters differ from this configuration's "
                                   "(other mode / train_vae_base?)")
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])

    # ------------------------------------------------------------------ data
    def global_indices(self, step: int) -> List[int]:
        """The triplets of global step `step`'s batch: the epochs' shuffles (seed + epoch, as DistributedSampler's)
        laid end to end, `batch_size` at a time; a function of (seed, step) only -> exact resume, any world size."""
        n, size = len(self.dataset), self.config.batch_size
        first, last = step * size, (step + 1) * size
        order: List[int] = []
        for epoch in range(first // n, (last - 1) // n + 1):
            order += torch.randperm(n, generator=torch.Generator().manual_seed(self.config.seed + epoch)).tolist()
        return order[first % n : first % n + size]

    def rank_positions(self) -> range:
        """This rank's positions in the global batch (contiguous: rank r has [r·B/G, (r+1)·B/G))."""
        per_rank = self.config.batch_size // self.dist.world_size
        return range(self.dist.rank * per_rank, (self.dist.rank + 1) * per_rank)

    def batch(self, step: int) -> Dict[str, torch.Tensor]:
        """This rank's part of global step `step`'s batch, each sample cropped with its own generator.

        Per-sample generators (seeded by the sample's global position, not by the rank) make the crops, and in
        `train_step` the posterior and forward noise, the same whether one process draws the whole batch or G ranks
        draw B/G samples each: DDP's averaged gradient is then the single-process one.
        """
        indices = self.global_indices(step)
        out: Dict[str, List[torch.Tensor]] = {"rendered": [], "target": [], "reference": []}
        for pos in self.rank_positions():
            item = self.dataset[indices[pos]]
            gen = torch.Generator().manual_seed(derive_seed(self.config.seed, step, pos, 0))
            h, w = item["rendered"].shape[-2:]
            top = int(torch.randint(0, h - self.crop + 1, (1,), generator=gen))
            left = int(torch.randint(0, w - self.crop + 1, (1,), generator=gen))
            crops = {}
            for key in out:
                image = item[key]
                h, w = image.shape[-2:]
                # The reference is cropped at the same place when it has the view's size (it does for our triplets).
                t, l = min(top, h - self.crop), min(left, w - self.crop)
                crops[key] = image[:, t : t + self.crop, l : l + self.crop]
            for key, image in augment(crops, gen, self.config.flip, self.config.color_jitter).items():
                out[key].append(image)
        return {k: torch.stack(v).to(self.device) for k, v in out.items()}

    # ------------------------------------------------------------------ steps
    def _autocast(self):
        enabled = self.config.mixed_precision and self.device.type == "cuda"
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=enabled)

    def lr_factor(self, step: int) -> float:
        """The learning rate of optimizer step `step` (0-based) as a fraction of the configured one."""
        cfg = self.config
        if cfg.lr_schedule == "constant" or cfg.max_steps <= 1:
            return 1.0
        progress = min(step / (cfg.max_steps - 1), 1.0)
        return cfg.lr_final_ratio + (1.0 - cfg.lr_final_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def train_step(self) -> Dict[str, float]:
        """One optimizer step on the global batch of `self.step`; returns the loss terms (this rank's)."""
        cfg = self.config
        batch = self.batch(self.step)
        # One noise generator per sample (a list: diffusers' randn_tensor draws row i from generator i), consumed
        # by the posterior sample and then the forward noise of that sample alone.
        noise_gens = [torch.Generator(device=self.device).manual_seed(derive_seed(cfg.seed, self.step, pos, 1))
                      for pos in self.rank_positions()]
        # The Gram loss crops the whole batch at one place: one draw per step (stream 2), the same on every rank.
        loss_gen = torch.Generator().manual_seed(derive_seed(cfg.seed, self.step, 0, 2))
        self.module.train()
        if cfg.stage == "autoencoder":
            # Ground truth at even global positions, renders at odd ones: the encoder must serve both.
            target = torch.stack([batch["target" if pos % 2 == 0 else "rendered"][i]
                                  for i, pos in enumerate(self.rank_positions())])
            with self._autocast():
                refined, kl = self.model(target, noise_gens)
            loss, terms = self.loss(refined, target, self.step, loss_gen)
            terms["kl"] = kl.detach()
            loss = loss + cfg.kl_weight * kl
        else:
            target = batch["target"]
            with self._autocast():
                refined = self.model(batch["rendered"], batch["reference"], noise_gens)
            loss, terms = self.loss(refined, target, self.step, loss_gen)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for group, base in zip(self.optimizer.param_groups, self.base_lrs):
            group["lr"] = base * self.lr_factor(self.step)
        if cfg.grad_clip > 0:
            terms["grad_norm"] = torch.nn.utils.clip_grad_norm_(list(self.params.values()), cfg.grad_clip)
        self.optimizer.step()
        self.step += 1
        out = {"loss": float(loss.detach()), **{k: float(v) for k, v in terms.items()}}
        self._last = (batch, refined.detach(), target)
        return out

    def train(self) -> Dict[str, float]:
        cfg = self.config
        last: Dict[str, float] = {}
        start = time.perf_counter()
        first_step = self.step
        while self.step < cfg.max_steps:
            last = self.train_step()
            if self.writer is not None and (self.step % cfg.steps_per_log == 0 or self.step == 1):
                rate = (self.step - first_step) / max(time.perf_counter() - start, 1e-9)
                for k, v in last.items():
                    self.writer.add_scalar(f"train/{k}", v, self.step)
                self.writer.add_scalar("train/steps_per_s", rate, self.step)
                terms = " ".join(f"{k} {v:.4f}" for k, v in last.items() if k != "grad_norm")
                print(f"[{cfg.stage} {self.step}/{cfg.max_steps}] {terms} | {rate:.2f} steps/s, "
                      f"ETA {(cfg.max_steps - self.step) / max(rate, 1e-9) / 60:.1f} min", flush=True)
            if cfg.steps_per_image and self.step % cfg.steps_per_image == 0:
                self.write_sample_grid()
            if self.step % cfg.steps_per_save == 0 or self.step == cfg.max_steps:
                self.save_checkpoint()
        if cfg.stage == "autoencoder":
            self.calibrate_latent_scale()
        if self.dist.is_main:
            save_refiner(self.refiner, Path(cfg.output_dir) / "final", dtype=getattr(torch, cfg.final_dtype))
        if self.writer is not None:
            self.writer.flush()
        return last

    @torch.no_grad()
    def calibrate_latent_scale(self, max_items: int = 64) -> float:
        """Set the VAE's scaling factor to 1 / std of its latents (posterior samples) over training images.

        SD's 0.18215 was measured the same way; unit-variance latents keep the forward noise at its intended
        strength. Every rank computes it on the same images (no communication needed). Returns the factor.
        """
        refiner = self.refiner
        gen = torch.Generator(device=self.device).manual_seed(derive_seed(self.config.seed, self.step, 0, 3))
        latents = []
        for i in range(min(max_items, len(self.dataset))):
            image = self.dataset[i]["target"]
            x = refiner._to_model_input(image[None], tuple(image.shape[-2:]))
            posterior, _ = refiner.encode(x, keep_skips=False)
            latents.append(posterior.sample(generator=gen).float().flatten())
        scale = float(1.0 / torch.cat(latents).std().clamp_min(1e-6))
        refiner.vae.scaling_factor = scale
        refiner.config.vae_config = {**refiner.config.vae_layout, "scaling_factor": scale}
        if self.dist.is_main:
            print(f"[autoencoder] latent scaling factor calibrated to {scale:.5f} (1 / latent std)", flush=True)
        return scale

    @torch.no_grad()
    def write_sample_grid(self) -> None:
        """Rows of (rendered | refined | ground truth | reference): the last train batch and up to 4 eval triplets."""
        if self.writer is None:
            return
        from torchvision.utils import make_grid

        batch, refined, target = self._last
        if self.config.stage == "autoencoder":  # input | reconstruction
            rows = [torch.cat([target[i], refined[i].float()], -1) for i in range(min(4, len(refined)))]
        else:
            rows = [torch.cat([batch["rendered"][i], refined[i].float(), batch["target"][i], batch["reference"][i]], -1)
                    for i in range(min(4, len(refined)))]
        self.writer.add_image("train/samples", make_grid(torch.stack(rows).clamp(0, 1).cpu(), nrow=1), self.step)
        if self.eval_dataset is not None and self.config.stage == "refiner":
            self.module.eval()
            rows = []
            for i in range(min(4, len(self.eval_dataset))):
                item = self.eval_dataset[i]
                out = self.refiner.refine(item["rendered"][None].to(self.device),
                                          item["reference"][None].to(self.device), num_samples=1)[0, 0].cpu()
                rows.append(torch.cat([item["rendered"], out, item["target"], item["reference"]], -1))
            if rows and len({r.shape for r in rows}) == 1:
                self.writer.add_image("eval/samples", make_grid(torch.stack(rows).clamp(0, 1), nrow=1), self.step)

    def save_checkpoint(self) -> Optional[Path]:
        """Rank 0 writes checkpoints/step-N/: refiner/ (save_refiner format) + trainer_state.pt (optimizer, step)."""
        if not self.dist.is_main:
            return None
        folder = checkpoint_folder(self.config.output_dir, self.step)
        save_refiner(self.refiner, folder / REFINER_DIR)
        state = {"step": self.step, "optimizer": self.optimizer.state_dict(), "param_names": list(self.params),
                 "config": json.loads(json.dumps(dataclasses.asdict(self.config), default=str))}
        tmp = folder / f".{STATE_FILE}.tmp"
        torch.save(state, tmp)
        tmp.replace(folder / STATE_FILE)  # the state file marks a complete checkpoint
        return folder


def main(argv: Optional[List[str]] = None) -> int:
    """Console script `dualdiff3d-train-refiner` (also under `torchrun --nproc-per-node G -m ...`)."""
    config = tyro.cli(RefinerTrainConfig, args=argv)
    try:
        trainer = RefinerTrainer(config)
        last = trainer.train()
    except DualDiff3DError as err:
        return report_error(err, "dualdiff3d-train-refiner")
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if trainer.dist.is_main:
        print(f"dualdiff3d-train-refiner: {trainer.step} steps, last loss {last.get('loss', float('nan')):.4f}; "
              f"weights in {Path(config.output_dir) / 'final'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
