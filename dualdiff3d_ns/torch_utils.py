"""Small torch helpers every room uses, defined once (bottom layer)."""

from __future__ import annotations

import contextlib
import math
import random
from typing import Iterator, Optional

import numpy as np
import torch


def default_device(local_rank: Optional[int] = None) -> torch.device:
    """CUDA (this rank's card when `local_rank` is given) when a driver is there, else the CPU: nothing of this
    package hard-codes `.cuda()`, and nerfstudio's default device (cuda) is replaced by this on machines without one."""
    if torch.cuda.is_available():
        return torch.device("cuda", local_rank) if local_rank is not None else torch.device("cuda")
    return torch.device("cpu")


def psnr(prediction: torch.Tensor, target: torch.Tensor, data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB of two images (or batches) on the same scale; inf when equal."""
    mse = float(torch.mean((prediction.float() - target.float()) ** 2))
    return float("inf") if mse == 0 else -10.0 * math.log10(mse) + 20.0 * math.log10(data_range)


@contextlib.contextmanager
def preserved_rng() -> Iterator[None]:
    """Run a block without moving any random stream training draws from (torch CPU and CUDA, numpy, Python): e.g.
    building a refiner or a teacher model, whose random initialisation would otherwise shift the scene's initial
    Gaussians and every later draw, so that a run with refinement is no longer paired with its plain twin."""
    py_state, np_state = random.getstate(), np.random.get_state()
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=devices):
        try:
            yield
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)
