"""The TAEF2 layout of the refiner (issue 11): strict loading of the pretrained tiny autoencoder, identity at
initialisation through the zero skips and the skip-connected step, determinism, and the real released files."""

import numpy as np
import pytest
import torch

from dualdiff3d_ns.refiner import DualDiffConfig, build_refiner, load_refiner, save_refiner
from dualdiff3d_ns.refiner.config import TAEF2_VAE_CONFIG
from dualdiff3d_ns.refiner.tiny_autoencoder import (
    DECODER_FILE,
    ENCODER_FILE,
    TinyAutoencoderWeightsError,
    TinySkipAutoencoder,
)
from tests.conftest import seeded_generator as _gen
from tests.conftest import shared_path

pytestmark = pytest.mark.usefixtures("one_cpu_thread")


def _released_layout_files(folder, seed=0):
    """Random weights saved exactly as the released files are: plain nn.Sequential state dicts."""
    torch.manual_seed(seed)
    ae = TinySkipAutoencoder(TAEF2_VAE_CONFIG, lora_rank=0)
    torch.save(ae.encoder.layers.state_dict(), folder / ENCODER_FILE)
    torch.save(ae.decoder.layers.state_dict(), folder / DECODER_FILE)
    return ae


def test_released_layout_loads_strictly_into_encoder_and_decoder_base(tmp_path):
    source = _released_layout_files(tmp_path)
    ae = TinySkipAutoencoder(TAEF2_VAE_CONFIG).load_pretrained(tmp_path)  # with LoRA layers in the decoder
    assert torch.equal(ae.encoder.layers[14].weight, source.encoder.layers[14].weight)
    assert torch.equal(ae.decoder.layers[3].pool[1].weight, source.decoder.layers[3].pool[1].weight)  # GroupNorm
    assert torch.equal(ae.decoder.layers[19].base_layer.weight, source.decoder.layers[19].weight)
    assert ae.lora_targets and all(t.startswith("decoder.") for t in ae.lora_targets)


def test_swapped_truncated_and_foreign_files_name_the_problem(tmp_path):
    _released_layout_files(tmp_path)
    swapped = tmp_path / "swapped"
    swapped.mkdir()
    (swapped / ENCODER_FILE).write_bytes((tmp_path / DECODER_FILE).read_bytes())
    (swapped / DECODER_FILE).write_bytes((tmp_path / ENCODER_FILE).read_bytes())
    with pytest.raises(TinyAutoencoderWeightsError, match="looks like the decoder file"):
        TinySkipAutoencoder(TAEF2_VAE_CONFIG).load_pretrained(swapped)

    truncated = tmp_path / "truncated"
    truncated.mkdir()
    (truncated / ENCODER_FILE).write_bytes((tmp_path / ENCODER_FILE).read_bytes()[:1000])
    with pytest.raises(TinyAutoencoderWeightsError, match="not a readable PyTorch state dict"):
        TinySkipAutoencoder(TAEF2_VAE_CONFIG).load_pretrained(truncated)

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    torch.save({"0.weight": torch.zeros(64, 3, 3, 3)}, foreign / ENCODER_FILE)
    with pytest.raises(TinyAutoencoderWeightsError, match="missing key"):
        TinySkipAutoencoder(TAEF2_VAE_CONFIG).load_pretrained(foreign)

    with pytest.raises(TinyAutoencoderWeightsError, match="not found"):
        TinySkipAutoencoder(TAEF2_VAE_CONFIG).load_pretrained(tmp_path / "nowhere")


def _taef2_refiner(tmp_path, **overrides):
    _released_layout_files(tmp_path)
    config = DualDiffConfig(size="taef2", latent_skip=True, merge_lora=False, **overrides)
    refiner = build_refiner(config, device="cpu", seed=0)
    for unet in (refiner.structure_unet, refiner.appearance_unet):  # what the trainer does from scratch
        torch.nn.init.zeros_(unet.conv_out.weight)
        torch.nn.init.zeros_(unet.conv_out.bias)
    refiner.vae.load_pretrained(tmp_path)
    return refiner


def test_untrained_refiner_is_the_pretrained_autoencoder(tmp_path):
    """Zero skip convs, zero LoRA delta and zero UNet outputs through the skip-connected step: refine = decode(encode)."""
    refiner = _taef2_refiner(tmp_path, noise_strength=0.0)
    torch.manual_seed(1)
    views, refs = torch.rand(2, 3, 24, 40), torch.rand(2, 3, 24, 40)
    refined = refiner.refine(views, refs, num_samples=2, generator=_gen())
    with torch.no_grad():
        latents, _ = refiner.vae.encoder(views)
        plain = refiner.vae.decoder(latents, None).clamp(0, 1)  # TAESD's own reconstruction, no skips
    assert refined.shape == (2, 2, 3, 24, 40)
    torch.testing.assert_close(refined[:, 0], plain, atol=2e-5, rtol=0)
    torch.testing.assert_close(refined[:, 1], plain, atol=2e-5, rtol=0)


def test_image_residual_refiner_starts_as_the_identity_and_adds_what_the_step_changed(tmp_path):
    """image_residual: x + D(x0) − D(x_t). Untrained (zero UNet outputs) the refiner returns its input at any noise
    strength, not the autoencoder's reconstruction; trained, the change is the decoded step minus the decoded input."""
    from dualdiff3d_ns.refiner.train.forward import refine_for_training

    refiner = _taef2_refiner(tmp_path, noise_strength=0.5, image_residual=True)
    views, refs = torch.rand(2, 3, 24, 40, generator=_gen(1)), torch.rand(2, 3, 24, 40, generator=_gen(2))
    refined = refiner.refine(views, refs, num_samples=2, generator=_gen())
    torch.testing.assert_close(refined, views[:, None].expand_as(refined), atol=1e-6, rtol=0)
    torch.testing.assert_close(refine_for_training(refiner, views, refs, _gen()), views, atol=1e-6, rtol=0)

    refiner.config = refiner.config.replace(noise_strength=0.0)  # x_t = z: D(x_t) is the decoded input
    with torch.no_grad():  # a UNet that does something
        refiner.structure_unet.conv_out.weight.normal_(0, 0.05, generator=_gen(3))
    changed = refiner.refine(views, refs, num_samples=1, generator=_gen())[:, 0]
    plain = _taef2_refiner(tmp_path, noise_strength=0.0)
    plain.load_state_dict(refiner.state_dict())
    with torch.no_grad():
        stepped = plain.refine(views, refs, num_samples=1, generator=_gen())[:, 0] * 2 - 1  # D(x0), clamped
        posterior, skips = plain.vae.encode(views * 2 - 1)
        reconstructed = plain.vae.decode(posterior.mode(), skips)  # D(z)
    assert (changed - views).abs().max() > 1e-3
    expected = ((views * 2 - 1 + stepped - reconstructed).clamp(-1, 1) + 1) / 2
    inside = (stepped.abs() < 0.999).all(1, keepdim=True).expand_as(views)  # where D(x0) was not clamped
    torch.testing.assert_close(changed[inside], expected[inside], atol=1e-4, rtol=0)
    torch.testing.assert_close(refine_for_training(refiner, views, refs, _gen()), changed, atol=1e-5, rtol=0)


def test_taef2_refiner_is_deterministic_and_round_trips_through_our_checkpoint(tmp_path):
    refiner = _taef2_refiner(tmp_path)
    with torch.no_grad():  # make the skips and UNets do something
        for p in refiner.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=_gen(3)))
    views, refs = torch.rand(1, 3, 16, 16, generator=_gen(4)), torch.rand(1, 3, 16, 16, generator=_gen(5))
    a = refiner.refine(views, refs, num_samples=3, generator=_gen(7))
    b = refiner.refine(views, refs, num_samples=3, generator=_gen(7))
    assert torch.equal(a, b) and not torch.equal(a[0, 0], a[0, 1])  # the forward noise makes the K samples differ
    save_refiner(refiner, tmp_path / "ckpt")
    loaded = load_refiner(tmp_path / "ckpt", device="cpu", merge_lora=False)
    assert isinstance(loaded.vae, TinySkipAutoencoder) and loaded.config.latent_skip
    assert torch.equal(loaded.refine(views, refs, num_samples=3, generator=_gen(7)), a)


@pytest.mark.needs_shared
def test_released_taef2_files_reconstruct_llff_fern():
    """The real files (../shared/weights/taef2) load strictly and reconstruct a fern frame well above sparse-view
    renders (their README measures 25.4 dB on fern)."""
    from PIL import Image

    folder = shared_path("weights", "taef2")
    image = sorted(shared_path("data", "llff", "fern", "images_8").glob("*.png"))[0]
    x = torch.from_numpy(np.array(Image.open(image).convert("RGB"))).permute(2, 0, 1).float()[None] / 255
    x = x[..., :376, :504]
    ae = TinySkipAutoencoder(TAEF2_VAE_CONFIG).load_pretrained(folder).eval()
    with torch.no_grad():
        posterior, skips = ae.encode(x * 2 - 1)
        y = ((ae.decode(posterior.mode(), skips) + 1) / 2).clamp(0, 1)
    psnr = -10 * torch.log10(((y - x) ** 2).mean())
    assert psnr > 24.0


def test_training_augmentation_changes_render_target_and_reference_alike():
    """Flips and colour jitter (RefinerTrainConfig.flip / color_jitter, applied by trainer.augment) draw once per
    sample: the same flip, channel permutation and gains hit the render, its ground truth and its reference, so no
    pixel correspondence is lost."""
    from dualdiff3d_ns.refiner.train.trainer import augment

    image = torch.rand(3, 8, 10, generator=_gen(1))
    images = {"rendered": image, "target": image.clone(), "reference": image.clone()}
    seen = set()
    for seed in range(8):
        out = augment(images, _gen(seed), flip=True, color_jitter=0.2)
        assert torch.equal(out["rendered"], out["target"]) and torch.equal(out["rendered"], out["reference"])
        again = augment(images, _gen(seed), flip=True, color_jitter=0.2)
        assert torch.equal(again["rendered"], out["rendered"])  # a function of the sample's generator
        seen.add(bool(torch.allclose(out["rendered"].mean((1, 2)), image.mean((1, 2)))))
    assert False in seen  # the colours do change
    assert torch.equal(augment(images, _gen(0), flip=False, color_jitter=0.0)["rendered"], image)
