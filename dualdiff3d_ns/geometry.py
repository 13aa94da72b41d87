"""Camera geometry shared by PSF (pose interpolation, closest views), CDW (reprojection) and the RRO loop (cameras).

The bottom layer of the package: it imports torch and, for `make_cameras`, nerfstudio's camera class, nothing of
ours. Conventions: cameras are nerfstudio/OpenGL ``camera_to_world`` matrices [..., 3, 4] (x right, y up, the
camera looks along -z), intrinsics are pinhole K [3, 3], depth is z-depth along the viewing axis (what gsplat's
"ED" render mode returns), and pixel (row i, column j) has its centre at image coordinates (j + 0.5, i + 0.5), as in
nerfstudio's ray generation and gsplat's rasterizer. Rotations are computed in the dtype given (PSF uses float64).
"""

from __future__ import annotations

import math
from typing import Tuple

import torch
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras, CameraType


# --------------------------------------------------------------------------- rotations
def so3_exp(omega: Tensor) -> Tensor:
    """Rodrigues: axis-angle vectors [..., 3] -> rotation matrices [..., 3, 3]."""
    theta = omega.norm(dim=-1, keepdim=True)[..., None]  # [..., 1, 1]
    k = _skew(omega)
    small = theta < 1e-8
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1.0 - theta**2 / 6.0, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta**2 / 24.0, (1.0 - torch.cos(safe)) / safe**2)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand(k.shape)
    return eye + a * k + b * (k @ k)


def so3_log(rot: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] -> axis-angle vectors [..., 3] (angle in [0, π])."""
    cos = ((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    theta = torch.arccos(cos)
    vee = torch.stack(
        [rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]], dim=-1
    )
    sin = torch.sin(theta)
    # Generic case: ω = θ / (2 sin θ) · vee(R - Rᵀ); near 0 the factor tends to 1/2.
    factor = torch.where(theta < 1e-6, 0.5 + theta**2 / 12.0, theta / (2.0 * sin.clamp_min(1e-12)))
    omega = factor[..., None] * vee
    # Near π, R - Rᵀ vanishes: take the axis from the symmetric part, R + I = 2·k·kᵀ (up to sign).
    near_pi = theta > math.pi - 1e-3
    if bool(near_pi.any()):
        sym = (rot + torch.eye(3, dtype=rot.dtype, device=rot.device)) / 2.0
        col = sym.norm(dim=-2).argmax(dim=-1)  # the column with the largest norm is a stable multiple of k
        axis = torch.gather(sym, -1, col[..., None, None].expand(*sym.shape[:-1], 1)).squeeze(-1)
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        sign = torch.where((axis * vee).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(rot.dtype)
        omega = torch.where(near_pi[..., None], sign * axis * theta[..., None], omega)
    return omega


def _skew(v: Tensor) -> Tensor:
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*v.shape[:-1], 3, 3)


def slerp_rotation(rot_a: Tensor, rot_b: Tensor, t: Tensor) -> Tensor:
    """Geodesic interpolation R_a·exp(t·log(R_aᵀR_b)); t outside [0, 1] extrapolates along the same geodesic."""
    rel = so3_log(rot_a.transpose(-1, -2) @ rot_b)
    return rot_a @ so3_exp(t[..., None] * rel)


def interpolate_poses(c2w_a: Tensor, c2w_b: Tensor, t: Tensor) -> Tensor:
    """Poses [N, 3, 4] a fraction t [N] of the way from c2w_a to c2w_b [N, 3, 4]: position lerp, rotation slerp.

    t = 0 gives a, t = 1 gives b; t < 0 or t > 1 extrapolates beyond a or b along the same line and geodesic."""
    pos = c2w_a[:, :3, 3] + t[:, None] * (c2w_b[:, :3, 3] - c2w_a[:, :3, 3])
    rot = slerp_rotation(c2w_a[:, :3, :3], c2w_b[:, :3, :3], t)
    return torch.cat([rot, pos[:, :, None]], dim=-1)


# --------------------------------------------------------------------------- pose distances
def viewing_directions(camera_to_worlds: Tensor) -> Tensor:
    """Unit viewing directions [N, 3]: OpenGL cameras look along their -z axis."""
    return -camera_to_worlds[..., :3, 2]


def scene_scale(camera_to_worlds: Tensor) -> float:
    """Radius of the camera centres about their mean (gsplat's scene_scale without its 1.1 margin); 1 if they coincide."""
    centres = camera_to_worlds[:, :3, 3].double()
    radius = float((centres - centres.mean(dim=0)).norm(dim=-1).max()) if len(centres) else 0.0
    return radius if radius > 1e-8 else 1.0


def pose_distance(c2w_a: Tensor, c2w_b: Tensor, scale: float, angle_weight: float) -> Tensor:
    """Pairwise pose distance [A, B]: |Δposition| / scale + angle_weight · angle between viewing directions (rad)."""
    ta, tb = c2w_a[:, :3, 3].double(), c2w_b[:, :3, 3].double()
    da, db = viewing_directions(c2w_a).double(), viewing_directions(c2w_b).double()
    da = da / da.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    db = db / db.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    angle = torch.arccos((da @ db.T).clamp(-1.0, 1.0))
    return torch.cdist(ta, tb) / scale + angle_weight * angle


def closest_training_views(
    camera_to_worlds: Tensor, train_camera_to_worlds: Tensor, angle_weight: float = 1.0
) -> Tensor:
    """Index [N] of the training camera closest to each camera (position distance + viewing-direction angle)."""
    scale = scene_scale(train_camera_to_worlds)
    return pose_distance(camera_to_worlds, train_camera_to_worlds, scale, angle_weight).argmin(dim=1)


# --------------------------------------------------------------------------- pixels <-> world points
def pixel_centres(height: int, width: int, device=None, dtype=torch.float32) -> Tuple[Tensor, Tensor]:
    """Image coordinates (x, y) [H, W] of pixel centres: (j + 0.5, i + 0.5)."""
    ys = torch.arange(height, device=device, dtype=dtype) + 0.5
    xs = torch.arange(width, device=device, dtype=dtype) + 0.5
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    return x, y


def backproject(depth: Tensor, K: Tensor, camera_to_world: Tensor) -> Tensor:
    """World points [H, W, 3] of every pixel centre at z-depth `depth` [H, W] (OpenGL camera: looks along -z)."""
    h, w = depth.shape
    x, y = pixel_centres(h, w, device=depth.device, dtype=depth.dtype)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam = torch.stack([(x - cx) / fx * depth, -(y - cy) / fy * depth, -depth], dim=-1)
    rot, trans = camera_to_world[:3, :3].to(depth.dtype), camera_to_world[:3, 3].to(depth.dtype)
    return cam @ rot.T + trans


def project(points: Tensor, K: Tensor, camera_to_world: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Image coordinates (x, y) and z-depth of world points [..., 3] in an OpenGL camera (z > 0 is in front)."""
    rot, trans = camera_to_world[:3, :3].to(points.dtype), camera_to_world[:3, 3].to(points.dtype)
    cam = (points - trans) @ rot  # world -> camera: Rᵀ(p - t), written for row vectors
    z = -cam[..., 2]
    safe_z = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
    x = K[0, 0] * cam[..., 0] / safe_z + K[0, 2]
    y = -K[1, 1] * cam[..., 1] / safe_z + K[1, 2]
    return x, y, z


# --------------------------------------------------------------------------- nerfstudio cameras
def intrinsics_matrix(cameras: Cameras) -> Tensor:
    """Pinhole K [N, 3, 3] of nerfstudio cameras."""
    return cameras.get_intrinsics_matrices()


def make_cameras(camera_to_worlds: Tensor, intrinsics: Tensor, sizes: Tensor) -> Cameras:
    """nerfstudio perspective cameras from c2w [N, 3, 4], intrinsics [N, 4] (fx, fy, cx, cy), sizes [N, 2] (W, H)."""
    return Cameras(
        camera_to_worlds=camera_to_worlds.float(),
        fx=intrinsics[:, 0:1].float(),
        fy=intrinsics[:, 1:2].float(),
        cx=intrinsics[:, 2:3].float(),
        cy=intrinsics[:, 3:4].float(),
        width=sizes[:, 0:1].long(),
        height=sizes[:, 1:2].long(),
        camera_type=CameraType.PERSPECTIVE,
    )
