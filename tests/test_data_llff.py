"""llff-data: LLFF's poses_bounds.npy + images read into nerfstudio cameras with the sparse split; bad scenes give
one clear error naming the file or field, and nothing is written."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig, llff_to_opengl
from dualdiff3d_ns.data.sparse_split import DataError, SparseSplitConfig
from tests.conftest import shared_path

FERN_FOCAL_FULL_RES = 3260.52633  # poses_bounds.npy hwf of fern, at 4032 px width


def parse(data: Path, which: str = "train", **config):
    return LLFFDataParserConfig(data=data, **config).setup().get_dataparser_outputs(which)


def parse_tiny(data: Path, which: str = "train", **config):
    config.setdefault("downscale_factor", 1)  # the tiny scenes are written at their final size, in images/
    return parse(data, which, **config)


def make_scene(root: Path, n: int = 10, folder: str = "images", size=(16, 12), hwf=(12.0, 16.0, 14.0)) -> Path:
    """A tiny valid LLFF scene: n flat-colour PNGs and cameras on a line looking along LLFF's -back axis."""
    (root / folder).mkdir(parents=True)
    rows = []
    for i in range(n):
        Image.fromarray(np.full((size[1], size[0], 3), 10 * i, np.uint8)).save(root / folder / f"img_{i:03d}.png")
        pose = np.zeros((3, 5))
        pose[:, :3] = np.eye(3)  # LLFF camera axes (down, right, back) = world x, y, z
        pose[:, 3] = [0.0, 0.1 * i, 0.0]
        pose[:, 4] = hwf
        rows.append(np.concatenate([pose.ravel(), [2.0 + 0.01 * i, 20.0]]))
    np.save(root / "poses_bounds.npy", np.array(rows))
    return root


def listing(root: Path):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


# ------------------------------------------------------------------------------------------------ real fern


@pytest.fixture(scope="module")
def fern() -> Path:
    return shared_path("data", "llff", "fern")


def test_fern_three_training_views(fern):
    out = parse(fern)  # the default config: images_8/
    assert [f.name for f in out.image_filenames] == ["IMG_4027.png", "IMG_4036.png", "IMG_4045.png"]  # 1, 10, 19
    cams = out.cameras
    assert len(cams) == 3
    assert (cams.width == 504).all() and (cams.height == 378).all()
    assert torch.allclose(cams.fx, torch.full_like(cams.fx, FERN_FOCAL_FULL_RES * 504 / 4032), rtol=1e-5)
    c2w = cams.camera_to_worlds
    assert torch.isfinite(c2w).all()
    assert c2w[:, :, 3].abs().max() <= 1.0 + 1e-5  # cameras fit in [-1, 1]
    rotations = c2w[:, :, :3]
    assert torch.allclose(rotations @ rotations.transpose(1, 2), torch.eye(3).expand(3, 3, 3), atol=1e-4)
    meta = out.metadata
    assert "points3D_xyz" not in meta  # LLFF has no SfM points
    assert isinstance(meta["near"], float) and isinstance(meta["far"], float) and 0 < meta["near"] < meta["far"]
    # LLFF bounds scale with the camera positions: fern's raw near/far are 16.99..80.0 world units
    assert meta["near"] == pytest.approx(17.54 * out.dataparser_scale, rel=0.01)  # min over train views 1, 10, 19
    assert meta["far"] == pytest.approx(78.72 * out.dataparser_scale, rel=0.01)
    assert isinstance(meta["scene_scale"], float) and meta["scene_scale"] > 0
    assert meta["sparse_split"]["test"] == [0, 8, 16]


def test_fern_cameras_look_forward_and_up_is_up(fern):
    c2w = parse(fern).cameras.camera_to_worlds
    up, back = c2w[:, :, 1], c2w[:, :, 2]
    assert (up[:, 2] > 0.95).all()  # orientation "up": the cameras' up axis is the world's +z
    forward = -back
    assert (forward @ forward.mean(0) > 0.95).all()  # a forward-facing capture: all look the same way


def test_fern_splits_hold_only_their_views(fern):
    parser = LLFFDataParserConfig(data=fern).setup()
    names = {s: [f.name for f in parser.get_dataparser_outputs(s).image_filenames] for s in ("train", "val", "test")}
    assert names["test"] == ["IMG_4026.png", "IMG_4034.png", "IMG_4042.png"]  # 0, 8, 16
    assert names["val"] == ["IMG_4028.png", "IMG_4044.png"]  # 2, 18: held out
    assert not set(names["test"]) & (set(names["train"]) | set(names["val"]))
    assert not set(names["train"]) & set(names["val"])


def test_no_test_pose_shapes_what_training_sees(fern, tmp_path):
    # Same scene, test poses (0, 8, 16) thrown far away: training and validation data must not change.
    moved = tmp_path / "fern"
    moved.mkdir()
    os.symlink(fern / "images_8", moved / "images_8")
    poses = np.load(fern / "poses_bounds.npy")
    poses[[0, 8, 16], 3] += 1000.0
    poses[[0, 8, 16], 8] -= 500.0
    np.save(moved / "poses_bounds.npy", poses)
    for split in ("train", "val"):
        a, b = parse(fern, split), parse(moved, split)
        assert torch.equal(a.cameras.camera_to_worlds, b.cameras.camera_to_worlds)
        assert torch.equal(a.dataparser_transform, b.dataparser_transform) and a.dataparser_scale == b.dataparser_scale
        assert (a.metadata["near"], a.metadata["far"]) == (b.metadata["near"], b.metadata["far"])
        assert torch.equal(a.metadata["init_aabb"], b.metadata["init_aabb"])
    assert not torch.equal(parse(fern, "test").cameras.camera_to_worlds, parse(moved, "test").cameras.camera_to_worlds)


def test_nerfstudio_datamanager_trains_on_train_views_and_evaluates_on_val_or_test(fern):
    from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanagerConfig

    dataparser = LLFFDataParserConfig(data=fern, split=SparseSplitConfig(num_train_views=3))
    expected = {"val": ["IMG_4028.png", "IMG_4044.png"], "test": ["IMG_4026.png", "IMG_4034.png", "IMG_4042.png"]}
    for test_mode, eval_names in expected.items():
        manager = FullImageDatamanagerConfig(dataparser=dataparser, cache_images="cpu").setup(
            device="cpu", test_mode=test_mode
        )
        train_names = [f.name for f in manager.train_dataset.image_filenames]
        assert train_names == ["IMG_4027.png", "IMG_4036.png", "IMG_4045.png"]
        assert [f.name for f in manager.eval_dataset.image_filenames] == eval_names


def test_the_run_directory_gets_sparse_split_json(fern, tmp_path):
    out = parse(fern)
    out.save_dataparser_transform(tmp_path / "dataparser_transforms.json")
    split = json.loads((tmp_path / "sparse_split.json").read_text())
    assert split["train"] == [1, 10, 19] and split["test"] == [0, 8, 16]
    assert split["image_filenames"]["test"] == [f"images_8/IMG_40{i}.png" for i in (26, 34, 42)]
    assert split["dataparser"] == "llff-data"


# -------------------------------------------------------------------------------------- conventions, folders


def test_llff_axes_become_opengl_axes():
    # A hand-made LLFF camera: (down, right, back) columns = world (-z, x, -y), centre (1, 2, 3).
    down, right, back = np.array([0, 0, -1.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0])
    llff = np.stack([down, right, back, [1.0, 2.0, 3.0]], axis=-1)
    gl = llff_to_opengl(llff)
    np.testing.assert_allclose(gl[:, 0], right)  # x: right
    np.testing.assert_allclose(gl[:, 1], -down)  # y: up
    np.testing.assert_allclose(gl[:, 2], back)  # z: back (the camera looks down -z)
    np.testing.assert_allclose(gl[:, 3], [1.0, 2.0, 3.0])
    assert np.linalg.det(gl[:, :3]) == pytest.approx(1.0)
    # a point straight ahead of the camera, above the centre in the image, is at -z and +y in its OpenGL frame
    point = np.array([1.0, 2.0, 3.0]) - 5.0 * back + 0.5 * (-down)
    local = gl[:, :3].T @ (point - gl[:, 3])
    np.testing.assert_allclose(local, [0.0, 0.5, -5.0], atol=1e-12)


def test_raw_poses_pass_through_without_normalisation(tmp_path):
    scene = make_scene(tmp_path / "s")
    out = parse_tiny(scene, orientation_method="none", center_method="none", auto_scale_poses=False)
    c2w = out.cameras.camera_to_worlds[0]
    # LLFF identity axes (down, right, back) = (x, y, z)  ->  OpenGL (right, up, back) = (y, -x, z)
    torch.testing.assert_close(c2w[:, :3], torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    torch.testing.assert_close(c2w[:, 3], torch.tensor([0.0, 0.1, 0.0]))  # image 1 is the first training view
    assert out.metadata["near"] == pytest.approx(2.01) and out.metadata["far"] == pytest.approx(20.0)


def test_focal_follows_the_actual_image_width(tmp_path):
    scene = make_scene(tmp_path / "s", size=(16, 12), hwf=(48.0, 64.0, 56.0))  # hwf of a 4x larger original
    out = parse_tiny(scene, downscale_factor=1)
    assert float(out.cameras.fx[0]) == pytest.approx(56.0 * 16 / 64)
    assert (int(out.cameras.width[0]), int(out.cameras.height[0])) == (16, 12)
    assert float(out.cameras.cx[0]) == 8.0 and float(out.cameras.cy[0]) == 6.0


def test_auto_downscale_prefers_images_8_and_else_reads_images(tmp_path):
    scene = make_scene(tmp_path / "s")
    assert parse_tiny(scene, downscale_factor=None).image_filenames[0].parent.name == "images"
    make_scene(tmp_path / "t", folder="images_8", size=(16, 12))
    (tmp_path / "t" / "images").mkdir()
    assert parse_tiny(tmp_path / "t", downscale_factor=None).image_filenames[0].parent.name == "images_8"


def test_missing_images_n_is_downscaled_from_images_once(tmp_path):
    scene = make_scene(tmp_path / "s", size=(32, 24), hwf=(24.0, 32.0, 30.0))
    cache = tmp_path / "cache"
    out = parse_tiny(scene, downscale_factor=4, downscale_cache_dir=cache)
    assert (int(out.cameras.width[0]), int(out.cameras.height[0])) == (8, 6)
    assert float(out.cameras.fx[0]) == pytest.approx(30.0 / 4)
    assert all(f.is_relative_to(cache) for f in out.image_filenames)
    with Image.open(out.image_filenames[0]) as image:
        assert image.size == (8, 6)
    assert listing(scene) == listing(make_scene(tmp_path / "fresh", size=(32, 24), hwf=(24.0, 32.0, 30.0)))
    stamp = out.image_filenames[0].stat().st_mtime_ns
    again = parse_tiny(scene, downscale_factor=4, downscale_cache_dir=cache)
    assert again.image_filenames == out.image_filenames and out.image_filenames[0].stat().st_mtime_ns == stamp


def test_a_failed_parse_makes_no_downscaled_copy(tmp_path):
    scene = make_scene(tmp_path / "s", size=(32, 24), hwf=(24.0, 32.0, 30.0))
    cache = tmp_path / "cache"
    with pytest.raises(DataError, match="num_train_views"):
        parse_tiny(scene, downscale_factor=4, downscale_cache_dir=cache, split=SparseSplitConfig(num_train_views=20))
    assert not cache.exists()


# ------------------------------------------------------------------------------------------------ bad input


def expect_error(scene: Path, pattern: str, **config):
    before = listing(scene) if scene.exists() else None
    with pytest.raises(DataError, match=pattern) as err:
        parse_tiny(scene, **config)
    assert "\n" not in str(err.value), "one line"
    if before is not None:
        assert listing(scene) == before, "nothing may be written"
    return str(err.value)


def test_missing_data_directory(tmp_path):
    expect_error(tmp_path / "nowhere", r"nowhere: data directory not found")


def test_empty_data_directory(tmp_path):
    (tmp_path / "empty").mkdir()
    expect_error(tmp_path / "empty", r"empty: empty directory \(expected poses_bounds.npy")


def test_missing_poses_bounds(tmp_path):
    scene = make_scene(tmp_path / "s")
    (scene / "poses_bounds.npy").unlink()
    expect_error(scene, r"^poses_bounds.npy: not found in ")


def test_missing_image_folder(tmp_path):
    scene = make_scene(tmp_path / "s", folder="images_3")  # 3 does not divide 8: nothing to make images_8/ from
    expect_error(scene, r"no images_8/, images/ or images_k/ with k dividing 8 folder \(found images_3/\)",
                 downscale_factor=8)


def test_images_n_is_made_from_a_finer_images_k(tmp_path):
    """LLFF's release has only images_8/ (504x378): downscale_factor 16 reads it at half size (252x189)."""
    scene = make_scene(tmp_path / "s", folder="images_4", size=(16, 12))
    cache = tmp_path / "cache"
    out = parse_tiny(scene, downscale_factor=8, downscale_cache_dir=cache)
    assert out.image_filenames[0].parent.name == "images_8" and out.image_filenames[0].is_relative_to(cache)
    assert (int(out.cameras.width[0]), int(out.cameras.height[0])) == (8, 6)
    with Image.open(out.image_filenames[0]) as image:
        assert image.size == (8, 6)
    assert sorted(p.name for p in scene.iterdir()) == ["images_4", "poses_bounds.npy"]  # the scene is untouched


def test_image_count_differs_from_pose_rows(tmp_path):
    scene = make_scene(tmp_path / "s", n=20, folder="images_8")
    np.save(scene / "poses_bounds.npy", np.load(scene / "poses_bounds.npy")[:17])
    message = expect_error(scene, "poses_bounds.npy", downscale_factor=8)
    assert message == "poses_bounds.npy: expected 20 rows (one per image in images_8/), found 17"


def test_wrong_poses_bounds_shape(tmp_path):
    scene = make_scene(tmp_path / "s")
    np.save(scene / "poses_bounds.npy", np.zeros((10, 15)))
    expect_error(scene, r"poses_bounds.npy: expected shape \(N, 17\).*found \(10, 15\)")


def test_corrupt_poses_bounds_file(tmp_path):
    scene = make_scene(tmp_path / "s")
    (scene / "poses_bounds.npy").write_bytes(b"not a numpy file")
    expect_error(scene, r"poses_bounds.npy: unreadable")


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_poses(tmp_path, value):
    scene = make_scene(tmp_path / "s")
    poses = np.load(scene / "poses_bounds.npy")
    poses[3, 7] = value
    np.save(scene / "poses_bounds.npy", poses)
    expect_error(scene, r"poses_bounds.npy: non-finite values \(NaN/inf\) in row\(s\) \[3\]")


def test_bounds_out_of_order(tmp_path):
    scene = make_scene(tmp_path / "s")
    poses = np.load(scene / "poses_bounds.npy")
    poses[2, 15:] = [5.0, 1.0]
    np.save(scene / "poses_bounds.npy", poses)
    expect_error(scene, r"poses_bounds.npy: bounds must satisfy 0 < near < far, not in row\(s\) \[2\]")


def test_garbage_image(tmp_path):
    scene = make_scene(tmp_path / "s")
    (scene / "images" / "img_004.png").write_bytes(b"\x89PNG not really")
    expect_error(scene, r"^images/img_004.png: unreadable image")


def test_truncated_image(tmp_path):
    scene = make_scene(tmp_path / "s", size=(64, 48))
    noisy = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    Image.fromarray(noisy).save(scene / "images" / "img_007.png")
    data = (scene / "images" / "img_007.png").read_bytes()
    (scene / "images" / "img_007.png").write_bytes(data[: len(data) // 2])
    expect_error(scene, r"^images/img_007.png: unreadable image")


def test_an_image_of_another_size(tmp_path):
    scene = make_scene(tmp_path / "s")
    Image.fromarray(np.zeros((10, 16, 3), np.uint8)).save(scene / "images" / "img_005.png")
    expect_error(scene, r"images/img_005.png: image is 16x10, expected 16x12 like 9 of the 10 images")


def test_only_the_first_image_of_another_size_is_the_one_blamed(tmp_path):
    scene = make_scene(tmp_path / "s")
    Image.fromarray(np.zeros((10, 16, 3), np.uint8)).save(scene / "images" / "img_000.png")
    expect_error(scene, r"images/img_000.png: image is 16x10, expected 16x12 like 9 of the 10 images")


def test_a_truncated_image_is_named_at_set_up(tmp_path):
    scene = make_scene(tmp_path / "s")
    path = scene / "images" / "img_003.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (12, 16, 3), dtype=np.uint8)).save(path)
    path.write_bytes(path.read_bytes()[:-40])  # header intact, pixel data cut: only a full decode sees it
    expect_error(scene, r"images/img_003.png: unreadable image")


def test_16_bit_images_are_refused(tmp_path):
    scene = make_scene(tmp_path / "s")
    Image.fromarray(np.full((12, 16), 40000, np.uint16)).save(scene / "images" / "img_002.png")
    expect_error(scene, r"images/img_002.png: 16-bit image")


def test_transparent_pixels_are_refused_and_opaque_alpha_is_ignored(tmp_path):
    scene = make_scene(tmp_path / "s")
    rgba = np.full((12, 16, 4), 255, np.uint8)
    Image.fromarray(rgba).save(scene / "images" / "img_004.png")
    parse_tiny(scene)  # fully opaque: fine
    rgba[0, 0, 3] = 0
    Image.fromarray(rgba).save(scene / "images" / "img_004.png")
    expect_error(scene, r"images/img_004.png: RGBA image with transparent pixels \(alpha down to 0\)")


def test_grayscale_is_read_as_is_and_palette_images_through_an_rgb_copy(tmp_path):
    scene = make_scene(tmp_path / "s")
    Image.fromarray(np.full((12, 16), 90, np.uint8)).save(scene / "images" / "img_001.png")
    assert parse_tiny(scene).image_filenames[0].parent == scene / "images"  # L: nerfstudio repeats it to RGB
    Image.fromarray(np.full((12, 16, 3), 90, np.uint8)).convert("P", palette=Image.Palette.ADAPTIVE).save(scene / "images" / "img_006.png")
    cache = tmp_path / "cache"
    out = parse_tiny(scene, downscale_cache_dir=cache, split=SparseSplitConfig(train_views=[6]))
    assert out.image_filenames[0].is_relative_to(cache)
    with Image.open(out.image_filenames[0]) as image:
        assert image.mode == "RGB" and image.getpixel((0, 0)) == (90, 90, 90)


@pytest.mark.parametrize("rotation, problem", [(np.zeros((3, 3)), "not orthonormal"),
                                               (np.diag([1.0, 1.0, -1.0]), "a reflection")])
def test_a_pose_that_is_no_rotation_names_its_image(tmp_path, rotation, problem):
    scene = make_scene(tmp_path / "s")
    rows = np.load(scene / "poses_bounds.npy")
    pose = rows[7, :15].reshape(3, 5)
    pose[:, :3] = rotation
    rows[7, :15] = pose.ravel()
    np.save(scene / "poses_bounds.npy", rows)
    expect_error(scene, rf"poses_bounds.npy: the pose of image 7 \(images/img_007.png\) has an invalid rotation: {problem}")


def test_images_that_do_not_match_hwf(tmp_path):
    scene = make_scene(tmp_path / "s", size=(16, 16), hwf=(12.0, 16.0, 14.0))
    expect_error(scene, r"images/: images are 16x16 but poses_bounds.npy's hwf says 16x12")


@pytest.mark.parametrize("n", [0, 9])
def test_impossible_number_of_training_views(tmp_path, n):
    scene = make_scene(tmp_path / "s", n=10)  # test = 0, 8: 8 images left
    expect_error(scene, rf"split.num_train_views={n}: must be between 1 and the 8 non-test images",
                 split=SparseSplitConfig(num_train_views=n))


def test_unknown_split_name(tmp_path):
    scene = make_scene(tmp_path / "s")
    with pytest.raises(DataError, match="unknown split 'eval'"):
        parse_tiny(scene, "eval")
