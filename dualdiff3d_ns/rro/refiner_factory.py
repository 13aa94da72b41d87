"""Where the RRO loop's refiner comes from (paper §DualDiff3D, Refine step): the one place in rro/ that knows the
refiner package. It turns rro.refiner_weights, rro.refiner_mode and the rro.refiner options into a
`dualdiff3d_ns.refiner.load_refiner` call; everything else in rro/ sees only the `Refiner` protocol.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Union

import torch

from dualdiff3d_ns import refiner as refiner_package  # its diffusers-backed names load on first use
from dualdiff3d_ns.paper import DIFIX_HUB_ID
from dualdiff3d_ns.refiner.config import EMBEDDED, EMBEDDED_PURPOSE, RUNTIME_FIELDS, DualDiffConfig, RefinerConfigError
from dualdiff3d_ns.torch_utils import preserved_rng
from dualdiff3d_ns.rro.config import RefinerOptions, RROConfig, RROConfigError
from dualdiff3d_ns.rro.refiner_protocol import Refiner

if TYPE_CHECKING:
    from dualdiff3d_ns.refiner.loading import HubWeightsUnavailableError


def check_refiner_options(options: RefinerOptions) -> None:
    """Fail at set-up, not at the first round, on a value no refiner accepts (the error names the rro.refiner field)."""
    fields = {k: v for k, v in options.load_arguments().items() if k in RUNTIME_FIELDS}
    try:
        DualDiffConfig().replace(**fields)
    except RefinerConfigError as err:
        raise RROConfigError(str(err).replace("DualDiffConfig.", "rro.refiner.")) from err


def check_refiner_weights(config: RROConfig) -> None:
    """Fail at set-up on rro.refiner_weights that is neither a local path, "embedded" nor (the loader's rule) a hub
    id; on a hub id that is not in huggingface_hub's cache and cannot be downloaded (one line naming the three ways
    on); with rro.check_refiner_at_setup, also on weights that do not load (the loader's error names the file)."""
    weights = config.refiner_weights
    on_disk = weights_label(config) == EMBEDDED or Path(weights).expanduser().exists()
    if not on_disk and not refiner_package.looks_like_hub_id(weights):
        raise RROConfigError(f"rro.refiner_weights: {weights} does not exist (give a refiner checkpoint folder, a "
                             f"Difix folder or .pkl, a Hugging Face id such as {DIFIX_HUB_ID}, or "
                             f"{EMBEDDED})")
    hub = not on_disk and config.refiner_plugin is None
    try:
        if config.check_refiner_at_setup:  # every file read and fitted to its layout (a hub id resolved on the way),
            make_refiner(config, "cpu")  # then dropped; the round loads it again
        elif hub:
            refiner_package.resolve_weights(weights, config.refiner.local_files_only)
    except refiner_package.HubWeightsUnavailableError as err:
        if not hub or err.hub_id != str(weights):  # e.g. rro.refiner.base_model's hub id: the loader's own line
            raise
        raise RROConfigError(weights_unavailable(err)) from None


def weights_unavailable(err: HubWeightsUnavailableError) -> str:
    """The one line of a run whose hub weights cannot be had: what failed and the three ways on."""
    flag = "--pipeline.datamanager.rro.refiner-weights"
    return (f"rro.refiner_weights {err.hub_id}: not in the Hugging Face cache ({err.cache}) and it cannot be "
            f"downloaded ({err.reason}). Choose one: a local copy ({flag} DIR), the embedded refiner ({flag} "
            f"{EMBEDDED}: {EMBEDDED_PURPOSE}), or plain 3DGS (ns-train "
            "dualdiff3d-plain)")


def weights_label(config: RROConfig) -> str:
    """rro.refiner_weights as the logs name it (None, in configs of earlier versions: the embedded refiner)."""
    return str(config.refiner_weights or EMBEDDED)


def refiner_notice(config: RROConfig) -> str | None:
    """What a run with the embedded refiner is told when it loads it (None for any other refiner)."""
    if config.refiner_plugin is not None or weights_label(config) != EMBEDDED:
        return None
    return (f"the embedded refiner is {EMBEDDED_PURPOSE}: it knows only that family of scenes "
            f"(docs/refiner.md, 'The embedded refiner'). On photos use Difix weights (the default, {DIFIX_HUB_ID})")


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
