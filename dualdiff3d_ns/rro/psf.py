"""Progressive Sampling and Filtering (PSF, paper §DualDiff3D): where the RRO loop's novel views come from.

`PSFSampler` makes candidate cameras (``psf_cameras``) ONLY from the training cameras: it interpolates between pairs
of neighbouring training cameras (position lerp, rotation slerp), slightly extrapolates beyond a camera of the pair,
and adds small random perturbations; the reachable range widens with each refinement round. Each candidate is
paired with its closest training view, which the refiner gets as the reference image. The filtering half of PSF is
the confidence test of `dualdiff3d_ns.rro.cdw`.

`RandomPoseSampler` is the ablation "w/o PSF": random poses near random training cameras, no progression.

Cameras are nerfstudio/OpenGL ``camera_to_world`` matrices [N, 3, 4] (x right, y up, the camera looks along -z); the
pose geometry (slerp, pose distance, closest views) is `dualdiff3d_ns.geometry`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Tuple

import torch
from torch import Tensor

from dualdiff3d_ns.rro.errors import RROConfigError
from dualdiff3d_ns.geometry import closest_training_views, interpolate_poses, pose_distance, scene_scale, so3_exp


@dataclass
class PSFConfig:
    """Progressive Sampling and Filtering: candidate novel cameras made from the training cameras."""

    enabled: bool = True
    """False: the paper's baseline ablation, random poses near the training cameras (RandomPoseSampler)."""
    num_candidates: int = 8
    """Candidate psf_cameras rendered and refined per round (not given by the paper)."""
    neighbors: int = 2
    """Each training camera is paired with its this-many closest training cameras (pose distance)."""
    interpolation_reach: float = 0.5
    """At full width a candidate moves up to this fraction of the way towards its pair partner (0.5 = midpoint)."""
    extrapolation: float = 0.2
    """At full width a candidate may go up to this fraction of the pair's distance beyond a camera, away from it."""
    translation_jitter: float = 0.05
    """At full width, radius of the random position offset, as a fraction of the scene scale (camera radius)."""
    rotation_jitter_deg: float = 3.0
    """At full width, largest random rotation of a candidate about a random axis, degrees."""
    rounds_to_full_width: int = 5
    """The sampled range (reach, extrapolation, jitter) grows linearly: (round + 1) / this, full from then on."""
    angle_weight: float = 1.0
    """Pose distance = |Δposition| / scene scale + angle_weight * viewing-direction angle (radians)."""
    random_translation: float = 0.25
    """Ablation w/o PSF: radius of the random position offset around a training camera, fraction of scene scale."""
    random_rotation_deg: float = 5.0
    """Ablation w/o PSF: largest random rotation around a training camera, degrees."""

    def __post_init__(self) -> None:
        for name in ("interpolation_reach", "extrapolation", "translation_jitter", "rotation_jitter_deg",
                     "random_translation", "random_rotation_deg", "angle_weight"):
            if getattr(self, name) < 0:
                raise RROConfigError(f"rro.psf.{name} must be >= 0, got {getattr(self, name)}")
        if self.num_candidates < 0:
            raise RROConfigError(f"rro.psf.num_candidates must be >= 0, got {self.num_candidates}")
        if self.neighbors < 1:
            raise RROConfigError(f"rro.psf.neighbors must be >= 1, got {self.neighbors}")
        if self.rounds_to_full_width < 1:
            raise RROConfigError(f"rro.psf.rounds_to_full_width must be >= 1, got {self.rounds_to_full_width}")


@dataclass
class PSFCandidates:
    """One round's psf_cameras and how each was made (indices are into the training cameras given to `sample`)."""

    camera_to_worlds: Tensor
    """[N, 3, 4] candidate poses (OpenGL convention)."""
    reference_indices: Tensor
    """[N] closest training view of each candidate: the refiner's reference image."""
    anchor_indices: Tensor
    """[N] training camera each candidate starts from; its intrinsics are used to render the candidate."""
    partner_indices: Tensor
    """[N] the other camera of the pair (== anchor for the random baseline or a single training camera)."""
    t: Tensor
    """[N] fraction of the anchor→partner distance moved: (0, reach] interpolates, < 0 extrapolates."""
    width: float
    """Progressive width ρ of this round in (0, 1]: the fraction of the full sampling range in use."""

    def __len__(self) -> int:
        return int(self.camera_to_worlds.shape[0])


# --------------------------------------------------------------------------- neighbour pairs and perturbations
def neighbour_pairs(train_camera_to_worlds: Tensor, neighbors: int, angle_weight: float) -> List[Tuple[int, int]]:
    """Unordered pairs (i < j): each training camera with its `neighbors` closest other training cameras."""
    n = train_camera_to_worlds.shape[0]
    if n < 2:
        return []
    dist = pose_distance(train_camera_to_worlds, train_camera_to_worlds, scene_scale(train_camera_to_worlds), angle_weight)
    dist.fill_diagonal_(float("inf"))
    k = min(neighbors, n - 1)
    pairs = set()
    for i, row in enumerate(dist.topk(k, dim=1, largest=False).indices.tolist()):
        for j in row:
            pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def _random_unit_vectors(n: int, generator: torch.Generator) -> Tensor:
    v = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _perturb(
    rot: Tensor, pos: Tensor, max_translation: float, max_rotation_rad: float, generator: torch.Generator
) -> Tuple[Tensor, Tensor]:
    """Position offset uniform in a ball of radius max_translation; rotation about a random axis by an angle uniform
    in [0, max_rotation_rad], applied in the camera frame. Both bounds are hard, so tests can check them."""
    n = pos.shape[0]
    radius = max_translation * torch.rand(n, 1, generator=generator, dtype=torch.float64) ** (1.0 / 3.0)
    pos = pos + radius * _random_unit_vectors(n, generator)
    angle = max_rotation_rad * torch.rand(n, 1, generator=generator, dtype=torch.float64)
    rot = rot @ so3_exp(angle * _random_unit_vectors(n, generator))
    return rot, pos


def _check_train_cameras(train_camera_to_worlds: Tensor) -> Tensor:
    if train_camera_to_worlds.ndim != 3 or tuple(train_camera_to_worlds.shape[1:]) not in ((3, 4), (4, 4)):
        raise ValueError(f"train camera_to_worlds must be [N, 3, 4], got {tuple(train_camera_to_worlds.shape)}")
    if train_camera_to_worlds.shape[0] < 1:
        raise ValueError("PSF needs at least one training camera")
    return train_camera_to_worlds[:, :3, :4]


class PSFSampler:
    """Progressive Sampling (paper §PSF): interpolate / slightly extrapolate / perturb between training cameras.

    At round r the width is ρ = min(1, (r + 1) / rounds_to_full_width). A candidate picks a neighbour pair and one of
    its cameras as the anchor, moves a fraction t ~ U[-extrapolation·ρ, interpolation_reach·ρ] of the way towards
    the partner (t < 0: beyond the anchor, away from the partner), then is perturbed by at most
    translation_jitter·ρ·scene_scale and rotation_jitter_deg·ρ. Early rounds stay close to the training views,
    where renders (and so refinements) are most reliable; later rounds reach the mid-points and beyond.
    """

    def __init__(self, config: PSFConfig):
        self.config = config

    def width(self, round_idx: int) -> float:
        """Progressive width ρ in (0, 1] of round `round_idx` (0-based)."""
        return min(1.0, (round_idx + 1) / self.config.rounds_to_full_width)

    def sample(self, train_camera_to_worlds: Tensor, round_idx: int, generator: torch.Generator) -> PSFCandidates:
        """psf_cameras of round `round_idx`, made from `train_camera_to_worlds` [N, 3, 4] alone (CPU generator)."""
        cfg = self.config
        train = _check_train_cameras(train_camera_to_worlds)
        train64 = train.detach().cpu().double()
        rho = self.width(round_idx)
        num = cfg.num_candidates
        scale = scene_scale(train64)
        pairs = neighbour_pairs(train64, cfg.neighbors, cfg.angle_weight)
        if pairs:
            pair_idx = torch.randint(len(pairs), (num,), generator=generator)
            flip = torch.rand(num, generator=generator) < 0.5
            pair_t = torch.tensor(pairs, dtype=torch.long)[pair_idx]  # [num, 2]
            anchor = torch.where(flip, pair_t[:, 1], pair_t[:, 0])
            partner = torch.where(flip, pair_t[:, 0], pair_t[:, 1])
            lo, hi = -cfg.extrapolation * rho, cfg.interpolation_reach * rho
            t = lo + (hi - lo) * torch.rand(num, generator=generator, dtype=torch.float64)
        else:  # a single training camera: nothing to interpolate towards, only perturbations
            anchor = partner = torch.zeros(num, dtype=torch.long)
            t = torch.zeros(num, dtype=torch.float64)
        start = interpolate_poses(train64[anchor], train64[partner], t)
        rot, pos = _perturb(
            start[:, :3, :3],
            start[:, :3, 3],
            cfg.translation_jitter * rho * scale,
            math.radians(cfg.rotation_jitter_deg) * rho,
            generator,
        )
        c2w = torch.cat([rot, pos[:, :, None]], dim=-1)
        reference = closest_training_views(c2w, train64, cfg.angle_weight)
        return PSFCandidates(
            camera_to_worlds=c2w.to(dtype=train.dtype),
            reference_indices=reference,
            anchor_indices=anchor,
            partner_indices=partner,
            t=t.to(dtype=train.dtype),
            width=rho,
        )


class RandomPoseSampler:
    """Ablation "w/o PSF" (the paper's baseline): a random training camera, moved by up to random_translation ·
    scene_scale and rotated by up to random_rotation_deg; the same range in every round."""

    def __init__(self, config: PSFConfig):
        self.config = config

    def width(self, round_idx: int) -> float:
        return 1.0

    def sample(self, train_camera_to_worlds: Tensor, round_idx: int, generator: torch.Generator) -> PSFCandidates:
        cfg = self.config
        train = _check_train_cameras(train_camera_to_worlds)
        train64 = train.detach().cpu().double()
        num = cfg.num_candidates
        anchor = torch.randint(train64.shape[0], (num,), generator=generator)
        rot, pos = _perturb(
            train64[anchor, :3, :3],
            train64[anchor, :3, 3],
            cfg.random_translation * scene_scale(train64),
            math.radians(cfg.random_rotation_deg),
            generator,
        )
        c2w = torch.cat([rot, pos[:, :, None]], dim=-1)
        return PSFCandidates(
            camera_to_worlds=c2w.to(dtype=train.dtype),
            reference_indices=closest_training_views(c2w, train64, cfg.angle_weight),
            anchor_indices=anchor,
            partner_indices=anchor.clone(),
            t=torch.zeros(num, dtype=train.dtype),
            width=1.0,
        )


def make_sampler(config: PSFConfig):
    """PSFSampler, or RandomPoseSampler when PSF is ablated (config.enabled=False)."""
    return PSFSampler(config) if config.enabled else RandomPoseSampler(config)
