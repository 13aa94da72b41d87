"""RRO schedule (paper: 30k plain, a round every 2k until 60k, validation every 500, rollback after 3 non-improving
checks) and the pseudo-view pool (add, discard a round, checkpoint round trip)."""

from __future__ import annotations

import pytest
import torch

from dualdiff3d_ns.rro.pool import PseudoViewPool
from dualdiff3d_ns.rro.schedule import RROSchedule, ValidationMonitor


def test_paper_schedule_has_15_rounds_from_30k_every_2k():
    sched = RROSchedule(refine_start=30_000, refine_every=2_000, refine_stop=60_000, validate_every=500)
    assert sched.num_rounds == 15
    assert sched.round_steps() == list(range(30_000, 60_000, 2_000))
    assert sched.round_index(30_000) == 0 and sched.round_index(58_000) == 14
    assert sched.round_index(31_000) is None and sched.round_index(60_000) is None and sched.round_index(0) is None
    assert sched.current_round(29_999) is None and sched.current_round(33_999) == 1 and sched.current_round(59_999) == 14
    assert [s for s in range(29_000, 32_001) if sched.is_validation_step(s)] == [30_000, 30_500, 31_000, 31_500, 32_000]
    assert RROSchedule(refine_start=100, refine_every=40, refine_stop=100).num_rounds == 0
    assert RROSchedule(refine_start=100, refine_every=40, refine_stop=181).round_steps() == [100, 140, 180]


def test_three_non_improving_validations_in_a_row_trigger_a_rollback():
    mon = ValidationMonitor(patience=3)
    mon.start_round(baseline_psnr=20.0)
    assert [mon.update(p) for p in (19.0, 20.5, 20.5, 20.4)] == ["not_improved", "improved", "not_improved", "not_improved"]
    assert mon.update(20.49) == "rollback"
    assert mon.update(25.0) == "idle"  # the round's cache is used up
    mon.start_round(baseline_psnr=21.0, watch=False)  # a round that added no views: nothing to roll back
    assert mon.update(10.0) == "idle"
    state = ValidationMonitor(patience=3)
    mon.start_round(20.0)
    mon.update(19.0)
    state.load_state_dict(mon.state_dict())
    assert state.update(19.0) == "not_improved" and state.update(19.0) == "rollback"


def _view(seed: int, h: int = 6, w: int = 5):
    gen = torch.Generator().manual_seed(seed)
    return {
        "camera_to_world": torch.randn(3, 4, generator=gen),
        "intrinsics": torch.tensor([50.0, 50.0, w / 2, h / 2]),
        "image": torch.rand(h, w, 3, generator=gen),
        "confidence_mask": torch.rand(h, w, generator=gen),
    }


def test_pool_adds_serves_and_discards_by_round():
    pool = PseudoViewPool()
    for i, r in enumerate([0, 0, 1, 2, 1]):
        pool.add(**_view(i), round_idx=r, reference_idx=i % 2)
    assert len(pool) == 5 and pool.count_round(1) == 2
    v = _view(2)
    got = pool.get(2)
    assert got["image"].dtype == torch.uint8 and got["confidence_mask"].shape == (6, 5, 1)
    assert torch.allclose(got["image"].float() / 255.0, v["image"], atol=0.5 / 255 + 1e-6)
    assert torch.allclose(got["confidence_mask"][..., 0], v["confidence_mask"], atol=1e-3)
    assert torch.equal(got["camera_to_world"], v["camera_to_world"])
    assert pool.discard_round(1) == 2 and pool.rounds == [0, 0, 2] and pool.reference_indices == [0, 1, 1]
    assert torch.equal(pool.get(2)["camera_to_world"], _view(3)["camera_to_world"])
    with pytest.raises(ValueError, match="does not match"):
        pool.add(_view(0)["camera_to_world"], torch.ones(4), torch.rand(4, 4, 3), torch.rand(3, 4), 0)


def test_pool_round_trips_through_a_weights_only_checkpoint(tmp_path):
    pool = PseudoViewPool()
    for i in range(3):
        pool.add(**_view(i, h=4 + i), round_idx=i)
    torch.save({"pool": pool.state_dict()}, tmp_path / "pool.ckpt")
    loaded = PseudoViewPool()
    loaded.load_state_dict(torch.load(tmp_path / "pool.ckpt", weights_only=True)["pool"])
    a, b = pool.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], list):
            assert all(torch.equal(x, y) for x, y in zip(a[key], b[key])) and len(a[key]) == len(b[key])
        else:
            assert torch.equal(a[key], b[key])
    empty = PseudoViewPool()
    empty.load_state_dict(PseudoViewPool().state_dict())
    assert len(empty) == 0
