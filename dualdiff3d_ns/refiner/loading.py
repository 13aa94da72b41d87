"""Building, saving and loading DualDiff refiners (paper §DualDiff: both branches initialised from Difix).

Formats read (the Difix layouts as released by nv-tlabs/Difix3D; docs/refiner.md):
- our checkpoint: a folder with `config.json` ({"format": "dualdiff3d-refiner", "config": DualDiffConfig}) and
  `model.safetensors` (state dict of DualDiffRefiner, incl. the cached prompt embedding); bit-exact round trip;
- a Difix diffusers folder (`nvidia/difix`, `nvidia/difix_ref`): unet/, vae/ (skips + LoRA, merged or not),
  scheduler/, text_encoder/ + tokenizer/ (used once, to embed the prompt); Difix's custom Python files are
  never imported;
- Difix's training `.pkl` (torch.save dict: full UNet, VAE LoRA + skip weights only) plus a base folder
  (sd-turbo or a Difix folder) for the VAE base weights and the text encoder;
- a Hugging Face hub id for either folder kind, read from huggingface_hub's cache (HF_HOME, HF_HUB_OFFLINE) or
  downloaded into it;
- `embedded` (or None): the small refiner shipped in the package (EMBEDDED_WEIGHTS_DIR).
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import pickle
import re
import warnings
from pathlib import Path
from typing import Any, Optional

import torch
from huggingface_hub import constants as hub_constants
from huggingface_hub import snapshot_download

from dualdiff3d_ns.errors import DualDiff3DError, first_line
from dualdiff3d_ns.torch_utils import default_device
from .config import EMBEDDED, DualDiffConfig
from .model import PROMPT_TOKENS, DualDiffRefiner
from .vae import LORA_ADAPTER

FORMAT_TAG = "dualdiff3d-refiner"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
EMBEDDED_WEIGHTS_DIR = Path(__file__).resolve().parent / "weights" / EMBEDDED
"""That refiner's checkpoint (our format, package data): a small DualDiff trained on procedural scenes
(docs/refiner.md, 'The embedded refiner')."""

DIFIX_FOLDER_LAYOUT = (
    "model_index.json, unet/config.json + unet/diffusion_pytorch_model.safetensors, "
    "vae/config.json + vae/diffusion_pytorch_model.safetensors, scheduler/scheduler_config.json, "
    "text_encoder/ and tokenizer/"
)
OUR_LAYOUT = f"{CONFIG_FILE} (format '{FORMAT_TAG}') + {WEIGHTS_FILE}"
WEIGHT_NAMES = (
    "diffusion_pytorch_model.safetensors",
    "model.safetensors",
    "diffusion_pytorch_model.safetensors.index.json",
    "model.safetensors.index.json",
    "diffusion_pytorch_model.fp16.safetensors",
    "model.fp16.safetensors",
    "diffusion_pytorch_model.bin",
    "pytorch_model.bin",
)
# Keys Difix adds to the AutoencoderKL config (vae/config.json); lora_alpha is read if a variant stores it.
DIFIX_VAE_EXTRAS = ("lora_rank", "lora_alpha", "gamma", "ignore_skip")
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
_LORA_KEY = re.compile(r"^(?P<module>.+)\.lora_(?P<ab>[AB])(?:\.(?P<adapter>[^.]+))?\.weight$")


class RefinerWeightsError(DualDiff3DError, ValueError):
    """A weights file or folder exists but is not in a layout the refiner can load."""


class RefinerWeightsNotFoundError(DualDiff3DError, FileNotFoundError):
    """A weights path (or a file it must contain) does not exist."""


class HubWeightsUnavailableError(RefinerWeightsNotFoundError):
    """A hub id that is not in huggingface_hub's cache and could not be downloaded into it."""

    def __init__(self, message: str, hub_id: str, cache: str, reason: str):
        super().__init__(message)
        self.hub_id, self.cache, self.reason = hub_id, cache, reason


# ---------------------------------------------------------------------------------------------- building
def build_refiner(
    config: DualDiffConfig | None = None, device: torch.device | str | None = None, seed: int = 0, **overrides
) -> DualDiffRefiner:
    """A random-weight refiner (tests, benchmarks). Both branches start from the same UNet weights, as from Difix.

    Modules are created directly on `device` (no CPU detour for the full-size model); the global RNG is restored.
    """
    config = config or DualDiffConfig()
    if overrides:
        config = config.replace(**overrides)
    device = torch.device(device) if device is not None else default_device()
    fork_devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=fork_devices):
        torch.manual_seed(seed)
        if device.type == "cuda":
            torch.cuda.manual_seed(seed)
        with torch.device(device):
            refiner = DualDiffRefiner(config)
        if refiner.appearance_unet is not None:
            refiner.appearance_unet.load_state_dict(refiner.structure_unet.state_dict())
    return refiner.finalize(device)


def _build_empty(config: DualDiffConfig) -> DualDiffRefiner:
    """Modules on the meta device (no memory, no init), to be filled by `_assign`."""
    with torch.device("meta"):
        return DualDiffRefiner(config)


# ---------------------------------------------------------------------------------------------- our format
def save_refiner(refiner: DualDiffRefiner, path: str | os.PathLike, dtype: Optional[torch.dtype] = None) -> Path:
    """Write `path/config.json` + `path/model.safetensors`. `dtype` None: the weights in their current dtype (an
    exact round trip); else the floating-point tensors stored in `dtype` (e.g. torch.float16: half the file; the
    load casts them back to the configured dtype)."""
    from safetensors.torch import save_file

    if refiner.vae.lora_merged:
        raise RefinerWeightsError(
            "cannot save a refiner whose VAE LoRA is merged (merge_lora=True); load it with merge_lora=False"
        )
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").contiguous() for k, v in refiner.state_dict().items()}
    if dtype is not None:
        state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
    save_file(state, str(path / WEIGHTS_FILE), metadata={"format": "pt", "producer": FORMAT_TAG})
    meta = {"format": FORMAT_TAG, "format_version": FORMAT_VERSION, "config": refiner.config.to_dict()}
    (path / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return path


def _is_our_checkpoint(path: Path) -> bool:
    cfg = path / CONFIG_FILE
    if not cfg.is_file():
        return False
    try:
        return json.loads(cfg.read_text()).get("format") == FORMAT_TAG
    except (json.JSONDecodeError, AttributeError):
        return False


def _load_ours(path: Path, device: torch.device, overrides: dict[str, Any]) -> DualDiffRefiner:
    meta = json.loads((path / CONFIG_FILE).read_text())
    if meta.get("format_version", 0) > FORMAT_VERSION:
        raise RefinerWeightsError(f"{path / CONFIG_FILE}: format_version {meta['format_version']} is newer than "
                                  f"this code reads ({FORMAT_VERSION})")
    if not (path / WEIGHTS_FILE).is_file():
        raise RefinerWeightsNotFoundError(f"{path}: missing {WEIGHTS_FILE} (expected {OUR_LAYOUT})")
    saved = DualDiffConfig.from_dict(meta.get("config", {}), source=str(path / CONFIG_FILE))
    config = saved.replace(**overrides) if overrides else saved
    state = _read_weights(path / WEIGHTS_FILE)
    has_appearance = any(k.startswith("appearance_unet.") for k in state)
    if config.mode == "difix":
        state = {k: v for k, v in state.items() if not k.startswith("appearance_unet.")}
    elif not has_appearance:
        # A Difix-mode checkpoint used in DualDiff-mode: initialise the appearance branch from the structure one.
        state.update({"appearance_unet." + k[len("structure_unet."):]: v.clone()
                      for k, v in state.items() if k.startswith("structure_unet.")})
    refiner = _build_empty(config)
    _assign(refiner, state, source=str(path / WEIGHTS_FILE))
    return refiner.finalize(device)


def _assign(module: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """load_state_dict(assign=True) with missing/unexpected keys and shape mismatches named in one error."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [f"{k}: file {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
              for k in sorted(set(state) & set(expected)) if tuple(state[k].shape) != tuple(expected[k].shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s) {_preview(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s) {_preview(unexpected)}")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatch(es) {_preview(shapes)}")
        raise RefinerWeightsError(f"{source}: weights do not fit the configured layout: " + "; ".join(parts))
    module.load_state_dict(state, strict=True, assign=True)


def _preview(items: list[str], n: int = 6) -> str:
    return "[" + ", ".join(items[:n]) + (f", ... (+{len(items) - n})" if len(items) > n else "") + "]"


# ---------------------------------------------------------------------------------------------- Difix
def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise RefinerWeightsNotFoundError(f"missing {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RefinerWeightsError(f"{path} is not valid JSON: {err}") from None


def _weights_file(folder: Path, what: str) -> Path:
    for name in WEIGHT_NAMES:
        if (folder / name).is_file():
            return folder / name
    raise RefinerWeightsNotFoundError(f"{folder}: no {what} weights (expected one of {', '.join(WEIGHT_NAMES[:2])})")


_ALIGNMENT = 64
"""Bytes: the alignment of PyTorch's CPU allocator, which loaded weights are given (see _read_weights)."""


def _read_weights(file: Path) -> dict[str, torch.Tensor]:
    if file.name.endswith(".index.json"):
        index = _read_json(file)
        shards = sorted(set(index.get("weight_map", {}).values()))
        if not shards:
            raise RefinerWeightsError(f"{file}: empty weight_map")
        state: dict[str, torch.Tensor] = {}
        for shard in shards:
            state.update(_read_weights(file.parent / shard))
        return state
    if not file.is_file():
        raise RefinerWeightsNotFoundError(f"missing weights file {file}")
    if file.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            state = load_file(str(file))
        except Exception as err:  # safetensors raises its own error types for truncated/invalid files
            raise RefinerWeightsError(f"{file}: not a readable safetensors file ({err})") from None
        # safetensors' tensors start wherever the file's header put them (e.g. 24 bytes past a 64-byte boundary);
        # CPU kernels take other code paths for such data, so a loaded refiner computed different last bits than
        # the one saved (seen on an AMD EPYC host). A copy gets the allocator's alignment.
        return {k: v if v.data_ptr() % _ALIGNMENT == 0 else v.clone() for k, v in state.items()}
    try:
        return _torch_load(file)
    except Exception as err:
        raise RefinerWeightsError(f"{file}: not a readable torch weights file ({_torch_load_reason(err)})") from None


def _torch_load(path: Path) -> Any:
    """torch.load, weights only, on the CPU; without torch's note on the file's pickle protocol (a refusal or the
    loaded tensors say what matters)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
        return torch.load(path, map_location="cpu", weights_only=True)


def _torch_load_reason(err: Exception) -> str:
    """torch.load's error in a few words (its weights-only refusal is a paragraph advising an unsafe reload)."""
    if isinstance(err, pickle.UnpicklingError) and "weights_only" in str(err):
        return ("torch's weights-only reader refused it: not a torch file, or it holds Python objects besides tensors, "
                "which weights files and Difix checkpoints never do")
    return f"{type(err).__name__}: {first_line(err) if str(err).strip() else 'no detail'}"


def _strip_prefix(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    if state and all(k.startswith(prefix) for k in state):
        return {k[len(prefix):]: v for k, v in state.items()}
    return state


def _lora_rank_in(state: dict[str, torch.Tensor]) -> int | None:
    ranks = {v.shape[0] for k, v in state.items() if (m := _LORA_KEY.match(k)) and m["ab"] == "A"}
    if len(ranks) > 1:
        raise RefinerWeightsError(f"VAE LoRA tensors have several ranks {sorted(ranks)}")
    return ranks.pop() if ranks else None


def remap_difix_vae_state(
    source: dict[str, torch.Tensor], expected: dict[str, torch.Tensor], origin: str
) -> dict[str, torch.Tensor]:
    """Map a Difix VAE state dict onto our SkipAutoencoder's keys (peft names, adapter "vae_skip").

    Accepts LoRA unmerged (`X.base_layer.weight` + `X.lora_A/B.<adapter>.weight`, any adapter name, or none) or
    merged (`X.weight` only: lora_B is then zero, lora_A a fixed Gaussian, so the delta is zero), and skip convs
    with or without LoRA. Anything else is listed in one error.
    """
    source = _strip_prefix(_strip_prefix(source, "module."), "vae.")
    mapped: dict[str, torch.Tensor] = {}
    unexpected: list[str] = []
    adapters: set[str] = set()
    for key, value in source.items():
        if key in expected:
            target = key
        elif (m := _LORA_KEY.match(key)) is not None:
            adapters.add(m["adapter"] or "")
            target = f"{m['module']}.lora_{m['ab']}.{LORA_ADAPTER}.weight"
        else:
            module, _, leaf = key.rpartition(".")
            target = f"{module}.base_layer.{leaf}"
        if target not in expected:
            unexpected.append(key)
        elif target in mapped:
            raise RefinerWeightsError(f"{origin}: {key} and another key both map to {target}")
        else:
            mapped[target] = value
    if len(adapters) > 1:
        raise RefinerWeightsError(f"{origin}: several LoRA adapters in the VAE weights: {sorted(adapters)}")
    # Merged LoRA (or a stock VAE under skip/LoRA weights): modules with a base weight but no LoRA get a zero delta.
    generator = torch.Generator().manual_seed(0)
    lora_modules = sorted({m["module"] for k in expected if (m := _LORA_KEY.match(k)) is not None})
    for module in lora_modules:
        base = f"{module}.base_layer.weight"
        key_a, key_b = (f"{module}.lora_{ab}.{LORA_ADAPTER}.weight" for ab in "AB")
        if base not in mapped or key_a in mapped or key_b in mapped:
            continue  # unmerged (or missing, reported below)
        dtype = mapped[base].dtype
        # peft's "gaussian" init for A (std 1/r), zero B: the LoRA delta is exactly zero.
        shape_a = expected[key_a].shape
        mapped[key_a] = (torch.randn(shape_a, generator=generator) / shape_a[0]).to(dtype)
        mapped[key_b] = torch.zeros(expected[key_b].shape, dtype=dtype)
    missing = sorted(set(expected) - set(mapped))
    if unexpected or missing:
        parts = []
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s) {_preview(sorted(unexpected))}")
        if missing:
            parts.append(f"{len(missing)} missing key(s) {_preview(missing)}")
        raise RefinerWeightsError(f"{origin}: not a Difix VAE (SD VAE + skip_conv_1..n + decoder LoRA): "
                                  + "; ".join(parts))
    return mapped


@contextlib.contextmanager
def quiet_transformers():
    """No transformers progress bars while loading/saving the small text encoder (restored afterwards)."""
    from transformers.utils import logging as hf_logging

    was_enabled = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if was_enabled:
            hf_logging.enable_progress_bar()


def encode_prompt(folders: list[Path], prompt: str) -> torch.Tensor:
    """CLIP embedding (1, 77, d) of the fixed prompt from the first folder holding text_encoder/ and tokenizer/.

    Run once when converting weights; refinement itself never needs the text encoder.
    """
    for folder in folders:
        if (folder / "text_encoder" / "config.json").is_file() and (folder / "tokenizer").is_dir():
            from transformers import CLIPTextModel, CLIPTokenizer

            with quiet_transformers():
                tokenizer = CLIPTokenizer.from_pretrained(str(folder / "tokenizer"), local_files_only=True)
                encoder = CLIPTextModel.from_pretrained(str(folder / "text_encoder"), local_files_only=True)
            ids = tokenizer(prompt, max_length=tokenizer.model_max_length, padding="max_length",
                            truncation=True, return_tensors="pt").input_ids
            with torch.no_grad():
                embeds = encoder(ids)[0].float()
            if embeds.shape[1] != PROMPT_TOKENS:
                warnings.warn(f"{folder / 'tokenizer'}: prompt embedding has {embeds.shape[1]} tokens, not 77")
            return embeds
    names = ", ".join(str(f) for f in folders)
    raise RefinerWeightsNotFoundError(
        f"no text_encoder/ + tokenizer/ in {names}: they are needed once to embed the prompt; "
        "pass base_model=<local sd-turbo or Difix folder>"
    )


def _is_difix_folder(path: Path) -> bool:
    return (path / "unet").is_dir() and (path / "vae").is_dir()


def _difix_reference_weights(path: Path) -> bool:
    """True for `nvidia/difix_ref`-style folders (UNet trained with joint reference attention)."""
    if (path / "unet" / "unet_2d_condition.py").is_file():
        return True
    index = path / "model_index.json"
    if index.is_file():
        try:
            unet_entry = json.loads(index.read_text()).get("unet") or []
        except json.JSONDecodeError:
            return False
        return bool(unet_entry) and unet_entry[0] not in ("diffusers", None)
    return False


def _difix_config(
    unet_cfg: dict, vae_cfg: dict, sched_cfg: dict | None, lora_rank: int, extra: dict, overrides: dict
) -> DualDiffConfig:
    data: dict[str, Any] = {
        "unet_config": {k: v for k, v in unet_cfg.items() if not k.startswith("_")},
        "vae_config": {k: v for k, v in vae_cfg.items()
                       if not k.startswith("_") and k not in DIFIX_VAE_EXTRAS},
        "lora_rank": lora_rank,
        **extra,
    }
    if sched_cfg is not None:
        data["scheduler_config"] = {k: v for k, v in sched_cfg.items() if not k.startswith("_")}
    data.update(overrides)
    return DualDiffConfig.from_dict(data, source="Difix weights + load arguments")


def _fill_refiner(refiner: DualDiffRefiner, unet_state, vae_state, prompt_embeds: torch.Tensor, origin: str) -> None:
    """Assign the Difix UNet to the structure (and appearance) branch, the VAE weights and the prompt embedding."""
    unet_state = _strip_prefix(_strip_prefix(unet_state, "module."), "unet.")
    state: dict[str, torch.Tensor] = {"prompt_embeds": prompt_embeds}
    state.update({"structure_unet." + k: v for k, v in unet_state.items()})
    if refiner.appearance_unet is not None:
        state.update({"appearance_unet." + k: v.clone() for k, v in unet_state.items()})
    expected_vae = {k[len("vae."):]: v for k, v in refiner.state_dict().items() if k.startswith("vae.")}
    state.update({"vae." + k: v for k, v in remap_difix_vae_state(vae_state, expected_vae, origin).items()})
    _assign(refiner, state, source=origin)


def _load_difix_folder(path: Path, device, overrides: dict, base_model: Path | None) -> DualDiffRefiner:
    for rel in ("unet/config.json", "vae/config.json"):
        if not (path / rel).is_file():
            raise RefinerWeightsNotFoundError(f"{path} is not a Difix diffusers folder: missing {rel} "
                                              f"(expected {DIFIX_FOLDER_LAYOUT})")
    unet_cfg = _read_json(path / "unet" / "config.json")
    vae_cfg = _read_json(path / "vae" / "config.json")
    sched_file = path / "scheduler" / "scheduler_config.json"
    sched_cfg = _read_json(sched_file) if sched_file.is_file() else None
    unet_state = _read_weights(_weights_file(path / "unet", "UNet"))
    vae_state = _read_weights(_weights_file(path / "vae", "VAE"))
    rank = _lora_rank_in(vae_state)
    declared = vae_cfg.get("lora_rank")
    if rank is not None and declared is not None and int(declared) != rank:
        warnings.warn(f"{path / 'vae' / 'config.json'}: lora_rank {declared} but the tensors have rank {rank}; "
                      f"using {rank}")
    rank = rank if rank is not None else int(declared if declared is not None else 4)
    extra = {"gamma": float(vae_cfg.get("gamma", 1.0)), "ignore_skip": bool(vae_cfg.get("ignore_skip", False)),
             "difix_reference": _difix_reference_weights(path)}
    if "lora_alpha" in vae_cfg:  # not in the published config (peft's default 8 applies), honoured if present
        extra["lora_alpha"] = float(vae_cfg["lora_alpha"])
    config = _difix_config(unet_cfg, vae_cfg, sched_cfg, rank, extra, overrides)
    folders = [path] + ([base_model] if base_model is not None else [])
    prompt_embeds = encode_prompt(folders, config.prompt)
    refiner = _build_empty(config)
    _fill_refiner(refiner, unet_state, vae_state, prompt_embeds, origin=str(path))
    return refiner.finalize(device)


def _load_difix_pkl(path: Path, device, overrides: dict, base_model: Path | None) -> DualDiffRefiner:
    try:
        ckpt = _torch_load(path)
    except Exception as err:
        raise RefinerWeightsError(f"{path}: not a readable Difix training checkpoint ({_torch_load_reason(err)})") from None
    needed = ("state_dict_unet", "state_dict_vae", "rank_vae")
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in needed):
        keys = sorted(ckpt)[:8] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise RefinerWeightsError(f"{path}: not a Difix training .pkl (expected keys {list(needed)} "
                                  f"+ vae_lora_target_modules, found {keys})")
    if int(ckpt.get("rank_unet", 0) or 0) > 0:
        raise RefinerWeightsError(f"{path}: UNet-LoRA Difix checkpoints (rank_unet > 0) are not supported")
    if base_model is None:
        raise RefinerWeightsError(
            f"{path}: a Difix .pkl stores only the UNet and the VAE LoRA/skip weights; pass base_model=<local "
            "sd-turbo (or Difix) folder> for the VAE base weights and the text encoder"
        )
    vae_folder = base_model / "vae"
    vae_cfg = _read_json(vae_folder / "config.json")
    vae_state = dict(_read_weights(_weights_file(vae_folder, "VAE")))
    vae_state.update(_strip_prefix(ckpt["state_dict_vae"], "vae."))
    unet_state = _strip_prefix(ckpt["state_dict_unet"], "unet.")
    if (base_model / "unet" / "config.json").is_file():
        unet_cfg = _read_json(base_model / "unet" / "config.json")
    else:
        raise RefinerWeightsNotFoundError(f"{base_model}: missing unet/config.json (UNet layout for {path.name})")
    sched_file = base_model / "scheduler" / "scheduler_config.json"
    sched_cfg = _read_json(sched_file) if sched_file.is_file() else None
    targets = ckpt.get("vae_lora_target_modules")
    extra: dict[str, Any] = {}
    if targets:
        extra["lora_targets"] = list(targets)
    config = _difix_config(unet_cfg, vae_cfg, sched_cfg, int(ckpt["rank_vae"]), extra, overrides)
    prompt_embeds = encode_prompt([base_model], config.prompt)
    refiner = _build_empty(config)
    _fill_refiner(refiner, unet_state, vae_state, prompt_embeds, origin=str(path))
    return refiner.finalize(device)


def looks_like_hub_id(path: str | os.PathLike) -> bool:
    """Whether a weights path that does not exist locally is read as a Hugging Face hub id ("owner/name"): the one
    rule every caller (the loader, the RRO datamanager's start-up check) applies."""
    text = str(path)
    return bool(_HUB_ID.match(text)) and not text.startswith((".", "~"))


def resolve_weights(path: str | os.PathLike, local_files_only: bool | None = None,
                    what: str = "refiner weights") -> Path:
    """A local path as is; a hub id as its folder in huggingface_hub's cache (HF_HOME; downloaded into it unless
    local_files_only or HF_HUB_OFFLINE), or HubWeightsUnavailableError."""
    local = Path(path).expanduser()
    if local.exists():
        return local
    text = str(path)
    if not looks_like_hub_id(text):
        raise RefinerWeightsNotFoundError(f"{what} not found: {text}")
    if local_files_only is None:
        local_files_only = os.environ.get("HF_HUB_OFFLINE", "").lower() in ("1", "true", "yes", "on")
    try:
        folder = snapshot_download(
            text,
            local_files_only=local_files_only,
            allow_patterns=["model_index.json", "unet/*", "vae/*", "scheduler/*", "text_encoder/*", "tokenizer/*"],
            ignore_patterns=["*.fp16.*", "*.ckpt", "*.onnx*", "*.msgpack", "*.h5"],
        )
    except Exception as err:
        reason = f"{type(err).__name__}: {first_line(err, limit=400).split('. ')[0].rstrip('.')}"  # its first sentence
        cache = hub_constants.HF_HUB_CACHE
        raise HubWeightsUnavailableError(
            f"{what} '{text}' is not a local path, not in the Hugging Face cache ({cache}) and could not be "
            f"downloaded ({reason}). On a machine with network run `hf download {text} --local-dir <dir>` and pass "
            "that local folder instead.", text, cache, reason,
        ) from None
    return Path(folder)


def load_difix(
    path: str | os.PathLike,
    *,
    device: torch.device | str | None = None,
    base_model: str | os.PathLike | None = None,
    local_files_only: bool | None = None,
    **overrides,
) -> DualDiffRefiner:
    """Released Difix weights -> refiner with both branches initialised from the Difix UNet (paper).

    path: a Difix diffusers folder, a Difix training `.pkl`, or a hub id such as "nvidia/difix_ref".
    base_model: sd-turbo (or Difix) folder / hub id with vae/ and text_encoder/ + tokenizer/ (needed for a .pkl).
    overrides: DualDiffConfig fields (mode, noise_strength, ...).
    """
    device = torch.device(device) if device is not None else default_device()
    resolved = resolve_weights(path, local_files_only, "Difix weights")
    base = resolve_weights(base_model, local_files_only, "base model") if base_model is not None else None
    if resolved.is_file():
        return _load_difix_pkl(resolved, device, overrides, base)
    if _is_difix_folder(resolved):
        return _load_difix_folder(resolved, device, overrides, base)
    raise RefinerWeightsError(f"{resolved}: not a Difix folder (expected {DIFIX_FOLDER_LAYOUT}) nor a Difix .pkl")


# ---------------------------------------------------------------------------------------------- entry point
def load_refiner(
    path: str | os.PathLike | None = None,
    *,
    device: torch.device | str | None = None,
    mode: str | None = None,
    base_model: str | os.PathLike | None = None,
    local_files_only: bool | None = None,
    **overrides,
) -> DualDiffRefiner:
    """Load a refiner from our checkpoint, a Difix folder / .pkl / hub id, or the embedded weights.

    `mode` and `overrides` replace DualDiffConfig fields. With path "embedded" or None the package's checkpoint
    (EMBEDDED_WEIGHTS_DIR, the small DualDiff of docs/refiner.md) is loaded; if that folder is missing (a broken
    install) it raises RefinerWeightsNotFoundError rather than refine with a model that knows nothing.
    """
    if mode is not None:
        overrides["mode"] = mode
    device = torch.device(device) if device is not None else default_device()
    if path is None or str(path) == EMBEDDED:
        if _is_our_checkpoint(EMBEDDED_WEIGHTS_DIR):
            return _load_ours(EMBEDDED_WEIGHTS_DIR, device, overrides)
        raise RefinerWeightsNotFoundError(
            f"the embedded refiner's weights are missing from this install ({EMBEDDED_WEIGHTS_DIR}): reinstall "
            "dualdiff3d-ns, or use other refiner weights")
    resolved = resolve_weights(path, local_files_only, "refiner weights")
    if resolved.is_file() and resolved.suffix in (".safetensors", ".json"):
        folder = next((f for f in (resolved.parent, resolved.parent.parent)
                       if _is_our_checkpoint(f) or _is_difix_folder(f)), None)
        if folder is not None:
            raise RefinerWeightsError(f"{resolved}: this is one file of a weights folder; give the folder {folder}")
    if resolved.is_dir() and _is_our_checkpoint(resolved):
        return _load_ours(resolved, device, overrides)
    if resolved.is_dir() and not _is_difix_folder(resolved):
        raise RefinerWeightsError(
            f"{resolved}: unrecognised weights folder; expected our checkpoint ({OUR_LAYOUT}) "
            f"or a Difix diffusers folder ({DIFIX_FOLDER_LAYOUT})"
        )
    return load_difix(resolved, device=device, base_model=base_model, local_files_only=local_files_only, **overrides)


def export_difix_folder(refiner: DualDiffRefiner, path: str | os.PathLike, merged_lora: bool = False) -> Path:
    """Write the structure branch in Difix's diffusers folder layout (unet/, vae/, scheduler/, model_index.json).

    LoRA unmerged under peft names (as `nvidia/difix` is believed to store it) or merged into plain weights.
    text_encoder/ and tokenizer/ are not written: a prompt embedding cannot be turned back into a text encoder.
    """
    from safetensors.torch import save_file

    if refiner.vae.lora_merged:
        raise RefinerWeightsError("export needs unmerged LoRA weights (load with merge_lora=False)")
    path = Path(path)
    for sub in ("unet", "vae", "scheduler"):
        (path / sub).mkdir(parents=True, exist_ok=True)
    cfg = refiner.config
    unet_state = {k: v.detach().cpu().contiguous() for k, v in refiner.structure_unet.state_dict().items()}
    save_file(unet_state, str(path / "unet" / "diffusion_pytorch_model.safetensors"), metadata={"format": "pt"})
    unet_json = {"_class_name": "UNet2DConditionModel", **cfg.unet_layout}
    (path / "unet" / "config.json").write_text(json.dumps(unet_json, indent=2))
    vae = copy.deepcopy(refiner.vae).cpu()
    if merged_lora:
        vae.merge_lora()
        vae_state = {}
        for k, v in vae.state_dict().items():
            if ".lora_" in k:
                continue
            vae_state[k.replace(".base_layer.", ".")] = v
    else:
        vae_state = vae.state_dict()
    vae_state = {k: v.detach().contiguous() for k, v in vae_state.items()}
    save_file(vae_state, str(path / "vae" / "diffusion_pytorch_model.safetensors"), metadata={"format": "pt"})
    vae_json = {"_class_name": "AutoencoderKL", **cfg.vae_layout, "lora_rank": cfg.lora_rank, "gamma": cfg.gamma,
                "ignore_skip": cfg.ignore_skip}
    if cfg.lora_alpha != 8.0:  # Difix's files rely on peft's default alpha of 8
        vae_json["lora_alpha"] = cfg.lora_alpha
    (path / "vae" / "config.json").write_text(json.dumps(vae_json, indent=2))
    (path / "scheduler" / "scheduler_config.json").write_text(
        json.dumps({"_class_name": "DDPMScheduler", **cfg.scheduler_layout}, indent=2))
    # difix_ref ships its UNet as custom code (mv_unet); the entry marks joint-reference weights.
    unet_entry = ["unet_2d_condition" if cfg.difix_reference else "diffusers", "UNet2DConditionModel"]
    index = {"_class_name": "DifixPipeline", "scheduler": ["diffusers", "DDPMScheduler"],
             "text_encoder": ["transformers", "CLIPTextModel"], "tokenizer": ["transformers", "CLIPTokenizer"],
             "unet": unet_entry, "vae": ["autoencoder_kl", "AutoencoderKL"]}
    (path / "model_index.json").write_text(json.dumps(index, indent=2))
    return path
