"""The RRO datamanager on real LLFF data (fern, 3 training views): which views validate (held-out / train /
leave-one-out, never test), PSF and the refiner see training views only, pseudo-views reach the model as
confidence-weighted batches, and the pool lives in the (weights_only-loadable) pipeline state dict."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from huggingface_hub import constants as hub_constants

from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig
from dualdiff3d_ns.data.sparse_split import SparseSplitConfig
from dualdiff3d_ns.paper import DIFIX_HUB_ID
from dualdiff3d_ns.refiner import load_refiner
from dualdiff3d_ns.refiner.config import EMBEDDED
from dualdiff3d_ns.refiner.testing import write_tiny_hub_cache
from dualdiff3d_ns.rro.config import RefinerOptions, RROConfig
from dualdiff3d_ns.rro.datamanager import RRODatamanager, RRODatamanagerConfig, RROConfigError
from dualdiff3d_ns.rro.refiner_factory import make_refiner
from dualdiff3d_ns.rro.refiner_protocol import Refiner
from tests.conftest import shared_path


def _datamanager(test_mode: str = "val", validation: str = "held-out", **rro) -> RRODatamanager:
    fern = shared_path("data", "llff", "fern")
    config = RRODatamanagerConfig(
        dataparser=LLFFDataParserConfig(data=fern, split=SparseSplitConfig(num_train_views=3, validation=validation)),
        cache_images="gpu",  # the training device (CPU here); nerfstudio's "cpu" cache pins memory (needs CUDA)
        cache_images_type="uint8",
        rro=RROConfig(**{"refiner_weights": EMBEDDED, **rro}),
    )
    return config.setup(device="cpu", test_mode=test_mode)


def _files(dataset) -> set:
    return {Path(f).name for f in dataset._dataparser_outputs.image_filenames}


def test_auto_validates_on_held_out_views_that_are_neither_train_nor_test():
    dm = _datamanager()
    loop = dm.rro_loop
    assert loop.validation_mode == "held-out"
    test = {Path(f).name for f in dm.dataparser.get_dataparser_outputs(split="test").image_filenames}
    val, train = _files(dm.eval_dataset), _files(dm.train_dataset)
    assert len(loop.validation_views) == len(val) > 0 and not val & test and not val & train
    # PSF sources, refiner references and reprojection targets are exactly the training cameras.
    assert torch.equal(loop.train_views.cameras.camera_to_worlds, dm.train_dataset.cameras.camera_to_worlds)
    assert loop.train_views.indices == [0, 1, 2]


def test_without_held_out_views_auto_falls_back_to_training_views_and_held_out_is_refused():
    dm = _datamanager(validation="train")  # the dataparser's val split is the training views
    assert dm.rro_loop.validation_mode == "train"
    assert torch.equal(dm.rro_loop.validation_views.cameras.camera_to_worlds, dm.train_dataset.cameras.camera_to_worlds)
    with pytest.raises(RROConfigError, match="rro.validation_views=held-out"):
        _datamanager(validation="train", validation_views="held-out")


def test_leave_one_out_withholds_one_training_view_from_training_psf_and_cdw():
    dm = _datamanager(validation_views="leave-one-out", leave_one_out_index=1)
    loop = dm.rro_loop
    assert loop.validation_mode == "leave-one-out" and loop.validation_views.indices == [1]
    assert loop.train_views.indices == [0, 2]
    seen = {dm.next_train(step)[0].metadata["cam_idx"] for step in range(12)}
    assert seen == {0, 2}
    with pytest.raises(RROConfigError, match="leave_one_out_index"):
        _datamanager(validation_views="leave-one-out", leave_one_out_index=5)


def test_pseudo_views_reach_the_model_as_confidence_weighted_batches():
    dm = _datamanager(real_view_ratio=0.5, lpips_weight=0.25)
    h, w = 20, 30
    dm.pool.add(torch.eye(4)[:3], torch.tensor([25.0, 25.0, w / 2, h / 2]), torch.rand(h, w, 3), torch.full((h, w), 0.7), 0)
    dm.rro_loop.pseudo_active = True
    batches = [dm.next_train(step) for step in range(8)]
    pseudo = [(cam, b) for cam, b in batches if "confidence_mask" in b]
    assert len(pseudo) == 4  # ratio 0.5: one pseudo-view in every block of 2 iterations
    camera, batch = pseudo[0]
    assert camera.shape == (1,) and int(camera.width) == w and int(camera.height) == h
    assert camera.metadata is None  # no training index: the camera optimizer leaves pseudo-views alone
    assert batch["image"].dtype == torch.uint8 and batch["image"].shape == (h, w, 3)
    assert batch["confidence_mask"].shape == (h, w, 1) and torch.allclose(batch["confidence_mask"], torch.tensor(0.7), atol=1e-3)
    assert batch["lpips_weight"] == 0.25 and batch["loss_weight"] == 1.0
    real = [b for _, b in batches if "confidence_mask" not in b]
    assert all(b["image"].shape[:2] == (378, 504) for b in real)


def test_alongside_mixing_trains_every_real_view_and_serves_the_pseudo_views_beside_them():
    """rro.mixing "alongside": next_train gives the plain run's real views at every step, and next_pseudo_view the
    pool views at the iterations where "replace" would have put them instead."""
    h, w = 20, 30
    managers = {}
    for mixing in ("replace", "alongside", "plain"):
        dm = _datamanager(real_view_ratio=0.5, mixing="replace" if mixing == "plain" else mixing)
        if mixing != "plain":
            dm.pool.add(torch.eye(4)[:3], torch.tensor([25.0, 25.0, w / 2, h / 2]), torch.rand(h, w, 3),
                        torch.full((h, w), 0.7), 0)
            dm.rro_loop.pseudo_active = True
        managers[mixing] = dm
    steps = range(8)
    replaced = [("confidence_mask" in managers["replace"].next_train(s)[1]) for s in steps]
    alongside = [managers["alongside"].next_train(s) for s in steps]
    plain = [managers["plain"].next_train(s) for s in steps]
    assert [c.metadata["cam_idx"] for c, _ in alongside] == [c.metadata["cam_idx"] for c, _ in plain]
    assert not any("confidence_mask" in b for _, b in alongside)
    beside = [managers["alongside"].next_pseudo_view(s) for s in steps]
    assert [b is not None for b in beside] == replaced and sum(replaced) == 4
    assert all(b[1]["confidence_mask"].shape == (h, w, 1) for b in beside if b is not None)
    assert all(managers[m].next_pseudo_view(s) is None for m in ("replace", "plain") for s in steps)


def test_the_pool_and_loop_state_ride_in_the_state_dict_and_load_weights_only(tmp_path):
    dm = _datamanager()
    for r in range(2):
        dm.pool.add(torch.eye(4)[:3], torch.tensor([25.0, 25.0, 8.0, 6.0]), torch.rand(12, 16, 3), torch.rand(12, 16), r)
    dm.rro_loop.rounds_done = [0, 1]
    dm.rro_loop.pseudo_active = True
    torch.save(dm.state_dict(), tmp_path / "dm.ckpt")
    state = torch.load(tmp_path / "dm.ckpt", weights_only=True)
    assert "_extra_state" in state
    fresh = _datamanager()
    fresh.load_state_dict(state)
    assert len(fresh.pool) == 2 and fresh.rro_loop.rounds_done == [0, 1] and fresh.rro_loop.pseudo_active
    assert all(torch.equal(a, b) for a, b in zip(fresh.pool.images, dm.pool.images))
    # ns-eval builds the datamanager in test mode: no RRO loop (nothing validates on test), but the pool loads.
    evaluating = _datamanager(test_mode="test")
    evaluating.load_state_dict(state)
    assert evaluating.rro_loop is None and len(evaluating.pool) == 2
    assert evaluating.get_extra_state()["loop"]["rounds_done"] == [0, 1]


def test_missing_refiner_weights_fail_at_setup_naming_the_field(tmp_path):
    with pytest.raises(RROConfigError, match="rro.refiner_weights"):
        _datamanager(refiner_weights=tmp_path / "no-such-weights")


def test_the_default_difix_weights_come_from_the_hub_cache_or_stop_set_up_with_the_ways_on(tmp_path, monkeypatch):
    """rro.refiner_weights defaults to the paper's Difix weights by hub id: read from huggingface_hub's cache at
    set-up; not there and not downloadable (HF_HUB_OFFLINE here), one line names the three ways on."""
    assert RROConfig().refiner_weights == DIFIX_HUB_ID
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "empty"))
    for check in (True, False):  # the hub check runs even where the load at set-up is switched off
        with pytest.raises(RROConfigError) as err:
            _datamanager(refiner_weights=DIFIX_HUB_ID, check_refiner_at_setup=check)
        line = str(err.value)
        assert "\n" not in line and line.startswith(
            f"rro.refiner_weights {DIFIX_HUB_ID}: not in the Hugging Face cache ({tmp_path / 'empty'})"), line
        flag = "--pipeline.datamanager.rro.refiner-weights"
        assert all(way in line for way in (f"{flag} DIR", f"{flag} embedded: ", "ns-train dualdiff3d-plain")), line
    snapshot = write_tiny_hub_cache(tmp_path / "hub", DIFIX_HUB_ID)
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    dm = _datamanager(refiner_weights=DIFIX_HUB_ID)  # loads (and drops) the cached tiny Difix at set-up
    loaded, direct = dm.load_refiner(torch.device("cpu")), load_refiner(snapshot, device="cpu")
    assert loaded.state_dict().keys() == direct.state_dict().keys()
    assert all(torch.equal(v, direct.state_dict()[k]) for k, v in loaded.state_dict().items())


def test_unreadable_refiner_weights_fail_at_setup_unless_the_check_is_off(tmp_path):
    from dualdiff3d_ns.refiner import RefinerWeightsError, save_refiner
    from dualdiff3d_ns.refiner.testing import tiny_refiner

    weights = save_refiner(tiny_refiner(), tmp_path / "tiny")
    _datamanager(refiner_weights=weights)  # loads (and drops) the refiner
    tensors = weights / "model.safetensors"
    tensors.write_bytes(tensors.read_bytes()[:100])
    with pytest.raises(RefinerWeightsError, match="tiny/model.safetensors: not a readable safetensors file"):
        _datamanager(refiner_weights=weights)
    dm = _datamanager(refiner_weights=weights, check_refiner_at_setup=False)  # then the first round finds out
    with pytest.raises(RefinerWeightsError, match="not a readable safetensors file"):
        dm.load_refiner(torch.device("cpu"))


def test_refiner_options_from_the_command_line_reach_the_loaded_refiner(tmp_path):
    import tyro
    from nerfstudio.engine.trainer import TrainerConfig

    from dualdiff3d_ns.method_configs import build_trainer_config
    from dualdiff3d_ns.refiner import save_refiner
    from dualdiff3d_ns.refiner.testing import tiny_refiner

    weights = save_refiner(tiny_refiner(), tmp_path / "tiny")  # saved with noise_strength 0.1, timestep 199
    rro = "--pipeline.datamanager.rro"
    parsed = tyro.cli(TrainerConfig, default=build_trainer_config("dualdiff3d"), args=[
        f"{rro}.refiner-weights", str(weights), f"{rro}.refiner.noise-strength", "0.5",
        f"{rro}.refiner.timestep", "150", f"{rro}.refiner.process-size", "24", "32",
        f"{rro}.cdw.weights.c-var", "0.1", f"{rro}.cdw.weights.c-proj", "0.6",  # the CDW weights, by term name
    ])
    assert parsed.pipeline.datamanager.rro.cdw.weights == {"c_var": 0.1, "c_diff": 0.3, "c_proj": 0.6}
    options = parsed.pipeline.datamanager.rro.refiner
    assert options.load_arguments() == {"noise_strength": 0.5, "timestep": 150, "process_size": [24, 32]}
    refiner = make_refiner(parsed.pipeline.datamanager.rro, "cpu")
    assert isinstance(refiner, Refiner) and not refiner.training
    assert (refiner.config.noise_strength, refiner.config.timestep, refiner.config.process_size) == (0.5, 150, [24, 32])
    assert refiner.config.lora_rank == 4 and refiner.config.mode == "dualdiff"  # the rest is the checkpoint's
    # The datamanager builds its refiner the same way; unset options keep the checkpoint's values.
    dm = _datamanager(refiner_weights=weights, refiner=RefinerOptions(noise_strength=0.0))
    loaded = dm.load_refiner(torch.device("cpu"))
    assert loaded.config.noise_strength == 0.0 and loaded.config.timestep == 199


def test_refiner_options_are_dualdiffconfigs_runtime_fields_with_its_help_and_old_run_configs_load(capsys):
    import dataclasses
    import typing

    import tyro
    import yaml

    from dualdiff3d_ns.config_fields import field_docstrings
    from dualdiff3d_ns.refiner.config import DTYPES, RUNTIME_FIELDS, DualDiffConfig, WeightDtype

    names = [f.name for f in dataclasses.fields(RefinerOptions)]
    assert names == [*RUNTIME_FIELDS, "base_model", "local_files_only"]
    assert all(getattr(RefinerOptions(), name) is None for name in names)  # unset: the checkpoint's value
    assert set(typing.get_args(WeightDtype)) == {"auto", *DTYPES}  # the --dtype choices are the loader's
    with pytest.raises(SystemExit):
        tyro.cli(RefinerOptions, args=["--help"])
    shown = " ".join(capsys.readouterr().out.replace("│", " ").split())
    for name, doc in field_docstrings(DualDiffConfig).items():
        if name in RUNTIME_FIELDS:  # the flag with DualDiffConfig's help text (its first words)
            assert f"--{name.replace('_', '-')}" in shown and " ".join(doc.split()[:4]) in shown, name
    # A run's config.yml written before the options were derived (a tuple for process_size) still loads.
    saved = ("!!python/object:dualdiff3d_ns.rro.config.RefinerOptions\n"
             "{noise_strength: 0.3, process_size: !!python/tuple [24, 32], timestep: null, base_model: null}\n")
    options = yaml.load(saved, Loader=yaml.Loader)
    assert isinstance(options, RefinerOptions)
    assert options.load_arguments() == {"noise_strength": 0.3, "process_size": [24, 32]}


def test_a_refiner_option_no_refiner_accepts_fails_at_setup_naming_the_field():
    with pytest.raises(RROConfigError, match="rro.refiner.noise_strength"):
        _datamanager(refiner=RefinerOptions(noise_strength=2.0))


@pytest.mark.parametrize("field, value", [("refine_every", 0), ("validate_every", 0), ("refine_start", -1),
                                          ("rollback_patience", 0), ("refine_stop", -5)])
def test_a_bad_schedule_value_is_refused_when_the_config_is_built(field, value):
    """Checked in RROConfig itself, i.e. when ns-train parses its flags: before any scene is loaded."""
    from dualdiff3d_ns.rro.config import RROConfig

    with pytest.raises(RROConfigError, match=f"rro.{field}"):
        RROConfig(**{field: value})
