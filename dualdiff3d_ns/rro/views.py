"""The real views the RRO loop reads (training views: PSF sources, refiner references, reprojection targets;
validation views: the rollback's and the final guard's score), and how the loop renders and reads them."""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, List, Optional

import torch
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras


@dataclass
class ViewSet:
    """Real views with their cameras: images [H, W, 3|4] (uint8 or float in [0, 1]) and `indices` into the split."""

    cameras: Cameras
    images: List[Tensor]
    indices: List[int]
    name: str = ""

    def __len__(self) -> int:
        return len(self.images)


@contextmanager
def eval_mode(model: torch.nn.Module) -> Iterator[None]:
    """Render as for evaluation (no dropping, no random background, full resolution), then restore the mode."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        model.train(was_training)


def to_float_rgb(image: Tensor, background: Optional[Tensor] = None) -> Tensor:
    """[H, W, 3|4] uint8/float image -> float [H, W, 3] in [0, 1]; RGBA is composited over `background` (as
    splatfacto composites ground truth)."""
    img = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
    if img.shape[-1] == 4:
        bg = background.to(img.device, img.dtype) if background is not None else torch.ones(3, device=img.device)
        img = img[..., :3] * img[..., 3:4] + bg * (1.0 - img[..., 3:4])
    return img[..., :3]
