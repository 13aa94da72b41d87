"""When the RRO loop acts (paper §Implementation Details): plain 3DGS for `refine_start` iterations, then a
refinement round every `refine_every` iterations, validation every `validate_every` iterations, and a rollback after
`patience` consecutive validations that do not improve on the best PSNR of the round.

Both objects are pure (steps in, decisions out); the RRO callbacks call them in order every iteration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Literal, Optional

from dualdiff3d_ns.paper import PLAIN_ITERATIONS, REFINE_EVERY, TOTAL_ITERATIONS, VALIDATE_EVERY
from dualdiff3d_ns.rro.errors import RROConfigError


@dataclass(frozen=True)
class RROSchedule:
    """Rounds at refine_start + r·refine_every for r = 0, 1, ... while the step is < refine_stop."""

    refine_start: int = PLAIN_ITERATIONS
    refine_every: int = REFINE_EVERY
    refine_stop: int = TOTAL_ITERATIONS
    validate_every: int = VALIDATE_EVERY

    def __post_init__(self) -> None:
        if self.refine_start < 0 or self.refine_every < 1 or self.validate_every < 1:
            raise RROConfigError(
                f"RRO schedule needs refine_start >= 0, refine_every >= 1, validate_every >= 1; got {self}"
            )

    @property
    def num_rounds(self) -> int:
        if self.refine_stop <= self.refine_start:
            return 0
        return (self.refine_stop - self.refine_start + self.refine_every - 1) // self.refine_every

    def round_steps(self) -> List[int]:
        return [self.refine_start + r * self.refine_every for r in range(self.num_rounds)]

    def round_index(self, step: int) -> Optional[int]:
        """The round that starts at `step`, or None."""
        if step < self.refine_start or step >= self.refine_stop:
            return None
        offset = step - self.refine_start
        return offset // self.refine_every if offset % self.refine_every == 0 else None

    def current_round(self, step: int) -> Optional[int]:
        """The latest round started at or before `step` (None during the plain phase)."""
        if step < self.refine_start or self.num_rounds == 0:
            return None
        return min((step - self.refine_start) // self.refine_every, self.num_rounds - 1)

    def is_validation_step(self, step: int) -> bool:
        """Validation runs at every round start (the round's baseline) and every validate_every after it."""
        if step < self.refine_start or step > self.refine_stop:
            return False
        return (step - self.refine_start) % self.validate_every == 0


Verdict = Literal["baseline", "improved", "not_improved", "rollback", "idle"]


class ValidationMonitor:
    """Counts consecutive non-improving validations within one round (paper: 3 in a row -> roll back)."""

    def __init__(self, patience: int = 3, min_delta: float = 0.0):
        if patience < 1:
            raise RROConfigError(f"rollback patience must be >= 1, got {patience}")
        self.patience = patience
        self.min_delta = min_delta
        self.watching = False
        self.best: Optional[float] = None
        self.bad_checks = 0

    def start_round(self, baseline_psnr: Optional[float], watch: bool = True) -> None:
        """A round starts: the cached scene's PSNR is the value to beat. watch=False: nothing to roll back."""
        self.watching = watch
        self.best = baseline_psnr
        self.bad_checks = 0

    def update(self, psnr: float) -> Verdict:
        """Record one validation PSNR; "rollback" once `patience` checks in a row failed to beat the best."""
        if not self.watching:
            return "idle"
        if self.best is None:
            self.best = psnr
            return "baseline"
        if psnr > self.best + self.min_delta:
            self.best = psnr
            self.bad_checks = 0
            return "improved"
        self.bad_checks += 1
        if self.bad_checks >= self.patience:
            self.watching = False  # the round's cache is used up
            return "rollback"
        return "not_improved"

    def stop(self) -> None:
        self.watching = False

    def state_dict(self) -> Dict[str, Any]:
        return {"watching": self.watching, "best": self.best, "bad_checks": self.bad_checks}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.watching = bool(state["watching"])
        self.best = None if state["best"] is None else float(state["best"])
        self.bad_checks = int(state["bad_checks"])
