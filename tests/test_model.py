"""The 3DGS model on CPU: device-agnostic rendering, frustum-box random init, DropGaussian, pseudo-view loss."""

from __future__ import annotations

import math

import pytest
import torch

from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.scene_box import SceneBox

from dualdiff3d_ns.model import DualDiff3DModelConfig


def make_model(**overrides):
    settings = dict(rasterizer_backend="torch", init="random", num_random=300, sh_degree=0, num_downscales=0)
    config = DualDiff3DModelConfig(**{**settings, **overrides})
    aabb = torch.tensor([[-1.0, -1.0, -3.0], [1.0, 1.0, -1.0]])
    return config.setup(scene_box=SceneBox(aabb=aabb), num_train_data=3, metadata={"init_aabb": aabb})


def make_camera(width: int = 32, height: int = 24) -> Cameras:
    c2w = torch.eye(4)[:3][None]  # OpenGL convention: looking down -z, the init box lies in front
    return Cameras(camera_to_worlds=c2w, fx=30.0, fy=30.0, cx=width / 2, cy=height / 2, width=width, height=height,
                   camera_type=CameraType.PERSPECTIVE)


def set_single_gaussian(model, opacity: float) -> None:
    """One isotropic Gaussian 2 units in front of the camera; everything else removed."""
    with torch.no_grad():
        params = {
            "means": torch.tensor([[0.0, 0.0, -2.0]]),
            "scales": torch.log(torch.full((1, 3), 0.2)),
            "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
            "features_dc": torch.full((1, 3), 3.0),  # sh_degree 0: sigmoid colours ~0.95
            "features_rest": torch.zeros(1, 0, 3),
            "opacities": torch.logit(torch.tensor([[opacity]])),
        }
        for name, value in params.items():
            model.gauss_params[name] = torch.nn.Parameter(value)


def test_random_init_lies_in_the_frustum_box():
    model = make_model()
    means = model.means.detach()
    assert means.shape == (300, 3)
    assert torch.all(means >= torch.tensor([-1.0, -1.0, -3.0])) and torch.all(means <= torch.tensor([1.0, 1.0, -1.0]))


def test_eval_render_gives_rgb_depth_alpha_and_is_deterministic():
    model = make_model()
    model.eval()
    out1 = model.get_outputs(make_camera())
    out2 = model.get_outputs(make_camera())
    assert out1["rgb"].shape == (24, 32, 3) and out1["depth"].shape == (24, 32, 1)
    assert out1["accumulation"].shape == (24, 32, 1)
    assert torch.equal(out1["rgb"], out2["rgb"]) and torch.equal(out1["depth"], out2["depth"])
    # Expected depth of covered pixels lies inside the init box's depth range (1..3 in front of the camera).
    covered = out1["accumulation"][..., 0] > 0.5
    assert covered.any()
    assert torch.all((out1["depth"][..., 0][covered] > 0.9) & (out1["depth"][..., 0][covered] < 3.1))


def test_drop_rate_zero_is_bit_identical_to_the_plain_model():
    plain, drop0 = make_model(), make_model(drop_rate_max=0.0)
    drop0.load_state_dict(plain.state_dict())
    for model in (plain, drop0):
        model.train()
        model.step = 5000
        model.optimizers = {}
    torch.manual_seed(0)
    a = plain.get_outputs(make_camera())["rgb"]
    torch.manual_seed(0)
    b = drop0.get_outputs(make_camera())["rgb"]
    assert torch.equal(a, b)


def test_drop_gaussian_keeps_the_expected_opacity():
    """E[alpha] of a single Gaussian's centre pixel = (1-r)·min(0.99, o/(1-r)) under DropGaussian's compensation."""
    model = make_model(drop_rate_max=0.2, drop_rate_ramp=1000, background_color="black")
    set_single_gaussian(model, opacity=0.5)
    model.train()
    model.optimizers = {}
    model.step = 500  # half-way up the ramp: r = 0.1
    assert model.drop_rate() == pytest.approx(0.1)
    torch.manual_seed(0)
    draws = 400
    with torch.no_grad():
        alphas = torch.stack([model.activated_opacities(model.gauss_params["opacities"])[0] for _ in range(draws)])
    kept = alphas[alphas > 0]
    assert torch.allclose(kept, torch.full_like(kept, 0.5 / 0.9))  # dropped -> 0, kept -> o/(1-r)
    assert alphas.mean().item() == pytest.approx(0.5, abs=3 * math.sqrt(0.9 * 0.1 / draws) * 0.5 / 0.9)
    # Through the renderer: the centre pixel's alpha is the compensated opacity or 0, on average the formula.
    centre = []
    for _ in range(120):
        out = model.get_outputs(make_camera(17, 17))
        centre.append(out["accumulation"][8, 8, 0].item())
    expected = 0.9 * min(0.99, 0.5 / 0.9)
    assert sum(centre) / len(centre) == pytest.approx(expected, abs=0.1)
    model.eval()
    assert model.drop_rate() == 0.0
    out_a, out_b = model.get_outputs(make_camera(17, 17)), model.get_outputs(make_camera(17, 17))
    assert torch.equal(out_a["rgb"], out_b["rgb"]) and out_a["accumulation"][8, 8, 0].item() == pytest.approx(0.5, abs=1e-4)


def test_pseudo_view_loss_is_confidence_weighted_l1():
    model = make_model(background_color="black")
    model.train()
    model.optimizers = {}
    outputs = model.get_outputs(make_camera())
    target = torch.rand(24, 32, 3)
    mask = torch.zeros(24, 32, 1)
    mask[:12] = 1.0  # only the top half is trusted
    loss = model.get_loss_dict(outputs, {"image": target, "confidence_mask": mask, "lpips_weight": 0.0})
    expected = (outputs["rgb"][:12] - target[:12]).abs().mean()
    assert loss["pseudo_l1"].item() == pytest.approx(expected.item(), rel=1e-5)
    # Pixels with M = 0 do not matter at all.
    target2 = target.clone()
    target2[12:] = 1.0 - target2[12:]
    loss2 = model.get_loss_dict(outputs, {"image": target2, "confidence_mask": mask, "lpips_weight": 0.0})
    assert loss2["pseudo_l1"].item() == pytest.approx(loss["pseudo_l1"].item())
    loss2["pseudo_l1"].backward()
    assert model.means.grad is not None and torch.isfinite(model.means.grad).all()


def test_pseudo_view_lpips_term(lpips_weights_dir):
    model = make_model(background_color="black")
    model.train()
    model.optimizers = {}
    outputs = model.get_outputs(make_camera(64, 64))
    batch = {"image": torch.rand(64, 64, 3), "confidence_mask": torch.ones(64, 64, 1), "lpips_weight": 0.5}
    loss = model.get_loss_dict(outputs, batch)
    assert loss["pseudo_lpips"].item() > 0
    sum(loss.values()).backward()
    assert torch.isfinite(model.means.grad).all()
    assert not any(k.startswith("_perceptual") or "lpips" in k for k in model.state_dict())  # never checkpointed


def test_resume_points_the_optimizers_at_the_loaded_gaussians():
    """ns-train --load-dir: splatfacto's load_state_dict replaces the Parameters after the optimizers exist."""
    from types import SimpleNamespace

    from nerfstudio.engine.callbacks import TrainingCallbackAttributes

    trained, resumed = make_model(), make_model(num_random=120)
    adam = {name: torch.optim.Adam([p], lr=1e-3) for name, p in resumed.gauss_params.items()}
    optimizers = SimpleNamespace(optimizers=adam, parameters={n: [p] for n, p in resumed.gauss_params.items()})
    attrs = TrainingCallbackAttributes(optimizers=optimizers, grad_scaler=None, pipeline=None, trainer=None)
    callbacks = resumed.get_training_callbacks(attrs)
    resumed.load_state_dict(trained.state_dict())
    assert adam["means"].param_groups[0]["params"][0] is not resumed.gauss_params["means"]
    for cb in callbacks:
        if cb.func.__name__ == "rebind_after_load":
            cb.run_callback_at_location(0, cb.where_to_run[0])
    for name, param in resumed.gauss_params.items():
        assert adam[name].param_groups[0]["params"][0] is param
        assert optimizers.parameters[name][0] is param
    assert resumed.means.shape == (300, 3)
