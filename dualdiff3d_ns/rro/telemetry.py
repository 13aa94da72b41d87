"""Where the RRO loop reports (one interface over three sinks): ``rro_log.jsonl`` in the run folder (one strict-JSON
line per event: validation, round, decision, rollback, final_guard, plain_twin), nerfstudio's ``writer``
(tensorboard / wandb scalars and images under ``RRO/``) and the console. The loop's parts report through it and
never touch a sink themselves, so a run without a folder (the unit tests) simply has no log file."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

from torch import Tensor

from nerfstudio.utils import writer
from nerfstudio.utils.rich_utils import CONSOLE

PREFIX = "RRO"
"""Namespace of the loop's scalars and images in tensorboard / wandb."""


def _gray(x: Tensor) -> Tensor:
    """[H, W] map in [0, 1] -> [H, W, 3] for tensorboard."""
    return x.float().clamp(0, 1)[..., None].expand(*x.shape, 3).cpu()


def _rgb(x: Tensor) -> Tensor:
    """[3, H, W] image -> [H, W, 3] in [0, 1] for tensorboard."""
    return x.permute(1, 2, 0).clamp(0, 1).cpu()


class Telemetry:
    """The loop's log sinks; its only state is where the files go (set by the RRO pipeline from the run folder)."""

    def __init__(self, log_path: Optional[Path] = None, summary_path: Optional[Path] = None):
        self.log_path = log_path
        """rro_log.jsonl (None: no event file)."""
        self.summary_path = summary_path
        """rro_summary.json, written at the end of training (None: not written)."""

    def event(self, name: str, **fields: Any) -> None:
        """One line of the event log: {"event": name, **fields}; NaN / inf (no LPIPS, no projection) become null."""
        if self.log_path is None:
            return
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        record = {"event": name, **fields}
        clean = {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in record.items()}
        with open(self.log_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(clean) + "\n")

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        """Scalars ``RRO/<name>`` at `step`."""
        for name, value in values.items():
            writer.put_scalar(name=f"{PREFIX}/{name}", scalar=value, step=step)

    def view_images(self, step: int, view: int, rgb: Mapping[str, Tensor], maps: Mapping[str, Tensor]) -> None:
        """Images ``RRO/view_<view>/<name>`` at `step`: colour images [3, H, W], then confidence maps [H, W]."""
        tag = f"{PREFIX}/view_{view}"
        for name, image in rgb.items():
            writer.put_image(name=f"{tag}/{name}", image=_rgb(image), step=step)
        for name, image in maps.items():
            writer.put_image(name=f"{tag}/{name}", image=_gray(image), step=step)

    def say(self, message: str, timestamped: bool = False) -> None:
        """A console line: a result (``print``) or, `timestamped`, a progress note (``log``)."""
        (CONSOLE.log if timestamped else CONSOLE.print)(message)

    def write_summary(self, summary: Dict[str, Any]) -> None:
        if self.summary_path is not None:
            self.summary_path.write_text(json.dumps(summary, indent=2))
