"""Where the RRO loop's refiner comes from (paper §DualDiff3D, Refine step): the one place in rro/ that knows the
refiner package. It turns rro.refiner_weights, rro.refiner_mode and the rro.refiner options into a
`dualdiff3d_ns.refiner.load_refiner` call; everything else in rro/ sees only the `Refiner` protocol.
"""

from __future__ import annotations

from pathlib import Path
from typing import Union

import torch

from dualdiff3d_ns.refiner import DualDiffConfig, RefinerConfigError, load_refiner, looks_like_hub_id
from dualdiff3d_ns.rro.config import RefinerOptions, RROConfig, RROConfigError
from dualdiff3d_ns.rro.refiner_protocol import Refiner

LOAD_ARGUMENTS = ("base_model", "local_files_only")
"""RefinerOptions fields that are load_refiner arguments rather than DualDiffConfig fields."""


def check_refiner_options(options: RefinerOptions) -> None:
    """Fail at set-up, not at the first round, on a value no refiner accepts (the error names the rro.refiner field)."""
    fields = {k: v for k, v in options.load_arguments().items() if k not in LOAD_ARGUMENTS}
    try:
        DualDiffConfig().replace(**fields)
    except RefinerConfigError as err:
        raise RROConfigError(str(err).replace("DualDiffConfig.", "rro.refiner.")) from err


def check_refiner_weights(config: RROConfig) -> None:
    """Fail at set-up on rro.refiner_weights that is neither a local path nor (the loader's rule) a hub id; with
    rro.check_refiner_at_setup, also on weights that do not load (the loader's error names the file)."""
    weights = config.refiner_weights
    if weights is not None and not Path(weights).expanduser().exists() and not looks_like_hub_id(weights):
        raise RROConfigError(f"rro.refiner_weights: {weights} does not exist (give a refiner checkpoint folder, a "
                             "Difix folder or .pkl, or a Hugging Face id such as nvidia/difix_ref)")
    if config.check_refiner_at_setup:
        make_refiner(config, "cpu")  # every file read and fitted to its layout, then dropped; the round loads it again


def make_refiner(config: RROConfig, device: Union[torch.device, str]) -> Refiner:
    """The refiner of the RRO loop, in eval mode: load_refiner(rro.refiner_weights, mode=rro.refiner_mode, **options)."""
    refiner = load_refiner(config.refiner_weights, device=device, mode=config.refiner_mode,
                           **config.refiner.load_arguments())
    return refiner.eval()
