"""Scene-adaptive fine-tuning (`dualdiff3d-adapt-refiner`): leave-one-out renders of the scene's training views, and
a refiner fine-tuned on them, reading no test or validation view as data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from dualdiff3d_ns.data.sparse_split import SparseSplitConfig, sparse_split_indices
from dualdiff3d_ns.data.sample_scene import SampleSceneConfig, write_sample_scene
import dualdiff3d_ns.jobs.adapt_refiner as adapt_job
from dualdiff3d_ns.jobs.adapt_refiner import AdaptRefinerConfig, adapt_refiner
from dualdiff3d_ns.presets import PresetError
from dualdiff3d_ns.refiner.loading import save_refiner
from dualdiff3d_ns.refiner.testing import tiny_refiner
from dualdiff3d_ns.refiner.train.losses import RefinerLossConfig
from dualdiff3d_ns.refiner.train.trainer import RefinerTrainConfig

NUM_IMAGES = 10


def test_adaptation_fine_tunes_on_leave_one_out_renders_of_training_views_only(tmp_path, one_cpu_thread):
    scene = write_sample_scene(SampleSceneConfig(out_dir=tmp_path / "scene", num_views=NUM_IMAGES, width=48, height=36,
                                                 seed=0, force=True), progress=False)
    base = tmp_path / "base"
    save_refiner(tiny_refiner(seed=0), base)
    train = RefinerTrainConfig(max_steps=2, batch_size=2, crop_size=16, lr=1e-3, steps_per_save=1, steps_per_image=0,
                               loss=RefinerLossConfig(lambda_lpips=0.0, lambda_gram=0.0))
    config = AdaptRefinerConfig(scene=Path(scene), out_dir=tmp_path / "adapt", num_train_views=3, base_weights=base,
                                iterations=10, downscale_factor=1, rasterizer_backend="torch", train=train,
                                model_overrides={"pipeline.model.num_random": "300",
                                                 "pipeline.model.num_downscales": "0", "pipeline.model.sh_degree": "0"})
    final = adapt_refiner(config)

    user_split = sparse_split_indices(NUM_IMAGES, SparseSplitConfig(num_train_views=3))
    train_views = set(user_split["train"])
    # Every leave-one-out run trained and validated on training views of the user's split only.
    records = sorted((tmp_path / "adapt" / "triplets" / "runs").rglob("sparse_split.json"))
    assert len(records) == 3
    for record in records:
        split = json.loads(record.read_text())
        assert set(split["train"]) | set(split["val"]) <= train_views and len(split["val"]) == 1
        assert not set(split["val"]) & set(split["train"])
    manifest = json.loads((tmp_path / "adapt" / "triplets" / "manifest.json").read_text())
    assert sorted(v for e in manifest["entries"] for v in e["view_indices"]) == sorted(train_views)
    # The fine-tuning ran from the base weights and changed them.
    before, after = load_file(base / "model.safetensors"), load_file(final / "model.safetensors")
    assert before.keys() == after.keys()
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_a_recipe_value_the_job_does_not_read_is_refused(monkeypatch):
    real = adapt_job.preset_overrides(adapt_job.RECIPE)
    assert set(real) >= set(adapt_job.RECIPE_FIELDS)  # the shipped preset gives every default the job reads
    monkeypatch.setattr(adapt_job, "preset_overrides", lambda name, under=None: {**real, "downscale_factor": 32})
    with pytest.raises(PresetError, match="downscale_factor not read by dualdiff3d-adapt-refiner"):
        AdaptRefinerConfig()
