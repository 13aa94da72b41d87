"""Validation-and-rollback (paper §DualDiff3D): a rolled-back scene is bit-identical to the cached one — Gaussian
parameters, Adam moments and step counts, densification strategy counters — even after gsplat densified and pruned
in between, and training from it continues exactly as training from the cached state would."""

from __future__ import annotations

import copy

import pytest
import torch
from gsplat.strategy.ops import duplicate, remove

from nerfstudio.engine.optimizers import AdamOptimizerConfig, Optimizers

from dualdiff3d_ns.gaussian_optimizers import rebind_optimizers
from dualdiff3d_ns.rro.rollback import RollbackCache

NAMES = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")


def _scene(n: int = 40, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    shapes = {"means": (3,), "scales": (3,), "quats": (4,), "features_dc": (3,), "features_rest": (15, 3), "opacities": (1,)}
    params = torch.nn.ParameterDict({k: torch.nn.Parameter(torch.randn(n, *s, generator=gen)) for k, s in shapes.items()})
    optimizers = _optimizers(params)
    strategy_state = {
        "grad2d": torch.rand(n, generator=gen),
        "count": torch.randint(0, 5, (n,), generator=gen).float(),
        "radii": torch.rand(n, generator=gen),
        "scene_scale": 1.0,
    }
    return params, optimizers, strategy_state


def _optimizers(params) -> Optimizers:
    lrs = {"means": 1.6e-4, "scales": 5e-3, "quats": 1e-3, "features_dc": 2.5e-3, "features_rest": 1.25e-4, "opacities": 0.05}
    config = {k: {"optimizer": AdamOptimizerConfig(lr=lrs[k], eps=1e-15), "scheduler": None} for k in NAMES}
    return Optimizers(config, {k: [params[k]] for k in NAMES})


def _train_step(params, optimizers: Optimizers, strategy_state, step: int) -> None:
    """One Adam step on a loss whose gradient depends on the step, plus strategy accumulation like gsplat's."""
    optimizers.zero_grad_all()
    loss = sum(((p - 0.1 * step) ** 2 * (1 + i)).sum() for i, p in enumerate(params[k] for k in NAMES))
    loss.backward()
    optimizers.optimizer_step_all()
    with torch.no_grad():
        strategy_state["grad2d"] += params["means"].grad.norm(dim=-1)
        strategy_state["count"] += 1


def _frozen(params, optimizers: Optimizers, strategy_state):
    """An independent copy of the full state, to compare against."""
    return {
        "params": {k: params[k].detach().clone() for k in NAMES},
        "adam": {k: copy.deepcopy(optimizers.optimizers[k].state[params[k]]) for k in NAMES},
        "strategy": {k: (v.clone() if torch.is_tensor(v) else v) for k, v in strategy_state.items()},
    }


def _assert_identical(params, optimizers: Optimizers, strategy_state, frozen) -> None:
    for k in NAMES:
        p = params[k]
        assert torch.equal(p.detach(), frozen["params"][k]) and p.dtype == frozen["params"][k].dtype
        opt = optimizers.optimizers[k]
        # Parameter identity: the optimizer (and nerfstudio's clipping list) hold the live Parameter, state keyed by it.
        assert opt.param_groups[0]["params"][0] is p and optimizers.parameters[k][0] is p
        assert list(opt.state.keys()) == [p]
        state, ref = opt.state[p], frozen["adam"][k]
        assert set(state) == set(ref)
        for key in ref:
            assert torch.equal(state[key], ref[key]), f"{k}.{key} differs"
            assert state[key].device == ref[key].device
    assert set(strategy_state) == set(frozen["strategy"])
    for key, value in frozen["strategy"].items():
        assert torch.equal(strategy_state[key], value) if torch.is_tensor(value) else strategy_state[key] == value


@pytest.mark.parametrize("storage", ["cpu", None])
def test_rolled_back_scene_is_bit_identical_to_the_cached_one(storage):
    params, optimizers, strategy_state = _scene()
    for step in range(3):
        _train_step(params, optimizers, strategy_state, step)
    cache = RollbackCache(storage_device=storage)
    cache.snapshot(params, optimizers, strategy_state, step=3, round_idx=0)
    frozen = _frozen(params, optimizers, strategy_state)
    state_dict_object = strategy_state

    # The round goes on: more steps, gsplat densifies (new Parameter objects, grown Adam state) and prunes.
    for step in range(3, 6):
        _train_step(params, optimizers, strategy_state, step)
    grow = torch.zeros(len(params["means"]), dtype=torch.bool)
    grow[::3] = True
    duplicate(params, optimizers.optimizers, strategy_state, grow)
    prune = torch.zeros(len(params["means"]), dtype=torch.bool)
    prune[1::5] = True
    remove(params, optimizers.optimizers, strategy_state, prune)
    _train_step(params, optimizers, strategy_state, 6)
    assert len(params["means"]) != 40

    cache.restore(params, optimizers, strategy_state)
    assert strategy_state is state_dict_object  # the model and the strategy share this dict
    _assert_identical(params, optimizers, strategy_state, frozen)
    # The cache survives a restore unchanged (it holds copies), so it can be compared or restored again.
    assert torch.equal(cache.rollback_state["gauss_params"]["means"], frozen["params"]["means"])


def test_training_after_rollback_continues_exactly_like_training_from_the_cache():
    params, optimizers, strategy_state = _scene(seed=1)
    for step in range(2):
        _train_step(params, optimizers, strategy_state, step)
    cache = RollbackCache()
    cache.snapshot(params, optimizers, strategy_state, step=2, round_idx=0)
    # Reference: an independent copy of the scene at the cache point, with its own optimizers.
    ref_params = torch.nn.ParameterDict({k: torch.nn.Parameter(params[k].detach().clone()) for k in NAMES})
    ref_opt = _optimizers(ref_params)
    # deepcopy: Adam's load_state_dict keeps same-device tensors as they are, which would alias the live moments.
    ref_opt.load_optimizers(copy.deepcopy({k: optimizers.optimizers[k].state_dict() for k in NAMES}))
    ref_strategy = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in strategy_state.items()}

    for step in range(2, 5):
        _train_step(params, optimizers, strategy_state, step)
    duplicate(params, optimizers.optimizers, strategy_state, torch.rand(len(params["means"])) > 0.5)
    cache.restore(params, optimizers, strategy_state)

    for step in range(2, 6):
        _train_step(params, optimizers, strategy_state, step)
        _train_step(ref_params, ref_opt, ref_strategy, step)
    _assert_identical(params, optimizers, strategy_state, _frozen(ref_params, ref_opt, ref_strategy))


def test_rollback_state_round_trips_through_a_weights_only_checkpoint(tmp_path):
    params, optimizers, strategy_state = _scene()
    _train_step(params, optimizers, strategy_state, 0)
    cache = RollbackCache()
    cache.snapshot(params, optimizers, strategy_state, step=1, round_idx=4)
    frozen = _frozen(params, optimizers, strategy_state)
    torch.save({"rollback_state": cache.state_dict()}, tmp_path / "ckpt.pt")
    loaded = RollbackCache()
    loaded.load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=True)["rollback_state"])
    for step in range(1, 3):
        _train_step(params, optimizers, strategy_state, step)
    loaded.restore(params, optimizers, strategy_state)
    _assert_identical(params, optimizers, strategy_state, frozen)
    assert loaded.rollback_state["round"] == 4 and loaded.rollback_state["step"] == 1


def test_rebind_points_optimizers_at_replaced_parameters():
    # splatfacto's load_state_dict makes new Parameters after the trainer built its optimizers (resume).
    params, optimizers, strategy_state = _scene()
    _train_step(params, optimizers, strategy_state, 0)
    moments = {k: optimizers.optimizers[k].state[params[k]]["exp_avg"].clone() for k in NAMES}
    for k in NAMES:
        params[k] = torch.nn.Parameter(params[k].detach().clone())
    with pytest.raises(RuntimeError, match="rebind_optimizers"):
        RollbackCache().snapshot(params, optimizers, strategy_state, 1, 0)
    assert rebind_optimizers(params, optimizers) == len(NAMES)
    assert rebind_optimizers(params, optimizers) == 0
    for k in NAMES:
        assert optimizers.optimizers[k].param_groups[0]["params"][0] is params[k]
        assert torch.equal(optimizers.optimizers[k].state[params[k]]["exp_avg"], moments[k])
    before = params["means"].detach().clone()
    _train_step(params, optimizers, strategy_state, 1)
    assert not torch.equal(params["means"].detach(), before)  # the live Parameter is optimised again


def test_restore_without_snapshot_is_an_error():
    params, optimizers, strategy_state = _scene()
    with pytest.raises(RuntimeError, match="snapshot"):
        RollbackCache().restore(params, optimizers, strategy_state)
