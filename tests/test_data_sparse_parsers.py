"""blender-sparse and nerfstudio-sparse: nerfstudio's own parsing, subselected by the sparse split; and the
entry-point module that registers every sparse dataparser with nerfstudio."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from nerfstudio.data.datasets.base_dataset import InputDataset

from dualdiff3d_ns.data.blender_sparse_dataparser import BlenderSparseDataParserConfig
from dualdiff3d_ns.data.nerfstudio_sparse_dataparser import NerfstudioSparseDataParserConfig
from dualdiff3d_ns.data.sparse_split import DataError, SparseSplitConfig, apply_world_fit
from tests.conftest import HANG_S, REPO, needs_open3d, shared_path

SPLITS = ("train", "val", "test")


def outputs(config) -> dict:
    parser = config.setup()
    return {s: parser.get_dataparser_outputs(s) for s in SPLITS}


# ------------------------------------------------------------------------------------------------ blender


def test_blender_sparse_on_lego_picks_three_views_of_the_hundred():
    lego = shared_path("data", "nerf_synthetic", "lego")
    out = outputs(BlenderSparseDataParserConfig(data=lego, split=SparseSplitConfig(num_train_views=3)))
    names = {s: [f.name for f in out[s].image_filenames] for s in SPLITS}
    assert names["train"] == ["r_1.png", "r_50.png", "r_99.png"]  # pool = the 87 non-test views, ends + middle
    assert names["test"] == [f"r_{i}.png" for i in range(0, 100, 8)]
    assert names["val"] == ["r_2.png", "r_98.png"]
    train = out["train"]
    assert (train.cameras.width == 800).all() and (train.cameras.height == 800).all()
    assert float(train.cameras.fx[0]) == pytest.approx(0.5 * 800 / np.tan(0.5 * 0.6911112070083618))
    assert torch.equal(train.alpha_color, torch.ones(3))  # white background, as nerfstudio's Blender parser
    assert train.sparse_split["image_filenames"]["train"] == ["train/r_1.png", "train/r_50.png", "train/r_99.png"]
    assert train.sparse_split["pooled_files"] == ["transforms_train.json"]


def make_blender(root: Path, counts: dict) -> Path:
    """A tiny Blender scene: RGBA 8x8 images, left half transparent; one transforms file per split given."""
    for split, n in counts.items():
        (root / split).mkdir(parents=True)
        frames = []
        for i in range(n):
            rgba = np.zeros((8, 8, 4), np.uint8)
            rgba[:, :, 0] = 200
            rgba[:, 4:, 3] = 255
            Image.fromarray(rgba, "RGBA").save(root / split / f"r_{i}.png")
            pose = np.eye(4)
            pose[:3, 3] = [0.0, -4.0, float(i)]
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": pose.tolist()})
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.69, "frames": frames}))
    return root


def test_blender_sparse_pools_train_then_test_files_in_file_order(tmp_path):
    scene = make_blender(tmp_path / "b", {"train": 5, "test": 4})
    out = outputs(BlenderSparseDataParserConfig(data=scene))
    rel = lambda o: [str(f.relative_to(scene)) for f in o.image_filenames]  # noqa: E731
    # pool: train/r_0..4 then test/r_0..3; test = pool 0, 8; train = 3 spaced over pool 1..7
    assert rel(out["test"]) == ["train/r_0.png", "test/r_3.png"]
    assert rel(out["train"]) == ["train/r_1.png", "train/r_4.png", "test/r_2.png"]
    assert out["train"].sparse_split["pooled_files"] == ["transforms_train.json", "transforms_test.json"]
    assert not set(rel(out["val"])) & (set(rel(out["train"])) | set(rel(out["test"])))


def test_blender_sparse_composites_alpha_on_white_like_nerfstudio(tmp_path):
    scene = make_blender(tmp_path / "b", {"train": 6})
    image = InputDataset(outputs(BlenderSparseDataParserConfig(data=scene))["train"]).get_image_float32(0)
    assert image.shape == (8, 8, 3)
    assert torch.allclose(image[:, :4], torch.ones(8, 4, 3))  # transparent -> white
    assert torch.allclose(image[:, 4:, 0], torch.full((8, 4), 200 / 255))


def test_blender_sparse_errors_name_the_file(tmp_path):
    with pytest.raises(DataError, match="nowhere: data directory not found"):
        BlenderSparseDataParserConfig(data=tmp_path / "nowhere").setup().get_dataparser_outputs("train")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="^transforms_train.json: not found in "):
        BlenderSparseDataParserConfig(data=tmp_path / "empty").setup().get_dataparser_outputs("train")
    scene = make_blender(tmp_path / "b", {"train": 6})
    (scene / "train" / "r_3.png").write_bytes(b"garbage")
    with pytest.raises(DataError, match="^train/r_3.png: unreadable image"):
        BlenderSparseDataParserConfig(data=scene).setup().get_dataparser_outputs("train")


# ------------------------------------------------------------------------------------------------ nerfstudio


def make_nerfstudio(root: Path, n: int = 12, **extra) -> Path:
    """A tiny nerfstudio-data scene: frames listed in reverse order, cameras on a line, 16x12 images."""
    (root / "images").mkdir(parents=True)
    frames = []
    for i in range(n):
        Image.fromarray(np.full((12, 16, 3), 15 * i, np.uint8)).save(root / "images" / f"frame_{i:03d}.png")
        pose = np.eye(4)
        pose[:3, 3] = [0.5 * i, 0.2 * (i % 3), 2.0]
        frames.append({"file_path": f"images/frame_{i:03d}.png", "transform_matrix": pose.tolist()})
    meta = {"fl_x": 20.0, "fl_y": 20.0, "cx": 8.0, "cy": 6.0, "w": 16, "h": 12, "frames": frames[::-1], **extra}
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def file_poses(root: Path) -> torch.Tensor:
    """Every frame's transform_matrix [n, 4, 4], sorted by file name as nerfstudio sorts them."""
    frames = sorted(json.loads((root / "transforms.json").read_text())["frames"], key=lambda f: f["file_path"])
    return torch.tensor([f["transform_matrix"] for f in frames], dtype=torch.float32)


def test_nerfstudio_sparse_selects_the_split_from_every_frame_sorted_by_name(tmp_path):
    scene = make_nerfstudio(tmp_path / "n")
    out = outputs(NerfstudioSparseDataParserConfig(data=scene))
    index = lambda o: [int(f.stem[-3:]) for f in o.image_filenames]  # noqa: E731
    assert index(out["test"]) == [0, 8]
    assert index(out["train"]) == [1, 5, 11]  # pool 1..7, 9..11: positions round(0, 4.5, 9) = 0, 4, 9
    assert index(out["val"]) == [2, 10]
    assert out["train"].cameras.camera_to_worlds[:, :3, 3].abs().max() == pytest.approx(1.0)
    assert (out["train"].cameras.width == 16).all()


def test_nerfstudio_sparse_world_is_fitted_to_training_views_only(tmp_path):
    a = make_nerfstudio(tmp_path / "a")
    b = make_nerfstudio(tmp_path / "b")
    meta = json.loads((b / "transforms.json").read_text())
    for frame in meta["frames"]:  # move the test views 0 and 8 far away
        if frame["file_path"] in ("images/frame_000.png", "images/frame_008.png"):
            frame["transform_matrix"][0][3] += 100.0
    (b / "transforms.json").write_text(json.dumps(meta))
    out_a, out_b = outputs(NerfstudioSparseDataParserConfig(data=a)), outputs(NerfstudioSparseDataParserConfig(data=b))
    for split in ("train", "val"):
        assert torch.equal(out_a[split].cameras.camera_to_worlds, out_b[split].cameras.camera_to_worlds)
        assert torch.equal(out_a[split].dataparser_transform, out_b[split].dataparser_transform)


@pytest.mark.parametrize("applied", [None, [[0.0, 1.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.0]]])
def test_nerfstudio_sparse_transform_maps_back_to_the_original_poses(tmp_path, applied):
    extra = {"applied_transform": applied} if applied else {}
    scene = make_nerfstudio(tmp_path / "n", **extra)
    out = outputs(NerfstudioSparseDataParserConfig(data=scene))
    original = file_poses(scene)
    if applied:  # nerfstudio's "original" space is the one before applied_transform
        A = torch.cat([torch.tensor(applied), torch.tensor([[0.0, 0.0, 0.0, 1.0]])])
        original = torch.linalg.inv(A) @ original
    for split in SPLITS:
        back = out[split].transform_poses_to_original_space(out[split].cameras.camera_to_worlds, "opengl")
        index = [int(f.stem[-3:]) for f in out[split].image_filenames]
        torch.testing.assert_close(back, original[index, :3], atol=1e-5, rtol=1e-5)


def test_points_move_with_the_cameras(tmp_path):
    # SfM points get the same world fit as the cameras: camera centres used as points land on the cameras.
    scene = make_nerfstudio(tmp_path / "n")
    out = outputs(NerfstudioSparseDataParserConfig(data=scene))["train"]
    centres = file_poses(scene)[[1, 5, 11], :3, 3]
    moved = apply_world_fit(centres, out.dataparser_transform, out.dataparser_scale)
    torch.testing.assert_close(moved, out.cameras.camera_to_worlds[:, :3, 3], atol=1e-5, rtol=1e-5)


def test_nerfstudio_sparse_passes_sfm_points_through(tmp_path):
    needs_open3d()  # nerfstudio's nerfstudio-format parser reads the points with open3d
    from plyfile import PlyData, PlyElement

    scene = make_nerfstudio(tmp_path / "n", ply_file_path="sparse_pc.ply")
    centres = file_poses(scene)[:, :3, 3].numpy()
    vertices = np.array([(*c, 255, 0, 0) for c in centres],
                        dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    PlyData([PlyElement.describe(vertices, "vertex")]).write(str(scene / "sparse_pc.ply"))
    out = outputs(NerfstudioSparseDataParserConfig(data=scene, load_3D_points=True))["train"]
    torch.testing.assert_close(out.metadata["points3D_xyz"][[1, 5, 11]], out.cameras.camera_to_worlds[:, :3, 3],
                               atol=1e-5, rtol=1e-5)


def test_nerfstudio_sparse_errors_name_the_file(tmp_path):
    with pytest.raises(DataError, match="nowhere: data directory not found"):
        NerfstudioSparseDataParserConfig(data=tmp_path / "nowhere").setup().get_dataparser_outputs("train")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="^transforms.json: not found in "):
        NerfstudioSparseDataParserConfig(data=tmp_path / "empty").setup().get_dataparser_outputs("train")
    scene = make_nerfstudio(tmp_path / "own", train_filenames=["images/frame_001.png"])
    with pytest.raises(DataError, match="transforms.json: defines its own split \\(train_filenames\\)"):
        NerfstudioSparseDataParserConfig(data=scene).setup().get_dataparser_outputs("train")
    scene = make_nerfstudio(tmp_path / "few", n=4)
    with pytest.raises(DataError, match="num_train_views=5: must be between 1 and the 3 non-test images"):
        NerfstudioSparseDataParserConfig(data=scene, split=SparseSplitConfig(num_train_views=5)).setup()\
            .get_dataparser_outputs("train")


# ------------------------------------------------------------------------------------------------ entry points


def test_entry_point_module_loads_while_nerfstudio_builds_its_dataparser_list():
    # nerfstudio imports entry points from inside base_datamanager's import; a cycle would fail right here.
    env = dict(os.environ)
    env["NERFSTUDIO_DATAPARSER_CONFIGS"] = (
        "blender-sparse=dualdiff3d_ns.data.dataparser_configs:blender_sparse,"
        "nerfstudio-sparse=dualdiff3d_ns.data.dataparser_configs:nerfstudio_sparse"
    )
    code = (
        "import nerfstudio.data.datamanagers.full_images_datamanager\n"
        "from nerfstudio.configs.dataparser_configs import all_dataparsers as d\n"
        "print(*(type(d[k]).__name__ for k in ('llff-data', 'blender-sparse', 'nerfstudio-sparse')))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO, timeout=HANG_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[-3:] == [
        "LLFFDataParserConfig", "BlenderSparseDataParserConfig", "NerfstudioSparseDataParserConfig"
    ]
