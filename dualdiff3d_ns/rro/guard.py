"""The rollback-and-guard part of the RRO loop (paper §DualDiff3D: "validate ... roll back to the cached state"):
validation on views never trained on as test, the round's rollback_state and the rollback after `patience`
non-improving validations, and the final guard (RROConfig.final_guard), which keeps the best validated scene.

The score the rollback and the final guard compare is PSNR − rro.validation_lpips_db · LPIPS (dB); the plain twin's
comparison (`prefers_plain_twin`) also asks for a PSNR gain and bounds the LPIPS loss. The part decides and remembers;
the scene is copied and replaced only through the `SceneSurgery` it is handed (rro/pipeline.py).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import torch

from dualdiff3d_ns.rro.config import RROConfig
from dualdiff3d_ns.rro.pipeline import SceneSurgery
from dualdiff3d_ns.rro.pool import PseudoViewPool
from dualdiff3d_ns.rro.rollback import RollbackCache
from dualdiff3d_ns.rro.schedule import RROSchedule, Verdict, ValidationMonitor
from dualdiff3d_ns.rro.telemetry import Telemetry
from dualdiff3d_ns.rro.views import ViewSet, eval_mode, to_float_rgb
from dualdiff3d_ns.torch_utils import psnr

LPIPS_MIN_SIZE = 32
"""Smallest image side LPIPS-alex can take (its pooling stack); smaller validation views are scored by PSNR alone."""


@dataclass
class GuardState:
    """What the rollback-and-guard part carries between iterations (checkpointed, plain types)."""

    baseline_psnr: Optional[float] = None
    """Score of the current round's cached scene (the value its validations must beat)."""
    best_psnr: Optional[float] = None
    """Score of the best validated scene so far (`RollbackGuard.best`'s)."""
    rollbacks: int = 0
    """Rollbacks so far."""
    validation_curve: List[Tuple[int, float]] = field(default_factory=list)
    """(step, score) of every validation."""
    final_guard: Optional[Dict[str, Any]] = None
    """What the final guard saw and kept (None until it ran, or when it had nothing to compare)."""


class RollbackGuard:
    """Validation, rollback to the round's cache, and the final guard's best snapshot."""

    def __init__(self, config: RROConfig, views: ViewSet, mode: str, telemetry: Telemetry):
        self.config = config
        self.views = views
        """The validation views (held-out, train or the withheld training view; never the test split)."""
        self.mode = mode
        """Which validation views: "held-out", "train" or "leave-one-out"."""
        self.telemetry = telemetry
        self.cache = RollbackCache(storage_device="cpu" if config.rollback_storage == "cpu" else None)
        """The current round's rollback_state."""
        self.best = RollbackCache(storage_device=self.cache.storage_device)
        """The final guard's candidate: the best validated scene so far (often the same dict as the round cache)."""
        self.monitor = ValidationMonitor(config.rollback_patience, config.rollback_min_delta)
        self.state = GuardState()

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def metrics(self, model) -> Dict[str, float]:
        """Mean PSNR and LPIPS of the current scene on the validation views, and the score (see the module)."""
        values, perceptual = [], []
        weight = self.config.validation_lpips_db
        with eval_mode(model):
            background = model.background_color.to(model.device)  # what eval renders composite over
            for i, image in enumerate(self.views.images):
                out = model.get_outputs_for_camera(self.views.cameras[i : i + 1].to(model.device))
                gt = to_float_rgb(image.to(model.device), background)
                values.append(psnr(out["rgb"], gt))
                if weight > 0 and min(gt.shape[:2]) >= LPIPS_MIN_SIZE:
                    to_batch = lambda im: im.permute(2, 0, 1)[None].clamp(0, 1)  # noqa: E731
                    perceptual.append(float(model.perceptual("alex")(to_batch(out["rgb"]), to_batch(gt))))
        metrics = {"psnr": float(sum(values) / len(values))}
        metrics["lpips"] = float(sum(perceptual) / len(perceptual)) if perceptual else float("nan")
        metrics["score"] = metrics["psnr"] - (weight * metrics["lpips"] if perceptual else 0.0)
        return metrics

    def score(self, model) -> float:
        """The validation score (plain PSNR when rro.validation_lpips_db is 0)."""
        return self.metrics(model)["score"]

    def validate(self, step: int, surgery: SceneSurgery, schedule: RROSchedule, round_start: bool) -> Verdict:
        """Validate at `step` and record it. "rollback" is the caller's cue to call `rollback` (which also touches the
        pool and the mixing); otherwise the score becomes the round's baseline (`round_start`: the round's cache is
        taken next) or, if it beats every earlier one, the final guard's candidate."""
        metrics = self.metrics(surgery.model)
        value = metrics["score"]
        self.state.validation_curve.append((int(step), value))
        self.telemetry.scalars(step, {"validation_psnr": metrics["psnr"], "validation_score": value})
        verdict = self.monitor.update(value)
        self.telemetry.event("validation", step=step, psnr=metrics["psnr"], lpips=metrics["lpips"], score=value,
                             verdict=verdict, views=self.mode)
        if verdict != "idle":
            self.telemetry.say(f"[RRO] step {step}: validation PSNR {metrics['psnr']:.2f} dB, LPIPS {metrics['lpips']:.3f}, "
                               f"score {value:.2f} ({self.mode} views) -> {verdict}", timestamped=True)
        if verdict != "rollback":  # after a rollback the baseline becomes the cached scene's score
            if round_start:
                self.state.baseline_psnr = value
            else:
                self._keep_if_best(step, value, surgery, schedule)
        return verdict

    # ------------------------------------------------------------------ the round's cache and the rollback
    def open_round(self, step: int, round_idx: int, surgery: SceneSurgery, schedule: RROSchedule) -> None:
        """Before a round refines: its baseline (validated now unless this step validated already), its cache."""
        if not schedule.is_validation_step(step):  # refine_every is not a multiple of validate_every
            self.state.baseline_psnr = self.score(surgery.model)
        surgery.snapshot(self.cache, step, round_idx)
        self.cache.rollback_state["baseline_psnr"] = self.state.baseline_psnr
        self._keep_if_best(step, self.state.baseline_psnr, surgery, schedule, cached=self.cache.rollback_state)

    def close_round(self, accepted: int) -> None:
        """After a round: its validations watch for a rollback only if it pooled views (else nothing to undo)."""
        self.monitor.start_round(self.state.baseline_psnr, watch=accepted > 0)

    def rollback(self, step: int, surgery: SceneSurgery, pool: PseudoViewPool) -> Optional[Dict[str, Any]]:
        """Restore the round's cached scene (Gaussians, Adam state, strategy state) and discard the round's
        pseudo-views; returns the cached state's record (None, with a warning, when nothing is cached)."""
        state = self.cache.rollback_state
        if state is None:
            warnings.warn(f"[RRO] step {step}: rollback requested but no rollback_state is cached; continuing")
            return None
        surgery.restore(self.cache)
        removed = pool.discard_round(state["round"])
        self.state.rollbacks += 1
        # The restored scene is the cached one, whose score was measured when it was cached.
        self.state.baseline_psnr = state.get("baseline_psnr", self.state.baseline_psnr)
        self.telemetry.scalars(step, {"rollbacks": self.state.rollbacks})
        self.telemetry.event("rollback", step=step, round=state["round"], cached_step=state["step"],
                             discarded_views=removed, rollbacks=self.state.rollbacks)
        self.telemetry.say(
            f"[bold yellow][RRO] step {step}: {self.config.rollback_patience} validations without improvement -> "
            f"rolled back to the cache of round {state['round']} (step {state['step']}), discarded {removed} "
            f"pseudo-views; real views only until the next round"
        )
        return state

    # ------------------------------------------------------------------ the final guard
    def _keep_if_best(self, step: int, value: float, surgery: SceneSurgery, schedule: RROSchedule,
                      cached: Optional[Dict[str, Any]] = None) -> None:
        """Remember the scene validated at `step` if it beats every earlier one (`cached`: it is already copied)."""
        best = self.state.best_psnr
        if not self.config.final_guard or (best is not None and value <= best):
            return
        if cached is not None:
            self.best.rollback_state = cached  # shared with the round cache: restores copy out, neither is mutated
        else:
            surgery.snapshot(self.best, step, schedule.current_round(step))
        self.best.rollback_state["baseline_psnr"] = value
        self.state.best_psnr = value

    def finish(self, step: int, surgery: SceneSurgery, accepted: int) -> Optional[Dict[str, Any]]:
        """The final guard, after the last iteration and before the final checkpoint: validate the final scene; if
        the best validated scene scored higher, restore it exactly. `accepted`: pseudo-views accepted over the run.
        Returns what it did, None when it had nothing to compare (disabled or no round ran)."""
        if not self.config.final_guard or self.best.rollback_state is None:
            return None
        value = self.score(surgery.model)
        best = self.best.rollback_state
        # A run whose every candidate was refused never trained on a pseudo-view: it IS the plain run of its seed, so
        # it is kept as it is, whatever an earlier validation of that same training scored.
        keep_best = value < self.state.best_psnr and accepted > 0
        if keep_best:
            self.cache.rollback_state = None  # the round cache may be the same dict; nothing may restore it later
            surgery.restore(self.best)
        record = {"step": int(step), "final_score": value, "best_score": self.state.best_psnr,
                  "best_step": int(best["step"]), "kept": "best" if keep_best else "final", "views": self.mode,
                  "score": "psnr - %g * lpips" % self.config.validation_lpips_db, "accepted_views": accepted}
        self.state.final_guard = record
        self.telemetry.event("final_guard", **record)
        self.telemetry.scalars(step, {"final_guard_kept_best": float(keep_best)})
        kept, style = (f"step {best['step']}'s", "bold yellow") if keep_best else ("the last", "bold")
        self.telemetry.say(
            f"[{style}][RRO] final guard: the last scene validates at {value:.2f}, the best earlier one (step "
            f"{best['step']}) at {self.state.best_psnr:.2f} (score PSNR − {self.config.validation_lpips_db:g}·LPIPS, "
            f"{self.mode} views; {accepted} pseudo-views accepted) -> kept {kept}"
        )
        return record

    def prefers_plain_twin(self, rro: Dict[str, float], twin: Dict[str, float]) -> bool:
        """The plain twin's rule (rro.final_guard_plain_twin), on the `metrics` of each scene: the RRO result is kept
        only if its score beats the twin's **and** its PSNR is at least rro.final_guard_min_psnr_gain_db higher
        **and** its LPIPS at most rro.final_guard_max_lpips_loss higher. The score alone let a PSNR loss through
        whenever LPIPS fell by a tenth as much, and a PSNR gain within what a few validation views can resolve ended
        below plain on the test views; so each number has its own condition. Where LPIPS was not measured (views too
        small, or rro.validation_lpips_db = 0) the score is PSNR: the PSNR must then be higher by the margin, and by
        something even when the margin is negative. A NaN anywhere keeps the twin."""
        config = self.config
        gain = rro["psnr"] - twin["psnr"]
        if not (rro["score"] > twin["score"] and gain >= config.final_guard_min_psnr_gain_db):
            return True
        lpips_rro, lpips_twin = rro.get("lpips", float("nan")), twin.get("lpips", float("nan"))
        if not (lpips_rro == lpips_rro and lpips_twin == lpips_twin):  # NaN: not measured
            return False  # the score, i.e. PSNR, was higher by the margin (and by something)
        return not lpips_rro - lpips_twin <= config.final_guard_max_lpips_loss

    def twin_rule(self) -> str:
        """`prefers_plain_twin` in words (logged with its decision)."""
        c = self.config
        gain = c.final_guard_min_psnr_gain_db + 0.0  # + 0.0: no "-0"
        if c.validation_lpips_db <= 0:  # metrics() measures no LPIPS then: the score is PSNR
            psnr = f"is at least {gain:g} dB higher" if gain > 0 else "is higher"
            return f"RRO kept if its validation PSNR {psnr} (LPIPS not measured: rro.validation_lpips_db = 0)"
        psnr = f"PSNR at least {gain:g} dB higher" if gain >= 0 else f"PSNR at most {-gain:g} dB lower"
        return (f"RRO kept if its score (PSNR - {c.validation_lpips_db:g}*LPIPS) is higher, {psnr} and LPIPS at most "
                f"{c.final_guard_max_lpips_loss:g} higher")

    def record_plain_twin(self, twin: Dict[str, Any]) -> None:
        """What the trainer's plain-twin comparison saw and kept (part of the final guard's record)."""
        if self.state.final_guard is not None:
            self.state.final_guard["plain_twin"] = twin
        self.telemetry.event("plain_twin", **twin)

    # ------------------------------------------------------------------ checkpointing (weights_only-loadable)
    def state_dict(self) -> Dict[str, Any]:
        s, keep = self.state, self.config.checkpoint_rollback_state
        return {
            "rollbacks": s.rollbacks,
            "validation_curve": [[int(step), float(v)] for step, v in s.validation_curve],
            "baseline_psnr": s.baseline_psnr,
            "monitor": self.monitor.state_dict(),
            "rollback_state": self.cache.state_dict() if keep else None,
            "best_state": self.best.state_dict() if keep else None,
            "best_psnr": s.best_psnr,
            "final_guard": s.final_guard,
            "validation_views": self.mode,
        }

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        s = self.state
        s.rollbacks = int(state["rollbacks"])
        s.validation_curve = [(int(step), float(v)) for step, v in state["validation_curve"]]
        s.baseline_psnr = state["baseline_psnr"]
        self.monitor.load_state_dict(state["monitor"])
        self.cache.load_state_dict(state["rollback_state"])
        # Checkpoints written before the final guard existed have no best state: the guard starts from here.
        self.best.load_state_dict(state.get("best_state"))
        s.best_psnr = state.get("best_psnr") if self.best.has_state else None
        s.final_guard = state.get("final_guard")
        if state["rollback_state"] is None and self.monitor.watching:
            self.telemetry.say("[yellow][RRO] the checkpoint has no rollback_state: this round can no longer roll back",
                               timestamped=True)
            self.monitor.stop()
        if state.get("validation_views") not in (None, self.mode):
            self.telemetry.say(f"[yellow][RRO] the checkpoint validated on {state['validation_views']} views, this run "
                               f"on {self.mode} views", timestamped=True)
