"""gsplat 1.4.0 CUDA backend of the 3DGS rasterizer: availability check and the call into gsplat.rasterization."""

from __future__ import annotations

import functools
from typing import Dict, Tuple

import torch
from torch import Tensor


@functools.lru_cache(maxsize=1)
def gsplat_available() -> bool:
    """True when gsplat's CUDA extension can be used here. Never raises; cheap and silent without CUDA.

    gsplat builds its extension with a JIT compile on first import of ``gsplat.cuda._backend``; on a machine
    without CUDA we never get that far.
    """
    try:
        if not torch.cuda.is_available():
            return False
        from gsplat.cuda._backend import _C  # noqa: PLC0415 - deferred: importing may JIT-compile

        return _C is not None
    except Exception:  # an unusable extension is "not available", whatever the reason
        return False


def rasterize_gsplat(**kwargs) -> Tuple[Tensor, Tensor, Dict]:
    """Forward the gsplat-compatible keyword arguments to ``gsplat.rendering.rasterization``."""
    from gsplat.rendering import rasterization  # noqa: PLC0415

    return rasterization(**kwargs)
