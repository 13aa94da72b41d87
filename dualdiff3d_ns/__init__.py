"""dualdiff3d-ns: DualDiff3D (sparse-view 3D Gaussian Splatting with a dual-branch diffusion refiner) for nerfstudio."""

from dualdiff3d_ns.errors import quiet_library_warnings

__version__ = "0.1.0"

quiet_library_warnings()  # first: before this package imports torch, nerfstudio, diffusers (entry points only)


def _allow_numpy_scalars_in_checkpoints() -> None:
    """Let torch's weights-only loader read the numpy float64 learning rates nerfstudio writes into checkpoints.

    nerfstudio 1.1.5's schedulers return numpy scalars, which end up in every checkpoint's optimizer / scheduler
    state; torch >= 2.6 loads with weights_only=True and refuses them, so ns-eval, ns-viewer, ns-export and
    `ns-train --load-dir` would fail on every run. This allow-lists exactly numpy's scalar reconstruction (torch's
    documented `add_safe_globals` mechanism); nerfstudio imports this package before it loads our checkpoints.
    """
    import numpy as np
    import torch

    scalar = np.core.multiarray.scalar if hasattr(np, "core") else np._core.multiarray.scalar
    torch.serialization.add_safe_globals([scalar, np.dtype, type(np.dtype(np.float64))])


_allow_numpy_scalars_in_checkpoints()
