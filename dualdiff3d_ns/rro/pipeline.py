"""The RRO pipeline (the ``dualdiff3d`` method): nerfstudio's VanillaPipeline, plus the part of the RRO loop that
needs the model and the trainer's optimizers together.

* ``SceneSurgery`` is the model-and-optimizer surgery: the one place in rro/ that copies the Gaussians (a round's
  rollback_state, the final guard's best scene), puts a copy back (rollback, final guard) and re-points the
  Gaussian optimizers at the live Parameters (after a resume). The loop's parts decide; they act on the scene only
  through it.
* ``RROPipeline.get_training_callbacks`` binds one ``SceneSurgery`` to its model and the trainer's optimizers and
  adds the loop's two callbacks between the datamanager's and the model's (where the datamanager used to add them):
  BEFORE_TRAIN_ITERATION -> ``RROLoop.step_before_iteration`` (validation / rollback / round), AFTER_TRAIN ->
  ``RROLoop.write_summary``. ``finish_training`` runs the final guard; the trainer calls it before its final
  checkpoint.

The datamanager keeps the data side (views, the pseudo-view pool, ``next_train``, the loop's place in checkpoints)
and never sees the optimizers.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List, Optional, Type

from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig

from dualdiff3d_ns.gaussian_optimizers import rebind_optimizers
from dualdiff3d_ns.rro.rollback import RollbackCache


@dataclass
class SceneSurgery:
    """The model's Gaussians and their optimizers, as the loop's parts may change them."""

    model: Any
    """The 3DGS model: ``gauss_params`` (ParameterDict), ``strategy_state`` (gsplat's densification state), device."""
    optimizers: Any
    """nerfstudio's ``Optimizers`` (or a name -> torch optimizer mapping): one Adam per Gaussian attribute."""

    def snapshot(self, cache: RollbackCache, step: int, round_idx: Optional[int]) -> None:
        """Copy the Gaussians, their Adam state and the strategy state into `cache`."""
        cache.snapshot(self.model.gauss_params, self.optimizers, self.model.strategy_state, step, round_idx)

    def restore(self, cache: RollbackCache) -> None:
        """Put `cache`'s scene back: new Parameters in the model and in the optimizers, with their state."""
        cache.restore(self.model.gauss_params, self.optimizers, self.model.strategy_state)

    def rebind_optimizers(self) -> int:
        """Point each Gaussian optimizer at the model's live Parameter (0 when they already match)."""
        return rebind_optimizers(self.model.gauss_params, self.optimizers)


@dataclass
class RROPipelineConfig(VanillaPipelineConfig):
    """nerfstudio's VanillaPipelineConfig building `RROPipeline` (datamanager: the RRO datamanager)."""

    _target: Type = field(default_factory=lambda: RROPipeline)
    """target class to instantiate"""

    @classmethod
    def of(cls, config: VanillaPipelineConfig) -> "RROPipelineConfig":
        """The same pipeline settings as `config` (e.g. a config.yml written before this class existed)."""
        if isinstance(config, cls):
            return config
        return cls(**{f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.init and f.name != "_target"})


class RROPipeline(VanillaPipeline):
    """VanillaPipeline + the RRO loop's callbacks and final guard, acting on the scene through `SceneSurgery`."""

    config: RROPipelineConfig
    surgery: Optional[SceneSurgery] = None
    """Bound in get_training_callbacks (the trainer's optimizers exist from then on)."""

    @property
    def rro_loop(self):
        """The datamanager's RROLoop (None for ns-eval / inference, or with rro.enabled off at set-up)."""
        return getattr(self.datamanager, "rro_loop", None)

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        callbacks = self.datamanager.get_training_callbacks(training_callback_attributes)
        loop = self.rro_loop
        if loop is not None:
            callbacks = callbacks + self._rro_callbacks(loop, training_callback_attributes)
        return callbacks + self.model.get_training_callbacks(training_callback_attributes)

    def _rro_callbacks(self, loop, attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        self.surgery = SceneSurgery(self.model, attributes.optimizers)
        trainer = attributes.trainer
        last = None
        if trainer is not None:
            last = getattr(trainer, "_start_step", 0) + trainer.config.max_num_iterations
            loop.telemetry.log_path = Path(trainer.base_dir) / "rro_log.jsonl"
            loop.telemetry.summary_path = Path(trainer.base_dir) / "rro_summary.json"
        loop.set_schedule(last)
        loop.telemetry.say(loop.describe(), timestamped=True)
        surgery = self.surgery

        def rro_before_iteration(step: int) -> None:
            loop.step_before_iteration(step, surgery)

        def rro_after_train(step: int) -> None:
            loop.write_summary()

        return [TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], rro_before_iteration),
                TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN], rro_after_train)]

    def get_train_loss_dict(self, step: int):
        """VanillaPipeline's, plus (rro.mixing "alongside") the L_refine of the pseudo-view this iteration trains
        beside its real view. The model's rasterization info (densification's statistics) stays the real view's."""
        model_outputs, loss_dict, metrics_dict = super().get_train_loss_dict(step)
        pseudo = self.datamanager.next_pseudo_view(step) if self.rro_loop is not None else None
        if pseudo is not None:
            camera, batch = pseudo
            info = self.model.info
            outputs = self._model(camera)
            self.model.info = info
            loss_dict.update(self.model.get_loss_dict(outputs, batch))
        return model_outputs, loss_dict, metrics_dict

    def finish_training(self, step: int) -> None:
        """The loop's final guard (RROConfig.final_guard); the trainer calls it before its final checkpoint."""
        loop = self.rro_loop
        if loop is not None and self.surgery is not None:
            loop.step_after_training(step, self.surgery)
