"""CDW (paper §CDW): C_var, C_diff, C_proj and M equal hand-computed values; a view consistent with a known depth
plane reprojects with zero error, a shifted one does not; occluded / out-of-view projections do not count; the
pixel and image filters decide as configured."""

from __future__ import annotations

import math

import pytest
import torch

from dualdiff3d_ns.rro.cdw import (
    CONFIDENCE_TERMS,
    CDWConfig,
    ConfidenceWeighting,
    c_diff,
    c_proj,
    c_var,
    combine,
    filter_view,
    refine_variance,
    reprojection_error,
)
from dualdiff3d_ns.geometry import backproject, project, so3_exp

PLANE_Z = -5.0  # the scene: a textured plane z = -5 (world), seen by cameras near the origin looking along -z


def _texture(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Colour [3, ...] of the plane at world (x, y): linear, so bilinear resampling of its image is exact."""
    return torch.stack([0.5 + 0.05 * x, 0.5 + 0.05 * y, 0.5 + 0.02 * (x + y)])


def _intrinsics(f: float, w: int, h: int) -> torch.Tensor:
    return torch.tensor([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _render_plane(K: torch.Tensor, c2w: torch.Tensor, w: int, h: int):
    """Exact image [3, H, W] and z-depth [H, W] of the plane, at pixel centres (j + 0.5, i + 0.5)."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
    dirs_cam = torch.stack([(xs - K[0, 2]) / K[0, 0], -(ys - K[1, 2]) / K[1, 1], -torch.ones_like(xs)], dim=-1)
    dirs = dirs_cam @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    s = (PLANE_Z - origin[2]) / dirs[..., 2]  # ray parameter; the camera-space z of dirs_cam is -1, so s is z-depth
    points = origin + s[..., None] * dirs
    return _texture(points[..., 0], points[..., 1]), s


def _pose(rotvec, position) -> torch.Tensor:
    rot = so3_exp(torch.tensor(rotvec, dtype=torch.float64))
    return torch.cat([rot, torch.tensor(position, dtype=torch.float64)[:, None]], dim=1)


REF_W, REF_H = 80, 60
REF_K = _intrinsics(40.0, REF_W, REF_H)  # wide reference view: the novel views' footprints fall inside it
REF_C2W = _pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
NOVEL_W, NOVEL_H = 32, 24
NOVEL_K = _intrinsics(60.0, NOVEL_W, NOVEL_H)


def _reference():
    image, depth = _render_plane(REF_K, REF_C2W, REF_W, REF_H)
    return image[None], depth[None]


def test_refine_variance_and_c_var_match_hand_computation():
    # K = 3 refinements of a 1x2 image: pixel 0 sees 0.2 / 0.4 / 0.6 in every channel, pixel 1 is stable.
    samples = torch.zeros(3, 3, 1, 2, dtype=torch.float64)
    samples[:, :, 0, 0] = torch.tensor([0.2, 0.4, 0.6], dtype=torch.float64)[:, None]
    samples[:, :, 0, 1] = 0.7
    sigma2 = refine_variance(samples)
    # σ² = 1/K Σ_k ‖I_k − Ī‖²: per channel (0.04 + 0 + 0.04) / 3, summed over 3 channels = 0.08.
    assert torch.allclose(sigma2, torch.tensor([[0.08, 0.0]], dtype=torch.float64))
    assert torch.allclose(c_var(samples, alpha=10.0), torch.tensor([[math.exp(-0.8), 1.0]], dtype=torch.float64))
    batched = torch.stack([samples, samples * 0.5])  # [B, K, 3, H, W]
    assert torch.allclose(refine_variance(batched)[1], sigma2 * 0.25)


def test_c_diff_and_combine_match_hand_computation():
    refined = torch.tensor([0.5, 0.5, 0.5], dtype=torch.float64).reshape(3, 1, 1).repeat(1, 1, 2)
    low = refined.clone()
    low[:, 0, 1] = torch.tensor([0.4, 0.7, 0.5], dtype=torch.float64)  # L1 over RGB = 0.1 + 0.2 + 0 = 0.3
    cd = c_diff(refined, low, beta=2.0)
    assert torch.allclose(cd, torch.tensor([[1.0, math.exp(-0.6)]], dtype=torch.float64))
    terms = {"c_var": torch.tensor([0.5]), "c_diff": torch.tensor([0.2]), "c_proj": torch.tensor([0.9])}
    m = combine(terms, CDWConfig().weights)  # paper λ = 0.2 / 0.3 / 0.5
    assert torch.allclose(m, torch.tensor([0.2 * 0.5 + 0.3 * 0.2 + 0.5 * 0.9]))
    cp = c_proj(torch.tensor([0.3, 0.0]), torch.tensor([2, 0]), gamma=3.0, unprojected_confidence=0.25)
    assert torch.allclose(cp, torch.tensor([math.exp(-0.9), 0.25]))


def test_backproject_then_project_is_the_identity():
    c2w = _pose([0.1, -0.2, 0.05], [0.3, 0.1, 0.4])
    depth = 2.0 + torch.rand(NOVEL_H, NOVEL_W, dtype=torch.float64)
    x, y, z = project(backproject(depth, NOVEL_K, c2w), NOVEL_K, c2w)
    ys, xs = torch.meshgrid(torch.arange(NOVEL_H) + 0.5, torch.arange(NOVEL_W) + 0.5, indexing="ij")
    assert torch.allclose(x, xs.double(), atol=1e-9) and torch.allclose(y, ys.double(), atol=1e-9)
    assert torch.allclose(z, depth, atol=1e-9)


def test_view_consistent_with_a_depth_plane_reprojects_with_zero_error():
    ref_img, ref_depth = _reference()
    c2w = _pose([0.05, -0.08, 0.03], [0.4, -0.3, 0.5])  # translated and rotated novel camera
    novel, depth = _render_plane(NOVEL_K, c2w, NOVEL_W, NOVEL_H)
    e, n = reprojection_error(novel, depth, NOVEL_K, c2w, ref_img, REF_K[None], REF_C2W[None], ref_depth)
    assert torch.all(n == 1), "every novel pixel sees the plane inside the reference view"
    assert float(e.max()) < 1e-9
    assert torch.allclose(c_proj(e, n, gamma=3.0), torch.ones_like(e))


def test_shifted_image_has_the_hand_computed_reprojection_error():
    ref_img, ref_depth = _reference()
    c2w = _pose([0.0, 0.0, 0.0], [0.3, -0.2, 0.5])  # translation only: pixel x maps linearly to world x
    novel, depth = _render_plane(NOVEL_K, c2w, NOVEL_W, NOVEL_H)
    shift = 2
    shifted = torch.roll(novel, shifts=shift, dims=2)
    e, n = reprojection_error(shifted, depth, NOVEL_K, c2w, ref_img, REF_K[None], REF_C2W[None], ref_depth)
    # Shifting by k pixels moves world x by k·D/f; only the R (0.05·x) and B (0.02·x) channels depend on x.
    d = float(depth[0, 0])
    expected = (0.05 + 0.02) * shift * d / float(NOVEL_K[0, 0])
    inner = e[:, shift:]  # the first columns wrapped around in torch.roll
    assert torch.allclose(inner, torch.full_like(inner, expected), atol=1e-9)
    assert float(c_proj(e, n, gamma=3.0)[:, shift:].max()) < 1.0


def test_occluded_outside_and_behind_projections_are_not_valid():
    ref_img, ref_depth = _reference()
    c2w = _pose([0.0, 0.0, 0.0], [0.3, -0.2, 0.5])
    novel, depth = _render_plane(NOVEL_K, c2w, NOVEL_W, NOVEL_H)
    # Something at depth 2 covers the left half of the reference view: the plane (z = 5) is hidden there.
    occluded_depth = ref_depth.clone()
    occluded_depth[:, :, : REF_W // 2] = 2.0
    _, n = reprojection_error(novel, depth, NOVEL_K, c2w, ref_img, REF_K[None], REF_C2W[None], occluded_depth)
    x, _, _ = project(backproject(depth, NOVEL_K, c2w), REF_K, REF_C2W)
    assert torch.equal(n == 0, x < REF_W // 2)
    assert 0 < int((n == 0).sum()) < n.numel()
    # Two reference views, one of them facing away: N_u counts only the one that sees the point.
    away = _pose([0.0, math.pi, 0.0], [0.0, 0.0, 0.0])
    e2, n2 = reprojection_error(
        novel, depth, NOVEL_K, c2w, ref_img.repeat(2, 1, 1, 1), REF_K[None].repeat(2, 1, 1),
        torch.stack([REF_C2W, away]), None,
    )
    assert torch.all(n2 == 1) and float(e2.max()) < 1e-9
    # A reference view that does not overlap the novel view gives no valid projection.
    far = _pose([0.0, 0.0, 0.0], [50.0, 0.0, 0.0])
    _, n3 = reprojection_error(novel, depth, NOVEL_K, c2w, ref_img, REF_K[None], far[None], None)
    assert torch.all(n3 == 0)
    # Pixels without a surface (low accumulation) are not reprojected.
    valid = torch.zeros(NOVEL_H, NOVEL_W, dtype=torch.bool)
    valid[:, :5] = True
    _, n4 = reprojection_error(novel, depth, NOVEL_K, c2w, ref_img, REF_K[None], REF_C2W[None], ref_depth, valid=valid)
    assert torch.equal(n4 > 0, valid)


def test_filter_zeroes_low_confidence_pixels_and_rejects_weak_views():
    cfg = CDWConfig(pixel_threshold=0.5, min_mean_confidence=0.4, min_kept_fraction=0.25)
    m = torch.tensor([[0.9, 0.6], [0.45, 0.1]])
    mask, decision = filter_view(m, cfg)
    assert torch.equal(mask, torch.tensor([[0.9, 0.6], [0.0, 0.0]]))
    assert decision.accepted and decision.kept_fraction == 0.5 and abs(decision.mean_confidence - 0.5125) < 1e-6
    _, low_mean = filter_view(torch.full((4, 4), 0.3), CDWConfig(pixel_threshold=0.2))
    assert not low_mean.accepted and "mean M" in low_mean.reason
    few = torch.zeros(4, 4)
    few[0, 0] = 1.0
    _, few_kept = filter_view(few + 0.45, cfg)
    assert not few_kept.accepted and "kept pixels" in few_kept.reason
    _, nan_view = filter_view(torch.full((2, 2), float("nan")), cfg)
    assert not nan_view.accepted


def test_confidence_weighting_end_to_end_and_cdw_off():
    ref_img, ref_depth = _reference()
    c2w = _pose([0.02, 0.0, 0.0], [0.2, 0.0, 0.3])
    novel, depth = _render_plane(NOVEL_K, c2w, NOVEL_W, NOVEL_H)
    samples = novel[None].repeat(3, 1, 1, 1)
    samples[1, :, :, :8] += 0.3  # the refiner disagrees with itself in the left columns
    cfg = CDWConfig()
    result = ConfidenceWeighting(cfg)(samples, novel, depth, NOVEL_K, c2w, ref_img, REF_K[None], REF_C2W[None], ref_depth)
    refined = samples.mean(0)
    assert torch.allclose(result.terms["c_var"], c_var(samples, cfg.alpha))
    assert torch.allclose(result.terms["c_diff"], c_diff(refined, novel, cfg.beta))
    expected_m = 0.2 * result.terms["c_var"] + 0.3 * result.terms["c_diff"] + 0.5 * result.terms["c_proj"]
    assert torch.allclose(result.m, expected_m)
    assert float(result.m[:, 8:].min()) > 0.999  # consistent, stable pixels are fully trusted
    assert float(result.m[:, :8].max()) < float(result.m[:, 8:].min())
    assert result.decision.accepted and result.decision.projected_fraction == 1.0
    off = ConfidenceWeighting(CDWConfig(enabled=False))(samples, novel, depth, NOVEL_K, c2w, ref_img, REF_K[None],
                                                        REF_C2W[None], ref_depth)
    assert torch.equal(off.confidence_mask, torch.ones(NOVEL_H, NOVEL_W, dtype=off.confidence_mask.dtype))
    assert off.decision.accepted


def test_weights_are_the_papers_and_must_be_registered_non_negative_and_sum_to_one():
    assert CDWConfig().weights == {"c_var": 0.2, "c_diff": 0.3, "c_proj": 0.5}
    with pytest.raises(ValueError, match="rro.cdw.weights must be >= 0 and sum to 1"):
        CDWConfig(weights={"c_var": 0.5, "c_diff": 0.5, "c_proj": 0.5})
    with pytest.raises(ValueError, match="rro.cdw.weights must be >= 0 and sum to 1"):
        CDWConfig(weights={"c_var": -0.5, "c_diff": 1.0, "c_proj": 0.5})
    with pytest.raises(ValueError, match=r"rro.cdw.weights: unknown confidence term\(s\) \['c_typo'\]"):
        CDWConfig(weights={"c_typo": 1.0})
    preset = CDWConfig()
    preset.weights["c_var"] = 0.9  # a preset sets fields after construction: the weighting checks again
    with pytest.raises(ValueError, match="sum to 1"):
        ConfidenceWeighting(preset)


def test_a_registered_term_with_a_weight_enters_m_and_the_decision(monkeypatch):
    """Adding a term = one function + one weight: M, CDWResult.terms and the logged decision pick it up by name."""

    def brightness_confidence(x):  # trust bright pixels of the refined view (a made-up term)
        return x.refined.mean(dim=0).clamp(0, 1)

    monkeypatch.setitem(CONFIDENCE_TERMS, "c_bright", brightness_confidence)
    ref_img, ref_depth = _reference()
    c2w = _pose([0.02, 0.0, 0.0], [0.2, 0.0, 0.3])
    novel, depth = _render_plane(NOVEL_K, c2w, NOVEL_W, NOVEL_H)
    samples = novel[None].repeat(3, 1, 1, 1)
    weights = {"c_var": 0.2, "c_diff": 0.3, "c_proj": 0.3, "c_bright": 0.2}
    args = (samples, novel, depth, NOVEL_K, c2w, ref_img, REF_K[None], REF_C2W[None], ref_depth)
    result = ConfidenceWeighting(CDWConfig(weights=weights))(*args)
    paper = ConfidenceWeighting(CDWConfig())(*args)
    assert list(result.terms) == ["c_var", "c_diff", "c_proj", "c_bright"]
    assert torch.allclose(result.terms["c_bright"], novel.mean(dim=0))
    expected = sum(w * result.terms[name] for name, w in weights.items())
    assert torch.allclose(result.m, expected) and not torch.allclose(result.m, paper.m)
    record = result.decision.to_dict()
    assert record["mean_c_bright"] == pytest.approx(float(novel.mean()))
    assert {"mean_c_var", "mean_c_diff", "mean_c_proj"} <= record.keys() and "term_means" not in record
    # Weight 0 keeps a term computed and logged but out of M.
    zero = ConfidenceWeighting(CDWConfig(weights={**CDWConfig().weights, "c_bright": 0.0}))(*args)
    assert "mean_c_bright" in zero.decision.to_dict() and torch.equal(zero.m, paper.m)


def test_detail_and_reprojection_filters_refuse_blurrier_or_less_supported_views():
    from dualdiff3d_ns.rro.cdw import CDWConfig, detail_ratio, filter_view

    g = torch.Generator().manual_seed(0)
    sharp = torch.rand(3, 32, 32, generator=g)
    blurred = torch.nn.functional.avg_pool2d(sharp[None], 3, stride=1, padding=1, count_include_pad=False)[0]
    assert detail_ratio(blurred, sharp) < 0.5 < 1.0 < detail_ratio(sharp, blurred)
    m = torch.ones(32, 32)
    off = CDWConfig()  # both filters off by default (the paper): the ratios are only logged
    assert filter_view(m, off, detail=0.1, reprojection=5.0)[1].accepted
    strict = CDWConfig(min_detail_ratio=0.9, max_reprojection_ratio=1.0)
    decision = filter_view(m, strict, detail=0.5, reprojection=1.5)[1]
    assert not decision.accepted and "detail ratio" in decision.reason and "reprojection ratio" in decision.reason
    assert decision.to_dict()["reprojection_ratio"] == 1.5
    assert filter_view(m, strict, detail=1.2, reprojection=0.8)[1].accepted
    assert not filter_view(m, strict, detail=float("nan"), reprojection=0.8)[1].accepted  # NaN refuses
