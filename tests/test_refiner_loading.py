"""Refiner weights (paper: both branches initialised from Difix): Difix layouts, our checkpoints, clear errors."""

import json
import os
import subprocess
import sys
import warnings

import pytest
import torch
from diffusers import AutoencoderKL, UNet2DConditionModel
from huggingface_hub import constants as hub_constants
from peft import LoraConfig
from safetensors.torch import load_file, save_file

from dualdiff3d_ns.paper import DIFIX_HUB_ID
from dualdiff3d_ns.refiner import (
    DualDiffConfig,
    DualDiffRefiner,
    HubWeightsUnavailableError,
    RefinerWeightsError,
    RefinerWeightsNotFoundError,
    load_refiner,
    resolve_weights,
    save_refiner,
)
from dualdiff3d_ns.refiner.config import EMBEDDED, SD_TURBO_UNET_CONFIG, SD_TURBO_VAE_CONFIG
from dualdiff3d_ns.refiner.testing import (
    tiny_refiner,
    write_tiny_difix_folder,
    write_tiny_difix_pkl,
    write_tiny_hub_cache,
)
from dualdiff3d_ns.refiner.vae import DIFIX_LORA_SUFFIXES, init_kwargs
from tests.conftest import seeded_generator as _gen

# difix_facts.md §1: Difix's skip convs in the SD VAE.
DIFIX_SKIP_SHAPES = {1: (512, 512, 1, 1), 2: (512, 256, 1, 1), 3: (512, 128, 1, 1), 4: (256, 128, 1, 1)}


pytestmark = pytest.mark.usefixtures("one_cpu_thread")


@pytest.fixture(scope="module")
def original():
    return tiny_refiner(seed=3)


@pytest.fixture(scope="module")
def difix_folder(tmp_path_factory, original):
    path, _ = write_tiny_difix_folder(tmp_path_factory.mktemp("difix") / "difix", original)
    return path


@pytest.fixture(scope="module")
def views():
    torch.manual_seed(0)
    return torch.rand(1, 3, 16, 24), torch.rand(1, 3, 16, 24)


def _refined(refiner, views, mode="dualdiff"):
    return refiner.refine(*views, num_samples=2, generator=_gen(5), mode=mode)


def test_full_size_layout_has_exactly_the_keys_diffusers_and_difix_produce():
    """Built on the meta device: SD-Turbo UNet keys, and the Difix VAE recipe (stock AutoencoderKL + skip convs
    attached to its decoder + `add_adapter(LoraConfig(r=4, gaussian, Difix targets), "vae_skip")`)."""
    with torch.device("meta"):
        ours = DualDiffRefiner(DualDiffConfig(merge_lora=False))
        unet = UNet2DConditionModel(**init_kwargs(UNet2DConditionModel, SD_TURBO_UNET_CONFIG))
        difix_vae = AutoencoderKL(**init_kwargs(AutoencoderKL, SD_TURBO_VAE_CONFIG))
        for i, shape in DIFIX_SKIP_SHAPES.items():
            setattr(difix_vae.decoder, f"skip_conv_{i}", torch.nn.Conv2d(shape[1], shape[0], 1, bias=False))
    targets = [n for n, _ in difix_vae.named_modules()
               if "decoder" in n and any(n.endswith(s) for s in DIFIX_LORA_SUFFIXES)]
    assert len(targets) == 43  # difix_facts.md: 43 modules, skip convs included
    difix_vae.add_adapter(LoraConfig(r=4, init_lora_weights="gaussian", target_modules=targets),
                          adapter_name="vae_skip")

    def shapes(module):
        return {k: tuple(v.shape) for k, v in module.state_dict().items()}

    assert shapes(ours.structure_unet) == shapes(unet)
    assert shapes(ours.appearance_unet) == shapes(unet)
    assert shapes(ours.vae) == shapes(difix_vae)
    assert ours.vae.lora_targets == targets
    assert ours.vae.decoder.conv_in.scaling == {"vae_skip": 2.0}  # alpha 8 / r 4, as peft's default in Difix
    for i, shape in DIFIX_SKIP_SHAPES.items():
        assert shapes(ours.vae)[f"decoder.skip_conv_{i}.base_layer.weight"] == shape
    assert tuple(ours.prompt_embeds.shape) == (1, 77, 1024)


def test_our_checkpoint_round_trip_is_bit_exact(tmp_path, original, views):
    save_refiner(original, tmp_path / "ckpt")
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert saved["format"] == "dualdiff3d-refiner" and saved["config"]["unet_config"]["block_out_channels"] == [32, 64]
    loaded = load_refiner(tmp_path / "ckpt", device="cpu", merge_lora=False)
    a, b = original.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    assert torch.equal(_refined(original, views), _refined(loaded, views))


def test_a_float16_checkpoint_is_half_the_file_and_loads_back_as_float32(tmp_path, original, views):
    save_refiner(original, tmp_path / "fp32")
    save_refiner(original, tmp_path / "fp16", dtype=torch.float16)
    size32, size16 = ((tmp_path / d / "model.safetensors").stat().st_size for d in ("fp32", "fp16"))
    assert size16 < 0.55 * size32
    loaded = load_refiner(tmp_path / "fp16", device="cpu", merge_lora=False)
    a, b = original.state_dict(), loaded.state_dict()
    assert all(b[k].dtype == a[k].dtype for k in a)  # cast back to the configured dtype
    assert all(torch.equal(b[k], a[k].half().to(a[k].dtype)) for k in a if a[k].is_floating_point())
    torch.testing.assert_close(_refined(loaded, views), _refined(original, views), atol=5e-3, rtol=0)


def test_difix_folder_loads_both_branches_from_the_difix_unet(difix_folder, original, views):
    loaded = load_refiner(difix_folder, device="cpu")  # LoRA unmerged on disk, merged after loading
    assert loaded.vae.lora_merged
    structure = loaded.structure_unet.state_dict()
    for k, v in loaded.appearance_unet.state_dict().items():
        assert torch.equal(v, structure[k])
        assert v.data_ptr() != structure[k].data_ptr()  # two branches, separately trainable
    assert torch.equal(loaded.prompt_embeds, original.prompt_embeds)  # the tiny CLIP's "remove degradation"
    for mode in ("dualdiff", "difix"):
        torch.testing.assert_close(_refined(loaded, views, mode), _refined(original, views, mode), atol=2e-5, rtol=0)


def test_difix_vae_with_merged_lora_or_another_adapter_name_loads_the_same(tmp_path, original, difix_folder, views):
    merged, _ = write_tiny_difix_folder(tmp_path / "merged", original, merged_lora=True)
    assert not any(".lora_" in k or "base_layer" in k
                   for k in load_file(merged / "vae" / "diffusion_pytorch_model.safetensors"))
    renamed = tmp_path / "renamed"
    import shutil

    shutil.copytree(difix_folder, renamed)
    vae_file = renamed / "vae" / "diffusion_pytorch_model.safetensors"
    state = load_file(vae_file)
    save_file({k.replace(".vae_skip.", ".default."): v for k, v in state.items()}, vae_file)
    expected = _refined(original, views)
    for folder in (merged, renamed):
        torch.testing.assert_close(_refined(load_refiner(folder, device="cpu"), views), expected, atol=2e-5, rtol=0)


def test_difix_training_pkl_loads_with_a_base_model(tmp_path, original, views):
    pkl, base, _ = write_tiny_difix_pkl(tmp_path / "model_1001.pkl", tmp_path / "sd-turbo", original)
    loaded = load_refiner(pkl, base_model=base, device="cpu")
    torch.testing.assert_close(_refined(loaded, views), _refined(original, views), atol=2e-5, rtol=0)
    with pytest.raises(RefinerWeightsError, match="base_model"):
        load_refiner(pkl, device="cpu")


def test_difix_ref_folder_turns_on_reference_mixing_for_difix_mode(tmp_path, difix_folder):
    import shutil

    ref_folder = tmp_path / "difix_ref"
    shutil.copytree(difix_folder, ref_folder)
    (ref_folder / "unet" / "unet_2d_condition.py").write_text("# Difix's mv_unet: never imported\n")
    assert load_refiner(ref_folder, device="cpu", mode="difix").config.difix_reference
    assert not load_refiner(difix_folder, device="cpu", mode="difix").config.difix_reference


def test_wrong_paths_and_layouts_raise_one_clear_error(tmp_path, difix_folder):
    with pytest.raises(RefinerWeightsNotFoundError, match="not found: .*nowhere"):
        load_refiner(tmp_path / "nowhere", device="cpu")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("x")
    with pytest.raises(RefinerWeightsError, match="expected our checkpoint .* or a Difix diffusers folder"):
        load_refiner(tmp_path / "junk", device="cpu")
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(difix_folder, broken)
    (broken / "vae" / "diffusion_pytorch_model.safetensors").unlink()
    with pytest.raises(RefinerWeightsNotFoundError, match=r"vae: no VAE weights \(expected one of diffusion_pytorch"):
        load_refiner(broken, device="cpu")
    extra = tmp_path / "extra"
    shutil.copytree(difix_folder, extra)
    vae_file = extra / "vae" / "diffusion_pytorch_model.safetensors"
    save_file({**load_file(vae_file), "decoder.skip_conv_9.weight": torch.zeros(1)}, vae_file)
    with pytest.raises(RefinerWeightsError, match=r"1 unexpected key\(s\) \[decoder.skip_conv_9.weight\]"):
        load_refiner(extra, device="cpu")


class _Notes:
    """A pickled Python object: what a .pkl that is not a weights file holds."""


def test_damaged_files_and_a_file_for_its_folder_name_the_file(tmp_path, original, difix_folder):
    """Issue 13: a truncated model.safetensors, a pickle that is not a weights file and a weights file given for its
    folder each raise one RefinerWeightsError naming the path (no raw safetensors error, no torch advice)."""
    folder = save_refiner(original, tmp_path / "ckpt")
    weights = folder / "model.safetensors"
    with pytest.raises(RefinerWeightsError, match="one file of a weights folder; give the folder .*ckpt$"):
        load_refiner(weights, device="cpu")
    with pytest.raises(RefinerWeightsError, match="one file of a weights folder; give the folder .*difix$"):
        load_refiner(difix_folder / "unet" / "config.json", device="cpu")
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(RefinerWeightsError, match=r"ckpt/model.safetensors: not a readable safetensors file"):
        load_refiner(folder, device="cpu")
    import pickle

    (tmp_path / "notes.pkl").write_bytes(pickle.dumps({"notes": _Notes()}))
    with pytest.raises(RefinerWeightsError, match="notes.pkl: not a readable Difix training checkpoint") as err:
        load_refiner(tmp_path / "notes.pkl", device="cpu")
    assert "weights_only=False" not in str(err.value) and "\n" not in str(err.value)


def test_offline_hub_id_fails_with_download_instructions():
    with pytest.raises(RefinerWeightsNotFoundError, match="hf download nvidia/difix_ref --local-dir"):
        load_refiner("nvidia/difix_ref", device="cpu", local_files_only=True)


def test_a_hub_id_resolves_offline_from_the_hugging_face_cache(tmp_path, monkeypatch, original, views):
    """The default weights' hub id, read from huggingface_hub's cache (HF_HUB_OFFLINE: never the network); a cache
    without them gives one line naming the cache."""
    snapshot = write_tiny_hub_cache(tmp_path / "hub", DIFIX_HUB_ID, original)
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "hub"))  # what HF_HOME sets at import
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert resolve_weights(DIFIX_HUB_ID) == snapshot
    assert torch.equal(_refined(load_refiner(DIFIX_HUB_ID, device="cpu"), views),
                       _refined(load_refiner(snapshot, device="cpu"), views))
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "empty"))
    with pytest.raises(HubWeightsUnavailableError) as err:
        resolve_weights(DIFIX_HUB_ID)
    assert err.value.hub_id == DIFIX_HUB_ID and err.value.cache == str(tmp_path / "empty")
    assert str(tmp_path / "empty") in str(err.value) and "\n" not in str(err.value)


def test_hf_home_points_the_loader_at_its_cache(tmp_path):
    """HF_HOME, as a user sets it for a fresh process: the hub id resolves to the snapshot under HF_HOME/hub."""
    snapshot = write_tiny_hub_cache(tmp_path / "hf" / "hub", DIFIX_HUB_ID)
    code = f"from dualdiff3d_ns.refiner import resolve_weights; print(resolve_weights({DIFIX_HUB_ID!r}))"
    env = {**os.environ, "HF_HOME": str(tmp_path / "hf"), "HF_HUB_OFFLINE": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == str(snapshot), out.stderr[-2000:]


def test_embedded_names_the_shipped_refiner(views):
    assert torch.equal(_refined(load_refiner(EMBEDDED, device="cpu"), views),
                       _refined(load_refiner(None, device="cpu"), views))


def test_without_shipped_weights_the_embedded_refiner_is_refused_not_replaced_by_a_random_one(tmp_path, monkeypatch):
    monkeypatch.setattr("dualdiff3d_ns.refiner.loading.EMBEDDED_WEIGHTS_DIR", tmp_path / "none")
    for path in (None, EMBEDDED):
        with pytest.raises(RefinerWeightsNotFoundError, match="embedded refiner's weights are missing"):
            load_refiner(path, device="cpu")


def test_the_embedded_refiner_loads_refines_one_image_and_credits_its_taef2_weights():
    from dualdiff3d_ns.refiner.loading import EMBEDDED_WEIGHTS_DIR

    files = sorted(p.name for p in EMBEDDED_WEIGHTS_DIR.iterdir())
    assert files == ["LICENSE-TAEF2", "config.json", "model.safetensors"]
    notice = (EMBEDDED_WEIGHTS_DIR / "LICENSE-TAEF2").read_text()
    assert "madebyollin/taesd" in notice and "MIT License" in notice
    assert (EMBEDDED_WEIGHTS_DIR / "model.safetensors").stat().st_size < 20 * 2**20  # issue 23: under 20 MB
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the shipped refiner loads without any warning
        refiner = load_refiner(None, device="cpu")
    assert refiner.config.mode == "dualdiff" and refiner.appearance_unet is not None
    assert refiner.config.size == "taef2" and refiner.config.image_residual  # the identity before training
    # Trained, not a fresh build: the UNet's zero-initialised output conv has learned weights.
    assert refiner.structure_unet.conv_out.weight.abs().sum() > 0
    image = torch.rand(1, 3, 45, 61, generator=torch.Generator().manual_seed(0))
    out = refiner.refine(image, image, num_samples=2, generator=torch.Generator().manual_seed(0))
    assert out.shape == (1, 2, 3, 45, 61) and torch.isfinite(out).all() and 0 <= float(out.min()) <= float(out.max()) <= 1
