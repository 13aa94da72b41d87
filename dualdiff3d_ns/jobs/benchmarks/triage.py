"""What a benchmark run's folder says about its training, read before the harness trains it: which nerfstudio
checkpoints it holds (the last iteration's: done; an earlier readable one: resume; none: fresh; truncated ones of a
killed command are deleted), and which ns-train processes trained it (``benchmark_segments.json``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

from dualdiff3d_ns import checkpoints


def checkpoint_steps(run_dir: Path) -> List[int]:
    """The steps checkpointed in a run folder (the trainer's rule for nerfstudio's step-N.ckpt names)."""
    return checkpoints.checkpoint_steps(run_dir / "nerfstudio_models")


def _loadable(ckpt: Path) -> bool:
    """A checkpoint written completely (nerfstudio's own Trainer, e.g. splatfacto's rows, writes in place: a command
    killed mid-save leaves a truncated file; ours write atomically)."""
    try:
        checkpoints.read_checkpoint(ckpt)
        return True
    except checkpoints.CheckpointError:
        return False


def training_state(run_dir: Path, last: int) -> Tuple[str, Optional[int]]:
    """("done", None) when the run dir holds the checkpoint of the last iteration, ("resume", step) when it holds an
    earlier readable one (truncated checkpoints of a killed command are deleted), else ("fresh", None)."""
    steps = checkpoint_steps(run_dir)
    while steps and steps[-1] != last and not _loadable(
            run_dir / "nerfstudio_models" / checkpoints.checkpoint_file_name(steps[-1])):
        (run_dir / "nerfstudio_models" / checkpoints.checkpoint_file_name(steps[-1])).unlink()
        steps = steps[:-1]
    if steps and steps[-1] == last and (run_dir / "config.yml").is_file():
        return "done", None
    if steps and steps[-1] < last:
        return "resume", steps[-1]
    return "fresh", None


SEGMENTS_FILE = "benchmark_segments.json"
"""Per run dir: the ns-train processes that trained it (seconds, start step, interrupted)."""


def read_segments(run_dir: Path) -> List[Dict[str, Any]]:
    """The processes that trained the run folder so far, oldest first (none: an empty list)."""
    path = run_dir / SEGMENTS_FILE
    return json.loads(path.read_text()) if path.exists() else []


def append_segment(run_dir: Path, segment: Mapping[str, Any]) -> None:
    """Add one training process (seconds, start step, interrupted, exit code) to the run folder's segments."""
    (run_dir / SEGMENTS_FILE).write_text(json.dumps(read_segments(run_dir) + [dict(segment)], indent=1))
