"""The sparse-view split: LLFF's every-8th test views, FSGS/DNGaussian's uniformly spaced training views, held-out
validation views, and the record written to the run directory."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs

from dualdiff3d_ns.data.sparse_split import (
    DataError,
    SparseDataparserOutputs,
    SparseSplitConfig,
    compose_world_fit,
    fit_world_to_views,
    log_split,
    select_views,
    sparse_split_indices,
    sparse_split_record,
)


def test_fern_three_views_match_the_fsgs_protocol():
    # fern has 20 images: test = 0, 8, 16; the 17 others hold train 1, 10, 19 (FSGS / measured_anchors.md).
    split = sparse_split_indices(20, SparseSplitConfig(num_train_views=3))
    assert split["test"] == [0, 8, 16]
    assert split["train"] == [1, 10, 19]
    assert split["val"] == [2, 18]  # the two ends of the 14 held-out images


@pytest.mark.parametrize(
    "num_images, test, train",
    [
        (34, [0, 8, 16, 24, 32], [1, 17, 33]),  # flower
        (24, [0, 8, 16], [1, 12, 23]),  # the sample scene
    ],
)
def test_three_views_on_other_pools(num_images, test, train):
    split = sparse_split_indices(num_images, SparseSplitConfig(num_train_views=3))
    assert split["test"] == test and split["train"] == train


@pytest.mark.parametrize("num_images", [20, 24, 34])
def test_every_view_count_gives_disjoint_sorted_uniformly_spaced_splits(num_images):
    pool = [i for i in range(num_images) if i % 8]
    for n in range(1, len(pool) + 1):
        split = sparse_split_indices(num_images, SparseSplitConfig(num_train_views=n))
        train, val, test = split["train"], split["val"], split["test"]
        assert len(train) == n and train == sorted(set(train))
        assert not set(train) & set(test) and not set(val) & set(test)
        assert set(train) <= set(pool)
        if n >= 2:  # spread over the whole pool: both ends are training views
            assert train[0] == pool[0] and train[-1] == pool[-1]
            positions = [pool.index(i) for i in train]
            gaps = np.diff(positions)
            assert gaps.max() - gaps.min() <= 1  # uniform up to rounding
        if len(pool) > n:
            assert not set(val) & set(train), "val must be held out while held-out images remain"


def test_val_on_training_views_when_asked():
    split = sparse_split_indices(20, SparseSplitConfig(num_train_views=3, validation="train"))
    assert split["val"] == [1, 19]
    assert set(split["val"]) <= set(split["train"])


def test_val_falls_back_to_training_views_and_says_so(capsys):
    config = SparseSplitConfig(num_train_views=17)  # every non-test image of a 20-image scene is a training view
    split = sparse_split_indices(20, config)
    assert set(split["val"]) <= set(split["train"]) and split["val"]
    record = sparse_split_record(split, [f"{i}.png" for i in range(20)], ".", config, dataparser="llff-data")
    assert record["val_source"].startswith("train (fallback")
    log_split(record)
    assert "TRAINING views" in capsys.readouterr().out


def test_more_val_views_than_held_out_images_takes_them_all():
    split = sparse_split_indices(20, SparseSplitConfig(num_train_views=15, num_val_views=5))
    held_out = set(range(20)) - set(split["test"]) - set(split["train"])
    assert set(split["val"]) == held_out and len(held_out) == 2


@pytest.mark.parametrize("n", [0, -1, 18])
def test_impossible_view_counts_name_the_field_and_the_available_count(n):
    with pytest.raises(DataError) as err:
        sparse_split_indices(20, SparseSplitConfig(num_train_views=n))
    message = str(err.value)
    assert "num_train_views" in message and "17 non-test images" in message and "\n" not in message


def test_a_scene_with_only_test_images_has_no_training_views():
    with pytest.raises(DataError, match="num_train_views=3.*0 non-test images"):
        sparse_split_indices(5, SparseSplitConfig(test_every=1))


@pytest.mark.parametrize("field, value", [("test_every", 0), ("num_val_views", 0)])
def test_bad_split_fields_are_named(field, value):
    with pytest.raises(DataError, match=field):
        sparse_split_indices(20, SparseSplitConfig(**{field: value}))


def _toy_outputs(n: int) -> DataparserOutputs:
    c2w = torch.eye(4)[:3].repeat(n, 1, 1)
    c2w[:, 0, 3] = torch.arange(n, dtype=torch.float32)
    cameras = Cameras(camera_to_worlds=c2w, fx=10.0, fy=10.0, cx=4.0, cy=3.0, width=8, height=6)
    return DataparserOutputs(image_filenames=[f"/scene/images/{i:02d}.png" for i in range(n)], cameras=cameras)


def test_each_split_returns_only_its_own_views():
    full = _toy_outputs(20)
    config = SparseSplitConfig()
    split = sparse_split_indices(20, config)
    record = sparse_split_record(split, full.image_filenames, "/scene", config, dataparser="toy")
    for name in ("train", "val", "test"):
        out = select_views(full, split[name], record)
        assert [int(str(f)[-6:-4]) for f in out.image_filenames] == split[name]
        assert out.cameras.camera_to_worlds[:, 0, 3].long().tolist() == split[name]
        assert out.metadata["sparse_split"]["test"] == [0, 8, 16]


def test_save_dataparser_transform_writes_the_split_next_to_it(tmp_path):
    full = _toy_outputs(20)
    config = SparseSplitConfig(num_train_views=3)
    split = sparse_split_indices(20, config)
    record = sparse_split_record(split, full.image_filenames, "/scene", config, dataparser="toy")
    out = select_views(full, split["train"], record)
    assert isinstance(out, SparseDataparserOutputs)
    run_dir = tmp_path / "run"
    out.save_dataparser_transform(run_dir / "dataparser_transforms.json")  # what nerfstudio's Trainer.train calls
    assert json.loads((run_dir / "dataparser_transforms.json").read_text())["scale"] == 1.0
    written = json.loads((run_dir / "sparse_split.json").read_text())
    assert written["train"] == [1, 10, 19] and written["test"] == [0, 8, 16] and written["val"] == [2, 18]
    assert written["image_filenames"]["train"] == ["images/01.png", "images/10.png", "images/19.png"]
    assert written["config"]["num_train_views"] == 3 and written["val_source"] == "held-out"


def test_world_fit_uses_only_the_training_cameras():
    torch.manual_seed(0)
    c2w = torch.eye(4)[:3].repeat(6, 1, 1)
    c2w[:, :, 3] = torch.randn(6, 3)
    moved = c2w.clone()
    moved[[0, 5], :, 3] += 100.0  # test views far away
    a, ta, sa = fit_world_to_views(c2w, [1, 2, 3])
    b, tb, sb = fit_world_to_views(moved, [1, 2, 3])
    assert torch.allclose(a[1:4], b[1:4]) and torch.allclose(ta, tb) and sa == sb
    assert a[[1, 2, 3], :3, 3].abs().max() == pytest.approx(1.0)  # training cameras fit in [-1, 1]


def test_composed_world_fits_apply_in_sequence():
    torch.manual_seed(1)
    x = torch.randn(5, 3)
    c2w = torch.eye(4)[:3].repeat(4, 1, 1)
    c2w[:, :, 3] = torch.randn(4, 3)
    c2w[:, :3, :3] = torch.linalg.qr(torch.randn(3, 3))[0]
    _, t1, s1 = fit_world_to_views(c2w, [0, 1, 2], orientation_method="pca")
    _, t2, s2 = fit_world_to_views(c2w * 0.5, [0, 1, 3], orientation_method="up")
    step = lambda t, s, p: s * (p @ t[:, :3].T + t[:, 3])  # noqa: E731
    t, s = compose_world_fit(t1, s1, t2, s2)
    assert torch.allclose(step(t, s, x), step(t2, s2, step(t1, s1, x)), atol=1e-5)
