"""nerfstudio's Trainer for our methods (``ns-train dualdiff3d``, ``dualdiff3d-plain``, ``dualdiff3d-train``), with
two differences at the edges of a run and none in training itself:

- an error of ours (`DualDiff3DError`) in set-up or training ends the run with ONE line on stderr,
  ``ns-train: error: <message>``, and exit status 2; ``DUALDIFF3D_DEBUG=1`` shows the traceback instead.
  nerfstudio's own errors and bugs keep their tracebacks.
- a run started in an existing run folder (same experiment name, method and ``--timestamp``) does not overwrite
  that folder's config.yml before its set-up (data read, model built) succeeded: nerfstudio's ``train.main`` saves
  the config before anything is read, so a start that fails would leave a good run's checkpoints beside a config
  that no longer describes them.
- SIGTERM or Ctrl-C (SIGINT) during training: the iteration in progress finishes, a checkpoint of the last
  finished iteration is written, and the run ends with one line naming it and the --load-dir to resume with (a
  second Ctrl-C stops at once, as before).
- ``--load-dir`` / ``--load-checkpoint``: a missing, unreadable or foreign checkpoint is one line naming the file
  (nerfstudio asserts, or fails deep inside torch.load / load_state_dict with a traceback).

The methods' TrainerConfig names this Trainer as its ``_target``; config.yml stores that class, and ns-eval,
ns-viewer and ``ns-train --load-config`` read it back like any TrainerConfig (they build only the pipeline).
"""

from __future__ import annotations

import os
import re
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Literal, Type

import torch
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation
from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils import comms
from nerfstudio.utils.rich_utils import CONSOLE

from dualdiff3d_ns.errors import DualDiff3DError, one_line_errors
from dualdiff3d_ns.rro.datamanager import RRODatamanager

CONFIG_FILE = "config.yml"
CHECKPOINT_NAME = re.compile(r"step-(\d+)\.ckpt")
"""nerfstudio's checkpoint file names (Trainer.save_checkpoint)."""
CHECKPOINT_KEYS = ("step", "pipeline", "optimizers", "scalers")
"""What a nerfstudio checkpoint holds (Trainer.save_checkpoint)."""


class TrainingInterrupted(DualDiff3DError):
    """SIGTERM / SIGINT stopped training; the message names the checkpoint written and how to resume."""


class CheckpointError(DualDiff3DError, ValueError):
    """--load-dir / --load-checkpoint names no usable checkpoint; the message names the file."""


def checkpoint_path(load_dir: Path, load_step: Any) -> Path:
    """The checkpoint --load-dir [--load-step] means (nerfstudio: the latest step-N.ckpt), checked to exist."""
    load_dir = Path(load_dir)
    if not load_dir.is_dir():
        raise CheckpointError(f"--load-dir {load_dir}: no such folder")
    steps = sorted(int(m.group(1)) for name in os.listdir(load_dir) if (m := CHECKPOINT_NAME.fullmatch(name)))
    if not steps:
        raise CheckpointError(f"--load-dir {load_dir}: no step-NNNNNNNNN.ckpt checkpoint in it")
    step = steps[-1] if load_step is None else int(load_step)
    path = load_dir / f"step-{step:09d}.ckpt"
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
        first = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(err).__name__}: {first})") from err
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not a nerfstudio checkpoint (no {', '.join(missing)})")
    return state


@dataclass
class DualDiff3DTrainerConfig(TrainerConfig):
    """nerfstudio's TrainerConfig building `DualDiff3DTrainer`; an existing run's config.yml is kept until set-up."""

    _target: Type = field(default_factory=lambda: DualDiff3DTrainer)
    """target class to instantiate"""

    def save_config(self, keep_existing: bool = True) -> None:
        """Save config.yml in the run folder (nerfstudio's `train.main` calls this before the data is read); an
        existing config.yml is left as it is until `DualDiff3DTrainer.setup` succeeded (`keep_existing=False`)."""
        path = self.get_base_dir() / CONFIG_FILE
        if keep_existing and path.is_file():
            CONSOLE.log(f"{path} exists (an earlier run): it is replaced only once this run's set-up succeeded")
            return
        super().save_config()


class DualDiff3DTrainer(Trainer):
    """nerfstudio's Trainer; errors of ours become one line (see the module docstring)."""

    config: DualDiff3DTrainerConfig

    def setup(self, test_mode: Literal["test", "val", "inference"] = "val") -> None:
        with one_line_errors():
            super().setup(test_mode=test_mode)
        self.callbacks.insert(0, TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                                                  self._stop_if_signalled))
        if comms.is_main_process() and isinstance(self.config, DualDiff3DTrainerConfig):
            self.config.save_config(keep_existing=False)

    def train(self) -> None:
        self._stop_signal = None
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                handlers[sig] = signal.signal(sig, self._on_stop_signal)
        try:
            with one_line_errors():
                super().train()
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)

    def _on_stop_signal(self, signum, frame) -> None:
        if self._stop_signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now, as nerfstudio would
        self._stop_signal = signal.Signals(signum).name
        CONSOLE.print(f"[bold yellow]{self._stop_signal}: finishing this iteration, then saving a checkpoint")

    def _stop_if_signalled(self, step: int) -> None:
        """First BEFORE_TRAIN_ITERATION callback: after a stop signal, checkpoint the last finished iteration (all
        of its callbacks ran) and end the run before anything of `step` happens."""
        if getattr(self, "_stop_signal", None) is None:
            return
        last = step - 1
        if last < self._start_step:
            raise TrainingInterrupted(f"{self._stop_signal} before the first iteration: no checkpoint written")
        self.save_checkpoint(last)
        path = self.checkpoint_dir / f"step-{last:09d}.ckpt"
        raise TrainingInterrupted(
            f"{self._stop_signal} at step {step}: saved {path}; resume with the same command plus --load-dir "
            f"{self.checkpoint_dir} and --max-num-iterations set to the steps still to train"
        )

    def _load_checkpoint(self) -> None:
        # nerfstudio 1.1.5's Trainer._load_checkpoint with its asserts and raw torch errors turned into one line; the
        # loading itself (pipeline, optimizers, schedulers, grad scaler) is the same.
        config = self.config
        if config.load_dir is None and config.load_checkpoint is None:
            CONSOLE.print("No Nerfstudio checkpoint to load, so training from scratch.")
            return
        path = checkpoint_path(config.load_dir, config.load_step) if config.load_dir is not None else config.load_checkpoint
        state = read_checkpoint(path)
        try:
            self.pipeline.load_pipeline(state["pipeline"], state["step"])
            self.optimizers.load_optimizers(state["optimizers"])
            if "schedulers" in state and config.load_scheduler:
                self.optimizers.load_schedulers(state["schedulers"])
            self.grad_scaler.load_state_dict(state["scalers"])
        except (RuntimeError, KeyError, ValueError) as err:
            if isinstance(err, DualDiff3DError):
                raise
            first = (str(err).strip().splitlines() or [type(err).__name__])[0][:240]
            raise CheckpointError(f"{path}: does not fit this method's model ({type(err).__name__}: {first})") from err
        self._start_step = state["step"] + 1
        CONSOLE.print(f"Done loading Nerfstudio checkpoint from {path}")

    def _after_train(self) -> None:
        # nerfstudio 1.1.5's Trainer.train ends with _after_train, which saves the final checkpoint and then runs the
        # AFTER_TRAIN callbacks: the RRO final guard must run before that save, so it is called here.
        datamanager = self.pipeline.datamanager
        if isinstance(datamanager, RRODatamanager):
            datamanager.finish_training(self.step, self.pipeline.model, self.optimizers)
        super()._after_train()
