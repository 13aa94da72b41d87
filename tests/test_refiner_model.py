"""DualDiff refiner behaviour (paper §DualDiff) on the tiny same-layout model, CPU, fp32."""

import pytest
import torch
from diffusers import AutoencoderKL

from dualdiff3d_ns.refiner import DualDiffConfig, RefinerInputError, build_refiner
from dualdiff3d_ns.refiner.testing import tiny_refiner
from dualdiff3d_ns.refiner.vae import SkipAutoencoder, init_kwargs
from tests.conftest import seeded_generator as _gen


pytestmark = pytest.mark.usefixtures("one_cpu_thread")


@pytest.fixture(scope="module")
def refiner():
    return tiny_refiner(seed=0)


@pytest.fixture(scope="module")
def views():
    torch.manual_seed(0)
    return torch.rand(2, 3, 19, 27), torch.rand(2, 3, 19, 27)


def test_refine_returns_k_samples_per_view_in_unit_range_at_the_input_size(refiner, views):
    rendered, refs = views  # 19 x 27: not multiples of 8, padded then cropped back
    out = refiner.refine(rendered, refs, num_samples=3, generator=_gen())
    assert out.shape == (2, 3, 3, 19, 27) and out.dtype == torch.float32
    assert out.min() >= 0 and out.max() <= 1


def test_refine_is_deterministic_under_a_seed_and_its_k_samples_differ(refiner, views):
    rendered, refs = views
    a = refiner.refine(rendered, refs, num_samples=3, generator=_gen(7))
    b = refiner.refine(rendered, refs, num_samples=3, generator=_gen(7))
    c = refiner.refine(rendered, refs, num_samples=3, generator=_gen(8))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert (a.var(dim=1) > 0).float().mean() > 0.5  # CDW's per-pixel variance over the K samples is informative


def test_k_samples_of_a_view_run_as_one_batch(refiner, views):
    rendered, refs = views
    batches: dict[str, list[int]] = {"encoder": [], "structure_unet": [], "appearance_unet": [], "decoder": []}
    hooks = [getattr(refiner, name).register_forward_pre_hook(
        lambda m, args, name=name: batches[name].append(args[0].shape[0]))
        for name in ("structure_unet", "appearance_unet")]
    hooks += [getattr(refiner.vae, name).register_forward_pre_hook(
        lambda m, args, name=name: batches[name].append(args[0].shape[0])) for name in ("encoder", "decoder")]
    refiner.refine(rendered, refs, num_samples=3, generator=_gen())
    for h in hooks:
        h.remove()
    # refs and views encoded once each; one appearance pass per reference; one structure pass and one decode
    # for all B x K samples.
    assert batches == {"encoder": [2, 2], "appearance_unet": [2], "structure_unet": [6], "decoder": [6]}


def test_reference_changes_dualdiff_output_but_not_difix_without_reference(refiner, views):
    rendered, refs = views
    other = torch.rand_like(refs)
    dual = [refiner.refine(rendered, r, num_samples=2, generator=_gen(1)) for r in (refs, other)]
    difix = [refiner.refine(rendered, r, num_samples=2, generator=_gen(1), mode="difix") for r in (refs, other)]
    assert (dual[0] - dual[1]).abs().max() > 1e-3
    assert torch.equal(difix[0], difix[1])


def test_difix_reference_mixing_reads_the_reference():
    refiner = tiny_refiner(seed=1, mode="difix", difix_reference=True)
    assert refiner.appearance_unet is None  # Difix-mode builds the single branch only
    rendered, refs = torch.rand(1, 3, 16, 16), torch.rand(2, 3, 16, 16)
    a, b = (refiner.refine(rendered, r[None], num_samples=2, generator=_gen(2)) for r in refs)
    assert (a - b).abs().max() > 1e-3
    with pytest.raises(RefinerInputError, match="reference"):
        refiner.refine(rendered, None)


def test_cached_appearance_features_give_the_same_refinement(refiner, views):
    rendered, refs = views
    direct = refiner.refine(rendered, refs, num_samples=2, generator=_gen(3))
    cached = refiner.refine(rendered, num_samples=2, generator=_gen(3), appearance=refiner.cache_appearance(refs))
    torch.testing.assert_close(direct, cached, atol=0, rtol=0)
    # One reference shared by every view (batch 1, broadcast) == the same reference repeated per view.
    shared = refiner.refine(rendered, refs[:1], num_samples=2, generator=_gen(3))
    repeated = refiner.refine(rendered, refs[:1].expand(2, -1, -1, -1), num_samples=2, generator=_gen(3))
    torch.testing.assert_close(shared, repeated, atol=1e-5, rtol=1e-4)  # batch 1 vs 2 kernels


def test_zero_initialised_skips_leave_the_decoder_output_unchanged():
    torch.manual_seed(0)
    config = DualDiffConfig(size="tiny")
    ours = SkipAutoencoder(config.vae_layout, skip_init=0.0).eval()
    stock = AutoencoderKL(**init_kwargs(AutoencoderKL, config.vae_layout)).eval()
    stock_state = {k.replace(".base_layer.", "."): v for k, v in ours.state_dict().items()
                   if "lora_" not in k and "skip_conv" not in k}
    stock.load_state_dict(stock_state, strict=True)
    images = torch.rand(2, 3, 24, 32) * 2 - 1
    with torch.no_grad():
        posterior, skips = ours.encode(images)
        z = posterior.mode()
        expected = stock.decode(z).sample
        with_skips = ours.decode(z, skips)
        torch.testing.assert_close(posterior.mode(), stock.encode(images).latent_dist.mode(), atol=0, rtol=0)
        torch.testing.assert_close(with_skips, expected, atol=1e-6, rtol=1e-6)
        ours.decoder.skip_conv_1.base_layer.weight.normal_()  # a trained skip changes the output: it is wired
        assert (ours.decode(z, skips) - expected).abs().max() > 1e-3


def test_x0_is_the_scheduler_step_at_the_fixed_timestep(refiner):
    sched = refiner.scheduler
    z, eps = torch.randn(1, 4, 4, 4), torch.randn(1, 4, 4, 4)
    abar = sched.alphas_cumprod[199]
    assert abs(float(abar) - 0.7552) < 1e-3  # difix_facts.md §1: abar_199 ~ 0.7552
    x0 = sched.step(eps, refiner.config.timestep, z).pred_original_sample
    torch.testing.assert_close(x0, (z - (1 - abar).sqrt() * eps) / abar.sqrt())


def test_noise_strength_interpolates_between_difix_and_the_forward_process():
    base = tiny_refiner(seed=0, perturb=False)
    z = torch.randn(2, 4, 4, 4)
    difix = build_refiner(base.config.replace(noise_strength=0.0), device="cpu")
    assert torch.equal(difix.add_noise(z, _gen(4)), z)  # Difix: the clean latent is x_t
    full = build_refiner(base.config.replace(noise_strength=1.0), device="cpu")
    noise = torch.randn(z.shape, generator=_gen(4))
    expected = full.scheduler.add_noise(z, noise, torch.tensor([199]))
    torch.testing.assert_close(full.add_noise(z, _gen(4)), expected)


def test_process_size_refines_at_a_fixed_size_and_returns_the_input_size():
    refiner = tiny_refiner(seed=0, process_size=[16, 24])
    out = refiner.refine(torch.rand(1, 3, 21, 30), torch.rand(1, 3, 10, 10), num_samples=1, generator=_gen())
    assert out.shape == (1, 1, 3, 21, 30)


def test_bad_inputs_raise_one_clear_error(refiner):
    good = torch.rand(1, 3, 16, 16)
    with pytest.raises(RefinerInputError, match=r"rendered must be a float tensor \[B, 3, H, W\]"):
        refiner.refine(torch.rand(3, 16, 16), good)
    with pytest.raises(RefinerInputError, match="refs batch must be 1 or 2"):
        refiner.refine(torch.rand(2, 3, 16, 16), torch.rand(3, 3, 16, 16))
    with pytest.raises(RefinerInputError, match="needs reference views"):
        refiner.refine(good, None)
    with pytest.raises(RefinerInputError, match="mode must be"):
        refiner.refine(good, good, mode="other")
