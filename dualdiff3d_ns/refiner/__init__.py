"""DualDiff refiner (paper §DualDiff): two-branch one-step SD-Turbo model with Structure-Appearance Attention.

    refiner = load_refiner(path_or_none, device=..., mode="dualdiff" | "difix")
    refined = refiner.refine(rendered[B,3,H,W], refs[B,3,H,W], num_samples=3, generator=g)  # [B,K,3,H,W]
"""

from .attention import AppearanceProcessor, SAAStore, StructureProcessor, set_saa_processors
from .config import DualDiffConfig, RefinerConfigError
from .loading import (
    DEFAULT_WEIGHTS_DIR,
    RefinerWeightsError,
    RefinerWeightsNotFoundError,
    build_refiner,
    export_difix_folder,
    load_difix,
    load_refiner,
    looks_like_hub_id,
    save_refiner,
)
from .model import AppearanceFeatures, DualDiffRefiner, RefinerInputError

__all__ = [
    "AppearanceFeatures",
    "AppearanceProcessor",
    "DEFAULT_WEIGHTS_DIR",
    "DualDiffConfig",
    "DualDiffRefiner",
    "RefinerConfigError",
    "RefinerInputError",
    "RefinerWeightsError",
    "RefinerWeightsNotFoundError",
    "SAAStore",
    "StructureProcessor",
    "build_refiner",
    "export_difix_folder",
    "load_difix",
    "load_refiner",
    "looks_like_hub_id",
    "save_refiner",
    "set_saa_processors",
]
