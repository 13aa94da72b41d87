"""Methods and presets: every shipped preset builds a TrainerConfig; presets ship inside the package (a plain
`pip install` has them); bad presets fail with one clear error."""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import pytest

import dualdiff3d_ns
from dualdiff3d_ns.method_configs import apply_overrides, build_trainer_config, load_preset
from dualdiff3d_ns.presets import PresetError, cli_flags, list_presets, preset_overrides, read_preset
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
    assert names == list_presets("all") == sorted(list_presets() + list_presets("job"))
    assert {"llff-3view", "sample-scene", "cpu-benchmark", "refiner-triplets"} <= set(list_presets())
    assert list_presets("job") == ["adapt-refiner"]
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


def test_a_preset_named_as_method_is_its_base_and_its_own_overrides_win():
    base, cpu = read_preset("refiner-triplets"), read_preset("cpu-benchmark")
    assert cpu.method == base.method == "dualdiff3d-plain"
    assert cpu.overrides == {**base.overrides, "pipeline.model.stop_split_at": 300,
                             "pipeline.model.rasterizer_backend": "torch"}
    assert base.overrides["pipeline.model.stop_split_at"] == 600  # the triplets densify to 600 of 800 iterations
    config = load_preset("cpu-benchmark")
    assert (config.pipeline.model.stop_split_at, config.pipeline.model.num_random) == (300, 3000)
    assert preset_overrides("cpu-benchmark", under="pipeline.model") == cpu.overrides


def test_a_base_preset_path_is_read_beside_the_preset_and_a_circle_is_refused(tmp_path):
    (tmp_path / "mine.yaml").write_text("method: cpu-benchmark\noverrides: {pipeline.model.num_random: 500}\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "child.yaml").write_text("method: ../mine.yaml\noverrides: {}\n")  # beside the preset
    assert load_preset(tmp_path / "sub" / "child.yaml").pipeline.model.num_random == 500
    (tmp_path / "a.yaml").write_text("method: b.yaml\noverrides: {}\n")
    (tmp_path / "b.yaml").write_text("method: a.yaml\noverrides: {}\n")
    with pytest.raises(PresetError, match="its base presets name it again"):
        load_preset(tmp_path / "a.yaml")


def test_cli_flags_of_a_preset_give_ns_train_the_presets_config():
    import tyro
    from nerfstudio.engine.trainer import TrainerConfig

    overrides = preset_overrides("sample-scene")
    dataparser = cli_flags(overrides, under="pipeline.datamanager.dataparser")
    assert dataparser == ["--downscale-factor", "1", "--split.num-train-views", "6"]
    rest = {k: v for k, v in overrides.items() if not k.startswith("pipeline.datamanager.dataparser.")}
    parsed = tyro.cli(TrainerConfig, default=build_trainer_config("dualdiff3d"),
                      args=[*cli_flags(rest), "llff-data", *dataparser])
    assert parsed == load_preset("sample-scene")
    assert cli_flags({"a.b_c": [24, 32], "d": True, "e": None}) == ["--a.b-c", "24", "32", "--d", "True", "--e", "None"]


def test_a_job_preset_is_the_jobs_defaults_and_no_training_preset():
    from dualdiff3d_ns.jobs.adapt_refiner import AdaptRefinerConfig

    recipe = read_preset("adapt-refiner")
    assert recipe.job == "dualdiff3d-adapt-refiner" and recipe.method is None
    config = AdaptRefinerConfig()
    assert (config.iterations, config.model_preset) == (800, "refiner-triplets")
    assert (config.train.max_steps, config.train.lr, config.train.loss.lambda_gram) == (100, 1e-4, 0.02)
    assert config.train.image_residual is None  # left to the base weights
    with pytest.raises(PresetError, match="the recipe of dualdiff3d-adapt-refiner"):
        load_preset("adapt-refiner")
