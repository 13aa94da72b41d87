"""nerfstudio's Trainer for our methods (``ns-train dualdiff3d``, ``dualdiff3d-plain``, ``dualdiff3d-train``), with
two differences at the edges of a run and none in training itself:

- an error of ours (`DualDiff3DError`) in set-up or training ends the run with ONE line on stderr,
  ``ns-train: error: <message>``, and exit status 2; ``DUALDIFF3D_DEBUG=1`` shows the traceback instead.
  nerfstudio's own errors and bugs keep their tracebacks.
- a run started in an existing run folder (same experiment name, method and ``--timestamp``) does not overwrite
  that folder's config.yml before its set-up (data read, model built) succeeded: nerfstudio's ``train.main`` saves
  the config before anything is read, so a start that fails would leave a good run's checkpoints beside a config
  that no longer describes them.

The methods' TrainerConfig names this Trainer as its ``_target``; config.yml stores that class, and ns-eval,
ns-viewer and ``ns-train --load-config`` read it back like any TrainerConfig (they build only the pipeline).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Type

from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils import comms
from nerfstudio.utils.rich_utils import CONSOLE

from dualdiff3d_ns.errors import one_line_errors
from dualdiff3d_ns.rro.datamanager import RRODatamanager

CONFIG_FILE = "config.yml"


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
        if comms.is_main_process() and isinstance(self.config, DualDiff3DTrainerConfig):
            self.config.save_config(keep_existing=False)

    def train(self) -> None:
        with one_line_errors():
            super().train()

    def _after_train(self) -> None:
        # nerfstudio 1.1.5's Trainer.train ends with _after_train, which saves the final checkpoint and then runs the
        # AFTER_TRAIN callbacks: the RRO final guard must run before that save, so it is called here.
        datamanager = self.pipeline.datamanager
        if isinstance(datamanager, RRODatamanager):
            datamanager.finish_training(self.step, self.pipeline.model, self.optimizers)
        super()._after_train()
