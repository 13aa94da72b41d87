"""The RRO loop on the real 3DGS model (CPU, torch rasterizer) with the tiny refiner: a round renders, refines and
pools PSF views; real and pseudo-views mix at the configured ratio; three non-improving validations roll the scene
back bit-exactly and discard the round's views; a non-finite refiner or an OOM skips the round without touching
the scene or the pool."""

from __future__ import annotations

import math

import pytest
import torch
from gsplat.strategy.ops import duplicate

from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.engine.optimizers import Optimizers

from dualdiff3d_ns.method_configs import _optimizers
from dualdiff3d_ns.model import DualDiff3DModelConfig
from dualdiff3d_ns.paper import DIFIX_HUB_ID
from dualdiff3d_ns.rro.cdw import CONFIDENCE_TERMS, CDWConfig
from dualdiff3d_ns.rro.config import RROConfig, RROConfigError
from dualdiff3d_ns.rro.loop import RROLoop, ViewSet
from dualdiff3d_ns.rro.pool import PseudoViewPool
from dualdiff3d_ns.rro.psf import PSFConfig
from dualdiff3d_ns.rro.refiner_protocol import Refiner

W, H = 24, 16


def _model():
    aabb = torch.tensor([[-1.0, -1.0, -3.0], [1.0, 1.0, -1.0]])
    config = DualDiff3DModelConfig(rasterizer_backend="torch", init="random", num_random=200, sh_degree=0, num_downscales=0)
    return config.setup(scene_box=SceneBox(aabb=aabb), num_train_data=3, metadata={"init_aabb": aabb})


def _cameras(xs) -> Cameras:
    c2w = torch.eye(4)[:3][None].repeat(len(xs), 1, 1)
    c2w[:, 0, 3] = torch.tensor(xs)
    return Cameras(camera_to_worlds=c2w, fx=20.0, fy=20.0, cx=W / 2, cy=H / 2, width=W, height=H,
                   camera_type=CameraType.PERSPECTIVE)


def _views(model, xs, noise: float, seed: int) -> ViewSet:
    """Real views: the model's own renders plus noise (so PSNR is finite and any change of the scene lowers it)."""
    cams = _cameras(xs)
    gen = torch.Generator().manual_seed(seed)
    images = []
    model.eval()
    with torch.no_grad():
        for i in range(len(xs)):
            rgb = model.get_outputs(cams[i : i + 1])["rgb"]
            images.append(((rgb + noise * torch.randn(rgb.shape, generator=gen)).clamp(0, 1) * 255).round().to(torch.uint8))
    model.train()
    return ViewSet(cameras=cams, images=images, indices=list(range(len(xs))))


_REFINERS = {}


def _tiny_refiner(device):
    """A tiny random-weight refiner (built once per session: importing diffusers dominates)."""
    if str(device) not in _REFINERS:
        from dualdiff3d_ns.refiner import DualDiffConfig, build_refiner

        _REFINERS[str(device)] = build_refiner(DualDiffConfig(size="tiny", mode="dualdiff"), device=device)
    return _REFINERS[str(device)]


def _loop(model, cdw: bool = True, refiner_factory=_tiny_refiner, **overrides) -> RROLoop:
    cfg = RROConfig(refine_start=0, refine_every=40, refine_stop=80, validate_every=10, num_refine_samples=2,
                    psf=PSFConfig(num_candidates=2), cdw=CDWConfig(enabled=cdw), **overrides)
    train = _views(model, [-0.2, 0.0, 0.2], noise=0.02, seed=0)
    val = _views(model, [-0.1, 0.1], noise=0.02, seed=1)
    loop = RROLoop(cfg, PseudoViewPool(), train, val, "held-out", refiner_factory)
    loop.set_schedule(None)
    return loop


def _params(model):
    return {k: v.detach().clone() for k, v in model.gauss_params.items()}


def test_a_round_renders_refines_and_pools_psf_views():
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    loop = _loop(model, cdw=False)
    before = _params(model)
    loop.before_iteration(0, model, optimizers)
    assert loop.rounds_done == [0] and len(loop.pool) == 2 and loop.pseudo_active
    assert all(torch.equal(before[k], v.detach()) for k, v in model.gauss_params.items())  # rendering never trains
    assert model.training  # the eval-mode renders put the model back in training mode
    view = loop.pool.get(0)
    assert view["image"].shape == (H, W, 3) and torch.equal(view["confidence_mask"], torch.ones(H, W, 1))
    decisions = loop.decisions
    assert len(decisions) == 2 and all(d["accepted"] and d["round"] == 0 for d in decisions)
    assert {d["reference"] for d in decisions} <= {0, 1, 2}
    assert loop.history[0]["accepted"] == 2 and loop.history[0]["status"] == "ok"
    assert loop.history[0]["kept_pixels"] == 2 * H * W and loop.history[0]["zeroed_pixels"] == 0  # M = 1
    # With CDW on, the tiny random-weight refiner's output disagrees with the real views: every view is weighed
    # and the decision recorded; its terms are in [0, 1].
    loop_on = _loop(model, cdw=True)
    loop_on.before_iteration(0, model, optimizers)
    for d in loop_on.decisions:
        assert 0.0 <= d["mean_c_var"] <= 1.0 and 0.0 <= d["mean_c_proj"] <= 1.0 and d["projected_fraction"] > 0.5


def test_pseudo_views_mix_with_real_views_at_the_configured_ratio():
    model = _model()
    loop = _loop(model, cdw=False, real_view_ratio=0.6)
    for i in range(4):
        loop.pool.add(torch.eye(4)[:3], torch.tensor([20.0, 20.0, W / 2, H / 2]), torch.rand(H, W, 3), torch.ones(H, W), 0)
    assert loop.pseudo_view_index(3) is None  # not in use before a round activates the pool
    loop.pseudo_active = True
    picks = [loop.pseudo_view_index(s) for s in range(400)]
    for block in range(0, 400, 5):  # every block of 5 iterations: exactly 3 real views, 2 pseudo-views
        assert sum(p is None for p in picks[block : block + 5]) == 3
    served = [p for p in picks if p is not None]
    assert sorted(set(served)) == [0, 1, 2, 3] and all(served.count(i) == 40 for i in range(4))
    assert any(picks[s] is not None for s in range(0, 400, 10)), "pseudo-views must not alias with periodic steps"
    assert picks == [loop.pseudo_view_index(s) for s in range(400)]  # a function of the step: resumable


def test_three_non_improving_validations_roll_back_exactly_and_discard_the_round():
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    loop = _loop(model, cdw=False)
    loop.before_iteration(0, model, optimizers)  # baseline validation + round 0 (cache, refine, pool)
    cached = _params(model)
    assert len(loop.pool) == 2 and loop.monitor.watching
    # The round "trains" badly: gsplat densifies (new Parameters) and the scene drifts away from the real views.
    grow = torch.zeros(len(model.gauss_params["means"]), dtype=torch.bool)
    grow[:50] = True
    duplicate(model.gauss_params, optimizers.optimizers, model.strategy_state, grow)
    with torch.no_grad():
        model.gauss_params["features_dc"].add_(1.5)
    for step in (10, 20):
        loop.before_iteration(step, model, optimizers)
        assert loop.rollbacks == 0
    loop.before_iteration(30, model, optimizers)
    assert loop.rollbacks == 1 and len(loop.pool) == 0 and not loop.pseudo_active
    assert loop.pseudo_view_index(31) is None  # real views only until the next round
    for name, value in cached.items():
        assert torch.equal(model.gauss_params[name].detach(), value)
        assert optimizers.optimizers[name].param_groups[0]["params"][0] is model.gauss_params[name]
    assert loop.history[0]["rolled_back_at"] == 30
    loop.before_iteration(40, model, optimizers)  # the next round starts from the restored scene
    assert loop.rounds_done == [0, 1] and len(loop.pool) == 2 and loop.pseudo_active


class _EchoRefiner:
    """A fake refiner through the protocol: returns the render K times, records what the loop passed."""

    def __init__(self):
        self.calls = []

    def refine(self, rendered, refs, num_samples, generator=None):
        self.calls.append((tuple(rendered.shape), tuple(refs.shape), num_samples, generator))
        return rendered[:, None].repeat(1, num_samples, 1, 1, 1)


def test_a_fake_refiner_drives_a_round_through_the_protocol():
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    fake = _EchoRefiner()
    assert isinstance(fake, Refiner)
    loop = _loop(model, cdw=True, refiner_factory=lambda device: fake)
    loop.before_iteration(0, model, optimizers)
    # Both candidates have the training views' size: one batch of refine_batch_size (4) >= 2 views, K = 2.
    assert [c[:3] for c in fake.calls] == [((2, 3, H, W), (2, 3, H, W), 2)]
    assert isinstance(fake.calls[0][3], torch.Generator)
    # An unchanged, self-consistent refinement: C_var = C_diff = 1 everywhere, only C_proj can lower M.
    for d in loop.decisions:
        assert d["mean_c_var"] == 1.0 and d["mean_c_diff"] == 1.0 and 0.0 <= d["mean_c_proj"] <= 1.0
        assert abs(d["mean_confidence"] - (0.5 + 0.5 * d["mean_c_proj"])) < 1e-5


def test_a_registered_confidence_term_reaches_the_decision_log_and_summary(monkeypatch):
    monkeypatch.setitem(CONFIDENCE_TERMS, "c_half", lambda x: torch.full_like(x.refined[0], 0.5))
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    loop = _loop(model, cdw=True, refiner_factory=lambda device: _EchoRefiner())
    loop.config.cdw.weights = {"c_var": 0.2, "c_diff": 0.3, "c_proj": 0.3, "c_half": 0.2}
    loop.before_iteration(0, model, optimizers)
    for d in loop.decisions:
        assert d["mean_c_half"] == 0.5
        assert abs(d["mean_confidence"] - (0.2 + 0.3 + 0.3 * d["mean_c_proj"] + 0.1)) < 1e-5
    assert loop.summary()["cdw_weights"]["c_half"] == 0.2


def test_a_factory_that_returns_no_refiner_is_refused_naming_the_protocol():
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    loop = _loop(model, cdw=False, refiner_factory=lambda device: object())
    with pytest.raises(TypeError, match="refine"):
        loop.before_iteration(0, model, optimizers)


class _NonFiniteRefiner:
    """Fault injection: the refiner returns NaN."""

    def refine(self, rendered, refs, num_samples=3, generator=None):
        return torch.full((rendered.shape[0], num_samples, *rendered.shape[1:]), float("nan"))


class _OutOfMemoryRefiner:
    """Fault injection: the refiner runs out of CUDA memory."""

    def refine(self, rendered, refs, num_samples=3, generator=None):
        raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")


@pytest.mark.parametrize("refiner", [_NonFiniteRefiner, _OutOfMemoryRefiner])
def test_a_faulty_refiner_skips_the_round_and_leaves_scene_and_pool_intact(refiner):
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    assert isinstance(refiner(), Refiner)
    loop = _loop(model, cdw=False, refiner_factory=lambda device: refiner())
    loop.pool.add(torch.eye(4)[:3], torch.tensor([20.0, 20.0, W / 2, H / 2]), torch.rand(H, W, 3), torch.ones(H, W), -1)
    pool_before = loop.pool.state_dict()
    params_before = _params(model)
    with pytest.warns(UserWarning, match="skipped"):
        loop.before_iteration(0, model, optimizers)
    assert loop.history[0]["status"].startswith("skipped") and loop.history[0]["accepted"] == 0
    assert len(loop.pool) == 1 and torch.equal(loop.pool.state_dict()["images"][0], pool_before["images"][0])
    assert all(torch.equal(params_before[k], v.detach()) for k, v in model.gauss_params.items())
    assert model.training and not loop.monitor.watching  # nothing new to validate against
    # The trainer writes a checkpoint of this iteration before the next one (and clears the request).
    assert loop.checkpoint_request.startswith("round 1 at step 0 skipped (")
    loop.before_iteration(10, model, optimizers)  # training goes on


def test_loop_state_round_trips_through_a_weights_only_checkpoint(tmp_path):
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    loop = _loop(model, cdw=False)
    loop.before_iteration(0, model, optimizers)
    loop.before_iteration(10, model, optimizers)
    torch.save({"loop": loop.state_dict(), "pool": loop.pool.state_dict()}, tmp_path / "rro.ckpt")
    state = torch.load(tmp_path / "rro.ckpt", weights_only=True)
    other = _loop(model, cdw=False)
    other.pool.load_state_dict(state["pool"])
    other.load_state_dict(state["loop"])
    assert other.state_dict()["history"] == loop.state_dict()["history"]
    assert other.rounds_done == [0] and other.pseudo_active and other.monitor.state_dict() == loop.monitor.state_dict()
    assert [other.pseudo_view_index(s) for s in range(50)] == [loop.pseudo_view_index(s) for s in range(50)]
    assert state["loop"]["refiner"] == {"weights": DIFIX_HUB_ID, "mode": "dualdiff"}  # referenced, never stored
    assert not math.isnan(other.baseline_psnr)


# ---------------------------------------------------------------------------------------------- the final guard
class _NoiseRefiner:
    """A refiner that returns uniform noise: every accepted pseudo-view teaches the scene garbage."""

    def refine(self, rendered, refs, num_samples, generator=None):
        return torch.rand((rendered.shape[0], num_samples, *rendered.shape[1:]), generator=generator)


def _train(loop, model, optimizers, steps):
    """A minimal training loop: the loop's callback, then one L1 step on a real view or on the pool's pseudo-view."""
    from dualdiff3d_ns.geometry import make_cameras

    model.optimizers = optimizers.optimizers  # what splatfacto's step callback sets (its strategy hooks read it)
    for step in steps:
        model.step = step
        loop.before_iteration(step, model, optimizers)
        index = loop.pseudo_view_index(step)
        if index is None:
            i = step % len(loop.train_views)
            camera = loop.train_views.cameras[i : i + 1]
            target = loop.train_views.images[i].float() / 255
        else:
            view = loop.pool.get(index)
            camera = make_cameras(view["camera_to_world"][None], view["intrinsics"][None], torch.tensor([[W, H]]))
            target = view["image"].float() / 255
        loss = (model.get_outputs(camera)["rgb"] - target).abs().mean()
        optimizers.zero_grad_all()
        loss.backward()
        optimizers.optimizer_step_all()


def test_final_guard_keeps_the_plain_scene_when_a_noise_refiner_made_it_worse():
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    # Rollback effectively off (patience larger than the validations), every noise view accepted (CDW off), pseudo-
    # views only: the scene drifts towards the noise; only the final guard stands between it and the result.
    loop = _loop(model, cdw=False, refiner_factory=lambda device: _NoiseRefiner(), rollback_patience=100,
                 real_view_ratio=0.2)
    loop.before_iteration(0, model, optimizers)
    plain = _params(model)
    plain_psnr = loop.baseline_psnr
    assert loop.best_psnr == plain_psnr and loop.best.rollback_state is loop.cache.rollback_state
    _train(loop, model, optimizers, range(1, 80))
    assert loop.rollbacks == 0 and loop.validation_psnr(model) < plain_psnr - 0.5  # the noise did its damage
    guard = loop.finish(80, model, optimizers)
    assert guard["kept"] == "best" and guard["best_score"] >= plain_psnr > guard["final_score"]
    # Exactly a validated scene of the run (here the plain phase's end), and the optimizers follow it.
    assert loop.validation_psnr(model) == pytest.approx(guard["best_score"], abs=1e-5)
    if guard["best_step"] == 0:
        assert all(torch.equal(plain[k], v.detach()) for k, v in model.gauss_params.items())
    for name in plain:
        assert optimizers.optimizers[name].param_groups[0]["params"][0] is model.gauss_params[name]
    assert loop.summary()["final_guard"] == guard


def test_final_guard_keeps_a_final_scene_that_validates_better():
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    loop = _loop(model, cdw=False, refiner_factory=lambda device: _EchoRefiner())
    with torch.no_grad():
        model.gauss_params["features_dc"].add_(0.5)  # a poor plain scene ...
    loop.before_iteration(0, model, optimizers)
    with torch.no_grad():
        model.gauss_params["features_dc"].sub_(0.5)  # ... that the rounds repaired
    final = _params(model)
    guard = loop.finish(80, model, optimizers)
    assert guard["kept"] == "final" and guard["final_score"] > guard["best_score"]
    assert all(torch.equal(final[k], v.detach()) for k, v in model.gauss_params.items())


def test_final_guard_off_or_without_rounds_does_nothing_and_survives_a_checkpoint(tmp_path):
    model = _model()
    optimizers = Optimizers(_optimizers(100), model.get_param_groups())
    assert _loop(model, final_guard=False).finish(80, model, optimizers) is None
    loop = _loop(model, cdw=False, refiner_factory=lambda device: _EchoRefiner())
    # Built now, before the scene changes: _loop's views are renders of the model as it is when the loop is made.
    other = _loop(model, cdw=False, refiner_factory=lambda device: _EchoRefiner())
    assert loop.finish(0, model, optimizers) is None  # no round ran: nothing validated to compare with
    loop.before_iteration(0, model, optimizers)
    with torch.no_grad():
        model.gauss_params["features_dc"].add_(1.0)
    loop.before_iteration(10, model, optimizers)  # a worse validation: not the best
    torch.save(loop.state_dict(), tmp_path / "loop.ckpt")
    other.load_state_dict(torch.load(tmp_path / "loop.ckpt", weights_only=True))
    assert other.best_psnr == loop.best_psnr and other.finish(20, model, optimizers)["kept"] == "best"


def test_the_plain_twin_wins_unless_the_rro_result_scores_higher_gains_psnr_and_keeps_lpips():
    """The plain twin's rule asks for each number as well as the combined score: a PSNR loss bought with LPIPS (a
    higher score) keeps the twin, so does a PSNR gain under 0.1 dB (what two validation views cannot resolve), and so
    does an LPIPS loss of more than 0.01 bought with PSNR."""
    prefers = _loop(_model()).prefers_plain_twin  # rro.final_guard_min_psnr_gain_db 0.1, max_lpips_loss 0.01
    score = lambda psnr, lpips: {"psnr": psnr, "lpips": lpips, "score": psnr - 10 * lpips}  # noqa: E731
    twin = score(17.555, 0.3613)
    assert prefers(score(17.320, 0.3133), twin)  # -0.235 dB, LPIPS -0.048: score +0.25, yet the twin wins
    assert prefers(score(17.605, 0.3133), twin)  # +0.05 dB and a better LPIPS: within the noise, the twin wins
    assert not prefers(score(17.680, 0.3133), twin)  # +0.125 dB and a better LPIPS: the RRO result
    assert prefers(score(17.900, 0.3750), twin)  # +0.35 dB but LPIPS +0.014
    assert not prefers(score(17.700, 0.3680), twin)  # +0.145 dB, LPIPS +0.007 within its bound, score higher
    assert prefers(score(17.555, 0.3613), twin)  # a tie keeps the twin (the RRO result must be better)
    assert prefers(score(17.660, 0.3720), twin)  # +0.105 dB, LPIPS +0.0107 over its bound
    # LPIPS not measured (views under LPIPS_MIN_SIZE): the score is PSNR, and the PSNR gain decides.
    nan = float("nan")
    assert not prefers({"psnr": 22.15, "lpips": nan, "score": 22.15}, {"psnr": 22.0, "lpips": nan, "score": 22.0})
    assert prefers({"psnr": 22.05, "lpips": nan, "score": 22.05}, {"psnr": 22.0, "lpips": nan, "score": 22.0})
    # A negative margin is the PSNR loss allowed: -0.1 lets -0.075 dB through when LPIPS pays for it.
    lenient = _loop(_model(), final_guard_min_psnr_gain_db=-0.1)
    assert not lenient.prefers_plain_twin(score(17.480, 0.3133), twin)
    assert lenient.prefers_plain_twin(score(17.480, 0.3613), twin)  # within the margin but a lower score
    assert lenient.prefers_plain_twin({"psnr": 21.95, "lpips": nan, "score": 21.95},
                                      {"psnr": 22.0, "lpips": nan, "score": 22.0})  # no LPIPS to pay for a loss
    assert prefers({"psnr": nan, "lpips": 0.3, "score": nan}, twin)  # a NaN keeps the twin
    assert lenient.twin_rule().endswith("PSNR at most 0.1 dB lower and LPIPS at most 0.01 higher")
    assert "PSNR at least 0.1 dB higher" in _loop(_model()).twin_rule()
    with pytest.raises(RROConfigError, match="final_guard_max_lpips_loss"):
        RROConfig(final_guard_max_lpips_loss=-0.01)
    for bad in (float("nan"), -math.inf, True):
        with pytest.raises(RROConfigError, match="final_guard_min_psnr_gain_db"):
            RROConfig(final_guard_min_psnr_gain_db=bad)
