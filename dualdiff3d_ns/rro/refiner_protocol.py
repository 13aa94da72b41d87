"""The refiner as the RRO loop sees it (paper §DualDiff3D, Refine step): one typed seam, nothing else.

The loop renders I_low for a batch of PSF cameras, pairs each with its closest training view, and asks for K
refinements of each; it never touches the refiner's modules, dtype or device (inputs and outputs are float images
on the render's device). Anything with this `refine` is a refiner: the DualDiff / Difix-mode model that
`dualdiff3d_ns.rro.refiner_factory.make_refiner` loads, or a small fake in a test.
"""

from __future__ import annotations

from typing import Optional, Protocol, runtime_checkable

import torch
from torch import Tensor


@runtime_checkable
class Refiner(Protocol):
    """What the RRO loop calls on its refiner (``isinstance(x, Refiner)`` checks that `refine` exists)."""

    def refine(
        self, rendered: Tensor, refs: Tensor, num_samples: int, generator: Optional[torch.Generator] = None
    ) -> Tensor:
        """K refinements of each rendered novel view.

        rendered: I_low [B, 3, H, W] in [0, 1]; refs: the closest training views [B, 3, H, W] in [0, 1];
        num_samples: K; generator: the seeded source of the sampling noise (on the renders' device), so a round is
        reproducible. Returns [B, K, 3, H, W] in [0, 1] on `rendered`'s device; I_refine is the mean over K and
        their variance is C_var's σ².
        """
        ...
