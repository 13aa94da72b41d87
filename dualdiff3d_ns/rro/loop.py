"""The reliability-enhanced RRO loop (paper §DualDiff3D), in gsplat's strategy shape: small parts with explicit
state, called in order by one callback.

=====================  ==========================  =====================================================================
part                   module                      role and state
=====================  ==========================  =====================================================================
``RROSchedule``        rro/schedule.py             when rounds and validations happen (frozen; set once training's length
                                                   is known)
``MixingSchedule``     rro/schedule.py             which iteration trains on which pseudo-view; ``MixingState.active``
``RollbackGuard``      rro/guard.py                validation, the round's rollback_state, rollback, the final guard's
                                                   best scene; ``GuardState`` + the two ``RollbackCache`` + the monitor
``RefinementRound``    rro/round.py                the round step: PSF cameras, render, K refinements, CDW, pool fill;
                                                   ``RoundState`` (rounds done, history, decisions)
``Telemetry``          rro/telemetry.py            rro_log.jsonl, tensorboard / wandb, console; where the files go
``SceneSurgery``       rro/pipeline.py             the model-and-optimizer surgery (snapshot, restore, re-point); bound
                                                   by ``RROPipeline`` to its model and the trainer's optimizers
=====================  ==========================  =====================================================================

`RROLoop.step_before_iteration` is the single entry point the RRO pipeline's callback calls, BEFORE the training
iteration: that is the only moment where the scene may be rendered for RRO or replaced by a rollback - after an
iteration splatfacto's densification still needs the ``info`` of that iteration's render and the current Gaussian
count. In order: re-point the optimizers (first step of a run or a resume), validate (and roll back), run the round
(guard caches the scene, round refines and fills the pool, mixing serves the pool, guard watches the round).
`step_after_training` is the final guard. The loop's checkpoint is the union of its parts' state (format version 1).
"""

from __future__ import annotations

import time
from operator import attrgetter
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import torch

from dualdiff3d_ns.rro.config import RROConfig
from dualdiff3d_ns.rro.guard import RollbackGuard
from dualdiff3d_ns.rro.pipeline import SceneSurgery
from dualdiff3d_ns.rro.pool import PseudoViewPool
from dualdiff3d_ns.rro.refiner_factory import weights_label
from dualdiff3d_ns.rro.refiner_protocol import Refiner
from dualdiff3d_ns.rro.round import RefinementRound
from dualdiff3d_ns.rro.schedule import MixingSchedule, RROSchedule
from dualdiff3d_ns.rro.telemetry import Telemetry
from dualdiff3d_ns.rro.views import ViewSet

__all__ = ["RROLoop", "ViewSet"]  # ViewSet: what the loop is built from


def _alias(path: str, doc: str) -> property:
    """A read-write attribute of the loop that is the attribute `path` ("part.state.field") of one of its parts."""
    owner, _, name = path.rpartition(".")
    get_owner = attrgetter(owner)
    return property(lambda self: getattr(get_owner(self), name),
                    lambda self, value: setattr(get_owner(self), name, value), doc=doc)


class RROLoop:
    """The RRO loop's parts and the order in which they run; owned by the RRO datamanager (its state rides in the
    datamanager's checkpoint state), driven by the RRO pipeline's callbacks."""

    def __init__(
        self,
        config: RROConfig,
        pool: PseudoViewPool,
        train_views: ViewSet,
        validation_views: ViewSet,
        validation_mode: str,
        refiner_factory: Optional[Callable[[torch.device], Refiner]] = None,
    ):
        self.config = config
        self.pool = pool
        self.train_views = train_views
        self.validation_views = validation_views
        self.validation_mode = validation_mode
        self.telemetry = Telemetry()
        self.mixing = MixingSchedule(config.real_view_ratio, config.seed)
        self.guard = RollbackGuard(config, validation_views, validation_mode, self.telemetry)
        self.rounds = RefinementRound(config, train_views, pool, refiner_factory, self.telemetry)
        self.schedule: Optional[RROSchedule] = None
        self.suspended = False
        """True while the trainer trains the plain twin (rro.final_guard_plain_twin): no validation, no round, no
        pseudo-view; the loop's state stays as the RRO phase left it."""
        self._device: Optional[torch.device] = None  # the model's, seen at the last step (the refiner is built there)
        self._bound_step: Optional[int] = None  # first step of this process: the optimizers are re-pointed there

    # The parts' state, under the names the trainer, the datamanager and the tests use.
    pseudo_active = _alias("mixing.state.active", "Pseudo-views are being served (MixingState.active).")
    rounds_done = _alias("rounds.state.rounds_done", "RoundState.rounds_done")
    history = _alias("rounds.state.history", "RoundState.history: one summary per round.")
    decisions = _alias("rounds.state.decisions", "RoundState.decisions: one record per candidate view.")
    checkpoint_request = _alias("rounds.state.checkpoint_request", "RoundState.checkpoint_request")
    rollbacks = _alias("guard.state.rollbacks", "GuardState.rollbacks")
    validation_curve = _alias("guard.state.validation_curve", "GuardState.validation_curve")
    baseline_psnr = _alias("guard.state.baseline_psnr", "GuardState.baseline_psnr")
    best_psnr = _alias("guard.state.best_psnr", "GuardState.best_psnr")
    final_guard = _alias("guard.state.final_guard", "GuardState.final_guard")
    cache = _alias("guard.cache", "The current round's rollback_state (RollbackGuard.cache).")
    best = _alias("guard.best", "The final guard's best validated scene (RollbackGuard.best).")
    monitor = _alias("guard.monitor", "The round's ValidationMonitor (RollbackGuard.monitor).")
    log_path = _alias("telemetry.log_path", "rro_log.jsonl (Telemetry.log_path).")
    sampler = _alias("rounds.sampler", "The PSF sampler (RefinementRound.sampler).")
    cdw = _alias("rounds.cdw", "Confidence-driven weighting (RefinementRound.cdw).")

    # ------------------------------------------------------------------ set-up
    def set_schedule(self, last_iteration: Optional[int]) -> RROSchedule:
        """Fix the schedule once the trainer's length is known (refine_stop=None -> its last iteration + 1)."""
        cfg = self.config
        stop = cfg.refine_stop if cfg.refine_stop is not None else (last_iteration if last_iteration is not None else 0)
        if not cfg.enabled:
            stop = cfg.refine_start  # no rounds
        self.schedule = RROSchedule(cfg.refine_start, cfg.refine_every, stop, cfg.validate_every)
        return self.schedule

    def describe(self) -> str:
        s = self.schedule
        rounds = f"{s.num_rounds} rounds at {s.refine_start}..{s.round_steps()[-1]} every {s.refine_every}" if s and s.num_rounds else "no rounds"
        return (
            f"[RRO] {rounds}; {len(self.train_views)} training views; validation on {self.validation_mode} views "
            f"{self.validation_views.indices} ({len(self.validation_views)}); refiner {self.config.refiner_mode} "
            f"({weights_label(self.config)}); PSF {'on' if self.config.psf.enabled else 'off (random poses)'}; "
            f"CDW {'on' if self.config.cdw.enabled else 'off (M = 1)'}"
        )

    @property
    def refiner(self) -> Refiner:
        """The refiner (built by the factory on the model's device at its first use)."""
        return self.rounds.refiner(self._device)

    # ------------------------------------------------------------------ the training callback
    def step_before_iteration(self, step: int, surgery: SceneSurgery) -> None:
        """Run whatever the schedule asks at `step`: validation (and rollback), then a refinement round."""
        if self.schedule is None:
            raise RuntimeError("RROLoop.set_schedule must run before training")
        if self.suspended:
            return
        self._device = surgery.model.device
        if self._bound_step is None:
            # A resumed model got new Parameters from load_state_dict after the optimizers were built.
            if surgery.rebind_optimizers():
                self.telemetry.say("[RRO] re-pointed the Gaussian optimizers at the loaded parameters", timestamped=True)
            self._bound_step = step
        round_idx = self.schedule.round_index(step)
        if self.schedule.is_validation_step(step):
            verdict = self.guard.validate(step, surgery, self.schedule, round_start=round_idx is not None)
            if verdict == "rollback":
                restored = self.guard.rollback(step, surgery, self.pool)
                if restored is not None:
                    self.mixing.state.active = False  # real views only until the next round
                    self.rounds.mark_rolled_back(restored["round"], step)
        if round_idx is not None and round_idx not in self.rounds.state.rounds_done:
            started = time.perf_counter()
            self.guard.open_round(step, round_idx, surgery, self.schedule)
            outcome = self.rounds.run(step, round_idx, surgery.model)
            self.mixing.state.active = len(self.pool) > 0
            self.guard.close_round(outcome.accepted)
            self.rounds.record(step, round_idx, outcome, started, self.baseline_psnr, self.schedule.num_rounds,
                               self.validation_mode)

    def before_iteration(self, step: int, model, optimizers) -> None:
        """`step_before_iteration` on `model` and `optimizers` (a SceneSurgery bound to them)."""
        self.step_before_iteration(step, SceneSurgery(model, optimizers))

    def pseudo_view_index(self, step: int) -> Optional[int]:
        """Pool index to train on at `step`, or None for a real view (see MixingSchedule)."""
        if self.suspended:
            return None
        return self.mixing.pseudo_view_index(step, len(self.pool))

    # ------------------------------------------------------------------ validation and the final guard
    def validation_metrics(self, model) -> Dict[str, float]:
        """Mean PSNR and LPIPS of the current scene on the validation views (never the test split), and the score
        the rollback and the final guard compare: PSNR − rro.validation_lpips_db · LPIPS (dB)."""
        return self.guard.metrics(model)

    def validation_psnr(self, model) -> float:
        """The validation score (PSNR − rro.validation_lpips_db · LPIPS; plain PSNR when that weight is 0)."""
        return self.guard.score(model)

    def validation_metrics(self, model) -> Dict[str, float]:
        """Validation PSNR, LPIPS and score of `model` (RollbackGuard.metrics)."""
        return self.guard.metrics(model)

    def prefers_plain_twin(self, rro: Dict[str, float], twin: Dict[str, float]) -> bool:
        """Whether the plain twin's validation `twin` beats the RRO result's `rro` (RollbackGuard's rule)."""
        return self.guard.prefers_plain_twin(rro, twin)

    def twin_rule(self) -> str:
        """The plain twin's rule in words (RollbackGuard.twin_rule)."""
        return self.guard.twin_rule()

    def accepted_views(self) -> int:
        """Pseudo-views accepted over the run (0: nothing ever reached training, the run is the plain run)."""
        return self.rounds.accepted_views()

    def record_plain_twin(self, twin: Dict[str, Any]) -> None:
        """What the trainer's plain-twin comparison saw and kept (part of the final guard's record)."""
        self.guard.record_plain_twin(twin)

    def step_after_training(self, step: int, surgery: SceneSurgery) -> Optional[Dict[str, Any]]:
        """The final guard (config.final_guard), after the last iteration and before the final checkpoint: validate
        the final scene; if the best validated scene scored higher, restore it exactly. Returns what it did (also in
        rro_summary.json as "final_guard"), None when it had nothing to compare (disabled or no round ran)."""
        if self.schedule is None:
            return None
        self._device = surgery.model.device
        return self.guard.finish(step, surgery, self.accepted_views())

    def finish(self, step: int, model, optimizers) -> Optional[Dict[str, Any]]:
        """`step_after_training` on `model` and `optimizers`."""
        return self.step_after_training(step, SceneSurgery(model, optimizers))

    # ------------------------------------------------------------------ the run's record
    def summary(self) -> Dict[str, Any]:
        """Totals of the run (also written as rro_summary.json at the end of training)."""
        history = self.history
        return {
            "validation_views": self.validation_mode,
            "validation_indices": list(self.validation_views.indices),
            "rounds": len(history),
            "rounds_skipped": sum(1 for h in history if h["status"] != "ok"),
            "accepted_views": sum(h["accepted"] for h in history),
            "rejected_views": sum(h["rejected"] for h in history),
            "rollbacks": self.rollbacks,
            "pool_size": len(self.pool),
            "refiner_mode": self.config.refiner_mode,
            "refiner_weights": str(self.config.refiner_weights) if self.config.refiner_weights else None,
            "refiner_options": {k: str(v) if isinstance(v, Path) else v
                                for k, v in self.config.refiner.load_arguments().items()},
            "psf": self.config.psf.enabled,
            "cdw": self.config.cdw.enabled,
            "cdw_weights": dict(self.config.cdw.weights),
            "history": history,
            "validation_curve": self.validation_curve,
            "final_guard": self.final_guard,
        }

    def write_summary(self) -> Dict[str, Any]:
        """At the end of training: rro_summary.json and one console line."""
        summary = self.summary()
        self.telemetry.write_summary(summary)
        self.telemetry.say(
            f"[bold][RRO] done: {summary['rounds']} rounds ({summary['rounds_skipped']} skipped), "
            f"{summary['accepted_views']} pseudo-views accepted / {summary['rejected_views']} rejected, "
            f"{summary['rollbacks']} rollbacks, pool {summary['pool_size']}, validation on "
            f"{summary['validation_views']} views"
        )
        return summary

    # ------------------------------------------------------------------ checkpointing (weights_only-loadable)
    def state_dict(self) -> Dict[str, Any]:
        """Format version 1: the union of the parts' state under the keys they have always had."""
        return {
            "version": 1,
            **self.mixing.state_dict(),
            **self.rounds.state_dict(),
            **self.guard.state_dict(),
            # The refiner is referenced, never stored: scene checkpoints stay small and weights stay where they are.
            "refiner": {"weights": str(self.config.refiner_weights) if self.config.refiner_weights else None,
                        "mode": self.config.refiner_mode},
        }

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.mixing.load_state_dict(state)
        self.rounds.load_state_dict(state)
        self.guard.load_state_dict(state)
