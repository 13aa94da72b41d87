"""Training the refiner (paper §Implementation Details): a few Adam steps on the tiny model lower the loss, a
checkpoint resumes at the same step with the same weights, and the training forward is the refiner's own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dualdiff3d_ns.refiner import load_refiner
from dualdiff3d_ns.refiner.testing import tiny_refiner
from dualdiff3d_ns.refiner.train import (
    RefinerLossConfig,
    RefinerTrainConfig,
    RefinerTrainer,
    TrainConfigError,
    refine_for_training,
    trainable_parameters,
)
from dualdiff3d_ns.refiner.train.trainer import checkpoint_folder, find_latest_checkpoint, main
from dualdiff3d_ns.refiner.train.triplets import write_manifest, write_triplets_file

torch.set_num_threads(1)
SIZE = 32


def _scene_images(n: int, seed: int) -> torch.Tensor:
    """Smooth colour patterns [n, 3, S, S] (stand-ins for ground-truth views)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(n, 3, 4, 4, generator=g)
    return F.interpolate(coarse, size=(SIZE, SIZE), mode="bicubic", align_corners=False).clamp(0, 1)


def _u8(x: torch.Tensor) -> np.ndarray:
    return (x.permute(0, 2, 3, 1).clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()


@pytest.fixture()
def triplet_dir(tmp_path) -> Path:
    """Two scenes of triplets: degraded = ground truth + noise and blur, reference = a shifted ground truth."""
    entries = []
    for k, scene in enumerate(("a", "b")):
        target = _scene_images(6, seed=k)
        g = torch.Generator().manual_seed(10 + k)
        rendered = F.avg_pool2d(target, 3, 1, 1) + 0.15 * torch.randn(target.shape, generator=g)
        reference = torch.roll(target, shifts=2, dims=-1)
        m = len(target)
        arrays = {
            "rendered": _u8(rendered), "target": _u8(target), "reference": _u8(reference),
            "camera_to_worlds": np.tile(np.eye(4)[:3], (m, 1, 1)).astype(np.float32),
            "intrinsics": np.tile([40.0, 40.0, 16.0, 16.0], (m, 1)).astype(np.float32),
            "reference_camera_to_worlds": np.tile(np.eye(4)[:3], (m, 1, 1)).astype(np.float32),
            "view_indices": np.arange(m), "reference_indices": np.zeros(m, dtype=np.int64),
        }
        splits = ["eval" if scene == "b" else "train"] * m
        entries.append(write_triplets_file(tmp_path, scene, 3, arrays, splits, [0]))
    write_manifest(tmp_path, entries, ["b"], iterations=0)
    return tmp_path


def _training_images(trainer: RefinerTrainer) -> "dict[str, torch.Tensor]":
    """The first batch of the trainer's training triplets, stacked (each image is one crop in size: all of it)."""
    items = [trainer.dataset[i] for i in range(trainer.config.batch_size)]
    return {key: torch.stack([item[key] for item in items]) for key in ("rendered", "target", "reference")}


def _config(triplet_dir: Path, out: Path, **changes) -> RefinerTrainConfig:
    settings = dict(triplets=triplet_dir, output_dir=out, size="tiny", lr=1e-3, batch_size=4, crop_size=SIZE,
                    train_vae_base=True, steps_per_image=0, steps_per_log=1, steps_per_save=1000,
                    loss=RefinerLossConfig(lambda_lpips=0.0, lambda_gram=0.0))
    settings.update(changes)
    return RefinerTrainConfig(**settings)


def test_the_training_forward_is_the_refiners_own_one_step_refinement():
    refiner = tiny_refiner(perturb=True)
    g = torch.Generator().manual_seed(0)
    rendered, refs = torch.rand(2, 3, SIZE, SIZE, generator=g), torch.rand(2, 3, SIZE, SIZE, generator=g)
    trained = refine_for_training(refiner, rendered, refs, torch.Generator().manual_seed(1))
    inference = refiner.refine(rendered, refs, num_samples=1, generator=torch.Generator().manual_seed(1))[:, 0]
    torch.testing.assert_close(trained, inference, atol=1e-5, rtol=1e-5)
    # ... but with gradients reaching both branches (SAA) and the decoder LoRA / skips.
    params = trainable_parameters(refiner, train_vae_base=False)
    for p in params.values():
        p.requires_grad_(True)
    refine_for_training(refiner, rendered, refs, torch.Generator().manual_seed(1)).mean().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in params.items() if n.startswith("appearance_unet."))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in params.items() if "lora_B" in n)
    assert not any(n.startswith("vae.encoder.") for n in params)  # the shared encoder stays frozen


def test_a_few_steps_on_the_tiny_model_lower_the_loss(triplet_dir, tmp_path, lpips_weights_dir):
    trainer = RefinerTrainer(_config(triplet_dir, tmp_path / "run", loss=RefinerLossConfig(), max_steps=6))

    def fixed_loss() -> float:  # the same images and noise before and after training
        batch = _training_images(trainer)
        with torch.no_grad():
            refined = refine_for_training(trainer.refiner, batch["rendered"], batch["reference"],
                                          torch.Generator().manual_seed(0))
            return float(trainer.loss(refined, batch["target"], 0, torch.Generator().manual_seed(0))[0])

    before = fixed_loss()
    trainer.train()
    after = fixed_loss()
    assert trainer.step == 6
    assert after < 0.8 * before, (before, after)
    assert (tmp_path / "run" / "final" / "config.json").is_file()
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))


def test_training_resumes_from_a_checkpoint_to_the_same_step_and_weights(triplet_dir, tmp_path):
    straight = RefinerTrainer(_config(triplet_dir, tmp_path / "straight", max_steps=4))
    straight.train()

    first = RefinerTrainer(_config(triplet_dir, tmp_path / "split", max_steps=2, steps_per_save=2))
    first.train()
    checkpoint = checkpoint_folder(tmp_path / "split", 2)
    assert checkpoint == tmp_path / "split" / "checkpoints" / "step-0000002"  # the names sort in step order
    assert (checkpoint / "trainer_state.pt").is_file() and find_latest_checkpoint(tmp_path / "split") == checkpoint
    # The checkpoint's weights are an ordinary refiner checkpoint (save_refiner format).
    assert load_refiner(checkpoint / "refiner", device="cpu", merge_lora=False) is not None

    resumed = RefinerTrainer(_config(triplet_dir, tmp_path / "split", max_steps=4, resume=Path("latest")))
    assert resumed.step == 2
    resumed.train()
    assert resumed.step == 4
    a, b = straight.refiner.state_dict(), resumed.refiner.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_a_cosine_schedule_decays_the_learning_rate_and_resumes_on_the_same_curve(triplet_dir, tmp_path):
    settings = dict(max_steps=4, lr_schedule="cosine", lr_final_ratio=0.1, skip_lr_scale=10.0)
    straight = RefinerTrainer(_config(triplet_dir, tmp_path / "straight", **settings))
    seen = []
    while straight.step < 4:
        straight.train_step()
        seen.append([group["lr"] for group in straight.optimizer.param_groups])
    assert len(seen[0]) == 2  # the skip convs have their own group, scaled alike
    torch.testing.assert_close(torch.tensor(seen[0]), torch.tensor([1e-3, 1e-2]))
    torch.testing.assert_close(torch.tensor(seen[-1]), torch.tensor([1e-4, 1e-3]))
    assert all(a[0] > b[0] for a, b in zip(seen, seen[1:]))  # it falls at every step

    # Stopped after two steps and resumed with the same settings: the same curve, the same weights.
    first = RefinerTrainer(_config(triplet_dir, tmp_path / "split", **settings))
    first.train_step()
    first.train_step()
    first.save_checkpoint()
    resumed = RefinerTrainer(_config(triplet_dir, tmp_path / "split", resume=Path("latest"), **settings))
    assert resumed.step == 2
    resumed.train()
    a, b = straight.refiner.state_dict(), resumed.refiner.state_dict()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_bad_settings_give_one_clear_error(triplet_dir, tmp_path, capsys):
    with pytest.raises(TrainConfigError, match="batch_size"):
        _config(triplet_dir, tmp_path, batch_size=0)
    with pytest.raises(TrainConfigError, match="lr_final_ratio"):
        _config(triplet_dir, tmp_path, lr_final_ratio=1.5)
    with pytest.raises(TrainConfigError, match="not a checkpoint folder"):
        RefinerTrainer(_config(triplet_dir, tmp_path / "r", resume=tmp_path))
    assert main(["--triplets", str(tmp_path / "missing"), "--output-dir", str(tmp_path / "o")]) == 2
    assert "triplet manifest not found" in capsys.readouterr().err


def test_training_starts_from_difix_weights_when_given(triplet_dir, tmp_path):
    from dualdiff3d_ns.refiner.testing import write_tiny_difix_folder

    folder, difix = write_tiny_difix_folder(tmp_path / "difix")
    trainer = RefinerTrainer(_config(triplet_dir, tmp_path / "run", init_weights=folder, train_vae_base=False))
    started = trainer.refiner
    assert started.config.mode == "dualdiff" and not started.vae.lora_merged
    for name, value in difix.structure_unet.state_dict().items():
        # Both branches start from the Difix UNet (paper).
        assert torch.equal(started.structure_unet.state_dict()[name], value), name
        assert torch.equal(started.appearance_unet.state_dict()[name], value), name
    lora = {k: v for k, v in difix.vae.state_dict().items() if "lora_" in k or "skip_conv" in k}
    assert lora and all(torch.equal(started.vae.state_dict()[k], v) for k, v in lora.items())
    # Only the UNets and the decoder's LoRA / skip convs train when starting from Difix.
    assert all(n.startswith(("structure_unet.", "appearance_unet.")) or "lora_" in n or "skip_conv" in n
               for n in trainer.params)


def test_autoencoder_stage_trains_the_vae_alone_and_calibrates_unit_variance_latents(triplet_dir, tmp_path):
    from dualdiff3d_ns.refiner.train.forward import autoencode_for_training

    trainer = RefinerTrainer(_config(triplet_dir, tmp_path / "ae", stage="autoencoder", max_steps=8, lr=3e-3))
    assert any(n.startswith("vae.encoder.") for n in trainer.params)
    assert all(n.startswith("vae.") and "lora_" not in n and "skip_conv" not in n for n in trainer.params)
    unet = {k: v.clone() for k, v in trainer.refiner.structure_unet.state_dict().items()}

    def reconstruction_error() -> float:
        images = _training_images(trainer)["target"]
        with torch.no_grad():
            recon, _ = autoencode_for_training(trainer.refiner, images, torch.Generator().manual_seed(0))
        return float(F.mse_loss(recon, images))

    before = reconstruction_error()
    trainer.train()
    assert reconstruction_error() < 0.8 * before
    assert all(torch.equal(v, trainer.refiner.structure_unet.state_dict()[k]) for k, v in unet.items())
    # The saved autoencoder carries its calibrated scale: scaled latents of the training images have unit std.
    saved = load_refiner(tmp_path / "ae" / "final", device="cpu", merge_lora=False)
    scale = saved.vae.scaling_factor
    assert scale == pytest.approx(trainer.refiner.vae.scaling_factor) and scale != pytest.approx(0.18215)
    with torch.no_grad():
        x = _training_images(trainer)["target"] * 2 - 1  # the VAE's input range (32 px: no padding, asserted below)
        z = saved.encode(x, keep_skips=False)[0].sample(generator=torch.Generator().manual_seed(5))
    assert float((z * scale).std()) == pytest.approx(1.0, abs=0.1)
    assert SIZE % saved.image_multiple == 0
    # The stage trained the decoder on the untrained refiner's own one-step path: refining = autoencoding.
    images = _training_images(trainer)["target"]
    with torch.no_grad():
        recon, _ = autoencode_for_training(saved, images, torch.Generator().manual_seed(3))
    refined = saved.refine(images, images, num_samples=1, generator=torch.Generator().manual_seed(3))[:, 0]
    torch.testing.assert_close(refined, recon, atol=1e-5, rtol=1e-5)


def test_a_from_scratch_refiner_starts_by_decoding_its_own_latent(triplet_dir, tmp_path):
    """Zero-initialised UNet outputs: eps = 0, so x0 = x_t / sqrt(abar_t) and the refiner is its autoencoder."""
    refiner = RefinerTrainer(_config(triplet_dir, tmp_path / "r", max_steps=1)).refiner
    assert not refiner.structure_unet.conv_out.weight.any() and not refiner.appearance_unet.conv_out.weight.any()
    refiner.config.noise_strength = 0.0
    g = torch.Generator().manual_seed(0)
    rendered, refs = torch.rand(2, 3, SIZE, SIZE, generator=g), torch.rand(2, 3, SIZE, SIZE, generator=g)
    out = refiner.refine(rendered, refs, num_samples=1, generator=torch.Generator().manual_seed(1))[:, 0]
    with torch.no_grad():
        assert SIZE % refiner.image_multiple == 0  # the model's input is the image in [-1, 1], not padded
        posterior, skips = refiner.encode(rendered * 2 - 1)
        z = posterior.sample(generator=torch.Generator().manual_seed(1))
        abar = refiner.scheduler.alphas_cumprod[refiner.config.timestep]
        decoded = refiner.vae.decode(z / abar.sqrt(), skips)
    torch.testing.assert_close(out, (decoded.clamp(-1, 1) + 1) / 2, atol=1e-5, rtol=1e-5)
