"""When the RRO loop acts (paper §Implementation Details): plain 3DGS for `refine_start` iterations, then a
refinement round every `refine_every` iterations, validation every `validate_every` iterations, and a rollback after
`patience` consecutive validations that do not improve on the best PSNR of the round; in between, the mixing
schedule says which iterations train on a pseudo-view and on which one.

All three are steps in, decisions out; their state is a few plain numbers (checkpointed by the loop).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from fractions import Fraction
from typing import Any, Dict, List, Literal, Optional

import torch

from dualdiff3d_ns.paper import PLAIN_ITERATIONS, REFINE_EVERY, TOTAL_ITERATIONS, VALIDATE_EVERY
from dualdiff3d_ns.rro.errors import RROConfigError
from dualdiff3d_ns.seeding import loop_stream_seed


class Stream(IntEnum):
    """The loop's random streams, each `seeding.loop_stream_seed(rro.seed, stream, key)`: a function of the seed and
    the step or round only, so a resumed run draws exactly what the uninterrupted one would have."""

    MIX_SLOTS = 0  # key: block of d iterations -> which of its positions serve a pseudo-view
    MIX_ORDER = 1  # key: pass over the pool -> the order in which that pass visits the pool
    PSF = 2  # key: round -> the round's psf_cameras
    REFINER = 3  # key: round -> the refiner's noise for that round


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


@dataclass
class MixingState:
    """What the mixing schedule carries between iterations (checkpointed as the loop's ``pseudo_active``)."""

    active: bool = False
    """Pseudo-views are served: on after a round that left views in the pool, off after a rollback."""


class MixingSchedule:
    """Which iteration trains on a pseudo-view, and on which one (rro.real_view_ratio).

    With real_view_ratio = 1 - p/d, every block of d consecutive iterations holds exactly p pseudo-views, at
    positions drawn per block from the seed, so pseudo-views never lock onto periodic events (logging,
    densification, opacity resets). A pure function of (seed, step, pool size) while active: a resumed run serves
    exactly what the original would have. Pseudo-views are visited in a seeded permutation per pass over the pool.
    """

    def __init__(self, real_view_ratio: float, seed: int):
        ratio = Fraction(real_view_ratio).limit_denominator(1000)
        self.share = 1 - ratio
        """p/d: exact, p pseudo-views in every block of d iterations."""
        self.seed = seed
        """rro.seed (the MIX_* streams)."""
        self.state = MixingState()

    def pseudo_view_index(self, step: int, pool_size: int) -> Optional[int]:
        """Pool index to train on at `step`, or None for a real view."""
        if not self.state.active or pool_size == 0:
            return None
        p, d = self.share.numerator, self.share.denominator
        if p == 0:
            return None
        block, pos = divmod(step, d)
        slots = torch.randperm(d, generator=self._generator(Stream.MIX_SLOTS, block))[:p]
        if pos not in set(slots.tolist()):
            return None
        ordinal = block * p + int((slots < pos).sum())  # pseudo-views served before this one
        epoch, k = divmod(ordinal, pool_size)
        order = torch.randperm(pool_size, generator=self._generator(Stream.MIX_ORDER, epoch))
        return int(order[k])

    def _generator(self, stream: Stream, key: int) -> torch.Generator:
        return torch.Generator().manual_seed(loop_stream_seed(self.seed, stream, key))

    def state_dict(self) -> Dict[str, Any]:
        return {"pseudo_active": self.state.active}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.state.active = bool(state["pseudo_active"])
