"""DualDiff refiner (paper §DualDiff): two-branch one-step SD-Turbo model with Structure-Appearance Attention.

    refiner = load_refiner("nvidia/difix_ref" | folder | "embedded", device=..., mode="dualdiff" | "difix")
    refined = refiner.refine(rendered[B,3,H,W], refs[B,3,H,W], num_samples=3, generator=g)  # [B,K,3,H,W]
"""

import importlib
from typing import Any

from .config import EMBEDDED, EMBEDDED_PURPOSE, DualDiffConfig, RefinerConfigError

_LAZY = {
    "AppearanceProcessor": "attention", "SAAStore": "attention", "StructureProcessor": "attention",
    "set_saa_processors": "attention",
    "EMBEDDED_WEIGHTS_DIR": "loading",
    "HubWeightsUnavailableError": "loading", "RefinerWeightsError": "loading", "RefinerWeightsNotFoundError": "loading",
    "build_refiner": "loading", "export_difix_folder": "loading", "load_difix": "loading", "load_refiner": "loading",
    "looks_like_hub_id": "loading", "resolve_weights": "loading", "save_refiner": "loading",
    "AppearanceFeatures": "model", "DualDiffRefiner": "model", "RefinerInputError": "model",
}
"""The package's names that need diffusers, and their modules: imported on first use (PEP 562), because
nerfstudio imports every plugin's method configs in each ns-* command, most of which never build a refiner."""


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    globals()[name] = value
    return value


__all__ = sorted(["DualDiffConfig", "EMBEDDED", "EMBEDDED_PURPOSE", "RefinerConfigError", *_LAZY])
