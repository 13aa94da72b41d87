"""Pure-torch 3D Gaussian rasterizer (any device) with gsplat 1.4.0's numerics, used for 3DGS training on CPU.

The splatting pipeline is gsplat's (``fully_fused_projection`` -> ``isect_tiles`` -> ``rasterize_to_pixels``),
re-derived from its CUDA kernels and written with plain torch ops so autograd gives the gradients:

1. projection: quaternion+scale -> 3D covariance -> camera -> EWA 2D covariance (+``eps2d`` low-pass), conic,
   3-sigma radius and gsplat's culling;
2. binning: a Gaussian belongs to every 16x16 tile its ``[mean - radius, mean + radius]`` box touches, sorted by
   depth, exactly as gsplat bins it, so every pixel sees the same Gaussians in the same order;
3. compositing: front-to-back alpha blending with gsplat's 0.999 clamp, 1/255 skip and 1e-4 early stop.

For speed each 16x16 tile is processed as ``block_size``-pixel sub-blocks: a Gaussian is kept in a sub-block only
if the sub-block lies in one of its gsplat tiles AND some pixel of it can reach alpha >= 1/255. That drops only
(pixel, Gaussian) pairs gsplat skips anyway, so the result is unchanged (up to float rounding: the exponent is
evaluated as an expanded quadratic, one batched matmul per chunk). Sub-blocks are processed in chunks whose
per-block Gaussian lists are padded to a common length; the chunk size follows a memory budget and, when the whole
image does not fit the budget, each chunk is recomputed in backward (activation checkpointing).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from .errors import RasterizeInputError

# gsplat's compositing constants (rasterize_to_pixels_fwd.cu).
ALPHA_MAX = 0.999  # alpha clamp; gsplat 1.4.0 uses 0.999 (the Inria rasterizer used 0.99)
ALPHA_MIN = 1.0 / 255.0  # Gaussians below this alpha at a pixel are skipped
T_MIN = 1e-4  # a Gaussian that would bring transmittance to <= T_MIN is not composited and the pixel stops

# SH basis constants (Sloan, "Efficient Spherical Harmonic Evaluation", JCGT 2013), as used by gsplat.
_SH_C0 = 0.2820947917738781
_SH_C1 = 0.48860251190292


@dataclass
class TorchRasterConfig:
    """Speed/memory knobs of the pure-torch rasterizer; none of them changes the rendered values (beyond rounding)."""

    memory_budget_mb: float = 2048.0
    """autograd memory one chunk of pixel blocks may use (MiB); also the threshold above which chunks are
    recomputed in backward instead of being kept."""
    block_size: int = 4
    """edge of the pixel sub-blocks the tiles are processed in (px); must divide tile_size."""
    pad_ratio: float = 0.8
    """a chunk only takes blocks with at least this fraction of its longest Gaussian list (bounds padding waste)."""
    checkpoint: str = "auto"
    """"auto": recompute chunks in backward only when the whole image exceeds the budget; "always"; "never"."""
    bytes_per_pair: int = 64
    """estimated autograd bytes per (pixel, Gaussian) pair, used to turn the budget into a chunk size."""


@functools.lru_cache(maxsize=None)
def _below(value: float, dtype: torch.dtype) -> float:
    """The largest ``dtype`` number below ``value``: ``x > _below(v)`` is ``x >= v`` in that dtype."""
    v = torch.tensor(value, dtype=dtype)
    return torch.nextafter(v, torch.zeros_like(v)).item()


class TorchRasterInputError(RasterizeInputError):
    """An argument the pure-torch rasterizer cannot handle (a RasterizeInputError of this backend)."""


# ----------------------------------------------------------------------------------------------------------------
# 1. Projection (fully_fused_projection_fwd.cu, utils.cuh)
# ----------------------------------------------------------------------------------------------------------------


def quat_scale_to_covar(quats: Tensor, scales: Tensor) -> Tensor:
    """3D covariance ``R S S^T R^T`` from (unnormalised, wxyz) quaternions and scales. [N, 3, 3]"""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)
    M = R * scales[..., None, :]
    return M @ M.transpose(-1, -2)


@dataclass
class Projection:
    """Per-(camera, Gaussian) screen-space quantities; entries with ``radii == 0`` are culled (values zeroed)."""

    radii: Tensor  # [C, N] int32, 3-sigma pixel radius, 0 = culled
    means2d: Tensor  # [C, N, 2] pixel coordinates of the projected centre
    depths: Tensor  # [C, N] camera-space z
    conics: Tensor  # [C, N, 3] inverse blurred 2D covariance (a, b, c) of [[a, b], [b, c]]
    covars2d: Tensor  # [C, N, 3] blurred 2D covariance (xx, xy, yy), used to bound footprints
    compensations: Optional[Tensor]  # [C, N] antialiasing factor sqrt(det(S) / det(S + eps2d I)), or None


def project_gaussians(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    eps2d: float,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    calc_compensations: bool,
) -> Projection:
    """EWA projection of 3D Gaussians to each camera, with gsplat's pinhole Jacobian clamp and culling."""
    R = viewmats[:, :3, :3]  # [C, 3, 3]
    t = viewmats[:, :3, 3]  # [C, 3]
    mean_c = torch.einsum("cij,nj->cni", R, means) + t[:, None, :]  # [C, N, 3]
    covar = quat_scale_to_covar(quats, scales)  # [N, 3, 3]
    covar_c = torch.einsum("cij,njk,clk->cnil", R, covar, R)  # R Sigma R^T, [C, N, 3, 3]

    x, y, z = mean_c.unbind(-1)
    in_depth = (z >= near_plane) & (z <= far_plane)
    # Culled entries still flow through the math; keep them finite so their (masked) gradients are 0, not NaN.
    z = torch.where(in_depth, z, torch.ones_like(z))

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [C, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    # gsplat clamps x/z, y/z used in the Jacobian to the image extent plus 30% of the half-FOV on each side.
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    rz = 1.0 / z
    rz2 = rz * rz
    tx = z * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x * rz))
    ty = z * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y * rz))
    zeros = torch.zeros_like(z)
    J = torch.stack(
        [fx * rz, zeros, -fx * tx * rz2, zeros, fy * rz, -fy * ty * rz2], dim=-1
    ).reshape(*z.shape, 2, 3)
    cov2d = J @ covar_c @ J.transpose(-1, -2)  # [C, N, 2, 2]
    mean2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)  # [C, N, 2]

    # add_blur: the eps2d low-pass on the diagonal; det before/after gives the antialiasing compensation.
    s_xx, s_xy, s_yy = cov2d[..., 0, 0], cov2d[..., 0, 1], cov2d[..., 1, 1]
    det_orig = s_xx * s_yy - s_xy * s_xy
    s_xx = s_xx + eps2d
    s_yy = s_yy + eps2d
    det = s_xx * s_yy - s_xy * s_xy
    valid = in_depth & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    inv_det = 1.0 / det
    conics = torch.stack([s_yy * inv_det, -s_xy * inv_det, s_xx * inv_det], dim=-1)
    compensations = None
    if calc_compensations:
        ratio = det_orig / det
        pos = ratio > 0
        compensations = torch.where(pos, torch.sqrt(torch.where(pos, ratio, torch.ones_like(ratio))), zeros)

    with torch.no_grad():
        # 3-sigma radius of the larger eigenvalue, exactly as gsplat (the 0.01 floor included); not differentiable.
        b = 0.5 * (s_xx + s_yy)
        v1 = b + torch.sqrt(torch.clamp_min(b * b - det, 0.01))
        radius = torch.ceil(3.0 * torch.sqrt(v1))
        valid = valid & (radius > radius_clip)
        mx, my = mean2d[..., 0], mean2d[..., 1]
        on_screen = (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
        valid = valid & on_screen
        radii = torch.where(valid, radius, torch.zeros_like(radius)).to(torch.int32)

    v = valid[..., None]
    return Projection(
        radii=radii,
        means2d=torch.where(v, mean2d, torch.zeros_like(mean2d)),
        depths=torch.where(valid, mean_c[..., 2], zeros),
        conics=torch.where(v, conics, torch.zeros_like(conics)),
        covars2d=torch.stack([s_xx, s_xy, s_yy], dim=-1).detach(),
        compensations=None if compensations is None else torch.where(valid, compensations, zeros),
    )


# ----------------------------------------------------------------------------------------------------------------
# Spherical harmonics (spherical_harmonics.cuh)
# ----------------------------------------------------------------------------------------------------------------


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """Real SH basis values up to ``degree`` (<= 4) at unit directions ``dirs`` [..., 3] -> [..., (degree+1)^2].

    Same sign convention and ordering as gsplat / the Inria 3DGS code.
    """
    if not 0 <= degree <= 4:
        raise TorchRasterInputError(f"rasterization: sh_degree must be in 0..4, got {degree}")
    out = [torch.full_like(dirs[..., 0], _SH_C0)]
    if degree >= 1:
        x, y, z = dirs.unbind(-1)
        out += [-_SH_C1 * y, _SH_C1 * z, -_SH_C1 * x]
    if degree >= 2:
        z2 = z * z
        fC1 = x * x - y * y
        fS1 = 2.0 * x * y
        fTmp0B = -1.092548430592079 * z
        sh6 = 0.9461746957575601 * z2 - 0.3153915652525201
        out += [0.5462742152960395 * fS1, fTmp0B * y, sh6, fTmp0B * x, 0.5462742152960395 * fC1]
    if degree >= 3:
        fTmp0C = -2.285228997322329 * z2 + 0.4570457994644658
        fTmp1B = 1.445305721320277 * z
        fC2 = x * fC1 - y * fS1
        fS2 = x * fS1 + y * fC1
        sh12 = z * (1.865881662950577 * z2 - 1.119528997770346)
        out += [
            -0.5900435899266435 * fS2, fTmp1B * fS1, fTmp0C * y, sh12,
            fTmp0C * x, fTmp1B * fC1, -0.5900435899266435 * fC2,
        ]
    if degree >= 4:
        fTmp0D = z * (-4.683325804901025 * z2 + 2.007139630671868)
        fTmp1C = 3.31161143515146 * z2 - 0.47308734787878
        fTmp2B = -1.770130769779931 * z
        fC3 = x * fC2 - y * fS2
        fS3 = x * fS2 + y * fC2
        out += [
            0.6258357354491763 * fS3, fTmp2B * fS2, fTmp1C * fS1, fTmp0D * y,
            1.984313483298443 * z * sh12 - 1.006230589874905 * sh6,
            fTmp0D * x, fTmp1C * fC1, fTmp2B * fC2, 0.6258357354491763 * fC3,
        ]
    return torch.stack(out, dim=-1)


def spherical_harmonics(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """View-dependent colour ``sum_k Y_k(dir) c_k`` from SH coefficients [..., K, 3] (first (degree+1)^2 used)."""
    n_bases = (degree + 1) ** 2
    if degree >= 1:
        dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    basis = sh_basis(degree, dirs)  # [..., n_bases]
    return (basis[..., None] * coeffs[..., :n_bases, :]).sum(dim=-2)


# ----------------------------------------------------------------------------------------------------------------
# 2. Binning (isect_tiles.cu) refined to sub-blocks
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class Binning:
    """(camera, Gaussian) ids of every non-empty pixel block, front to back, as a flat CSR list."""

    flat_ids: Tensor  # [n_isect] int64 index into the flattened [C * N] arrays, grouped by block, depth-sorted
    block_ids: Tensor  # [n_blocks_nonempty] int64 global block id (camera * blocks_per_image + by * nbx + bx)
    block_starts: Tensor  # [n_blocks_nonempty] int64 offset of each block's list in flat_ids
    block_counts: Tensor  # [n_blocks_nonempty] int64 list length of each block
    n_blocks_x: int
    n_blocks_y: int


def bin_gaussians(
    means2d: Tensor,
    radii: Tensor,
    depths: Tensor,
    covars2d: Tensor,
    opacities: Tensor,
    width: int,
    height: int,
    tile_size: int,
    block_size: int,
) -> Binning:
    """Assign each visible Gaussian to the pixel blocks where gsplat would composite it, sorted by depth."""
    C, N = radii.shape
    device = means2d.device
    k = tile_size // block_size
    nbx = math.ceil(width / block_size)
    nby = math.ceil(height / block_size)
    tile_w = math.ceil(width / tile_size)
    tile_h = math.ceil(height / tile_size)
    with torch.no_grad():
        mean = means2d.detach()
        r = radii.to(mean.dtype)
        ts = float(tile_size)
        # gsplat's tile range: [floor(x/ts - r/ts), ceil(x/ts + r/ts)) clamped to the tile grid.
        tile_r = r / ts
        tx, ty = mean[..., 0] / ts, mean[..., 1] / ts
        tx0 = torch.floor(tx - tile_r).clamp(0, tile_w)
        tx1 = torch.ceil(tx + tile_r).clamp(0, tile_w)
        ty0 = torch.floor(ty - tile_r).clamp(0, tile_h)
        ty1 = torch.ceil(ty + tile_r).clamp(0, tile_h)
        # Footprint where alpha = o exp(-sigma) can reach 1/255: sigma <= log(255 o), an ellipse whose half-extent
        # along x is sqrt(2 log(255 o) S_xx). One pixel of margin absorbs float rounding.
        o = opacities.detach()
        thr = torch.log(torch.clamp_min(o * 255.0, 1e-30))
        reach = (thr >= -1e-5) & (radii > 0)
        thr = torch.clamp_min(thr, 0.0)
        ex = torch.sqrt(2.0 * thr * covars2d[..., 0].clamp_min(0)) + 1.0
        ey = torch.sqrt(2.0 * thr * covars2d[..., 2].clamp_min(0)) + 1.0
        bs = float(block_size)
        bx0 = torch.maximum(tx0 * k, torch.floor((mean[..., 0] - ex) / bs)).clamp(0, nbx)
        bx1 = torch.minimum(tx1 * k, torch.floor((mean[..., 0] + ex) / bs) + 1).clamp(0, nbx)
        by0 = torch.maximum(ty0 * k, torch.floor((mean[..., 1] - ey) / bs)).clamp(0, nby)
        by1 = torch.minimum(ty1 * k, torch.floor((mean[..., 1] + ey) / bs) + 1).clamp(0, nby)
        nx = (bx1 - bx0).clamp_min(0).long()
        ny = (by1 - by0).clamp_min(0).long()
        counts = torch.where(reach, nx * ny, torch.zeros_like(nx))  # [C, N]

        # Enumerate (Gaussian, block) pairs in front-to-back order per camera (stable: ties keep index order,
        # as gsplat's stable radix sort does), then a stable sort by block keeps depth order inside each block.
        order = torch.argsort(depths.detach(), dim=1, stable=True)  # [C, N]
        flat_order = (order + torch.arange(C, device=device)[:, None] * N).reshape(-1)
        cnt = counts.reshape(-1)[flat_order]
        keep = cnt > 0
        flat_order, cnt = flat_order[keep], cnt[keep]
        total = int(cnt.sum())
        ids = torch.repeat_interleave(flat_order, cnt, output_size=total)
        first = torch.cumsum(cnt, 0) - cnt
        local = torch.arange(total, device=device) - torch.repeat_interleave(first, cnt, output_size=total)
        w = nx.reshape(-1)[ids]
        bx = bx0.reshape(-1)[ids].long() + local % w
        by = by0.reshape(-1)[ids].long() + local // w
        cam = ids // N
        block = (cam * nby + by) * nbx + bx
        block_sorted, perm = torch.sort(block, stable=True)
        flat_ids = ids[perm]
        block_ids, block_counts = torch.unique_consecutive(block_sorted, return_counts=True)
        block_starts = torch.cumsum(block_counts, 0) - block_counts
    return Binning(flat_ids, block_ids, block_starts, block_counts, nbx, nby)


# ----------------------------------------------------------------------------------------------------------------
# 3. Compositing (rasterize_to_pixels_fwd.cu)
# ----------------------------------------------------------------------------------------------------------------


def pixel_basis(block_size: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Monomials [1, u, v, u^2, v^2, uv] of the pixel centres of one block, relative to its centre. [P, 6]"""
    offs = torch.arange(block_size * block_size, device=device)
    u = (offs % block_size).to(dtype) + (0.5 - 0.5 * block_size)  # pixel centres at (x + 0.5, y + 0.5)
    v = (offs // block_size).to(dtype) + (0.5 - 0.5 * block_size)
    return torch.stack([torch.ones_like(u), u, v, u * u, v * v, u * v], dim=-1)


def gaussian_quadratic(mx: Tensor, my: Tensor, conic: Tensor, opac: Tensor) -> Tensor:
    """Coefficients G of ``log(o) - sigma`` as a quadratic in block-local pixel coordinates. [B, L] -> [B, 6, L]

    gsplat's per-pixel exponent is sigma = 0.5 (a dx^2 + c dy^2) + b dx dy with d = mean - pixel. Expanded in the
    pixel offset (u, v) from the block centre, with (mx, my) the mean relative to that centre, it is
    sigma = g0 - (a mx + b my) u - (c my + b mx) v + a/2 u^2 + c/2 v^2 + b uv, so all pixel-Gaussian exponents of
    a block are one batched matmul (pixel basis x G) instead of ~10 elementwise ops over every pair. Folding
    log(o) in makes o exp(-sigma) = exp(pixel basis x G).
    """
    a, b, c = conic.unbind(-1)
    ha, hc = 0.5 * a, 0.5 * c
    g0 = (ha * mx * mx + hc * my * my) + b * mx * my
    # opacity 0 (list padding) -> exp(-69) ~ 1e-30: below 1/255, so skipped like gsplat skips it
    log_o = torch.log(torch.clamp_min(opac, 1e-30))
    return torch.stack([log_o - g0, a * mx + b * my, c * my + b * mx, -ha, -hc, -b], dim=-2)


def composite_blocks(basis: Tensor, quad: Tensor, feats: Tensor, absgrad_hook=None) -> Tensor:
    """Front-to-back alpha compositing of B pixel blocks, each with its own depth-sorted Gaussian list.

    basis: [P, 6] pixel monomials (``pixel_basis``); quad: [B, 6, L] per-Gaussian coefficients
    (``gaussian_quadratic``; padding entries have opacity 0); feats: [B, L, F] with a trailing ones column.
    Returns [B, P, F]: sum_i w_i f_i with w_i = alpha_i T_i, so the last column is 1 - T_final.
    """
    log_alpha = torch.matmul(basis, quad)  # [B, P, L]: log(o) - sigma
    if absgrad_hook is not None and log_alpha.requires_grad:
        log_alpha.register_hook(absgrad_hook)
    # F.threshold keeps x > t (one fused op, cheaper than where); t just below 1/255 keeps alpha >= 1/255.
    # gsplat also skips sigma < 0, which for a positive-definite conic only happens through rounding at the
    # centre; the expanded form rounds differently there, so that test would drop valid centre pixels.
    alpha = F.threshold(torch.clamp_max(torch.exp(log_alpha), ALPHA_MAX), _below(ALPHA_MIN, log_alpha.dtype), 0.0)
    one_minus = 1.0 - alpha
    T_incl = torch.cumprod(one_minus, dim=-1)  # transmittance after each Gaussian
    # Early stop: the first Gaussian whose T_incl <= T_MIN and all behind it are not composited. T_incl only
    # decreases, so the composited set is the prefix where T_incl > T_MIN; there w_i = alpha_i T_i
    # = T_incl_i alpha_i / (1 - alpha_i), and zeroing T_incl elsewhere zeroes w.
    w = F.threshold(T_incl, T_MIN, 0.0) * (alpha / one_minus)
    return torch.bmm(w, feats)


def _plan_chunks(counts: List[int], pixels_per_block: int, budget_pairs: int, pad_ratio: float) -> List[Tuple[int, int]]:
    """Split blocks (sorted by descending list length) into [start, end) chunks within the pair budget."""
    neg = -np.asarray(counts, dtype=np.float64)  # ascending, for searchsorted
    chunks = []
    i, n = 0, len(counts)
    while i < n:
        L = counts[i]
        max_blocks = max(1, budget_pairs // max(1, L * pixels_per_block))
        # first index whose list is shorter than pad_ratio * L
        j_ratio = int(np.searchsorted(neg, -pad_ratio * L, side="right"))
        j = min(n, i + max_blocks, max(j_ratio, i + 1))
        chunks.append((i, j))
        i = j
    return chunks


class _AbsGradAccumulator:
    """Collects gsplat's absgrad: sum over pixels of |d loss / d mean2d| per (camera, Gaussian)."""

    def __init__(self, means2d: Tensor, basis: Tensor):
        self.means2d = means2d
        self.n = means2d.shape[0] * means2d.shape[1]
        self.acc = torch.zeros(self.n + 1, 2, dtype=means2d.dtype, device=means2d.device)
        self.basis = basis[:, :3]  # [P, 3]: 1, u, v
        means2d.absgrad = torch.zeros_like(means2d.detach())
        means2d.register_hook(self._publish)

    def hook_for(self, ids: Tensor, mx: Tensor, my: Tensor, conic: Tensor):
        """Hook on a chunk's per-pair g = dL/d log(alpha), log(alpha) = log(o) - sigma.

        Per pixel, dL/d mean = -g Q d with d = mean - pixel; Q d is linear in the pixel offset (u, v):
        (a mx + b my - a u - b v, b mx + c my - b u - c v), so it is one small matmul, not a per-pair recompute.
        """
        with torch.no_grad():
            a, b, c = conic.detach().unbind(-1)
            mx, my = mx.detach(), my.detach()
            coef = torch.stack(
                [torch.stack([a * mx + b * my, -a, -b], dim=1), torch.stack([b * mx + c * my, -b, -c], dim=1)],
                dim=1,
            )  # [B, 2, 3, L]

        def hook(g: Tensor):
            with torch.no_grad():
                per_pixel = torch.matmul(self.basis, coef).mul_(g[:, None])  # [B, 2, P, L]
                summed = torch.linalg.vector_norm(per_pixel, ord=1, dim=2)  # sum over pixels of |.|, [B, 2, L]
                self.acc.index_add_(0, ids.reshape(-1), summed.transpose(1, 2).reshape(-1, 2))

        return hook

    def _publish(self, grad: Tensor):
        # means2d's gradient is complete only after every chunk's per-pixel hook has run, so publish here.
        self.means2d.absgrad = self.acc[: self.n].reshape(self.means2d.shape).clone()
        self.acc.zero_()


def rasterize_torch(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: str = "RGB",
    absgrad: bool = False,
    rasterize_mode: str = "classic",
    config: Optional[TorchRasterConfig] = None,
) -> Tuple[Tensor, Tensor, Dict]:
    """gsplat-compatible rasterization (packed=False) in plain torch; see ``dualdiff3d_ns.rasterize``."""
    cfg = config or TorchRasterConfig()
    if cfg.checkpoint not in ("auto", "always", "never"):
        raise TorchRasterInputError(
            f"TorchRasterConfig.checkpoint must be 'auto', 'always' or 'never', got {cfg.checkpoint!r}"
        )
    if tile_size % cfg.block_size != 0:
        block_size = tile_size  # sub-blocks must tile each gsplat tile exactly
    else:
        block_size = cfg.block_size
    N = means.shape[0]
    C = viewmats.shape[0]
    device, dtype = means.device, means.dtype

    proj = project_gaussians(
        means, quats, scales, viewmats, Ks, width, height, eps2d, near_plane, far_plane, radius_clip,
        calc_compensations=(rasterize_mode == "antialiased"),
    )
    opac = opacities[None, :].expand(C, N)
    if proj.compensations is not None:
        opac = opac * proj.compensations

    # Colours per (camera, Gaussian).
    if sh_degree is None:
        feats = colors if colors.dim() == 3 else colors[None].expand(C, -1, -1)
    else:
        campos = torch.inverse(viewmats)[:, :3, 3]  # camera centres in world space, [C, 3]
        dirs = means[None, :, :] - campos[:, None, :]
        coeffs = colors if colors.dim() == 4 else colors[None].expand(C, -1, -1, -1)
        feats = spherical_harmonics(sh_degree, dirs, coeffs)
        feats = torch.clamp_min(feats + 0.5, 0.0)  # gsplat's offset, to match the Inria rasterizer
    if render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, proj.depths[..., None]], dim=-1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, torch.zeros_like(backgrounds[:, :1])], dim=-1)
    elif render_mode in ("D", "ED"):
        feats = proj.depths[..., None]
        if backgrounds is not None:
            backgrounds = torch.zeros_like(backgrounds[:, :1])
    D = feats.shape[-1]

    binning = bin_gaussians(
        proj.means2d, proj.radii, proj.depths, proj.covars2d, opac, width, height, tile_size, block_size
    )

    # One flattened per-(camera, Gaussian) table [mean2d | conic | opacity | features | 1], with a trailing
    # zero-opacity row used as list padding, so each chunk needs a single gather.
    pad_id = C * N
    table = torch.cat(
        [proj.means2d.reshape(C * N, 2), proj.conics.reshape(C * N, 3), opac.reshape(C * N, 1),
         feats.reshape(C * N, D), means.new_ones(C * N, 1)],
        dim=-1,
    )
    table = torch.cat([table, means.new_zeros(1, table.shape[1])])

    P = block_size * block_size
    basis = pixel_basis(block_size, dtype, device)
    n_img_blocks = binning.n_blocks_x * binning.n_blocks_y
    order = torch.argsort(binning.block_counts, descending=True, stable=True)
    counts_sorted = binning.block_counts[order].tolist()
    budget_pairs = int(cfg.memory_budget_mb * 2**20 / cfg.bytes_per_pair)
    chunks = _plan_chunks(counts_sorted, P, budget_pairs, cfg.pad_ratio)
    needs_grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (means, quats, scales, opacities, colors, viewmats)
    )
    total_pairs = sum((j - i) * counts_sorted[i] * P for i, j in chunks)
    use_ckpt = needs_grad and (
        cfg.checkpoint == "always" or (cfg.checkpoint == "auto" and total_pairs > budget_pairs)
    )
    absgrad_acc = _AbsGradAccumulator(proj.means2d, basis) if (absgrad and proj.means2d.requires_grad) else None

    outs, out_blocks = [], []
    for i, j in chunks:
        sel = order[i:j]
        blocks = binning.block_ids[sel]
        L = counts_sorted[i]
        ar = torch.arange(L, device=device)
        idx = (binning.block_starts[sel, None] + ar[None, :]).clamp_max(binning.flat_ids.numel() - 1)
        valid = ar[None, :] < binning.block_counts[sel, None]
        gid = torch.where(valid, binning.flat_ids[idx], pad_id)  # [B, L]
        # On the CPU index_select, not table[gid]: its backward (index_add_) sums in a fixed order on any number of
        # threads, advanced indexing's (index_put_ with accumulate) does not for float32, and made 2-thread CPU
        # training differ from run to run (3-view sample scene, plain: 31.3-32.3 dB over four identical runs). On
        # CUDA it is the other way round (index_add_ uses atomics; index_put_'s backward sorts), so keep indexing.
        if table.is_cuda:
            g = table[gid]  # [B, L, 7 + D]
        else:
            g = table.index_select(0, gid.reshape(-1)).reshape(*gid.shape, table.shape[1])
        in_img = blocks % n_img_blocks
        centre_x = (in_img % binning.n_blocks_x).to(dtype) * block_size + 0.5 * block_size
        centre_y = (in_img // binning.n_blocks_x).to(dtype) * block_size + 0.5 * block_size
        mx = g[..., 0] - centre_x[:, None]
        my = g[..., 1] - centre_y[:, None]
        conic = g[..., 2:5]
        quad = gaussian_quadratic(mx, my, conic, g[..., 5])
        hook = absgrad_acc.hook_for(gid, mx, my, conic) if absgrad_acc is not None else None
        if use_ckpt:
            out = checkpoint(composite_blocks, basis, quad, g[..., 6:], hook, use_reentrant=False)
        else:
            out = composite_blocks(basis, quad, g[..., 6:], hook)
        outs.append(out)
        out_blocks.append(blocks)

    full = means.new_zeros(C * n_img_blocks, P, D + 1)
    if outs:
        full = full.index_copy(0, torch.cat(out_blocks), torch.cat(outs))
    else:  # nothing visible: keep the (all-background) image in the graph so loss.backward() still works
        full = full + table[:0].sum()
    img = full.reshape(C, binning.n_blocks_y, binning.n_blocks_x, block_size, block_size, D + 1)
    img = img.permute(0, 1, 3, 2, 4, 5).reshape(
        C, binning.n_blocks_y * block_size, binning.n_blocks_x * block_size, D + 1
    )[:, :height, :width]
    render_colors, render_alphas = img[..., :D], img[..., D:]
    if backgrounds is not None:
        render_colors = render_colors + (1.0 - render_alphas) * backgrounds[:, None, None, :]
    if render_mode in ("ED", "RGB+ED"):
        # expected depth sum(w z) / sum(w), normalised like gsplat
        render_colors = torch.cat(
            [render_colors[..., :-1], render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1
        )

    info = {
        "camera_ids": None,
        "gaussian_ids": None,
        "radii": proj.radii,
        "means2d": proj.means2d,
        "depths": proj.depths,
        "conics": proj.conics,
        "opacities": opac,
        "tile_width": math.ceil(width / tile_size),
        "tile_height": math.ceil(height / tile_size),
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": C,
        "n_pairs": total_pairs,
        "checkpointed": use_ckpt,
    }
    return render_colors, render_alphas, info
