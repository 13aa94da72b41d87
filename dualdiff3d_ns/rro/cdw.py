"""Confidence-Driven Weighting (CDW, paper §CDW) and the filtering half of PSF: the confidence_mask M of a refined view.

Per pixel u of a novel view refined K times:

    C_var(u)  = exp(-α · σ²(u))          σ²: variance of the K refinements (summed over RGB)
    C_diff(u) = exp(-β · d(u))           d = ‖I_refine(u) - I_low(u)‖₁ (over RGB)
    C_proj(u) = exp(-γ · e_proj(u))      e_proj = mean over valid reprojections into training views j of
                                          ‖I_refine(u) - I_ref^j(π_j(u, D_novel(u)))‖₁
    M(u) = λ1·C_var + λ2·C_diff + λ3·C_proj,   λ = (0.2, 0.3, 0.5) (paper)

Filtering: pixels with M < τ_pix get weight 0; a view whose mean M or kept-pixel fraction is too low is rejected.
Everything here is a pure function of tensors; images are [3, H, W] (or batched [B, 3, H, W]) in [0, 1], cameras
are pinhole K [3, 3] and nerfstudio/OpenGL camera_to_world [3, 4], depth is the rendered z-depth along the
camera's viewing axis (what gsplat's "ED" render mode returns), and pixel (row i, column j) has its centre at
image coordinates (j + 0.5, i + 0.5), as in nerfstudio's ray generation and gsplat's rasterizer.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from dualdiff3d_ns.geometry import backproject, project


@dataclass
class CDWConfig:
    """Confidence-Driven Weighting: the terms of M, their weights and the pixel / image filters.

    α, β, γ are not given by the paper. Each is set so that confidence falls to 1/e at a deviation that is clearly
    an artefact rather than noise: a per-channel standard deviation of 0.1 (≈25/255) across the K refinements
    (α = 1/(3·0.1²)), a mean per-channel change of 0.2 between refined and rendered view (β = 1/(3·0.2); the
    refiner is meant to change artefacts, so this is the loosest), a mean per-channel reprojection error of 0.1
    (γ = 1/(3·0.1)). The factor 3 is there because σ² and the L1 norms are summed over RGB.
    """

    enabled: bool = True
    """False: the ablation "w/o CDW" — M ≡ 1 and no pixel or image is filtered."""
    lambda_var: float = 0.2
    """λ1, weight of the refine-variance confidence C_var (paper)."""
    lambda_diff: float = 0.3
    """λ2, weight of the pixel-discrepancy confidence C_diff (paper)."""
    lambda_proj: float = 0.5
    """λ3, weight of the reprojection confidence C_proj (paper); λ1 + λ2 + λ3 = 1."""
    alpha: float = 1.0 / (3 * 0.1**2)
    """α of C_var = exp(-α·σ²), σ² summed over RGB: a per-channel std of 0.1 across the K samples gives 1/e."""
    beta: float = 1.0 / (3 * 0.2)
    """β of C_diff = exp(-β·d), d = L1 over RGB: a mean per-channel change of 0.2 from the render gives 1/e."""
    gamma: float = 1.0 / (3 * 0.1)
    """γ of C_proj = exp(-γ·e_proj), e_proj = L1 over RGB: a mean per-channel error of 0.1 gives 1/e."""
    pixel_threshold: float = 0.5
    """τ_pix: pixels with M below this get weight 0 (pixel-level filtering)."""
    min_mean_confidence: float = 0.4
    """Image-level filtering: a view whose mean M is below this is rejected."""
    min_kept_fraction: float = 0.25
    """Image-level filtering: a view with fewer than this fraction of pixels at M >= τ_pix is rejected."""
    occlusion_tolerance: float = 0.1
    """Reprojection j is occluded where the point lies behind view j's rendered depth by more than this (relative)."""
    min_accumulation: float = 0.5
    """Novel pixels with rendered opacity below this have no surface to reproject (no valid projection)."""
    unprojected_confidence: float = 0.0
    """C_proj of pixels with no valid projection (N_u = 0): 0 = geometry that no training view confirms is not trusted."""
    max_projection_views: int = 4
    """Reproject into at most this many training views, the closest in pose (0 = all training views)."""

    def __post_init__(self) -> None:
        lambdas = (self.lambda_var, self.lambda_diff, self.lambda_proj)
        if min(lambdas) < 0 or abs(sum(lambdas) - 1.0) > 1e-6:
            raise ValueError(
                f"rro.cdw.lambda_var/lambda_diff/lambda_proj must be >= 0 and sum to 1 (paper: 0.2/0.3/0.5), got {lambdas}"
            )
        for name in ("alpha", "beta", "gamma", "occlusion_tolerance"):
            if getattr(self, name) < 0:
                raise ValueError(f"rro.cdw.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("pixel_threshold", "min_mean_confidence", "min_kept_fraction", "unprojected_confidence"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"rro.cdw.{name} must be in [0, 1], got {getattr(self, name)}")


# --------------------------------------------------------------------------- the three confidence terms
def refine_variance(samples: Tensor) -> Tensor:
    """σ²(u) = 1/K Σ_k ‖I^(k)(u) − Ī(u)‖² of K refinements [..., K, 3, H, W] -> [..., H, W] (summed over RGB)."""
    mean = samples.mean(dim=-4, keepdim=True)
    return ((samples - mean) ** 2).mean(dim=-4).sum(dim=-3)


def c_var(samples: Tensor, alpha: float) -> Tensor:
    """Refine-variance confidence C_var = exp(-α·σ²) of K refinements [..., K, 3, H, W] -> [..., H, W]."""
    return torch.exp(-alpha * refine_variance(samples))


def c_diff(refined: Tensor, low: Tensor, beta: float) -> Tensor:
    """Pixel-discrepancy confidence C_diff = exp(-β·‖I_refine − I_low‖₁) of [..., 3, H, W] images -> [..., H, W]."""
    return torch.exp(-beta * (refined - low).abs().sum(dim=-3))


def _sample(image: Tensor, x: Tensor, y: Tensor, mode: str) -> Tensor:
    """Sample `image` [C, H, W] at continuous image coordinates (x, y) [H', W'] -> [C, H', W']."""
    _, h, w = image.shape
    grid = torch.stack([2.0 * x / w - 1.0, 2.0 * y / h - 1.0], dim=-1)[None].to(image.dtype)
    return F.grid_sample(image[None], grid, mode=mode, padding_mode="border", align_corners=False)[0]


def reprojection_error(
    refined: Tensor,
    depth: Tensor,
    K: Tensor,
    camera_to_world: Tensor,
    ref_images: Tensor,
    ref_Ks: Tensor,
    ref_camera_to_worlds: Tensor,
    ref_depths: Optional[Tensor] = None,
    occlusion_tolerance: float = 0.1,
    valid: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """e_proj(u) and N_u: the mean L1 (over RGB) between the refined novel view and the training views it
    reprojects into, using the novel view's rendered depth.

    Args:
        refined: I_refine [3, H, W]. depth: D_novel [H, W] (z-depth). K, camera_to_world: the novel camera.
        ref_images: I_ref^j [J, 3, H', W'] (or a list, when sizes differ) with ref_Ks [J, 3, 3],
            ref_camera_to_worlds [J, 3, 4].
        ref_depths: [J, H', W'] (or a list) depth of each training view (rendered): the occlusion check; None skips it.
        valid: [H, W] bool, pixels of the novel view that have a surface to reproject (None: all).
    Returns:
        e_proj [H, W] (0 where N_u = 0) and N_u [H, W] (number of valid projections, long).
    A projection is valid when the point is in front of view j, lands inside its image, and (with ref_depths) is
    not behind view j's surface by more than `occlusion_tolerance` (relative): then view j can see the point.
    """
    points = backproject(depth, K, camera_to_world)
    h, w = depth.shape
    err_sum = torch.zeros(h, w, dtype=refined.dtype, device=refined.device)
    count = torch.zeros(h, w, dtype=torch.long, device=refined.device)
    base_valid = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        base_valid = base_valid & valid.to(torch.bool)
    for j in range(len(ref_images)):
        img = ref_images[j]
        hj, wj = img.shape[-2:]
        x, y, z = project(points, ref_Ks[j], ref_camera_to_worlds[j])
        ok = base_valid & (z > 1e-6) & (x >= 0) & (x < wj) & (y >= 0) & (y < hj)
        if ref_depths is not None:
            # Nearest sampling: a bilinear depth would blend foreground and background at occlusion edges.
            surface = _sample(ref_depths[j][None].to(refined.dtype), x, y, mode="nearest")[0]
            ok = ok & (z <= surface * (1.0 + occlusion_tolerance))
        colour = _sample(img.to(refined.dtype), x, y, mode="bilinear")
        err = (refined - colour).abs().sum(dim=0)
        err_sum = err_sum + torch.where(ok, err, torch.zeros_like(err))
        count = count + ok.long()
    e_proj = err_sum / count.clamp_min(1).to(err_sum.dtype)
    return e_proj, count


def c_proj(e_proj: Tensor, num_valid: Tensor, gamma: float, unprojected_confidence: float = 0.0) -> Tensor:
    """Reprojection confidence C_proj = exp(-γ·e_proj) where N_u > 0, `unprojected_confidence` elsewhere."""
    conf = torch.exp(-gamma * e_proj)
    return torch.where(num_valid > 0, conf, torch.full_like(conf, unprojected_confidence))


def combine(cv: Tensor, cd: Tensor, cp: Tensor, lambdas: Tuple[float, float, float] = (0.2, 0.3, 0.5)) -> Tensor:
    """The composite confidence M = λ1·C_var + λ2·C_diff + λ3·C_proj."""
    return lambdas[0] * cv + lambdas[1] * cd + lambdas[2] * cp


# --------------------------------------------------------------------------- filtering and the per-view record
@dataclass
class CDWDecision:
    """Why one refined view was accepted into the pseudo-view pool or rejected (logged for every candidate)."""

    accepted: bool
    reason: str
    mean_confidence: float
    """Mean of M over the image (before pixel filtering)."""
    kept_fraction: float
    """Fraction of pixels with M >= τ_pix (the valid fraction after pixel-level filtering)."""
    projected_fraction: float
    """Fraction of pixels with at least one valid reprojection (N_u > 0)."""
    mean_c_var: float
    mean_c_diff: float
    mean_c_proj: float

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


def filter_view(
    m: Tensor, config: CDWConfig, terms: Optional[Dict[str, Tensor]] = None, num_valid: Optional[Tensor] = None
) -> Tuple[Tensor, CDWDecision]:
    """Pixel- and image-level filtering of M [H, W]: (confidence_mask with weight 0 below τ_pix, decision)."""
    keep = m >= config.pixel_threshold
    mask = torch.where(keep, m, torch.zeros_like(m))
    mean_m = float(m.mean())
    kept = float(keep.float().mean())
    projected = float((num_valid > 0).float().mean()) if num_valid is not None else 1.0
    reasons = []
    if not mean_m >= config.min_mean_confidence:  # written so that NaN rejects
        reasons.append(f"mean M {mean_m:.3f} < {config.min_mean_confidence}")
    if not kept >= config.min_kept_fraction:
        reasons.append(f"kept pixels {kept:.3f} < {config.min_kept_fraction}")
    terms = terms or {}
    means = {k: float(terms[k].mean()) if k in terms else float("nan") for k in ("c_var", "c_diff", "c_proj")}
    decision = CDWDecision(
        accepted=not reasons,
        reason="; ".join(reasons) if reasons else "accepted",
        mean_confidence=mean_m,
        kept_fraction=kept,
        projected_fraction=projected,
        mean_c_var=means["c_var"],
        mean_c_diff=means["c_diff"],
        mean_c_proj=means["c_proj"],
    )
    return mask, decision


@dataclass
class CDWResult:
    """confidence_mask (filtered M, [H, W]), the raw M, its three terms and the accept/reject decision."""

    confidence_mask: Tensor
    m: Tensor
    terms: Dict[str, Tensor]
    num_valid: Tensor
    decision: CDWDecision


class ConfidenceWeighting:
    """CDW for one refined novel view: the three terms, M, and the PSF filter. With CDW off, M ≡ 1."""

    def __init__(self, config: CDWConfig):
        self.config = config

    def __call__(
        self,
        samples: Tensor,
        low: Tensor,
        depth: Tensor,
        K: Tensor,
        camera_to_world: Tensor,
        ref_images: Tensor,
        ref_Ks: Tensor,
        ref_camera_to_worlds: Tensor,
        ref_depths: Optional[Tensor] = None,
        accumulation: Optional[Tensor] = None,
    ) -> CDWResult:
        """samples: the K refinements [K, 3, H, W]; low: I_low [3, H, W]; depth / accumulation: [H, W] renders of
        the novel camera (K [3, 3], camera_to_world [3, 4]); ref_*: the training views to reproject into."""
        cfg = self.config
        refined = samples.mean(dim=0)
        h, w = refined.shape[-2:]
        if not cfg.enabled:
            ones = torch.ones(h, w, dtype=refined.dtype, device=refined.device)
            decision = CDWDecision(True, "accepted (CDW off: M = 1)", 1.0, 1.0, float("nan"), 1.0, 1.0, 1.0)
            return CDWResult(ones, ones, {}, torch.zeros(h, w, dtype=torch.long, device=refined.device), decision)
        valid = accumulation >= cfg.min_accumulation if accumulation is not None else None
        e_proj, num_valid = reprojection_error(
            refined, depth, K, camera_to_world, ref_images, ref_Ks, ref_camera_to_worlds,
            ref_depths=ref_depths, occlusion_tolerance=cfg.occlusion_tolerance, valid=valid,
        )
        terms = {
            "c_var": c_var(samples, cfg.alpha),
            "c_diff": c_diff(refined, low, cfg.beta),
            "c_proj": c_proj(e_proj, num_valid, cfg.gamma, cfg.unprojected_confidence),
        }
        m = combine(terms["c_var"], terms["c_diff"], terms["c_proj"], (cfg.lambda_var, cfg.lambda_diff, cfg.lambda_proj))
        mask, decision = filter_view(m, cfg, terms, num_valid)
        return CDWResult(mask, m, terms, num_valid, decision)
