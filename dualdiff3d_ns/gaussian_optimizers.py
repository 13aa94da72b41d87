"""The Gaussians' per-attribute optimizers (gsplat's convention: one Adam per Parameter, named like it), and the one
place that re-points them at live Parameters. Used by the model after `ns-train --load-dir` and by the RRO rollback.
"""

from __future__ import annotations

from typing import Any, Dict, MutableMapping

import torch

from dualdiff3d_ns.errors import DualDiff3DError


class OptimizerLayoutError(DualDiff3DError, ValueError):
    """An optimizer does not hold exactly the one Parameter gsplat's convention expects."""


def optimizer_dict(optimizers: Any) -> Dict[str, torch.optim.Optimizer]:
    """Accept nerfstudio's ``Optimizers`` (its ``.optimizers`` dict) or a plain name -> torch optimizer mapping."""
    return dict(getattr(optimizers, "optimizers", optimizers))


def single_param(optimizer: torch.optim.Optimizer, name: str) -> torch.nn.Parameter:
    groups = optimizer.param_groups
    if len(groups) != 1 or len(groups[0]["params"]) != 1:
        raise OptimizerLayoutError(
            f"optimizer '{name}' must hold exactly one parameter (gsplat's convention, one optimizer per Gaussian "
            f"attribute); it has {[len(g['params']) for g in groups]} in {len(groups)} group(s)"
        )
    return groups[0]["params"][0]


def rebind_optimizers(gauss_params: MutableMapping[str, torch.nn.Parameter], optimizers: Any) -> int:
    """Point each Gaussian optimizer at the live Parameter of the same name, moving its state along.

    Needed whenever Parameters were replaced outside gsplat's ops — e.g. splatfacto's ``load_state_dict`` builds new
    Parameters after the trainer has created its optimizers, so a resumed run would otherwise optimise orphans.
    Returns the number of optimizers re-pointed (0 when everything already matched).
    """
    opt = optimizer_dict(optimizers)
    changed = 0
    for name, param in gauss_params.items():
        if name not in opt:
            continue
        optimizer = opt[name]
        old = single_param(optimizer, name)
        if old is param:
            continue
        state = optimizer.state.pop(old, None)
        optimizer.param_groups[0]["params"] = [param]
        if state:
            optimizer.state[param] = state
        changed += 1
    if hasattr(optimizers, "parameters") and isinstance(optimizers.parameters, dict):
        for name, param in gauss_params.items():
            if name in optimizers.parameters:
                optimizers.parameters[name] = [param]  # nerfstudio clips gradients through this list
    return changed
