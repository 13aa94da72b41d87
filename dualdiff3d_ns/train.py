"""``dualdiff3d-train PRESET [ns-train flags...]``: train a preset with nerfstudio's own trainer.

PRESET is the name of a shipped preset (``dualdiff3d_ns/configs/``) or the path of a .yaml file.

The preset gives the defaults; every ns-train flag after it still applies (``--data``, ``--max-num-iterations``,
``--pipeline.model.*``, dataparser subcommands, ...). Training itself is ``nerfstudio.scripts.train.main``.
"""

from __future__ import annotations

import sys
from typing import List, Optional

import tyro

from dualdiff3d_ns.checkpoints import read_run_config
from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.method_configs import load_preset
from dualdiff3d_ns.presets import list_presets
from dualdiff3d_ns.trainer import TrainingInterrupted

PROG = "dualdiff3d-train"


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("-"):
        print("usage: dualdiff3d-train PRESET [ns-train flags...]  (PRESET: a name or a .yaml path)")
        print(f"presets: {', '.join(list_presets())}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    try:
        default = load_preset(argv[0])
        config = tyro.cli(
            # the preset's own config class (our TrainerConfig subclass), so its Trainer is the one built
            tyro.conf.FlagConversionOff[type(default)],  # type: ignore[valid-type]
            default=default,
            args=argv[1:],
            prog=f"dualdiff3d-train {argv[0]}",
        )
        if config.load_config is not None:
            read_run_config(config.load_config)  # nerfstudio would print yaml's traceback
        from nerfstudio.scripts.train import main as ns_train_main

        ns_train_main(config)  # errors of ours inside the Trainer end the process there, with the same one line
    except DualDiff3DError as err:
        return report_error(err, PROG)
    except KeyboardInterrupt:  # before the Trainer exists (it handles its own): nothing was written
        return report_error(TrainingInterrupted("SIGINT before set-up: stopped, nothing written"), PROG)
    return 0


if __name__ == "__main__":
    sys.exit(main())
