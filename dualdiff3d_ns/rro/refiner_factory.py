"""Where the RRO loop's refiner comes from (paper §DualDiff3D, Refine step): the one place in rro/ that knows the
refiner package. It turns rro.refiner_weights, rro.refiner_mode and the rro.refiner options into a
`dualdiff3d_ns.refiner.load_refiner` call; everything else in rro/ sees only the `Refiner` protocol.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable, Union

import torch

from dualdiff3d_ns.torch_utils import preserved_rng
from dualdiff3d_ns import refiner as refiner_package
from dualdiff3d_ns.refiner.config import DualDiffConfig, RefinerConfigError
from dualdiff3d_ns.refiner.config import RUNTIME_FIELDS
from dualdiff3d_ns.rro.config import RefinerOptions, RROConfig, RROConfigError
from dualdiff3d_ns.rro.refiner_protocol import Refiner


def check_refiner_options(options: RefinerOptions) -> None:
    """Fail at set-up, not at the first round, on a value no refiner accepts (the error names the rro.refiner field)."""
    fields = {k: v for k, v in options.load_arguments().items() if k in RUNTIME_FIELDS}
    try:
        DualDiffConfig().replace(**fields)
    except RefinerConfigError as err:
        raise RROConfigError(str(err).replace("DualDiffConfig.", "rro.refiner.")) from err


def check_refiner_weights(config: RROConfig) -> None:
    """Fail at set-up on rro.refiner_weights that is neither a local path nor (the loader's rule) a hub id; with
    rro.check_refiner_at_setup, also on weights that do not load (the loader's error names the file)."""
    weights = config.refiner_weights
    if weights is not None and not Path(weights).expanduser().exists() and not refiner_package.looks_like_hub_id(weights):
        raise RROConfigError(f"rro.refiner_weights: {weights} does not exist (give a refiner checkpoint folder, a "
                             "Difix folder or .pkl, or a Hugging Face id such as nvidia/difix_ref)")
    if config.check_refiner_at_setup:
        make_refiner(config, "cpu")  # every file read and fitted to its layout, then dropped; the round loads it again


def plugin_factory(spec: str) -> Callable[[RROConfig, Union[torch.device, str]], Refiner]:
    """The factory named by rro.refiner_plugin ("package.module:factory"), imported by name: the loop's rooms never
    import what a plugin is built from (a benchmark instrument lives in jobs/, above them)."""
    module_name, attribute = spec.split(":")
    try:
        factory = getattr(importlib.import_module(module_name), attribute)
    except (ImportError, AttributeError) as err:
        raise RROConfigError(f"rro.refiner_plugin={spec}: cannot import it ({type(err).__name__}: {err})") from None
    if not callable(factory):
        raise RROConfigError(f"rro.refiner_plugin={spec}: not callable")
    return factory


def make_refiner(config: RROConfig, device: Union[torch.device, str]) -> Refiner:
    """The refiner of the RRO loop, in eval mode: rro.refiner_plugin's factory(config, device) when one is named,
    else load_refiner(rro.refiner_weights, mode=rro.refiner_mode, **options)."""
    with preserved_rng():  # a refiner's random init must not shift training's draws (paired runs stay paired)
        if config.refiner_plugin is not None:
            refiner = plugin_factory(config.refiner_plugin)(config, device)
        else:
            refiner = refiner_package.load_refiner(config.refiner_weights, device=device, mode=config.refiner_mode,
                                   **config.refiner.load_arguments())
    return refiner.eval() if hasattr(refiner, "eval") else refiner
