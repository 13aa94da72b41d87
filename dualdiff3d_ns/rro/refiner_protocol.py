"""The refiner as the RRO loop sees it (paper §DualDiff3D, Refine step): one typed seam, nothing else.

The loop renders I_low for a batch of PSF cameras, pairs each with its closest training view, and asks for K
refinements of each; it never touches the refiner's modules, dtype or device (inputs and outputs are float images
on the render's device). Anything with this `refine` is a refiner: the DualDiff / Difix-mode model that
`dualdiff3d_ns.rro.refiner_factory.make_refiner` loads, a benchmark instrument built by `rro.refiner_plugin` (the
teacher of `dualdiff3d_ns.jobs.benchmarks.teacher`), or a small fake in a test.

Cameras. A refiner that needs to know where each novel view was rendered from (the benchmark's teacher renders
its own scene there) says so with a class attribute ``wants_cameras = True``; the loop then also passes
``cameras=`` (the batch's nerfstudio `Cameras`, in the run's world frame). Every other refiner is called exactly as
before. This is the smallest widening of the seam: an opt-in keyword, no new type the loop must know.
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


def wants_cameras(refiner: Refiner) -> bool:
    """Whether the loop passes ``cameras=`` to this refiner's `refine` (its opt-in class attribute)."""
    return bool(getattr(refiner, "wants_cameras", False))
