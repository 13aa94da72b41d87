"""Where the RRO loop's refiner comes from (paper §DualDiff3D, Refine step): the one place in rro/ that knows the
refiner package. It turns rro.refiner_weights, rro.refiner_mode and the rro.refiner options into a
`dualdiff3d_ns.refiner.load_refiner` call; everything else in rro/ sees only the `Refiner` protocol.
"""

from __future__ import annotations

from typing import Union

import torch

from dualdiff3d_ns.refiner import DualDiffConfig, RefinerConfigError, load_refiner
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


def make_refiner(config: RROConfig, device: Union[torch.device, str]) -> Refiner:
    """The refiner of the RRO loop, in eval mode: load_refiner(rro.refiner_weights, mode=rro.refiner_mode, **options)."""
    refiner = load_refiner(config.refiner_weights, device=device, mode=config.refiner_mode,
                           **config.refiner.load_arguments())
    return refiner.eval()
