"""Methods and presets: every shipped preset builds a TrainerConfig; presets ship inside the package (a plain
`pip install` has them); bad presets fail with one clear error."""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import pytest

import dualdiff3d_ns
from dualdiff3d_ns.method_configs import apply_overrides, build_trainer_config, load_preset
from dualdiff3d_ns.presets import PresetError, list_presets
from dualdiff3d_ns.presets import PRESET_DIR, preset_path


def test_both_methods_share_model_and_schedule_and_differ_only_in_refinement():
    full, plain = build_trainer_config("dualdiff3d"), build_trainer_config("dualdiff3d-plain")
    assert full.max_num_iterations == plain.max_num_iterations == 60_000
    assert full.pipeline.model == plain.pipeline.model
    assert hasattr(full.pipeline.datamanager, "rro") and not hasattr(plain.pipeline.datamanager, "rro")
    assert full.machine.device_type in ("cpu", "cuda")


@pytest.mark.parametrize("name", list_presets())
def test_every_preset_loads(name):
    config = load_preset(name)
    assert config.method_name in ("dualdiff3d", "dualdiff3d-plain")


def test_presets_are_package_data_found_by_name_without_the_checkout(tmp_path, monkeypatch):
    """The presets are the package's own files (importlib.resources), not a folder beside an editable checkout."""
    shipped = importlib.resources.files(dualdiff3d_ns) / "configs"
    names = sorted(Path(entry.name).stem for entry in shipped.iterdir() if entry.name.endswith(".yaml"))
    assert names == list_presets() and {"llff-3view", "sample-scene"} <= set(names)
    assert PRESET_DIR == Path(dualdiff3d_ns.__file__).resolve().parent / "configs"
    monkeypatch.chdir(tmp_path)  # found by name from any working directory
    assert preset_path("llff-3view") == PRESET_DIR / "llff-3view.yaml"
    assert load_preset("llff-3view").pipeline.datamanager.dataparser.split.num_train_views == 3


def test_sample_scene_preset_values_reach_nested_dataclasses_and_dicts():
    config = load_preset("sample-scene")
    assert config.pipeline.datamanager.dataparser.split.num_train_views == 6
    assert config.pipeline.datamanager.dataparser.downscale_factor == 1
    assert config.optimizers["means"]["scheduler"].max_steps == 150
    assert config.pipeline.datamanager.rro.refine_start == 150


def test_unknown_fields_and_presets_give_clear_errors(tmp_path):
    with pytest.raises(PresetError, match="has no field 'num_randm'"):
        apply_overrides(build_trainer_config("dualdiff3d-plain"), {"pipeline.model.num_randm": 3})
    with pytest.raises(PresetError, match="not found"):
        load_preset("no-such-preset")
    bad = tmp_path / "bad.yaml"
    bad.write_text("overrides: {}\n")
    with pytest.raises(PresetError, match="missing 'method'"):
        load_preset(bad)


def test_an_override_of_the_wrong_kind_names_the_field():
    config = build_trainer_config("dualdiff3d-plain")
    with pytest.raises(PresetError, match=r"preset.yaml: 'max_num_iterations': expected a number.*'20x'"):
        apply_overrides(config, {"max_num_iterations": "20x"}, source="preset.yaml")
    with pytest.raises(PresetError, match=r"'pipeline.model.no_such_field'.*no field 'no_such_field'"):
        apply_overrides(config, {"pipeline.model.no_such_field": 1}, source="preset.yaml")
    apply_overrides(config, {"pipeline.model.init_opacity": 1, "data": "scene"})  # int for a float, str for a Path
    assert config.pipeline.model.init_opacity == 1.0 and isinstance(config.pipeline.model.init_opacity, float)
