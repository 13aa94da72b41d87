"""Confidence-Driven Weighting (CDW, paper §CDW) and the filtering half of PSF: the confidence_mask M of a refined view.

Per pixel u of a novel view refined K times:

    C_var(u)  = exp(-α · σ²(u))          σ²: variance of the K refinements (summed over RGB)
    C_diff(u) = exp(-β · d(u))           d = ‖I_refine(u) - I_low(u)‖₁ (over RGB)
    C_proj(u) = exp(-γ · e_proj(u))      e_proj = mean over valid reprojections into training views j of
                                          ‖I_refine(u) - I_ref^j(π_j(u, D_novel(u)))‖₁
    M(u) = Σ_term λ_term·C_term = 0.2·C_var + 0.3·C_diff + 0.5·C_proj (paper)

A term is data: a function of one view's `ConfidenceInputs` registered under a name in `CONFIDENCE_TERMS` (with
`@confidence_term(name)`) and a weight under that name in `CDWConfig.weights`; M, the decision log, tensorboard and
the summaries pick the terms up by name. Adding a term = one function + one entry in the weights.

Filtering: pixels with M < τ_pix get weight 0; a view whose mean M or kept-pixel fraction is too low is rejected.
Everything here is a pure function of tensors; images are [3, H, W] (or batched [B, 3, H, W]) in [0, 1], cameras
are pinhole K [3, 3] and nerfstudio/OpenGL camera_to_world [3, 4], depth is the rendered z-depth along the
camera's viewing axis (what gsplat's "ED" render mode returns), and pixel (row i, column j) has its centre at
image coordinates (j + 0.5, i + 0.5), as in nerfstudio's ray generation and gsplat's rasterizer.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor

from dualdiff3d_ns.paper import CONFIDENCE_WEIGHTS
from dualdiff3d_ns.rro.errors import RROConfigError
from dualdiff3d_ns.geometry import backproject, project


@dataclass
class CDWConfig:
    """Confidence-Driven Weighting: the terms of M and their weights, their sensitivities and the pixel / image filters.

    α, β, γ are not given by the paper. Each is set so that confidence falls to 1/e at a deviation that is clearly
    an artefact rather than noise: a per-channel standard deviation of 0.1 (≈25/255) across the K refinements
    (α = 1/(3·0.1²)), a mean per-channel change of 0.2 between refined and rendered view (β = 1/(3·0.2); the
    refiner is meant to change artefacts, so this is the loosest), a mean per-channel reprojection error of 0.1
    (γ = 1/(3·0.1)). The factor 3 is there because σ² and the L1 norms are summed over RGB.
    """

    enabled: bool = True
    """False: the ablation "w/o CDW" — M ≡ 1 and no pixel or image is filtered."""
    weights: Dict[str, float] = field(default_factory=lambda: dict(PAPER_WEIGHTS))
    """λ of M = Σ λ_term·C_term, by term name in CONFIDENCE_TERMS; each >= 0, summing to 1 (paper: c_var 0.2 =
    refine variance, c_diff 0.3 = pixel discrepancy, c_proj 0.5 = reprojection). M is summed in this order."""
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
    min_detail_ratio: float = 0.0
    """Image-level filtering: a view whose I_refine has less fine detail than the render it refines (mean |Laplacian|
    of the luminance, `detail_ratio`, below this ratio) is rejected. A refiner is there to restore detail; a view
    blurrier than the render pulls the scene towards blur, which is what LPIPS measures. 0 = off (the paper)."""
    max_reprojection_ratio: float = float("inf")
    """Image-level filtering: a view whose I_refine agrees less with the training views it reprojects into than the
    render it refines did (`reprojection_ratio` = mean e_proj of I_refine over that of I_low, on pixels with a valid
    projection, above this) is rejected: the real views do not support the change. inf = off (the paper); the
    ratio is logged for every view either way."""
    max_projection_views: int = 4
    """Reproject into at most this many training views, the closest in pose (0 = all training views)."""

    def __post_init__(self) -> None:
        self.check_weights()
        for name in ("alpha", "beta", "gamma", "occlusion_tolerance", "min_detail_ratio", "max_reprojection_ratio"):
            if getattr(self, name) < 0:
                raise RROConfigError(f"rro.cdw.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("pixel_threshold", "min_mean_confidence", "min_kept_fraction", "unprojected_confidence"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise RROConfigError(f"rro.cdw.{name} must be in [0, 1], got {getattr(self, name)}")

    def check_weights(self) -> None:
        """Every weight names a registered term, is >= 0, and they sum to 1. Also run by ConfidenceWeighting, as
        presets set weights after construction."""
        unknown = sorted(set(self.weights) - set(CONFIDENCE_TERMS))
        if unknown:
            raise RROConfigError(f"rro.cdw.weights: unknown confidence term(s) {unknown}; registered: "
                             f"{sorted(CONFIDENCE_TERMS)} (add one with @confidence_term in dualdiff3d_ns/rro/cdw.py)")
        values = list(self.weights.values())
        if not values or min(values) < 0 or abs(sum(values) - 1.0) > 1e-6:
            raise RROConfigError(f"rro.cdw.weights must be >= 0 and sum to 1 (paper: {PAPER_WEIGHTS}), got {self.weights}")


PAPER_WEIGHTS: Dict[str, float] = CONFIDENCE_WEIGHTS
"""λ1, λ2, λ3 of the paper's M, the default of CDWConfig.weights."""


# --------------------------------------------------------------------------- the paper's three confidence terms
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


# --------------------------------------------------------------------------- terms as data
@dataclass
class ConfidenceInputs:
    """Everything a confidence term may look at, for one refined novel view (shapes as in ConfidenceWeighting)."""

    samples: Tensor
    """The K refinements [K, 3, H, W]."""
    refined: Tensor
    """I_refine [3, H, W]: the mean of the K samples."""
    low: Tensor
    """I_low [3, H, W]: the render that was refined."""
    depth: Tensor
    """D_novel [H, W]: rendered z-depth of the novel camera."""
    K: Tensor
    """Pinhole intrinsics [3, 3] of the novel camera."""
    camera_to_world: Tensor
    """[3, 4] pose of the novel camera."""
    ref_images: Union[Tensor, Sequence[Tensor]]
    """I_ref^j [J, 3, H', W'] (or a list): the training views to reproject into."""
    ref_Ks: Tensor
    """[J, 3, 3] their intrinsics."""
    ref_camera_to_worlds: Tensor
    """[J, 3, 4] their poses."""
    ref_depths: Optional[Union[Tensor, Sequence[Tensor]]]
    """[J, H', W'] (or a list) their rendered depths: the occlusion test; None skips it."""
    valid: Optional[Tensor]
    """[H, W] bool, novel pixels with a surface to reproject (rendered opacity >= min_accumulation); None = all."""
    config: CDWConfig
    _reprojection: Optional[Tuple[Tensor, Tensor]] = field(default=None, repr=False)

    def reprojection(self) -> Tuple[Tensor, Tensor]:
        """(e_proj [H, W], N_u [H, W]) of `reprojection_error`, computed once per view."""
        if self._reprojection is None:
            self._reprojection = reprojection_error(
                self.refined, self.depth, self.K, self.camera_to_world, self.ref_images, self.ref_Ks,
                self.ref_camera_to_worlds, ref_depths=self.ref_depths,
                occlusion_tolerance=self.config.occlusion_tolerance, valid=self.valid,
            )
        return self._reprojection


ConfidenceTerm = Callable[[ConfidenceInputs], Tensor]
"""A confidence term: one view's inputs -> per-pixel confidence [H, W] in [0, 1]."""

CONFIDENCE_TERMS: Dict[str, ConfidenceTerm] = {}
"""Every confidence term M can weigh, by the name CDWConfig.weights, the decision log and tensorboard use."""


def confidence_term(name: str) -> Callable[[ConfidenceTerm], ConfidenceTerm]:
    """Register a function as the confidence term `name` (give it a weight in CDWConfig.weights to use it)."""

    def register(fn: ConfidenceTerm) -> ConfidenceTerm:
        if name in CONFIDENCE_TERMS and CONFIDENCE_TERMS[name] is not fn:
            raise ValueError(f"confidence term {name!r} is already registered ({CONFIDENCE_TERMS[name].__name__})")
        CONFIDENCE_TERMS[name] = fn
        return fn

    return register


@confidence_term("c_var")
def refine_variance_confidence(x: ConfidenceInputs) -> Tensor:
    """C_var = exp(-α·σ²): the K refinements agree."""
    return c_var(x.samples, x.config.alpha)


@confidence_term("c_diff")
def pixel_discrepancy_confidence(x: ConfidenceInputs) -> Tensor:
    """C_diff = exp(-β·‖I_refine − I_low‖₁): the refiner changed the render little."""
    return c_diff(x.refined, x.low, x.config.beta)


@confidence_term("c_proj")
def reprojection_confidence(x: ConfidenceInputs) -> Tensor:
    """C_proj = exp(-γ·e_proj): the training views that see the point agree with the refined colour."""
    e_proj, num_valid = x.reprojection()
    return c_proj(e_proj, num_valid, x.config.gamma, x.config.unprojected_confidence)


def combine(terms: Dict[str, Tensor], weights: Dict[str, float]) -> Tensor:
    """The composite confidence M = Σ λ_term·C_term, summed in the order of `weights`."""
    m: Optional[Tensor] = None
    for name, weight in weights.items():
        m = weight * terms[name] if m is None else m + weight * terms[name]
    return m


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
    term_means: Dict[str, float] = field(default_factory=dict)
    """Mean of each confidence term over the image, by term name."""
    detail_ratio: float = float("nan")
    """Fine detail of I_refine over that of I_low (`detail_ratio`; < 1: the refined view is blurrier)."""
    reprojection_ratio: float = float("nan")
    """Mean reprojection error of I_refine over that of I_low (> 1: the refiner moved the view away from the
    training views)."""

    def to_dict(self) -> Dict[str, Any]:
        """Flat record for rro_log.jsonl: the fields, then mean_<term> per confidence term (mean_c_var, ...)."""
        record = asdict(self)
        means = record.pop("term_means")
        record.update({f"mean_{name}": value for name, value in means.items()})
        return record


_LAPLACIAN = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]])


def fine_detail(image: Tensor) -> Tensor:
    """|Laplacian| of the luminance of an image [3, H, W] -> [H, W] (zero at the border): how much fine detail it has."""
    luma = (0.299 * image[0] + 0.587 * image[1] + 0.114 * image[2])[None, None]
    lap = F.conv2d(luma, _LAPLACIAN.to(image.device, image.dtype)[None, None], padding=1)[0, 0].abs()
    lap[0, :], lap[-1, :], lap[:, 0], lap[:, -1] = 0.0, 0.0, 0.0, 0.0
    return lap


def detail_ratio(refined: Tensor, low: Tensor, valid: Optional[Tensor] = None) -> float:
    """Fine detail of I_refine over that of I_low (mean |Laplacian| over `valid` pixels): < 1 = blurrier."""
    a, b = fine_detail(refined), fine_detail(low)
    if valid is not None and bool(valid.any()):
        a, b = a[valid], b[valid]
    return float(a.mean() / b.mean().clamp_min(1e-8))


def filter_view(
    m: Tensor, config: CDWConfig, terms: Optional[Dict[str, Tensor]] = None, num_valid: Optional[Tensor] = None,
    detail: float = float("nan"), reprojection: float = float("nan"),
) -> Tuple[Tensor, CDWDecision]:
    """Pixel- and image-level filtering of M [H, W]: (confidence_mask with weight 0 below τ_pix, decision);
    `detail`: the view's detail_ratio (checked against min_detail_ratio when that is on)."""
    keep = m >= config.pixel_threshold
    mask = torch.where(keep, m, torch.zeros_like(m))
    mean_m = float(m.mean())
    kept = float(keep.float().mean())
    projected = float((num_valid > 0).float().mean()) if num_valid is not None else 1.0
    reasons = []
    if config.min_detail_ratio > 0 and not detail >= config.min_detail_ratio:
        reasons.append(f"detail ratio {detail:.2f} < {config.min_detail_ratio}")
    if math.isfinite(config.max_reprojection_ratio) and not reprojection <= config.max_reprojection_ratio:
        reasons.append(f"reprojection ratio {reprojection:.2f} > {config.max_reprojection_ratio}")
    if not mean_m >= config.min_mean_confidence:  # written so that NaN rejects
        reasons.append(f"mean M {mean_m:.3f} < {config.min_mean_confidence}")
    if not kept >= config.min_kept_fraction:
        reasons.append(f"kept pixels {kept:.3f} < {config.min_kept_fraction}")
    decision = CDWDecision(
        accepted=not reasons,
        reason="; ".join(reasons) if reasons else "accepted",
        mean_confidence=mean_m,
        kept_fraction=kept,
        projected_fraction=projected,
        term_means={name: float(term.mean()) for name, term in (terms or {}).items()},
        detail_ratio=detail,
        reprojection_ratio=reprojection,
    )
    return mask, decision


@dataclass
class CDWResult:
    """confidence_mask (filtered M, [H, W]), the raw M, its terms by name and the accept/reject decision."""

    confidence_mask: Tensor
    m: Tensor
    terms: Dict[str, Tensor]
    num_valid: Tensor
    decision: CDWDecision


class ConfidenceWeighting:
    """CDW for one refined novel view: the weighted terms, M, and the PSF filter. With CDW off, M ≡ 1."""

    def __init__(self, config: CDWConfig):
        config.check_weights()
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
            decision = CDWDecision(True, "accepted (CDW off: M = 1)", 1.0, 1.0, float("nan"),
                                   term_means={name: 1.0 for name in cfg.weights},
                                   detail_ratio=detail_ratio(refined, low))
            return CDWResult(ones, ones, {}, torch.zeros(h, w, dtype=torch.long, device=refined.device), decision)
        inputs = ConfidenceInputs(
            samples, refined, low, depth, K, camera_to_world, ref_images, ref_Ks, ref_camera_to_worlds, ref_depths,
            valid=accumulation >= cfg.min_accumulation if accumulation is not None else None, config=cfg,
        )
        e_refined, num_valid = inputs.reprojection()  # N_u: the projected fraction of every decision
        terms = {name: CONFIDENCE_TERMS[name](inputs) for name in cfg.weights}
        m = combine(terms, cfg.weights)
        e_low, _ = reprojection_error(low, depth, K, camera_to_world, ref_images, ref_Ks, ref_camera_to_worlds,
                                      ref_depths=ref_depths, occlusion_tolerance=cfg.occlusion_tolerance,
                                      valid=inputs.valid)
        projected = num_valid > 0
        ratio = (float(e_refined[projected].mean() / e_low[projected].mean().clamp_min(1e-8))
                 if bool(projected.any()) else float("nan"))
        mask, decision = filter_view(m, cfg, terms, num_valid, detail_ratio(refined, low, inputs.valid), ratio)
        return CDWResult(mask, m, terms, num_valid, decision)
