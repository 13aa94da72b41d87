"""Validation-and-rollback of the RRO loop (paper §DualDiff3D, "cache the Gaussian scene state at each refinement
step ... roll back to the cached state"): an exact snapshot of everything densification and Adam change.

The rollback_state holds deep copies of
  * the Gaussian parameters (``model.gauss_params``: means, scales, quats, features_dc, features_rest, opacities),
  * the Adam state of each of them (exp_avg, exp_avg_sq, step) in nerfstudio's per-parameter optimizers,
  * the densification strategy state (gsplat DefaultStrategy: grad2d, count, radii, scene_scale).
gsplat's densify/prune ops (``gsplat.strategy.ops._update_param_with_optimizer``) REPLACE each Parameter with a new
object and move the Adam state to it, so a restore must do the same: new Parameters, written into the ParameterDict
and into the optimizers' param_groups, with the state keyed by the new objects; otherwise Adam would keep stepping a
Parameter the model no longer renders. Learning rates are not restored: they follow the global iteration.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, MutableMapping, Optional, Union

import torch
from torch import Tensor

from dualdiff3d_ns.gaussian_optimizers import optimizer_dict, single_param

OptimizerDict = Mapping[str, torch.optim.Optimizer]


def _copy(value: Any, device: Optional[Union[str, torch.device]]) -> Any:
    if isinstance(value, Tensor):
        out = value.detach().to(device if device is not None else value.device, copy=True)
        return out
    if isinstance(value, dict):
        return {k: _copy(v, device) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_copy(v, device) for v in value)
    return value


class RollbackCache:
    """Holds one rollback_state (the cache of the current refinement round) and restores it bit-exactly."""

    def __init__(self, storage_device: Optional[Union[str, torch.device]] = "cpu"):
        """storage_device: where the copies live ("cpu" keeps GPU memory free for the refiner; None = in place)."""
        self.storage_device = storage_device
        self.rollback_state: Optional[Dict[str, Any]] = None

    @property
    def has_state(self) -> bool:
        return self.rollback_state is not None

    def snapshot(
        self,
        gauss_params: Mapping[str, torch.nn.Parameter],
        optimizers: Any,
        strategy_state: Mapping[str, Any],
        step: int,
        round_idx: int,
    ) -> None:
        """Cache deep copies of the Gaussians, their Adam state and the strategy state (replaces any earlier cache)."""
        opt = optimizer_dict(optimizers)
        device = self.storage_device
        params, optim_states, requires_grad, devices = {}, {}, {}, {}
        for name, param in gauss_params.items():
            params[name] = _copy(param.data, device)
            requires_grad[name] = bool(param.requires_grad)
            if name in opt:
                live = single_param(opt[name], name)
                if live is not param:
                    raise RuntimeError(
                        f"optimizer '{name}' does not hold the model's Parameter '{name}': call rebind_optimizers first"
                    )
                state = dict(opt[name].state.get(param, {}))
                optim_states[name] = _copy(state, device)
                devices[name] = {k: str(v.device) for k, v in state.items() if isinstance(v, Tensor)}
        strategy = dict(strategy_state)
        self.rollback_state = {
            "step": int(step),
            "round": int(round_idx),
            "param_device": str(next(iter(gauss_params.values())).device),
            "gauss_params": params,
            "requires_grad": requires_grad,
            "optimizer_states": optim_states,
            # Where each tensor lived, so it goes back there (Adam's "step" is a CPU tensor unless capturable/fused).
            "optimizer_state_devices": devices,
            "strategy_state": _copy(strategy, device),
            "strategy_state_devices": {k: str(v.device) for k, v in strategy.items() if isinstance(v, Tensor)},
        }

    def restore(
        self,
        gauss_params: MutableMapping[str, torch.nn.Parameter],
        optimizers: Any,
        strategy_state: MutableMapping[str, Any],
    ) -> None:
        """Put the cached state back: fresh Parameters (in the ParameterDict and the optimizers), their Adam state,
        and the strategy state (updated in place, since the model and the strategy share that dict). The cache
        itself is kept intact (copies are restored), so the restored scene can be compared to it."""
        if self.rollback_state is None:
            raise RuntimeError("no rollback_state cached: snapshot() must run before restore()")
        cached = self.rollback_state
        device = torch.device(cached["param_device"])
        opt = optimizer_dict(optimizers)
        for name, value in cached["gauss_params"].items():
            new = torch.nn.Parameter(value.to(device, copy=True), requires_grad=cached["requires_grad"][name])
            if name in opt:
                optimizer = opt[name]
                old = single_param(optimizer, name)
                optimizer.state.pop(old, None)
                optimizer.param_groups[0]["params"] = [new]
                state = cached["optimizer_states"].get(name, {})
                devices = cached["optimizer_state_devices"].get(name, {})
                if state:
                    optimizer.state[new] = {
                        k: (v.to(devices.get(k, device), copy=True) if isinstance(v, Tensor) else _copy(v, None))
                        for k, v in state.items()
                    }
            gauss_params[name] = new
        if hasattr(optimizers, "parameters") and isinstance(optimizers.parameters, dict):
            for name in cached["gauss_params"]:
                if name in optimizers.parameters:
                    optimizers.parameters[name] = [gauss_params[name]]
        devices = cached["strategy_state_devices"]
        restored = {
            k: (v.to(devices.get(k, device), copy=True) if isinstance(v, Tensor) else _copy(v, None))
            for k, v in cached["strategy_state"].items()
        }
        strategy_state.clear()
        strategy_state.update(restored)

    def clear(self) -> None:
        self.rollback_state = None

    # ------------------------------------------------------------------ checkpointing (weights_only-loadable)
    def state_dict(self) -> Optional[Dict[str, Any]]:
        return self.rollback_state

    def load_state_dict(self, state: Optional[Dict[str, Any]]) -> None:
        self.rollback_state = _copy(state, self.storage_device) if state is not None else None
