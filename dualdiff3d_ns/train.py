"""``dualdiff3d-train PRESET [ns-train flags...]``: train a preset with nerfstudio's own trainer.

PRESET is the name of a shipped preset (``dualdiff3d_ns/configs/``) or the path of a .yaml file.

The preset gives the defaults; every ns-train flag after it still applies (``--data``, ``--max-num-iterations``,
``--pipeline.model.*``, dataparser subcommands, ...). Training itself is ``nerfstudio.scripts.train.main``.
"""

from __future__ import annotations

import sys
from typing import List, Optional

import tyro

from nerfstudio.engine.trainer import TrainerConfig

from dualdiff3d_ns.method_configs import load_preset
from dualdiff3d_ns.presets import PresetError, list_presets


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("-"):
        print("usage: dualdiff3d-train PRESET [ns-train flags...]  (PRESET: a name or a .yaml path)")
        print(f"presets: {', '.join(list_presets())}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    try:
        default = load_preset(argv[0])
    except PresetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    config = tyro.cli(
        tyro.conf.FlagConversionOff[TrainerConfig],  # type: ignore[valid-type]
        default=default,
        args=argv[1:],
        prog=f"dualdiff3d-train {argv[0]}",
    )
    from nerfstudio.scripts.train import main as ns_train_main

    ns_train_main(config)
    return 0


if __name__ == "__main__":
    sys.exit(main())
