"""The RRO datamanager (paper §DualDiff3D, Optimize step): nerfstudio's full-image datamanager plus the pseudo-view
pool, the RRO loop's views and the pool's and the loop's place in checkpoints.

* ``next_train`` returns a real training view or, at the configured real-view ratio, a pseudo-view of the pool as
  (camera, {"image": I_refine, "confidence_mask": M, "loss_weight", "lpips_weight"}); the model's loss sees the
  ``confidence_mask`` key and applies L_refine. With rro.mixing "alongside" ``next_train`` always returns the real
  view and ``next_pseudo_view`` the pseudo-view that the RRO pipeline trains beside it.
* it builds the RRO loop (``rro_loop``) with the views it validates and refines on; the RRO pipeline
  (rro/pipeline.py) drives it from its training callbacks and does the model-and-optimizer surgery, so no
  nerfstudio trainer code is forked and the datamanager never sees the optimizers.
* ``get_extra_state`` / ``set_extra_state`` put the pool (images, masks, cameras) and the loop's state into the
  pipeline state dict, hence into every nerfstudio checkpoint; ``--load-dir`` resumes the rounds. The refiner's
  weights are referenced by path, never saved there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional, Tuple, Type, Union

import torch

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.utils.rich_utils import CONSOLE

from dualdiff3d_ns.geometry import make_cameras
from dualdiff3d_ns.rro.config import RROConfig, RROConfigError
from dualdiff3d_ns.rro.loop import RROLoop
from dualdiff3d_ns.rro.pool import PseudoViewPool
from dualdiff3d_ns.rro.refiner_factory import (
    check_refiner_options,
    check_refiner_weights,
    make_refiner,
    refiner_notice,
    weights_label,
)
from dualdiff3d_ns.rro.refiner_protocol import Refiner
from dualdiff3d_ns.rro.views import ViewSet


@dataclass
class RRODatamanagerConfig(FullImageDatamanagerConfig):
    """Full-image datamanager with the RRO loop's pseudo-view pool (the ``dualdiff3d`` method)."""

    _target: Type = field(default_factory=lambda: RRODatamanager)
    rro: RROConfig = field(default_factory=RROConfig)
    """The render-refine-optimize loop: schedule, PSF, CDW, pool mixing, validation and rollback."""


def _resolved(files) -> List[str]:
    return [str(Path(f).resolve()) for f in files]


class RRODatamanager(FullImageDatamanager):
    """FullImageDatamanager + PseudoViewPool + RROLoop (see the module docstring)."""

    config: RRODatamanagerConfig

    def __init__(
        self,
        config: RRODatamanagerConfig,
        device: Union[torch.device, str] = "cpu",
        test_mode: Literal["test", "val", "inference"] = "val",
        world_size: int = 1,
        local_rank: int = 0,
        **kwargs,
    ):
        super().__init__(config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank, **kwargs)
        self.pool = PseudoViewPool()
        self.rro_loop: Optional[RROLoop] = None
        self._pending_loop_state: Optional[Dict[str, Any]] = None
        rro = self.config.rro
        # Only a training run (test_mode "val") refines and validates; ns-eval ("test") just carries the pool.
        if test_mode == "val" and rro.enabled:
            check_refiner_options(rro.refiner)
            if rro.check_refiner_at_setup:
                CONSOLE.log(f"[RRO] checking the refiner weights ({weights_label(rro)}) at set-up")
            check_refiner_weights(rro)
            mode, validation = self._validation_views()
            self.rro_loop = RROLoop(rro, self.pool, self._loop_train_views(), validation, mode, self.load_refiner)

    # ------------------------------------------------------------------ which real views the loop uses
    def _leave_one_out(self) -> Optional[int]:
        rro = self.config.rro
        if rro.validation_views != "leave-one-out":
            return None
        n = len(self.train_dataset)
        if n < 2:
            raise RROConfigError("rro.validation_views=leave-one-out needs at least 2 training views")
        if not -n <= rro.leave_one_out_index < n:
            raise RROConfigError(f"rro.leave_one_out_index={rro.leave_one_out_index} is outside the {n} training views")
        return rro.leave_one_out_index % n

    def sample_train_cameras(self):
        """nerfstudio's camera order, without the withheld view when validating leave-one-out."""
        indices = super().sample_train_cameras()
        loo = self._leave_one_out()
        return [i for i in indices if i != loo] if loo is not None else indices

    def _view_set(self, cameras: Cameras, cache: List[Dict[str, torch.Tensor]], indices: List[int], name: str) -> ViewSet:
        return ViewSet(cameras=cameras[torch.tensor(indices, dtype=torch.long)], images=[cache[i]["image"] for i in indices],
                       indices=list(indices), name=name)

    def _loop_train_views(self) -> ViewSet:
        """PSF sources, refiner references and reprojection targets: the training views (never test/val ones)."""
        cache = self.cached_train  # loading may undistort and update the cameras: load first
        loo = self._leave_one_out()
        indices = [i for i in range(len(self.train_dataset)) if i != loo]
        return self._view_set(self.train_dataset.cameras, cache, indices, "train")

    def _held_out_check(self) -> Tuple[bool, str]:
        """Whether the eval ("val") split holds real views that are neither train nor test."""
        val = set(_resolved(self.eval_dataset._dataparser_outputs.image_filenames))
        if not val:
            return False, "the dataparser's val split is empty"
        train = set(_resolved(self.train_dataparser_outputs.image_filenames))
        test = set(_resolved(self.dataparser.get_dataparser_outputs(split="test").image_filenames))
        if val & test:
            return False, f"the dataparser's val split shares {len(val & test)} image(s) with the test split"
        if val & train:
            return False, f"the dataparser's val split shares {len(val & train)} image(s) with the training views"
        return True, "held-out views"

    def _validation_views(self) -> Tuple[str, ViewSet]:
        mode = self.config.rro.validation_views
        if mode in ("auto", "held-out"):
            ok, why = self._held_out_check()
            if ok:
                views = self._view_set(self.eval_dataset.cameras, self.cached_eval, list(range(len(self.eval_dataset))), "val")
                return "held-out", views
            if mode == "held-out":
                raise RROConfigError(f"rro.validation_views=held-out: {why}; use train or leave-one-out")
            CONSOLE.log(f"[yellow][RRO] validation_views=auto: no held-out views ({why}); validating on the training views")
            mode = "train"
        cache = self.cached_train
        if mode == "train":
            return "train", self._view_set(self.train_dataset.cameras, cache, list(range(len(self.train_dataset))), "train")
        loo = self._leave_one_out()
        return "leave-one-out", self._view_set(self.train_dataset.cameras, cache, [loo], "train (withheld)")

    def load_refiner(self, device: torch.device) -> Refiner:
        """The refiner that rro.refiner_weights / rro.refiner_plugin name, built on `device` (the loop's factory: it
        calls this at its first round)."""
        rro = self.config.rro
        options = rro.refiner.load_arguments()
        CONSOLE.log(f"[RRO] loading the refiner ({rro.refiner_mode}, {weights_label(rro)}"
                    + (f", {options}" if options else "") + ")")
        notice = refiner_notice(rro)
        if notice is not None:
            CONSOLE.log(f"[yellow][RRO] {notice}")
        return make_refiner(rro, device)

    # ------------------------------------------------------------------ training
    def next_train(self, step: int) -> Tuple[Cameras, Dict]:
        """A real view, or (rro.mixing "replace") a pseudo-view of the pool at the real-view ratio (see
        RROLoop.pseudo_view_index)."""
        if self.config.rro.mixing != "replace":
            return super().next_train(step)
        index = self.rro_loop.pseudo_view_index(step) if self.rro_loop is not None else None
        if index is None:
            return super().next_train(step)
        return self._pseudo_view(index)

    def next_pseudo_view(self, step: int) -> Optional[Tuple[Cameras, Dict]]:
        """rro.mixing "alongside": the pseudo-view that iteration `step` trains beside its real view, or None."""
        if self.config.rro.mixing != "alongside" or self.rro_loop is None:
            return None
        index = self.rro_loop.pseudo_view_index(step)
        return None if index is None else self._pseudo_view(index)

    def _pseudo_view(self, index: int) -> Tuple[Cameras, Dict]:
        """Pool view `index` as a training camera and batch (the batch's confidence_mask selects L_refine)."""
        view = self.pool.get(index, device=self.device)
        h, w = view["image"].shape[:2]
        camera = make_cameras(view["camera_to_world"][None].cpu(), view["intrinsics"][None].cpu(), torch.tensor([[w, h]]))
        rro = self.config.rro
        batch = {
            "image": view["image"],
            "confidence_mask": view["confidence_mask"],
            "loss_weight": rro.pseudo_view_loss_weight,
            "lpips_weight": rro.lpips_weight,
            "pseudo_view_idx": index,
        }
        return camera.to(self.device), batch

    # ------------------------------------------------------------------ checkpoints
    def get_extra_state(self) -> Dict[str, Any]:
        """Saved as ``datamanager._extra_state`` in the pipeline state dict (plain tensors / lists / numbers)."""
        loop_state = self.rro_loop.state_dict() if self.rro_loop is not None else self._pending_loop_state
        return {"version": 1, "pool": self.pool.state_dict(), "loop": loop_state}

    def set_extra_state(self, state: Dict[str, Any]) -> None:
        self.pool.load_state_dict(state["pool"])
        loop_state = state.get("loop")
        if loop_state is None:
            return
        if self.rro_loop is not None:
            self.rro_loop.load_state_dict(loop_state)
        else:  # ns-eval / inference: no loop, but keep the state so a re-save does not lose it
            self._pending_loop_state = loop_state
