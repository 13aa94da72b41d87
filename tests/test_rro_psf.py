"""PSF (paper §PSF): novel cameras come only from training cameras, interpolate / slightly extrapolate between them,
stay within the configured range, widen with each round, and each gets its closest training view as reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dualdiff3d_ns.geometry import (
    closest_training_views,
    interpolate_poses,
    pose_distance,
    scene_scale,
    slerp_rotation,
    so3_exp,
    so3_log,
)
from dualdiff3d_ns.rro.psf import PSFConfig, PSFSampler, RandomPoseSampler, make_sampler, neighbour_pairs
from tests.conftest import shared_path


def _look_at(position, target, up=(0.0, 1.0, 0.0)) -> torch.Tensor:
    """OpenGL camera_to_world [3, 4] at `position` looking at `target`."""
    position, target, up = (torch.tensor(v, dtype=torch.float64) for v in (position, target, up))
    back = position - target
    back = back / back.norm()
    right = torch.linalg.cross(up, back)
    right = right / right.norm()
    true_up = torch.linalg.cross(back, right)
    return torch.cat([torch.stack([right, true_up, back], dim=1), position[:, None]], dim=1).float()


def _ring_cameras(n: int = 5, radius: float = 2.0) -> torch.Tensor:
    angles = torch.linspace(0, 1.2, n)  # an arc of a ring, like a sparse capture
    return torch.stack([_look_at((radius * math.sin(a), 0.3 * a, radius * math.cos(a)), (0, 0, 0)) for a in angles])


def _angle_between(rot_a: torch.Tensor, rot_b: torch.Tensor) -> torch.Tensor:
    return so3_log(rot_a.transpose(-1, -2) @ rot_b).norm(dim=-1)


def _fern_cameras():
    """Fern's poses (LLFF -> OpenGL axes) with the FSGS split: test = every 8th image, 3 train views over the rest,
    the held-out remainder as validation pool."""
    poses = np.load(shared_path("data", "llff", "fern", "poses_bounds.npy"))[:, :15].reshape(-1, 3, 5)[:, :, :4]
    c2w = np.concatenate([poses[:, :, 1:2], -poses[:, :, 0:1], poses[:, :, 2:4]], axis=2)  # [down,right,back] -> [right,up,back]
    c2w = torch.from_numpy(c2w).float()
    n = len(c2w)
    test = list(range(0, n, 8))
    pool = [i for i in range(n) if i % 8]
    train = [pool[int(p)] for p in np.round(np.linspace(0, len(pool) - 1, 3))]
    held_out = [i for i in pool if i not in train]
    return c2w, train, test, held_out


def test_so3_log_exp_round_trip_and_slerp_end_points():
    gen = torch.Generator().manual_seed(0)
    omega = torch.randn(64, 3, generator=gen, dtype=torch.float64)
    omega = omega / omega.norm(dim=-1, keepdim=True) * torch.rand(64, 1, generator=gen, dtype=torch.float64) * 3.1
    assert torch.allclose(so3_log(so3_exp(omega)), omega, atol=1e-6)
    near_pi = torch.tensor([[0.0, 0.0, math.pi - 1e-5], [0.0, math.pi - 2e-4, 0.0]], dtype=torch.float64)
    assert torch.allclose(so3_exp(so3_log(so3_exp(near_pi))), so3_exp(near_pi), atol=1e-6)
    ra, rb = so3_exp(omega[:8]), so3_exp(omega[8:16])
    assert torch.allclose(slerp_rotation(ra, rb, torch.zeros(8, dtype=torch.float64)), ra, atol=1e-9)
    assert torch.allclose(slerp_rotation(ra, rb, torch.ones(8, dtype=torch.float64)), rb, atol=1e-6)
    half = slerp_rotation(ra, rb, torch.full((8,), 0.5, dtype=torch.float64))
    assert torch.allclose(_angle_between(ra, half), _angle_between(half, rb), atol=1e-6)
    # Whole poses: t = 0 / 1 are the end poses, t = 0.5 the midpoint position with the slerped rotation.
    pa = torch.cat([ra, torch.randn(8, 3, 1, generator=gen, dtype=torch.float64)], dim=-1)
    pb = torch.cat([rb, torch.randn(8, 3, 1, generator=gen, dtype=torch.float64)], dim=-1)
    assert torch.allclose(interpolate_poses(pa, pb, torch.zeros(8, dtype=torch.float64)), pa, atol=1e-9)
    assert torch.allclose(interpolate_poses(pa, pb, torch.ones(8, dtype=torch.float64)), pb, atol=1e-6)
    mid = interpolate_poses(pa, pb, torch.full((8,), 0.5, dtype=torch.float64))
    assert torch.allclose(mid[:, :, 3], (pa[:, :, 3] + pb[:, :, 3]) / 2) and torch.allclose(mid[:, :, :3], half)


def test_candidates_stay_within_configured_extrapolation_and_perturbation():
    cfg = PSFConfig(num_candidates=400, extrapolation=0.3, interpolation_reach=0.5, translation_jitter=0.05,
                    rotation_jitter_deg=4.0, rounds_to_full_width=3)
    train = _ring_cameras()
    sampler = PSFSampler(cfg)
    scale = scene_scale(train)
    for round_idx in (0, 1, 5):
        rho = sampler.width(round_idx)
        cands = sampler.sample(train, round_idx, torch.Generator().manual_seed(round_idx))
        assert len(cands) == 400 and cands.camera_to_worlds.shape == (400, 3, 4)
        assert cands.t.min() >= -cfg.extrapolation * rho - 1e-6 and cands.t.max() <= cfg.interpolation_reach * rho + 1e-6
        a = train[cands.anchor_indices].double()
        b = train[cands.partner_indices].double()
        assert bool((cands.anchor_indices != cands.partner_indices).all())
        # Position: within jitter of the anchor->partner line, between the extrapolation and reach limits.
        seg = b[:, :, 3] - a[:, :, 3]
        rel = cands.camera_to_worlds[:, :, 3].double() - a[:, :, 3]
        s = (rel * seg).sum(-1) / (seg * seg).sum(-1)
        closest = a[:, :, 3] + s.clamp(-cfg.extrapolation * rho, cfg.interpolation_reach * rho)[:, None] * seg
        off_segment = (cands.camera_to_worlds[:, :, 3].double() - closest).norm(dim=-1)
        assert off_segment.max() <= cfg.translation_jitter * rho * scale + 1e-5
        # Rotation: within the jitter angle of the slerp at t.
        base = slerp_rotation(a[:, :, :3], b[:, :, :3], cands.t.double())
        angle = _angle_between(base, cands.camera_to_worlds[:, :, :3].double())
        assert angle.max() <= math.radians(cfg.rotation_jitter_deg) * rho + 1e-5
        # Candidates are proper camera poses.
        rot = cands.camera_to_worlds[:, :, :3].double()
        assert torch.allclose(rot @ rot.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(400, 3, 3), atol=1e-5)
    # Both interpolation (t > 0) and extrapolation (t < 0) happen at full width.
    assert (cands.t > 0.05).any() and (cands.t < -0.05).any()


def test_sampling_widens_with_each_round_until_full_width():
    cfg = PSFConfig(num_candidates=300, rounds_to_full_width=4)
    train = _ring_cameras()
    sampler = PSFSampler(cfg)
    widths = [sampler.width(r) for r in range(7)]
    assert widths == sorted(widths) and widths[0] == 0.25 and widths[3:] == [1.0] * 4
    spread = []
    for r in range(4):
        cands = sampler.sample(train, r, torch.Generator().manual_seed(1))
        d = pose_distance(cands.camera_to_worlds, train, scene_scale(train), cfg.angle_weight).min(dim=1).values
        spread.append(float(d.mean()))
    assert spread == sorted(spread) and spread[-1] > 2.5 * spread[0]


def test_reference_is_the_closest_training_view():
    train = _ring_cameras(6)
    cands = PSFSampler(PSFConfig(num_candidates=50)).sample(train, 4, torch.Generator().manual_seed(3))
    dist = pose_distance(cands.camera_to_worlds, train, scene_scale(train), 1.0)
    assert torch.equal(cands.reference_indices, dist.argmin(dim=1))
    # A training camera is its own closest view; the angle term separates cameras at one position.
    assert torch.equal(closest_training_views(train, train), torch.arange(6))
    turned = train.clone()
    yaw = so3_exp(torch.tensor([0.0, 0.6, 0.0], dtype=torch.float64))
    turned[1, :, :3] = (turned[1, :, :3].double() @ yaw).float()
    turned[1, :, 3] = train[0, :, 3]
    assert closest_training_views(train[0:1], turned).tolist() == [0]


def test_pairs_are_neighbours_and_a_single_camera_only_gets_perturbations():
    train = _ring_cameras(5)  # ordered along the arc
    assert neighbour_pairs(train, 1, 1.0) == [(0, 1), (1, 2), (2, 3), (3, 4)]
    one = train[:1]
    cands = PSFSampler(PSFConfig(num_candidates=20)).sample(one, 10, torch.Generator().manual_seed(0))
    assert torch.all(cands.anchor_indices == 0) and torch.all(cands.reference_indices == 0)
    assert (cands.camera_to_worlds[:, :, 3] - one[0, :, 3]).norm(dim=-1).max() <= 0.05 * 1.0 + 1e-6


def test_sampling_is_a_function_of_training_cameras_seed_and_round():
    train = _ring_cameras()
    sampler = PSFSampler(PSFConfig())
    a = sampler.sample(train, 2, torch.Generator().manual_seed(7))
    b = sampler.sample(train.clone(), 2, torch.Generator().manual_seed(7))
    assert torch.equal(a.camera_to_worlds, b.camera_to_worlds) and torch.equal(a.reference_indices, b.reference_indices)
    c = sampler.sample(train, 3, torch.Generator().manual_seed(7))
    assert not torch.equal(a.camera_to_worlds, c.camera_to_worlds)


def test_psf_on_fern_never_returns_a_test_or_validation_pose():
    c2w, train, test, held_out = _fern_cameras()
    sampler = PSFSampler(PSFConfig(num_candidates=64))
    scale = scene_scale(c2w[train])
    for r in range(15):  # the paper's 15 rounds
        cands = sampler.sample(c2w[train], r, torch.Generator().manual_seed(r))
        assert cands.reference_indices.max() < len(train)  # references index the training views only
        dist = pose_distance(cands.camera_to_worlds, c2w[test + held_out], scale, 1.0)
        assert float(dist.min()) > 1e-3, "a PSF camera coincides with a test / validation pose"


def test_random_pose_baseline_stays_near_training_cameras_with_a_fixed_range():
    cfg = PSFConfig(enabled=False, num_candidates=200, random_translation=0.2, random_rotation_deg=6.0)
    sampler = make_sampler(cfg)
    assert isinstance(sampler, RandomPoseSampler)
    train = _ring_cameras()
    scale = scene_scale(train)
    for r in (0, 9):
        cands = sampler.sample(train, r, torch.Generator().manual_seed(r))
        anchor = train[cands.anchor_indices]
        assert (cands.camera_to_worlds[:, :, 3] - anchor[:, :, 3]).norm(dim=-1).max() <= 0.2 * scale + 1e-5
        angle = _angle_between(anchor[:, :, :3].double(), cands.camera_to_worlds[:, :, :3].double())
        assert angle.max() <= math.radians(6.0) + 1e-5
        assert cands.width == 1.0
    assert isinstance(make_sampler(PSFConfig()), PSFSampler)


def test_bad_psf_settings_raise_clear_errors():
    with pytest.raises(ValueError, match="rro.psf.extrapolation"):
        PSFConfig(extrapolation=-0.1)
    with pytest.raises(ValueError, match=r"\[N, 3, 4\]"):
        PSFSampler(PSFConfig()).sample(torch.zeros(3, 4), 0, torch.Generator())
