"""The rasterization() contract: backend dispatch, input errors, chunking, absgrad and gsplat's DefaultStrategy."""

import subprocess
import sys

import pytest
import torch
from gsplat.strategy import DefaultStrategy

from dualdiff3d_ns.rasterize import (
    RasterizeBackendError,
    RasterizeInputError,
    TorchRasterConfig,
    gsplat_available,
    rasterization,
    select_backend,
)


def scene(n, width, height, seed=0, dtype=torch.float32, scale=0.05):
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    z = 2 + 3 * torch.rand(n, generator=g)
    x = (torch.rand(n, generator=g) - 0.5) * 1.2 * width / f * z
    y = (torch.rand(n, generator=g) - 0.5) * 1.2 * height / f * z
    means = torch.stack([x, y, z], -1)
    quats = torch.randn(n, 4, generator=g)
    scales = scale * torch.exp(0.4 * torch.randn(n, 3, generator=g))
    opacities = 0.1 + 0.85 * torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    viewmats = torch.eye(4)[None]
    Ks = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])[None]
    return [t.to(dtype) for t in (means, quats, scales, opacities, colors, viewmats, Ks)]


def test_auto_backend_on_cpu_is_torch():
    means, quats, scales, opacities, colors, viewmats, Ks = scene(20, 16, 16)
    img, alpha, info = rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 16, 16)
    assert info["backend"] == "torch"
    assert img.shape == (1, 16, 16, 3) and alpha.shape == (1, 16, 16, 1)
    assert select_backend("auto", "cpu") == "torch"


def test_gsplat_backend_on_cpu_raises_a_clear_error():
    means, quats, scales, opacities, colors, viewmats, Ks = scene(5, 16, 16)
    with pytest.raises(RasterizeBackendError, match="CUDA tensors only.*backend='torch'"):
        rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 16, 16, backend="gsplat")
    with pytest.raises(RasterizeBackendError, match="backend must be"):
        rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 16, 16, backend="cuda")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only path")
def test_gsplat_available_is_cheap_and_silent_without_cuda():
    """On a CPU-only machine the check must not try gsplat's JIT build (no nvcc, no console output)."""
    code = (
        "import time, torch; t = time.perf_counter();"
        "from dualdiff3d_ns.rasterize import gsplat_available; ok = gsplat_available();"
        "import sys; print(ok, 'gsplat.cuda._backend' in sys.modules, time.perf_counter() - t)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    ok, imported_backend, seconds = out.stdout.split()  # one line: gsplat printed nothing
    assert ok == "False" and imported_backend == "False"
    assert float(seconds) < 30.0  # gsplat's JIT build takes minutes; the check's imports, a second on an idle core
    assert "gsplat" not in out.stderr and "nvcc" not in out.stderr
    assert gsplat_available() is False


def test_bad_inputs_name_the_field():
    means, quats, scales, opacities, colors, viewmats, Ks = scene(5, 16, 16)
    with pytest.raises(RasterizeInputError, match="`quats` must have shape"):
        rasterization(means, quats[:, :3], scales, opacities, colors, viewmats, Ks, 16, 16)
    with pytest.raises(RasterizeInputError, match="`colors`"):
        rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 16, 16, sh_degree=1)
    with pytest.raises(RasterizeInputError, match="render_mode"):
        rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 16, 16, render_mode="RGBD")
    with pytest.raises(RasterizeInputError, match="packed=True"):
        rasterization(means, quats, scales, opacities, colors, viewmats, Ks, 16, 16, packed=True)
    assert issubclass(RasterizeInputError, ValueError) and issubclass(RasterizeBackendError, ValueError)


def _render_with_grads(params, viewmats, Ks, W, H, cfg, absgrad=True):
    img, alpha, info = rasterization(*params, viewmats, Ks, W, H, backend="torch", absgrad=absgrad,
                                     torch_config=cfg, backgrounds=torch.full((1, 3), 0.3))
    info["means2d"].retain_grad()
    w = torch.rand(img.shape, generator=torch.Generator().manual_seed(1))
    ((img - w) ** 2).sum().backward()
    grads = [p.grad.clone() for p in params]
    for p in params:
        p.grad = None
    return img.detach(), alpha.detach(), grads, info


def test_chunked_and_checkpointed_equals_unchunked():
    """A tiny memory budget (many chunks, each recomputed in backward) changes neither the image nor any
    gradient, absgrad included."""
    W, H = 72, 56
    params = [t.requires_grad_() for t in scene(600, W, H, seed=2, scale=0.08)[:5]]
    viewmats, Ks = scene(1, W, H)[5:]
    big = _render_with_grads(params, viewmats, Ks, W, H, TorchRasterConfig(memory_budget_mb=4096))
    small = _render_with_grads(params, viewmats, Ks, W, H, TorchRasterConfig(memory_budget_mb=0.5))
    assert not big[3]["checkpointed"] and small[3]["checkpointed"]
    assert torch.allclose(big[0], small[0], atol=1e-6) and torch.allclose(big[1], small[1], atol=1e-6)
    for g_big, g_small in zip(big[2], small[2]):
        assert torch.allclose(g_big, g_small, rtol=1e-4, atol=1e-6)
    assert torch.allclose(big[3]["means2d"].grad, small[3]["means2d"].grad, rtol=1e-4, atol=1e-7)
    assert torch.allclose(big[3]["means2d"].absgrad, small[3]["means2d"].absgrad, rtol=1e-4, atol=1e-7)


def test_absgrad_is_sum_over_pixels_of_abs_per_pixel_gradient():
    """gsplat's AbsGS statistic, checked against one backward pass per pixel."""
    W, H = 10, 8
    params = [t.double().requires_grad_() for t in scene(6, W, H, seed=4, scale=0.15)[:5]]
    viewmats, Ks = [t.double() for t in scene(1, W, H)[5:]]
    img, alpha, info = rasterization(*params, viewmats, Ks, W, H, backend="torch", absgrad=True)
    target = torch.rand(img.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    per_pixel = ((img - target) ** 2).sum(-1)[0] + alpha[0, ..., 0]  # loss = sum of per-pixel terms
    means2d = info["means2d"]
    brute = torch.zeros_like(means2d)
    for y in range(H):
        for x in range(W):
            (g,) = torch.autograd.grad(per_pixel[y, x], means2d, retain_graph=True)
            brute += g.abs()
    means2d.retain_grad()
    per_pixel.sum().backward()
    assert brute.abs().sum() > 0
    assert torch.allclose(means2d.absgrad, brute, atol=1e-12)
    assert (means2d.absgrad >= means2d.grad.abs() - 1e-12).all()


@pytest.mark.parametrize("absgrad", [False, True])
def test_default_strategy_grows_and_prunes_with_the_torch_backend(absgrad):
    """gsplat's DefaultStrategy reads means2d.grad (or .absgrad), radii, width/height/n_cameras from our info
    and densifies: visible Gaussians with image-plane gradient are split, near-transparent ones pruned."""
    W, H, n = 32, 24, 40
    means, quats, scales, opacities, colors, viewmats, Ks = scene(n, W, H, seed=3, scale=0.05)
    logit = torch.logit(opacities)
    logit[:8] = -8.0  # sigmoid ~ 3e-4 < prune_opa
    means = means.clone()
    means[8:12, 2] = -3.0  # behind the camera: never visible, never grown
    params = torch.nn.ParameterDict({
        "means": torch.nn.Parameter(means), "scales": torch.nn.Parameter(torch.log(scales)),
        "quats": torch.nn.Parameter(quats), "opacities": torch.nn.Parameter(logit),
        "colors": torch.nn.Parameter(colors),
    })
    optimizers = {k: torch.optim.Adam([v], lr=1e-3) for k, v in params.items()}
    strategy = DefaultStrategy(refine_start_iter=0, refine_every=2, reset_every=10_000, grow_grad2d=1e-12,
                               prune_opa=0.005, absgrad=absgrad)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=1.0)
    target = torch.rand(1, H, W, 3, generator=torch.Generator().manual_seed(0))
    sizes = []
    for step in range(3):
        img, alpha, info = rasterization(
            params["means"], params["quats"], torch.exp(params["scales"]), torch.sigmoid(params["opacities"]),
            params["colors"], viewmats, Ks, W, H, backend="torch", absgrad=absgrad, packed=False,
        )
        strategy.step_pre_backward(params, optimizers, state, step, info)
        ((img - target) ** 2).mean().backward()
        if step == 0:
            visible = info["radii"][0] > 0
            assert not visible[8:12].any() and visible.sum() > 20
            grad_key = info["means2d"].absgrad if absgrad else info["means2d"].grad
            assert (grad_key[0][visible].norm(dim=-1) > 0).any()
        strategy.step_post_backward(params, optimizers, state, step, info, packed=False)
        if step == 0:  # accumulated statistics: exactly the visible Gaussians were counted
            assert torch.equal(state["count"] > 0, visible)
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        sizes.append(len(params["means"]))
    assert sizes[0] == n  # step 0, 1: no refinement yet (refine at step 2)
    assert sizes[2] > n - 8  # grew by more than it pruned
    assert (torch.sigmoid(params["opacities"]) >= 0.005).all()  # the 8 transparent ones are gone
    assert all(len(p) == sizes[2] for p in params.values())
    assert all(optimizers[k].state[optimizers[k].param_groups[0]["params"][0]]["exp_avg"].shape == params[k].shape
               for k in params)


def test_nothing_visible_renders_background_and_still_backpropagates():
    """All Gaussians behind the camera (or none at all, e.g. after pruning): background image, zero gradients."""
    means, quats, scales, opacities, colors, viewmats, Ks = scene(10, 16, 12)
    means = means * torch.tensor([1.0, 1.0, -1.0])
    for n in (10, 0):
        params = [t[:n].clone().requires_grad_() for t in (means, quats, scales, opacities, colors)]
        img, alpha, info = rasterization(*params, viewmats, Ks, 16, 12, backend="torch", absgrad=True,
                                         backgrounds=torch.tensor([[0.1, 0.2, 0.3]]))
        assert torch.allclose(img, torch.tensor([0.1, 0.2, 0.3]).expand(1, 12, 16, 3)) and alpha.abs().max() == 0
        (img.sum() + alpha.sum()).backward()
        assert all(p.grad is not None and p.grad.abs().sum() == 0 for p in params)
        assert info["means2d"].absgrad.shape == (1, n, 2)
