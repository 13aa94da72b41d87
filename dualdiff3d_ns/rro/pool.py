"""The augmented training pool of the RRO loop (paper §DualDiff3D, Optimize step): accepted pseudo-views.

Each pseudo-view is a camera (pinhole intrinsics + nerfstudio/OpenGL camera_to_world), its refined image I_refine
and its confidence_mask M, tagged with the refinement round that made it so a rollback can discard exactly that
round's views. The pool holds plain tensors only (no nerfstudio objects): its `state_dict` goes into nerfstudio
checkpoints and loads with ``torch.load(weights_only=True)``.

Storage: I_refine as uint8 (like the cached training images; the quantisation error, < 1/510, is far below what
the refiner changes) and M as float16, both on the CPU, so a paper-length run (15 rounds × a few views) stays
small in memory and in checkpoints.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional

import torch
from torch import Tensor


class PseudoViewPool:
    """Accepted pseudo-views (camera, I_refine, M) with the round that added each."""

    def __init__(self) -> None:
        self.camera_to_worlds: List[Tensor] = []  # [3, 4] float32 each
        self.intrinsics: List[Tensor] = []  # [4] fx, fy, cx, cy
        self.images: List[Tensor] = []  # [H, W, 3] uint8
        self.confidence_masks: List[Tensor] = []  # [H, W] float16
        self.rounds: List[int] = []
        self.reference_indices: List[int] = []  # training view the refiner was given

    def __len__(self) -> int:
        return len(self.images)

    def add(
        self,
        camera_to_world: Tensor,
        intrinsics: Tensor,
        image: Tensor,
        confidence_mask: Tensor,
        round_idx: int,
        reference_idx: int = -1,
    ) -> int:
        """Add one pseudo-view; `image` is I_refine [H, W, 3] in [0, 1] (or uint8), `confidence_mask` M [H, W].
        Returns its index."""
        if image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"pseudo-view image must be [H, W, 3], got {tuple(image.shape)}")
        if tuple(confidence_mask.shape) != tuple(image.shape[:2]):
            raise ValueError(f"confidence_mask {tuple(confidence_mask.shape)} does not match image {tuple(image.shape)}")
        if image.dtype != torch.uint8:
            image = (image.detach().float().clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
        self.camera_to_worlds.append(camera_to_world.detach()[:3, :4].to("cpu", torch.float32).clone())
        self.intrinsics.append(intrinsics.detach().reshape(4).to("cpu", torch.float32).clone())
        self.images.append(image.detach().to("cpu").clone())
        self.confidence_masks.append(confidence_mask.detach().to("cpu", torch.float16).clone())
        self.rounds.append(int(round_idx))
        self.reference_indices.append(int(reference_idx))
        return len(self) - 1

    def get(self, index: int, device: Optional[torch.device] = None) -> Dict[str, Tensor]:
        """Pseudo-view `index`: camera_to_world [3, 4], intrinsics [4], image uint8 [H, W, 3], confidence_mask
        float32 [H, W, 1], on `device`."""
        return {
            "camera_to_world": self.camera_to_worlds[index].to(device),
            "intrinsics": self.intrinsics[index].to(device),
            "image": self.images[index].to(device),
            "confidence_mask": self.confidence_masks[index].to(device, torch.float32)[..., None],
        }

    def indices(self, exclude_rounds: Optional[List[int]] = None) -> List[int]:
        """Indices of the pooled views, optionally without those of some rounds."""
        skip = set(exclude_rounds or [])
        return [i for i, r in enumerate(self.rounds) if r not in skip]

    def count_round(self, round_idx: int) -> int:
        return sum(1 for r in self.rounds if r == round_idx)

    def discard_round(self, round_idx: int) -> int:
        """Remove every view added by round `round_idx` (rollback); returns how many were removed."""
        keep = [i for i, r in enumerate(self.rounds) if r != round_idx]
        removed = len(self) - len(keep)
        for name in ("camera_to_worlds", "intrinsics", "images", "confidence_masks", "rounds", "reference_indices"):
            values = getattr(self, name)
            setattr(self, name, [values[i] for i in keep])
        return removed

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> Dict[str, Any]:
        """Plain tensors and lists (weights_only-loadable). Images may differ in size, so they stay lists."""
        return {
            "camera_to_worlds": torch.stack(self.camera_to_worlds) if self.camera_to_worlds else torch.zeros(0, 3, 4),
            "intrinsics": torch.stack(self.intrinsics) if self.intrinsics else torch.zeros(0, 4),
            "images": [t.clone() for t in self.images],
            "confidence_masks": [t.clone() for t in self.confidence_masks],
            "rounds": torch.tensor(self.rounds, dtype=torch.long),
            "reference_indices": torch.tensor(self.reference_indices, dtype=torch.long),
        }

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        n = len(state["images"])
        lengths = {k: len(state[k]) for k in ("camera_to_worlds", "intrinsics", "confidence_masks", "rounds", "reference_indices")}
        if any(v != n for v in lengths.values()):
            raise ValueError(f"pseudo-view pool state is inconsistent: {n} images but {lengths}")
        self.camera_to_worlds = [t.to("cpu", torch.float32).clone() for t in state["camera_to_worlds"]]
        self.intrinsics = [t.to("cpu", torch.float32).clone() for t in state["intrinsics"]]
        self.images = [t.to("cpu").clone() for t in state["images"]]
        self.confidence_masks = [t.to("cpu", torch.float16).clone() for t in state["confidence_masks"]]
        self.rounds = [int(r) for r in state["rounds"]]
        self.reference_indices = [int(r) for r in state["reference_indices"]]
