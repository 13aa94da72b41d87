"""nerfstudio run files: checkpoints (``nerfstudio_models/step-N.ckpt``: which steps a folder holds, which file
``--load-dir [--load-step]`` means, reading one) and a run's ``config.yml``, each read with a one-line error naming
the file. Used by the trainer (``--load-dir``), dualdiff3d-train (``--load-config``) and the benchmark harness."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Dict, List

import torch
import yaml

from dualdiff3d_ns.errors import DualDiff3DError, first_line

CHECKPOINT_NAME = re.compile(r"step-(\d+)\.ckpt")
"""nerfstudio's checkpoint file names (Trainer.save_checkpoint)."""
CHECKPOINT_KEYS = ("step", "pipeline", "optimizers", "scalers")
"""What a nerfstudio checkpoint holds (Trainer.save_checkpoint)."""



def checkpoint_file_name(step: int) -> str:
    """The file name nerfstudio's Trainer.save_checkpoint gives step `step` (``step-000000300.ckpt``)."""
    return f"step-{int(step):09d}.ckpt"


class CheckpointError(DualDiff3DError, ValueError):
    """--load-dir / --load-checkpoint names no usable checkpoint; the message names the file."""


def checkpoint_steps(folder: Path) -> List[int]:
    """The steps of the step-N.ckpt files in a checkpoint folder (nerfstudio_models/), sorted; [] if none or no folder."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(int(m.group(1)) for name in os.listdir(folder) if (m := CHECKPOINT_NAME.fullmatch(name)))


def checkpoint_path(load_dir: Path, load_step: Any) -> Path:
    """The checkpoint --load-dir [--load-step] means (nerfstudio: the latest step-N.ckpt), checked to exist."""
    load_dir = Path(load_dir)
    if not load_dir.is_dir():
        raise CheckpointError(f"--load-dir {load_dir}: no such folder")
    steps = checkpoint_steps(load_dir)
    if not steps:
        raise CheckpointError(f"--load-dir {load_dir}: no step-NNNNNNNNN.ckpt checkpoint in it")
    step = steps[-1] if load_step is None else int(load_step)
    path = load_dir / checkpoint_file_name(step)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint (steps there: {', '.join(map(str, steps[-5:]))})")
    return path


def read_checkpoint(path: Path) -> Dict[str, Any]:
    """torch.load as nerfstudio calls it, with a one-line error naming the file when it is not a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - torch raises many types for a truncated or foreign file
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(err).__name__}: {first_line(err)})") from err
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not a nerfstudio checkpoint (no {', '.join(missing)})")
    return state


def read_run_config(path: Path) -> Any:
    """A run's config.yml as nerfstudio reads it back (yaml.Loader: the config classes it names are imported); one
    CheckpointError naming the file when it is missing, unreadable, or not a nerfstudio TrainerConfig."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: a folder; give the run's config.yml")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such run config (config.yml)")
    try:
        config = yaml.load(path.read_text(encoding="utf-8"), Loader=yaml.Loader)
    except Exception as err:  # noqa: BLE001 - yaml and the classes it builds raise many types
        raise CheckpointError(f"{path}: unreadable run config ({type(err).__name__}: {first_line(err)})") from None
    if not all(hasattr(config, name) for name in ("pipeline", "method_name", "get_base_dir")):
        raise CheckpointError(f"{path}: not a nerfstudio run config (it holds a {type(config).__name__})")
    return config
