"""Triplet generation (paper §Implementation Details): plain sparse-view 3DGS runs on N views, every held-out view
rendered and stored with its ground truth and closest training view, listed in a manifest."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from dualdiff3d_ns.config_fields import RRO
from dualdiff3d_ns.jobs.make_triplets import (
    TripletsConfig,
    make_triplets,
    plain_overrides,
    procedural_scenes,
    run_config,
    usable_view_counts,
)
from dualdiff3d_ns.presets import preset_overrides
from dualdiff3d_ns.refiner.train import TripletDataset, TripletsError, read_manifest

torch.set_num_threads(1)

NUM_IMAGES = 10  # test views 0 and 8; 8 others


def _config(out_dir: Path, iterations: int = 20) -> TripletsConfig:
    # The procedural scene generator (dualdiff3d-sample) provides the scene.
    return TripletsConfig(
        procedural_scenes=1, procedural_views=NUM_IMAGES, procedural_size=[48, 36], out_dir=out_dir,
        view_counts=[3, 6, 24], iterations=iterations, rasterizer_backend="torch", downscale_factor=1,
        model_overrides={"pipeline.model.num_random": "300", "pipeline.model.num_downscales": "0",
                         "pipeline.model.sh_degree": "0"},
    )


@pytest.fixture(scope="module")
def triplets(tmp_path_factory):
    root = tmp_path_factory.mktemp("triplets")
    manifest = make_triplets(_config(root / "out"))
    return root / "out" / "procedural" / "procedural-000", manifest


def test_view_counts_above_what_the_scene_allows_are_dropped():
    assert usable_view_counts(NUM_IMAGES, [3, 6, 9, 24]) == [3, 6]
    assert usable_view_counts(20, [3, 6, 9, 24]) == [3, 6, 9]


def test_manifest_lists_one_valid_triplet_file_per_view_count(triplets):
    scene, manifest_path = triplets
    manifest = read_manifest(manifest_path)
    assert manifest["format"] == "dualdiff3d-triplets"
    entries = manifest["entries"]
    assert [e["num_train_views"] for e in entries] == [3, 6]
    for entry in entries:
        train = set(entry["train_indices"])
        assert len(train) == entry["num_train_views"]
        # Held out = every view that run did not train on: all of them, and none of the training views.
        assert sorted(entry["view_indices"]) == sorted(set(range(NUM_IMAGES)) - train)
        assert set(entry["reference_indices"]) <= train
        assert entry["image_size"] == [36, 48]
        with np.load(manifest_path.parent / entry["file"]) as data:
            m = entry["num_triplets"]
            for key in ("rendered", "target", "reference"):
                assert data[key].dtype == np.uint8 and data[key].shape == (m, 36, 48, 3)
            assert data["camera_to_worlds"].shape == (m, 3, 4) and data["intrinsics"].shape == (m, 4)
            np.testing.assert_allclose(data["camera_to_worlds"], np.array(entry["camera_to_worlds"]), atol=1e-5)
            # Ground truth and reference are the scene's own images (PNG, lossless).
            names = sorted((scene / "images").iterdir())
            for j, (view, ref) in enumerate(zip(entry["view_indices"], entry["reference_indices"])):
                assert np.array_equal(data["target"][j], np.asarray(Image.open(names[view]).convert("RGB")))
                assert np.array_equal(data["reference"][j], np.asarray(Image.open(names[ref]).convert("RGB")))
            # A 20-iteration 3DGS is a degraded rendering, not a copy of the ground truth.
            assert not np.array_equal(data["rendered"], data["target"])
        # One scene: its test views (every 8th image) are kept out of training.
        assert [v for v, s in zip(entry["view_indices"], entry["splits"]) if s == "eval"] == [0, 8]


def test_closest_training_view_is_the_nearest_camera(triplets):
    _, manifest_path = triplets
    entry = read_manifest(manifest_path)["entries"][0]
    with np.load(manifest_path.parent / entry["file"]) as data:
        c2w, ref_c2w = data["camera_to_worlds"], data["reference_camera_to_worlds"]
    # The sample scene's cameras all look forward, so position alone decides; the chosen one is the nearest.
    poses = np.load(Path(entry["scene_path"]) / "poses_bounds.npy")[:, :15].reshape(-1, 3, 5)[:, :, 3]
    for view, ref in zip(entry["view_indices"], entry["reference_indices"]):
        d = np.linalg.norm(poses[entry["train_indices"]] - poses[view], axis=1)
        assert entry["train_indices"][int(d.argmin())] == ref
    assert c2w.shape == ref_c2w.shape


def test_dataset_reads_the_train_and_eval_triplets(triplets):
    _, manifest_path = triplets
    train, evaluation = TripletDataset(manifest_path, "train"), TripletDataset(manifest_path, "eval")
    assert len(train) == 5 + 2 and len(evaluation) == 2 + 2
    item = train[0]
    assert item["rendered"].shape == (3, 36, 48) and 0 <= float(item["target"].min()) <= float(item["target"].max()) <= 1
    assert {it[4] for it in evaluation.items} == {0, 8}


def test_bad_manifests_and_scenes_give_one_clear_error(tmp_path, triplets):
    with pytest.raises(TripletsError, match="manifest not found"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(TripletsError, match="'format'"):
        read_manifest(tmp_path)
    with pytest.raises(TripletsError, match="no scenes given"):
        make_triplets(TripletsConfig(out_dir=tmp_path / "o"))
    with pytest.raises(TripletsError, match="not a scene folder"):
        make_triplets(TripletsConfig(scenes=[tmp_path], out_dir=tmp_path / "o"))


def test_a_rerun_reuses_finished_runs_and_rewrites_the_same_manifest(triplets, monkeypatch):
    scene, manifest_path = triplets
    before = json.loads(manifest_path.read_text())

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr("dualdiff3d_ns.jobs.make_triplets._train_run", no_training)
    assert make_triplets(_config(manifest_path.parent)) == manifest_path
    assert json.loads(manifest_path.read_text()) == before
    # Other settings (here: iterations) make the stored renders stale: those runs are made again.
    with pytest.raises(AssertionError, match="trained again"):
        make_triplets(_config(manifest_path.parent, iterations=21))


def _fake_run(out_dir: Path, scene: str, views=(1, 2, 3, 8)) -> None:
    from dualdiff3d_ns.refiner.train.triplets import assign_splits, write_manifest, write_triplets_file

    m = len(views)
    arrays = {"rendered": np.zeros((m, 4, 6, 3), np.uint8), "target": np.full((m, 4, 6, 3), 9, np.uint8),
              "reference": np.zeros((m, 4, 6, 3), np.uint8), "camera_to_worlds": np.zeros((m, 3, 4), np.float32),
              "intrinsics": np.ones((m, 4), np.float32), "reference_camera_to_worlds": np.zeros((m, 3, 4), np.float32),
              "view_indices": np.asarray(views), "reference_indices": np.zeros(m, np.int64)}
    out_dir.mkdir(parents=True)
    splits = assign_splits(scene, list(views), [0, 8], [])
    assert splits == ["train", "train", "train", "eval"]  # one scene: its test views (every 8th) are held out
    write_manifest(out_dir, [write_triplets_file(out_dir, scene, 3, arrays, splits, [4, 5, 6])], [], 20)


def test_merge_holds_out_whole_scenes_and_leaves_the_sources_alone(tmp_path):
    """Leave-one-scene-out folds from one make-triplets job per scene: the eval scene's triplets are all 'eval',
    every other scene's are all 'train', the files are copied and the source folders are untouched."""
    from dualdiff3d_ns.refiner.train.triplets import merge_triplets

    _fake_run(tmp_path / "a", "fern")
    _fake_run(tmp_path / "b", "lego")
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    manifest = read_manifest(merge_triplets([tmp_path / "a", tmp_path / "b"], tmp_path / "fold", ["lego"]))
    assert manifest["eval_scenes"] == ["lego"] and manifest["iterations"] == 20
    assert {e["scene"]: set(e["splits"]) for e in manifest["entries"]} == {"fern": {"train"}, "lego": {"eval"}}
    assert len(TripletDataset(tmp_path / "fold", "train")) == 4 and len(TripletDataset(tmp_path / "fold", "eval")) == 4
    assert sorted(str(p) for p in tmp_path.rglob("*") if "fold" not in p.parts) == before
    every = read_manifest(merge_triplets([tmp_path / "a", tmp_path / "b"], tmp_path / "all", []))
    assert all(set(e["splits"]) == {"train"} for e in every["entries"])  # --eval-scenes with no name: all train
    with pytest.raises(TripletsError, match="not among the merged scenes"):
        merge_triplets([tmp_path / "a"], tmp_path / "bad", ["flower"])


def test_leave_one_out_triplets_render_only_training_views_from_runs_without_them(tmp_path):
    """Scene-adaptation data: each training view rendered by a run trained on the other training views only."""
    from dualdiff3d_ns.data.sparse_split import SparseSplitConfig, sparse_split_indices

    config = _config(tmp_path / "loo", iterations=10)
    config.view_counts = [3]
    config.leave_one_out = True
    manifest = read_manifest(make_triplets(config))
    train = sparse_split_indices(NUM_IMAGES, SparseSplitConfig(num_train_views=3))["train"]
    entries = manifest["entries"]
    assert sorted(e["left_out_view"] for e in entries) == train
    scene = Path(entries[0]["scene_path"])
    images = sorted((scene / "images").iterdir())
    for entry in entries:
        v = entry["left_out_view"]
        assert entry["view_indices"] == [v] and entry["splits"] == ["train"]
        assert entry["train_indices"] == [i for i in train if i != v]  # the run never saw view v
        assert entry["reference_indices"][0] in entry["train_indices"]
        with np.load(Path(manifest["_root"]) / entry["file"]) as data:
            target = data["target"][0]
        assert np.array_equal(target, np.asarray(Image.open(images[v]).convert("RGB")))
    assert not any(set(e["view_indices"]) & {0, 8} for e in entries)  # no test view is ever a target
    # The run of the view left out trained on exactly the others (its split record says so).
    split = json.loads(next((tmp_path / "loo" / "runs").rglob(f"*loo{train[0]}*/sparse_split.json")).read_text())
    assert split["train"] == [i for i in train if i != train[0]] and split["val"] == [train[0]]
    assert len(TripletDataset(manifest["_root"], "train")) == 3


def test_explicit_training_views_must_be_non_test_images():
    from dualdiff3d_ns.data.errors import DataError
    from dualdiff3d_ns.data.sparse_split import SparseSplitConfig, sparse_split_indices

    assert sparse_split_indices(10, SparseSplitConfig(train_views=[5, 2]))["train"] == [2, 5]
    with pytest.raises(DataError, match="train_views"):
        sparse_split_indices(10, SparseSplitConfig(train_views=[8, 2]))
    with pytest.raises(DataError, match="train_views"):
        sparse_split_indices(10, SparseSplitConfig(train_views=[]))
    assert sparse_split_indices(10, SparseSplitConfig(train_views=[2, 5], val_views=[3]))["val"] == [3]
    with pytest.raises(DataError, match=r"val_views=\[5\].*bad: \[5\]"):  # a training view cannot validate
        sparse_split_indices(10, SparseSplitConfig(train_views=[2, 5], val_views=[5]))


def test_a_dualdiff3d_preset_gives_the_plain_runs_its_model_and_schedule_but_not_its_loop(tmp_path):
    """`--model-preset sample-scene` (the embedded refiner's triplets): the preset's model fields reach the plain
    runs, its RRO fields are dropped (plain 3DGS has no loop), and the job's own fields win over the preset's."""
    preset = preset_overrides("sample-scene")
    assert any(k.startswith(RRO + ".") for k in preset)
    assert not any(k.startswith(RRO) for k in plain_overrides(preset))
    config = TripletsConfig(out_dir=tmp_path, model_preset="sample-scene", iterations=40, rasterizer_backend="torch",
                            procedural_scenes=1, procedural_views=NUM_IMAGES, procedural_size=[32, 24])
    built = run_config(procedural_scenes(config)[0], 3, config, NUM_IMAGES, tmp_path / "runs")
    assert built.pipeline.model.num_random == preset["pipeline.model.num_random"]
    assert built.pipeline.model.stop_split_at == preset["pipeline.model.stop_split_at"]
    assert built.max_num_iterations == 40 and built.optimizers["means"]["scheduler"].max_steps == 40
    assert built.pipeline.datamanager.dataparser.split.num_train_views == 3  # the job's split, not the preset's 6
    assert not hasattr(built.pipeline.datamanager, "rro")


def test_procedural_scenes_start_at_the_first_seed(tmp_path):
    config = TripletsConfig(out_dir=tmp_path, procedural_scenes=2, procedural_first_seed=5, procedural_views=4,
                            procedural_size=[32, 24])
    scenes = procedural_scenes(config)
    assert [s.name for s in scenes] == ["procedural-005", "procedural-006"]
    seed0 = procedural_scenes(TripletsConfig(out_dir=tmp_path / "zero", procedural_scenes=1, procedural_views=4,
                                             procedural_size=[32, 24]))[0]
    image = lambda scene: np.asarray(Image.open(sorted((scene / "images").iterdir())[0]))  # noqa: E731
    assert not np.array_equal(image(scenes[0]), image(seed0))
