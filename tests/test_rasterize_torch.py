"""Numerics of the pure-torch 3DGS rasterizer: it renders and differentiates like gsplat 1.4.0's CUDA kernels."""

import math

import pytest
import torch

from dualdiff3d_ns.rasterize import TorchRasterConfig, rasterization
from dualdiff3d_ns.rasterize.torch_backend import ALPHA_MAX, ALPHA_MIN, T_MIN, spherical_harmonics


def random_scene(n, width, height, seed=0, dtype=torch.float64, scale=0.05, sh_degree=None, opacity=None):
    """Gaussians spread in front of one identity camera, so most land on screen."""
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    z = 2 + 3 * torch.rand(n, generator=g, dtype=dtype)
    x = (torch.rand(n, generator=g, dtype=dtype) - 0.5) * 1.2 * width / f * z
    y = (torch.rand(n, generator=g, dtype=dtype) - 0.5) * 1.2 * height / f * z
    means = torch.stack([x, y, z], -1)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = scale * torch.exp(0.4 * torch.randn(n, 3, generator=g, dtype=dtype))
    if opacity is None:
        opacities = 0.1 + 0.85 * torch.rand(n, generator=g, dtype=dtype)
    else:
        opacities = torch.full((n,), opacity, dtype=dtype)
    if sh_degree is None:
        colors = torch.rand(n, 3, generator=g, dtype=dtype)
    else:
        colors = 0.4 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype)
    viewmats = torch.eye(4, dtype=dtype)[None]
    Ks = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=dtype)[None]
    return means, quats, scales, opacities, colors, viewmats, Ks


def render(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kw):
    return rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backend="torch", **kw)


def sequential_reference(info, colors, width, height, tile_size=16, backgrounds=None):
    """gsplat's rasterize_to_pixels_fwd kernel transcribed literally: per tile, the Gaussians whose
    [mean - radius, mean + radius] box touches it, sorted by depth, composited one at a time per pixel."""
    radii, m2d, depths, conics, opac = info["radii"], info["means2d"], info["depths"], info["conics"], info["opacities"]
    C, N = radii.shape
    cols = colors.expand(C, N, -1) if colors.dim() == 2 else colors
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    r = radii.to(m2d.dtype)
    t0x = torch.floor(m2d[..., 0] / tile_size - r / tile_size).clamp(0, tw)
    t1x = torch.ceil(m2d[..., 0] / tile_size + r / tile_size).clamp(0, tw)
    t0y = torch.floor(m2d[..., 1] / tile_size - r / tile_size).clamp(0, th)
    t1y = torch.ceil(m2d[..., 1] / tile_size + r / tile_size).clamp(0, th)
    out_c = torch.zeros(C, height, width, cols.shape[-1], dtype=m2d.dtype)
    out_a = torch.zeros(C, height, width, 1, dtype=m2d.dtype)
    for c in range(C):
        for ty in range(th):
            for tx in range(tw):
                ys, xs = torch.meshgrid(
                    torch.arange(ty * tile_size, min(height, ty * tile_size + tile_size)),
                    torch.arange(tx * tile_size, min(width, tx * tile_size + tile_size)),
                    indexing="ij",
                )
                ys, xs = ys.reshape(-1), xs.reshape(-1)
                px, py = xs.to(m2d.dtype) + 0.5, ys.to(m2d.dtype) + 0.5
                sel = ((radii[c] > 0) & (t0x[c] <= tx) & (t1x[c] > tx) & (t0y[c] <= ty) & (t1y[c] > ty)).nonzero()[:, 0]
                sel = sel[torch.argsort(depths[c, sel], stable=True)]
                T = torch.ones_like(px)
                done = torch.zeros_like(px, dtype=torch.bool)
                acc = torch.zeros(px.shape[0], cols.shape[-1], dtype=m2d.dtype)
                for gi in sel.tolist():
                    dx, dy = m2d[c, gi, 0] - px, m2d[c, gi, 1] - py
                    a, b, cc = conics[c, gi]
                    sigma = 0.5 * (a * dx * dx + cc * dy * dy) + b * dx * dy
                    alpha = torch.clamp_max(opac[c, gi] * torch.exp(-sigma), ALPHA_MAX)
                    skip = (sigma < 0) | (alpha < ALPHA_MIN)
                    next_T = T * (1 - alpha)
                    done = done | ((~skip) & (next_T <= T_MIN))
                    use = (~skip) & (~done)
                    acc = acc + torch.where(use[:, None], (alpha * T)[:, None] * cols[c, gi][None], 0.0)
                    T = torch.where(use, next_T, T)
                if backgrounds is not None:
                    acc = acc + T[:, None] * backgrounds[c]
                out_c[c, ys, xs] = acc
                out_a[c, ys, xs, 0] = 1 - T
    return out_c, out_a


# ---------------------------------------------------------------------------------------------------------------


def test_single_gaussian_matches_closed_form():
    """Centre pixel = o * colour over background; a pixel at offset d = o exp(-0.5 d^T conic d), with the
    hand-computed EWA covariance (f/z)^2 R diag(s^2) R^T + 0.3 I."""
    dtype = torch.float64
    W, H, f, z = 40, 30, 50.0, 2.0
    cx, cy = 20.5, 15.5  # the mean projects onto the centre of pixel (20, 15)
    theta = math.radians(30)
    sx, sy, sz = 0.06, 0.03, 0.02
    o = 0.7
    col = torch.tensor([[0.9, 0.2, 0.4]], dtype=dtype)
    bg = torch.tensor([[0.1, 0.5, 0.3]], dtype=dtype)
    means = torch.tensor([[0.0, 0.0, z]], dtype=dtype)
    quats = torch.tensor([[math.cos(theta / 2), 0, 0, math.sin(theta / 2)]], dtype=dtype)  # rotation about z
    scales = torch.tensor([[sx, sy, sz]], dtype=dtype)
    Ks = torch.tensor([[[f, 0, cx], [0, f, cy], [0, 0, 1]]], dtype=dtype)
    img, alpha, info = render(means, quats, scales, torch.tensor([o], dtype=dtype), col, torch.eye(4, dtype=dtype)[None],
                              Ks, W, H, backgrounds=bg)

    c, s = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -s], [s, c]], dtype=dtype)
    cov2d = (f / z) ** 2 * rot @ torch.diag(torch.tensor([sx * sx, sy * sy], dtype=dtype)) @ rot.T
    cov2d = cov2d + 0.3 * torch.eye(2, dtype=dtype)
    conic = torch.linalg.inv(cov2d)
    assert torch.allclose(info["conics"][0, 0], torch.stack([conic[0, 0], conic[0, 1], conic[1, 1]]), atol=1e-12)
    assert torch.allclose(info["means2d"][0, 0], torch.tensor([cx, cy], dtype=dtype))
    lam_max = torch.linalg.eigvalsh(cov2d).max()
    assert info["radii"][0, 0].item() == math.ceil(3 * math.sqrt(lam_max))

    assert alpha[0, 15, 20, 0].item() == pytest.approx(o, abs=1e-12)
    assert torch.allclose(img[0, 15, 20], o * col[0] + (1 - o) * bg[0], atol=1e-12)
    d = torch.tensor([20.5 - 22.5, 15.5 - 14.5], dtype=dtype)  # mean - centre of pixel (22, 14)
    a_px = o * math.exp(-0.5 * float(d @ conic @ d))
    assert a_px > ALPHA_MIN
    assert alpha[0, 14, 22, 0].item() == pytest.approx(a_px, abs=1e-12)
    assert torch.allclose(img[0, 14, 22], a_px * col[0] + (1 - a_px) * bg[0], atol=1e-12)


@pytest.mark.parametrize("seed,scale,opacity", [(1, 0.3, 0.99), (2, 0.08, None)])
def test_blocks_composite_like_gsplats_per_pixel_loop(seed, scale, opacity):
    """Dense (clamped, early-stopped) and sparse scenes: the vectorised sub-block compositing equals gsplat's
    per-pixel front-to-back loop over its 16x16 tile lists, values and gradients."""
    W, H = 40, 28
    params = [p.requires_grad_() for p in random_scene(120, W, H, seed=seed, scale=scale, opacity=opacity)[:5]]
    viewmats, Ks = random_scene(1, W, H)[5:]
    bg = torch.tensor([[0.2, 0.3, 0.4]], dtype=torch.float64)
    img, alpha, info = render(*params, viewmats, Ks, W, H, backgrounds=bg)
    ref_img, ref_alpha = sequential_reference(info, params[4], W, H, backgrounds=bg)
    if opacity is not None:
        assert (ref_alpha > 0.998).float().mean() > 0.2  # the dense scene exercises the clamp and the early stop
    assert (img - ref_img).abs().max() < 1e-10
    assert (alpha - ref_alpha).abs().max() < 1e-10

    w = torch.rand(img.shape, generator=torch.Generator().manual_seed(3), dtype=img.dtype)
    grads = torch.autograd.grad((img * w).sum() + alpha.sum(), params, retain_graph=True)
    ref_grads = torch.autograd.grad((ref_img * w).sum() + ref_alpha.sum(), params)
    for g, rg in zip(grads, ref_grads):
        assert torch.allclose(g, rg, atol=1e-9, rtol=1e-7)


def test_gradcheck_float64():
    """Autograd gradients equal finite differences wrt means, quats, scales, opacities and colours (one 16x16
    tile, mid opacities: away from the tile, clamp and early-stop discontinuities)."""
    W, H = 14, 12
    means, quats, scales, opacities, colors, viewmats, Ks = random_scene(4, W, H, seed=5, scale=0.15)
    opacities = torch.tensor([0.45, 0.3, 0.5, 0.35], dtype=torch.float64)
    bg = torch.tensor([[0.3, 0.1, 0.2]], dtype=torch.float64)

    def fn(means, quats, scales, opacities, colors):
        img, alpha, _ = render(means, quats, scales, opacities, colors, viewmats, Ks, W, H, backgrounds=bg)
        return img, alpha

    inputs = [t.clone().requires_grad_() for t in (means, quats, scales, opacities, colors)]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_gradcheck_viewmats_and_sh():
    """Camera pose and SH coefficients (degree 2) are differentiable too."""
    W, H = 14, 12
    means, quats, scales, _, sh, viewmats, Ks = random_scene(3, W, H, seed=6, scale=0.15, sh_degree=2)
    opacities = torch.tensor([0.45, 0.3, 0.5], dtype=torch.float64)
    viewmats = viewmats.clone()
    viewmats[0, :3, 3] = torch.tensor([0.01, -0.02, 0.05], dtype=torch.float64)

    def fn(means, sh, viewmats):
        img, alpha, _ = render(means, quats, scales, opacities, sh, viewmats, Ks, W, H, sh_degree=2)
        return img, alpha

    inputs = [t.clone().requires_grad_() for t in (means, sh, viewmats)]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def _two_gaussians(z_red, z_green, opacity=0.8):
    dtype = torch.float64
    means = torch.tensor([[0.0, 0.0, z_red], [0.0, 0.0, z_green]], dtype=dtype)
    # scale with depth so both cover the same pixels
    scales = torch.tensor([[0.03 * z_red] * 3, [0.03 * z_green] * 3], dtype=dtype)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=dtype)
    colors = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]], dtype=dtype)
    Ks = torch.tensor([[[40.0, 0, 16.5], [0, 40.0, 16.5], [0, 0, 1]]], dtype=dtype)
    img, alpha, _ = render(means, quats, scales, torch.full((2,), opacity, dtype=dtype), colors,
                           torch.eye(4, dtype=dtype)[None], Ks, 33, 33)
    return img[0, 16, 16], alpha[0, 16, 16, 0]


def test_depth_ordering_nearer_gaussian_dominates():
    near_red, _ = _two_gaussians(2.0, 3.0)
    near_green, _ = _two_gaussians(3.0, 2.0)
    assert torch.allclose(near_red, torch.tensor([0.8, 0.2 * 0.8, 0.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(near_green, near_red[[1, 0, 2]], atol=1e-12)


def test_alpha_clamp_and_early_stop():
    """An opaque Gaussian reaches alpha 0.999 (gsplat 1.4.0's clamp); a second one behind it would bring T to
    1e-6 <= 1e-4, so it is not composited at all."""
    rgb, a = _two_gaussians(2.0, 3.0, opacity=1.0)
    assert a.item() == pytest.approx(ALPHA_MAX, abs=1e-12)
    assert torch.allclose(rgb, torch.tensor([ALPHA_MAX, 0.0, 0.0], dtype=torch.float64), atol=1e-12)


def test_faint_gaussians_below_one_over_255_are_skipped():
    dtype = torch.float64
    means = torch.tensor([[0.0, 0.0, 2.0]], dtype=dtype)
    args = (torch.tensor([[1.0, 0, 0, 0]], dtype=dtype), torch.full((1, 3), 0.06, dtype=dtype))
    Ks = torch.tensor([[[40.0, 0, 16.5], [0, 40.0, 16.5], [0, 0, 1]]], dtype=dtype)
    cam = (torch.eye(4, dtype=dtype)[None], Ks, 33, 33)
    col = torch.ones(1, 3, dtype=dtype)
    _, faint, _ = render(means, *args, torch.tensor([0.99 / 255], dtype=dtype), col, *cam)
    assert faint.abs().max().item() == 0.0
    _, visible, info = render(means, *args, torch.tensor([1.5 / 255], dtype=dtype), col, *cam)
    # exactly the pixels whose alpha o exp(-sigma) reaches 1/255 are lit, nothing fades out continuously
    lit = visible[0, ..., 0] > 0
    assert lit[16, 16] and 0 < lit.sum() < 33 * 33
    assert visible[0, ..., 0][lit].min().item() >= ALPHA_MIN


def test_depth_render_modes_give_the_gaussian_depth():
    dtype = torch.float64
    z = 2.5
    means = torch.tensor([[0.0, 0.0, z]], dtype=dtype)
    args = (torch.tensor([[1.0, 0, 0, 0]], dtype=dtype), torch.full((1, 3), 0.08, dtype=dtype),
            torch.tensor([0.995], dtype=dtype), torch.rand(1, 3, dtype=dtype))
    Ks = torch.tensor([[[40.0, 0, 16.0], [0, 40.0, 16.0], [0, 0, 1]]], dtype=dtype)
    cam = (torch.eye(4, dtype=dtype)[None], Ks, 32, 32)
    rgbed, alpha, _ = render(means, *args, *cam, render_mode="RGB+ED")
    assert rgbed.shape == (1, 32, 32, 4)
    assert rgbed[0, 16, 16, 3].item() == pytest.approx(z, rel=1e-9)
    lit = alpha[0, ..., 0] > 0
    assert torch.allclose(rgbed[0][lit][:, 3], torch.full_like(rgbed[0][lit][:, 3], z))  # expected depth: exactly z
    d, alpha_d, _ = render(means, *args, *cam, render_mode="D")
    assert d.shape == (1, 32, 32, 1)
    assert torch.allclose(d, alpha_d * z)  # accumulated depth sum(w z)
    ed, _, _ = render(means, *args, *cam, render_mode="ED")
    assert torch.allclose(ed[0][lit], torch.full_like(ed[0][lit], z))
    rgbd, _, _ = render(means, *args, *cam, render_mode="RGB+D", backgrounds=torch.ones(1, 3, dtype=dtype))
    assert torch.allclose(rgbd[..., 3:], d)  # the depth channel gets no background


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_colours_match_direct_evaluation(degree):
    """Rendering SH coefficients equals rendering clamp(SH(dir) + 0.5, 0) evaluated per Gaussian, and our SH
    basis equals gsplat's own torch reference."""
    from gsplat.cuda._torch_impl import _spherical_harmonics

    W, H = 24, 20
    means, quats, scales, opacities, sh, viewmats, Ks = random_scene(40, W, H, seed=degree, sh_degree=3)
    viewmats = viewmats.clone()
    viewmats[0, :3, 3] = torch.tensor([0.1, -0.05, 0.2], dtype=torch.float64)
    campos = torch.linalg.inv(viewmats[0])[:3, 3]
    dirs = means - campos
    ours = spherical_harmonics(degree, dirs, sh)
    assert torch.allclose(ours, _spherical_harmonics(degree, dirs, sh), atol=1e-12)
    if degree == 1:
        d = dirs / dirs.norm(dim=-1, keepdim=True)
        c0, c1 = 0.28209479177387814, 0.4886025119029199
        direct = c0 * sh[:, 0] + c1 * (-d[:, 1:2] * sh[:, 1] + d[:, 2:3] * sh[:, 2] - d[:, 0:1] * sh[:, 3])
        assert torch.allclose(ours, direct, atol=1e-12)
    img_sh, _, _ = render(means, quats, scales, opacities, sh, viewmats, Ks, W, H, sh_degree=degree)
    rgb = torch.clamp_min(ours + 0.5, 0.0)
    img_rgb, _, _ = render(means, quats, scales, opacities, rgb, viewmats, Ks, W, H)
    assert torch.allclose(img_sh, img_rgb, atol=1e-12)


def test_projection_matches_gsplat_torch_reference():
    """means2d, depths, conics, radii and antialiasing compensations equal gsplat's own torch projection,
    including Gaussians behind the camera and off screen (culled: radius 0)."""
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

    W, H = 48, 32
    means, quats, scales, opacities, colors, viewmats, Ks = random_scene(200, W, H, seed=9, scale=0.1)
    means = means.clone()
    means[:20, 2] = -means[:20, 2]  # behind the camera
    means[20:40, 0] += 20.0  # far off to the side
    means[40:60, 0] = 0.9 * means[40:60, 2]  # beyond gsplat's Jacobian clamp (x/z > 0.8125) but large enough
    scales = scales.clone()
    scales[40:60] *= 8.0  # ... to still reach the image
    _, _, info = render(means, quats, scales, opacities, colors, viewmats, Ks, W, H, rasterize_mode="antialiased")
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_preci=False, triu=False)
    radii, m2d, depths, conics, comp = _fully_fused_projection(means, covars, viewmats, Ks, W, H,
                                                              calc_compensations=True)
    assert torch.equal(info["radii"], radii)
    assert (radii[0, :40] == 0).all() and (radii[0, 40:] > 0).float().mean() > 0.8
    v = radii > 0
    assert torch.allclose(info["means2d"][v], m2d[v], atol=1e-10)
    assert torch.allclose(info["depths"][v], depths[v])
    assert torch.allclose(info["conics"][v], conics[v], atol=1e-10)
    # antialiased mode multiplies each opacity by sqrt(det(S) / det(S + eps2d I))
    assert torch.allclose(info["opacities"][v], (opacities[None] * comp)[v])
    assert (comp[v] < 1).all()


def test_multi_camera_batch_equals_single_renders():
    W, H = 24, 20
    means, quats, scales, opacities, colors, viewmats, Ks = random_scene(60, W, H, seed=11)
    vm2 = viewmats.clone()
    vm2[0, :3, 3] = torch.tensor([0.2, 0.1, 0.3], dtype=torch.float64)
    vms, Kss = torch.cat([viewmats, vm2]), Ks.expand(2, 3, 3)
    per_cam_colors = torch.stack([colors, colors.flip(-1)])  # [C, N, D] colours
    img, alpha, info = render(means, quats, scales, opacities, per_cam_colors, vms, Kss, W, H)
    assert img.shape == (2, H, W, 3) and info["radii"].shape == (2, 60) and info["n_cameras"] == 2
    for c, (vm, col) in enumerate([(viewmats, colors), (vm2, colors.flip(-1))]):
        one, one_alpha, _ = render(means, quats, scales, opacities, col, vm, Ks, W, H)
        assert torch.allclose(img[c], one[0], atol=1e-12)
        assert torch.allclose(alpha[c], one_alpha[0], atol=1e-12)


def test_float32_agrees_with_float64():
    W, H = 40, 28
    scene64 = random_scene(150, W, H, seed=12, scale=0.06)
    img64, alpha64, _ = render(*scene64, W, H)
    img32, alpha32, _ = render(*[t.float() for t in scene64], W, H)
    assert (img32.double() - img64).abs().max() < 1e-4
    assert (alpha32.double() - alpha64).abs().max() < 1e-4


def test_block_size_does_not_change_the_image():
    W, H = 40, 28
    scene = random_scene(150, W, H, seed=13, scale=0.08)
    base, base_a, _ = render(*scene, W, H, torch_config=TorchRasterConfig(block_size=16))
    for bs in (4, 8):
        img, a, _ = render(*scene, W, H, torch_config=TorchRasterConfig(block_size=bs))
        assert (img - base).abs().max() < 1e-10 and (a - base_a).abs().max() < 1e-10


def test_gradients_are_the_same_on_every_run_with_two_cpu_threads():
    """The backward sums each Gaussian's contributions in a fixed order however many threads run it: with
    advanced indexing (index_put_ with accumulate) two CPU threads summed them in a varying order, and identical
    2-thread trainings of the sample scene ended up to 1 dB apart. float32 and thousands of Gaussians on purpose:
    torch sums index_put_'s accumulation in parallel only for float32 and large gathers (float64 or a tiny scene
    would pass on the old code too)."""
    scene = [t.float() for t in random_scene(3000, 160, 120, seed=3, scale=0.08)]
    params = [t.clone().requires_grad_(True) for t in scene[:5]]
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        grads = []
        for _ in range(4):
            colors, alphas, _ = render(*params, *scene[5:], 160, 120)
            weights = torch.linspace(0.5, 1.5, colors.numel()).reshape(colors.shape)
            grads.append(torch.autograd.grad((colors * weights).sum() + alphas.sum(), params))
    finally:
        torch.set_num_threads(threads)
    assert all(bool(g.abs().sum() > 0) for g in grads[0])
    for other in grads[1:]:
        for a, b in zip(grads[0], other):
            assert torch.equal(a, b)
