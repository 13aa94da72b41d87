"""The 3DGS rasterizer used by every render of the method: one gsplat-1.4.0-compatible ``rasterization`` call.

``backend="gsplat"`` runs gsplat's CUDA kernels, ``backend="torch"`` our pure-torch rasterizer (any device, CPU
included, same numerics in "classic" mode), ``backend="auto"`` picks gsplat when the tensors are on CUDA and its
extension loads, else torch. Both return ``(render_colors [C,H,W,D'], render_alphas [C,H,W,1], info)`` with the
``info`` keys gsplat's ``DefaultStrategy`` reads, so densification behaves the same on both.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

from torch import Tensor
from typing_extensions import Literal

from .errors import RasterizeBackendError, RasterizeInputError
from .gsplat_backend import gsplat_available, rasterize_gsplat
from .torch_backend import TorchRasterConfig, TorchRasterInputError, rasterize_torch

__all__ = [
    "rasterization",
    "gsplat_available",
    "select_backend",
    "TorchRasterConfig",
    "RasterizeInputError",
    "RasterizeBackendError",
    "TorchRasterInputError",
]

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
RASTERIZE_MODES = ("classic", "antialiased")


def select_backend(backend: str, device_type: str) -> str:
    """Resolve ``backend`` ("auto" | "gsplat" | "torch") for tensors on ``device_type``; raise if impossible."""
    if backend == "auto":
        return "gsplat" if device_type == "cuda" and gsplat_available() else "torch"
    if backend == "torch":
        return "torch"
    if backend == "gsplat":
        if device_type != "cuda":
            raise RasterizeBackendError(
                f"rasterization(backend='gsplat'): gsplat 1.4.0 runs on CUDA tensors only, got tensors on "
                f"'{device_type}'. Use backend='torch' (or 'auto') for CPU rendering."
            )
        if not gsplat_available():
            raise RasterizeBackendError(
                "rasterization(backend='gsplat'): gsplat's CUDA extension could not be loaded on this machine. "
                "Use backend='torch' (or 'auto')."
            )
        return "gsplat"
    raise RasterizeBackendError(f"rasterization: backend must be 'auto', 'gsplat' or 'torch', got {backend!r}")


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, sh_degree, backgrounds, render_mode,
                  rasterize_mode) -> None:
    def bad(field: str, want: str, got) -> RasterizeInputError:
        return RasterizeInputError(f"rasterization: `{field}` must have shape {want}, got {tuple(got)}")

    if means.dim() != 2 or means.shape[1] != 3:
        raise bad("means", "[N, 3]", means.shape)
    N = means.shape[0]
    if viewmats.dim() != 3 or viewmats.shape[1:] != (4, 4):
        raise bad("viewmats", "[C, 4, 4]", viewmats.shape)
    C = viewmats.shape[0]
    if tuple(quats.shape) != (N, 4):
        raise bad("quats", f"[{N}, 4]", quats.shape)
    if tuple(scales.shape) != (N, 3):
        raise bad("scales", f"[{N}, 3]", scales.shape)
    if tuple(opacities.shape) != (N,):
        raise bad("opacities", f"[{N}]", opacities.shape)
    if tuple(Ks.shape) != (C, 3, 3):
        raise bad("Ks", f"[{C}, 3, 3]", Ks.shape)
    if sh_degree is None:
        ok = (colors.dim() == 2 and colors.shape[0] == N) or (colors.dim() == 3 and colors.shape[:2] == (C, N))
        if not ok:
            raise bad("colors", f"[{N}, D] or [{C}, {N}, D] (sh_degree=None)", colors.shape)
    else:
        ok = (colors.dim() == 3 and colors.shape[0] == N and colors.shape[2] == 3) or (
            colors.dim() == 4 and colors.shape[:2] == (C, N) and colors.shape[3] == 3
        )
        if not ok:
            raise bad("colors", f"[{N}, K, 3] or [{C}, {N}, K, 3] SH coefficients (sh_degree set)", colors.shape)
        if (sh_degree + 1) ** 2 > colors.shape[-2]:
            raise RasterizeInputError(
                f"rasterization: sh_degree={sh_degree} needs {(sh_degree + 1) ** 2} SH coefficients per channel, "
                f"`colors` has {colors.shape[-2]}"
            )
    if render_mode not in RENDER_MODES:
        raise RasterizeInputError(f"rasterization: render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
    if rasterize_mode not in RASTERIZE_MODES:
        raise RasterizeInputError(
            f"rasterization: rasterize_mode must be one of {RASTERIZE_MODES}, got {rasterize_mode!r}"
        )
    if backgrounds is not None and (backgrounds.dim() != 2 or backgrounds.shape[0] != C):
        raise bad("backgrounds", f"[{C}, D]", backgrounds.shape)


def rasterization(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [(C,) N, D] or [(C,) N, K, 3]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = False,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: Literal["RGB", "D", "ED", "RGB+D", "RGB+ED"] = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    backend: Literal["auto", "gsplat", "torch"] = "auto",
    torch_config: Optional[TorchRasterConfig] = None,
) -> Tuple[Tensor, Tensor, Dict]:
    """Rasterize N 3D Gaussians into C images, with gsplat 1.4.0's ``rasterization`` contract.

    Args (as gsplat): means [N,3] world centres; quats [N,4] wxyz, unnormalised ok; scales [N,3] (already exp'd);
    opacities [N] (already sigmoid'd); colors [N,D] / [C,N,D] post-activation, or SH coefficients [N,K,3] /
    [C,N,K,3] when ``sh_degree`` is set; viewmats [C,4,4] world->camera (OpenCV: x right, y down, z forward);
    Ks [C,3,3]; width/height in px; near/far planes; radius_clip (px, Gaussians with radius <= it are skipped);
    eps2d (px^2 low-pass added to the 2D covariance); packed (gsplat only); tile_size (px); backgrounds [C,D];
    render_mode "RGB" | "D" (accumulated depth) | "ED" (expected depth) | "RGB+D" | "RGB+ED"; sparse_grad
    (gsplat only); absgrad (after backward ``info["means2d"].absgrad`` holds sum over pixels of |dL/dmean2d|);
    rasterize_mode "classic" | "antialiased".
    Extra: ``backend`` "auto" | "gsplat" | "torch"; ``torch_config`` speed/memory knobs of the torch backend.

    Returns: render_colors [C,H,W,D'] (D' = D, 1 or D+1 by render_mode), render_alphas [C,H,W,1], info dict
    with "means2d" [C,N,2] (non-leaf; its .grad / .absgrad feed densification), "radii" [C,N] int32 (0 = culled),
    "depths", "conics", "opacities", "width", "height", "n_cameras", "tile_size", "gaussian_ids", "camera_ids",
    and "backend" (the one that ran); the torch backend adds "n_pairs" (pixel-Gaussian pairs evaluated) and
    "checkpointed" (chunks recomputed in backward).

    Note: gsplat 1.4.0 clamps alpha at 0.999 (not the Inria rasterizer's 0.99); both backends do.
    """
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, sh_degree, backgrounds, render_mode,
                  rasterize_mode)
    chosen = select_backend(backend, means.device.type)
    if chosen == "gsplat":
        render_colors, render_alphas, info = rasterize_gsplat(
            means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, viewmats=viewmats, Ks=Ks,
            width=width, height=height, near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip,
            eps2d=eps2d, sh_degree=sh_degree, packed=packed, tile_size=tile_size, backgrounds=backgrounds,
            render_mode=render_mode, sparse_grad=sparse_grad, absgrad=absgrad, rasterize_mode=rasterize_mode,
        )
    else:
        if packed:
            raise RasterizeInputError(
                "rasterization(backend='torch'): packed=True is not supported; pass packed=False "
                "(info tensors are then [C, N, ...], as DefaultStrategy expects by default)"
            )
        if sparse_grad:
            raise RasterizeInputError("rasterization(backend='torch'): sparse_grad=True is not supported")
        render_colors, render_alphas, info = rasterize_torch(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=near_plane,
            far_plane=far_plane, radius_clip=radius_clip, eps2d=eps2d, sh_degree=sh_degree, tile_size=tile_size,
            backgrounds=backgrounds, render_mode=render_mode, absgrad=absgrad, rasterize_mode=rasterize_mode,
            config=torch_config,
        )
    info["backend"] = chosen
    return render_colors, render_alphas, info
