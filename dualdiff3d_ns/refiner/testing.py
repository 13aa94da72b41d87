"""Tiny same-layout DualDiff refiners and Difix-format folders for tests and CPU dry runs (not for refinement).

The tiny layout keeps SD-Turbo's block types with small widths, so everything the loaders do for the released
Difix weights (diffusers folder, training .pkl, our checkpoint) can be exercised in milliseconds on a CPU.
"""

from __future__ import annotations

import json
import string
from pathlib import Path

import torch

from .config import DualDiffConfig
from .loading import build_refiner, encode_prompt, export_difix_folder, quiet_transformers
from .model import DualDiffRefiner


def tiny_refiner(seed: int = 0, perturb: bool = True, **overrides) -> DualDiffRefiner:
    """A tiny random refiner on the CPU, LoRA unmerged; `perturb` makes skips and LoRA non-zero (testable)."""
    overrides.setdefault("merge_lora", False)
    refiner = build_refiner(DualDiffConfig(size="tiny"), device="cpu", seed=seed, **overrides)
    if perturb:
        perturb_skips_and_lora(refiner, seed)
    return refiner


def loop_test_refiner(seed: int = 0) -> DualDiffRefiner:
    """A fast stand-in for a real refiner in CPU runs of the RRO loop (tests, dry runs): the tiny layout, its step
    skip-connected and image-residual with UNet outputs scaled by 0.1 (so it changes its input a little and its K
    samples differ), refining at 64x80 (`process_size`). On the 160x120 sample scene it refines 2 views x 3 samples in
    about 0.2 s on one CPU thread, against about 2 s for the embedded refiner, and returns the input within about
    28 dB: CDW accepts such views, so the pool fills. It refines nothing; it exercises the loop's mechanics."""
    refiner = tiny_refiner(seed, perturb=True, latent_skip=True, image_residual=True, process_size=[64, 80])
    with torch.no_grad():
        for unet in (refiner.structure_unet, refiner.appearance_unet):
            unet.conv_out.weight.mul_(0.1)
            unet.conv_out.bias.mul_(0.1)
    return refiner


def perturb_skips_and_lora(refiner: DualDiffRefiner, seed: int = 0, std: float = 0.05) -> None:
    """Give the zero-initialised skip convs and LoRA-B weights random values (as after training)."""
    generator = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, tensor in refiner.vae.state_dict(keep_vars=True).items():
            if "lora_B" in name or ("skip_conv" in name and "lora_" not in name):
                tensor.copy_(torch.randn(tensor.shape, generator=generator) * std)


def write_tiny_text_encoder(folder: str | Path, width: int = 32) -> Path:
    """A tiny CLIP text encoder + tokenizer in sd-turbo's sub-folder layout (text_encoder/, tokenizer/)."""
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    folder = Path(folder)
    tok_dir = folder / "tokenizer"
    tok_dir.mkdir(parents=True, exist_ok=True)
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in string.ascii_lowercase:
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    (tok_dir / "vocab.json").write_text(json.dumps(vocab))
    (tok_dir / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(tok_dir / "vocab.json"), str(tok_dir / "merges.txt"), model_max_length=77)
    tokenizer.save_pretrained(str(tok_dir))
    torch.manual_seed(0)
    config = CLIPTextConfig(vocab_size=len(vocab), hidden_size=width, intermediate_size=2 * width,
                            num_hidden_layers=2, num_attention_heads=2, max_position_embeddings=77,
                            bos_token_id=0, eos_token_id=1, pad_token_id=1)
    with quiet_transformers():
        CLIPTextModel(config).save_pretrained(str(folder / "text_encoder"))
    return folder


def write_tiny_difix_folder(
    path: str | Path, refiner: DualDiffRefiner | None = None, merged_lora: bool = False
) -> tuple[Path, DualDiffRefiner]:
    """A Difix-format diffusers folder of a tiny refiner; the refiner's prompt embedding is set to the tiny CLIP's."""
    refiner = refiner or tiny_refiner()
    path = Path(path)
    write_tiny_text_encoder(path, width=refiner.prompt_embeds.shape[-1])
    with torch.no_grad():
        refiner.prompt_embeds.copy_(encode_prompt([path], refiner.config.prompt))
    export_difix_folder(refiner, path, merged_lora=merged_lora)
    return path, refiner


def write_tiny_hub_cache(cache: str | Path, hub_id: str, refiner: DualDiffRefiner | None = None) -> Path:
    """A tiny Difix folder as huggingface_hub's cache holds a download of `hub_id` (HF_HOME/hub:
    models--owner--name/refs/main naming snapshots/<commit>/); returns the snapshot folder."""
    repo = Path(cache) / f"models--{hub_id.replace('/', '--')}"
    commit = "0123456789abcdef0123456789abcdef01234567"
    snapshot, _ = write_tiny_difix_folder(repo / "snapshots" / commit, refiner)
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(commit)
    return snapshot


def write_tiny_difix_pkl(
    pkl_path: str | Path, base_dir: str | Path, refiner: DualDiffRefiner | None = None
) -> tuple[Path, Path, DualDiffRefiner]:
    """Difix's training checkpoint (`model_{step}.pkl`) of a tiny refiner, plus an sd-turbo-like base folder.

    The .pkl holds what Difix's `save_ckpt` writes: the full UNet, VAE keys with "lora"/"skip", target list, rank,
    an optimizer state. The base folder holds the stock VAE weights, UNet config, scheduler and text encoder.
    """
    refiner = refiner or tiny_refiner()
    base_dir = Path(base_dir)
    folder, refiner = write_tiny_difix_folder(base_dir, refiner, merged_lora=False)
    vae_state = refiner.vae.state_dict()
    stock = {k.replace(".base_layer.", "."): v.contiguous()
             for k, v in vae_state.items() if "lora_" not in k and "skip_conv" not in k}
    from safetensors.torch import save_file

    save_file(stock, str(folder / "vae" / "diffusion_pytorch_model.safetensors"))
    cfg = json.loads((folder / "vae" / "config.json").read_text())
    for extra in ("lora_rank", "lora_alpha", "gamma", "ignore_skip"):
        cfg.pop(extra, None)
    (folder / "vae" / "config.json").write_text(json.dumps(cfg, indent=2))
    (folder / "unet" / "diffusion_pytorch_model.safetensors").unlink()  # sd-turbo's UNet is not needed: .pkl has it
    ckpt = {
        "vae_lora_target_modules": list(refiner.vae.lora_targets),
        "rank_vae": refiner.config.lora_rank,
        "state_dict_unet": dict(refiner.structure_unet.state_dict()),
        "state_dict_vae": {k: v for k, v in vae_state.items() if "lora" in k or "skip" in k},
        "optimizer": {"state": {}, "param_groups": [{"lr": 2e-5, "params": [0, 1]}]},
    }
    pkl_path = Path(pkl_path)
    torch.save(ckpt, pkl_path)
    return pkl_path, folder, refiner
