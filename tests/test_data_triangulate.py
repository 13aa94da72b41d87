"""init=triangulated (dualdiff3d_ns.data.triangulate): the points of a synthetic scene whose geometry is known come
back where they are, through nerfstudio's camera convention; only the training images are read; the second run reads
the cache; a scene without texture falls back to random points."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.scene_box import SceneBox

from dualdiff3d_ns.data import triangulate
from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig
from dualdiff3d_ns.data.sparse_split import SPLIT_VIEWS_KEY, SplitViews
from dualdiff3d_ns.data.triangulate import TriangulationConfig, colmap_cam_from_world, triangulate_views
from dualdiff3d_ns.model import DualDiff3DModelConfig

PLANE_Z = -6.0
"""The synthetic scene: a textured plane z = PLANE_Z (world), seen by cameras near the origin looking down -z."""
SIZE = (192, 144)
FOCAL = 160.0


def texture(size: int = 512, seed: int = 0) -> np.ndarray:
    """Multi-scale random texture (uint8 RGB): corners at every scale, so SIFT and ZNCC both find structure."""
    rng = np.random.default_rng(seed)
    out = np.zeros((size, size, 3), np.float32)
    for cells in (8, 16, 32, 64):
        small = rng.random((cells, cells, 3)).astype(np.float32)
        out += cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    out = (out - out.min()) / (out.max() - out.min())
    return (out * 255).astype(np.uint8)


def camera_to_world(center, yaw_deg: float = 0.0, pitch_deg: float = 0.0) -> np.ndarray:
    """nerfstudio (OpenGL) c2w [3, 4] at `center`, looking down -z, turned by yaw (about y) and pitch (about x)."""
    y, p = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    return np.hstack([ry @ rx, np.asarray(center, float)[:, None]])


def render_plane(c2w: np.ndarray, tex: np.ndarray, size=SIZE, focal=FOCAL, extent: float = 8.0) -> np.ndarray:
    """The plane's image in a nerfstudio camera (pixel centres at i + 0.5, principal point at the image centre)."""
    w, h = size
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    dirs_cam = np.stack([(xs - w / 2) / focal, -(ys - h / 2) / focal, -np.ones_like(xs)], -1)  # OpenGL: y up, -z
    dirs = dirs_cam @ c2w[:, :3].T
    t = (PLANE_Z - c2w[2, 3]) / dirs[..., 2]
    hit = c2w[:, 3] + dirs * t[..., None]
    n = tex.shape[0]
    u = ((hit[..., 0] / extent + 0.5) * n).astype(np.float32)
    v = ((hit[..., 1] / extent + 0.5) * n).astype(np.float32)
    return cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


POSES = [camera_to_world([0.0, 0.0, 0.0]), camera_to_world([0.6, 0.1, 0.0], yaw_deg=4.0),
         camera_to_world([0.1, 0.5, 0.2], yaw_deg=-2.0, pitch_deg=3.0)]


def plane_views(root: Path, image_scale: int = 1) -> SplitViews:
    """Three views of the plane; with image_scale > 1 the files are that much larger than the cameras say (a
    dataparser's finer source images)."""
    root.mkdir(parents=True, exist_ok=True)
    tex = texture()
    files = []
    for i, c2w in enumerate(POSES):
        size = (SIZE[0] * image_scale, SIZE[1] * image_scale)
        image = render_plane(c2w, tex, size=size, focal=FOCAL * image_scale)
        Image.fromarray(image).save(root / f"view_{i}.png")
        files.append(root / f"view_{i}.png")
    cameras = Cameras(camera_to_worlds=torch.from_numpy(np.stack(POSES)).float(), fx=FOCAL, fy=FOCAL,
                      cx=SIZE[0] / 2, cy=SIZE[1] / 2, width=SIZE[0], height=SIZE[1],
                      camera_type=CameraType.PERSPECTIVE)
    return SplitViews(image_filenames=files, cameras=cameras)


def test_the_colmap_camera_looks_down_plus_z_with_y_down():
    c2w = camera_to_world([1.0, 2.0, 3.0], yaw_deg=10.0)
    cam_from_world = colmap_cam_from_world(c2w)
    ahead = c2w[:, 3] - 4.0 * c2w[:, 2]  # 4 units in front of a nerfstudio camera (it looks down its -z axis)
    above = ahead + 1.0 * c2w[:, 1]  # its up axis
    cam = lambda x: cam_from_world[:, :3] @ x + cam_from_world[:, 3]  # noqa: E731
    np.testing.assert_allclose(cam(ahead), [0.0, 0.0, 4.0], atol=1e-9)
    np.testing.assert_allclose(cam(above), [0.0, -1.0, 4.0], atol=1e-9)  # up in the world is -y (down) in COLMAP
    np.testing.assert_allclose(cam(c2w[:, 3]), 0.0, atol=1e-9)  # the camera centre


@pytest.mark.parametrize("method,tolerance,least", [("sparse", 0.01, 50), ("stereo", 0.02, 2000)])
def test_the_points_of_a_known_plane_come_back_on_the_plane(tmp_path, method, tolerance, least):
    views = plane_views(tmp_path / "views")
    found = triangulate_views(views, TriangulationConfig(method=method, cache_dir=tmp_path / "cache"))
    assert len(found) >= least, found.record
    depth = np.abs(found.xyz[:, 2] - PLANE_Z) / abs(PLANE_Z)
    # Stated tolerance: 95 % of the points within 1 % (sparse) / 2 % (stereo) of their depth from the plane.
    assert np.quantile(depth, 0.95) <= tolerance, np.quantile(depth, [0.5, 0.95, 1.0])
    # Colours come from the images: not a constant, in the texture's range.
    assert found.rgb.dtype == np.uint8 and found.rgb.std() > 5


def test_finer_source_images_are_read_with_intrinsics_scaled_to_their_size(tmp_path):
    coarse = plane_views(tmp_path / "coarse")
    fine = plane_views(tmp_path / "fine", image_scale=2)
    views = SplitViews(image_filenames=coarse.image_filenames, cameras=coarse.cameras,
                       source_filenames=fine.image_filenames)
    found = triangulate_views(views, TriangulationConfig(cache_dir=tmp_path / "cache"))
    assert found.record["read_size"] == [[2 * SIZE[0], 2 * SIZE[1]]] * 3
    assert found.record["images"] == [str(p) for p in fine.image_filenames]
    depth = np.abs(found.xyz[:, 2] - PLANE_Z) / abs(PLANE_Z)
    assert len(found) >= 50 and np.quantile(depth, 0.95) <= 0.01


def test_the_second_run_reads_the_cache(tmp_path, monkeypatch):
    views = plane_views(tmp_path / "views")
    config = TriangulationConfig(cache_dir=tmp_path / "cache")
    first = triangulate_views(views, config)
    assert first.record["cache"] == "miss"

    def fail(*args, **kwargs):
        raise AssertionError("recomputed instead of reading the cache")

    monkeypatch.setattr(triangulate, "_sparse", fail)
    second = triangulate_views(views, config)
    assert second.record["cache"] == "hit"
    np.testing.assert_array_equal(second.xyz, first.xyz)
    np.testing.assert_array_equal(second.rgb, first.rgb)
    # The same images elsewhere (another folder, other file times: a scene copied to another machine) are the same
    # entry; an image whose content changed is not.
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "views", moved)
    copied = SplitViews(image_filenames=[moved / Path(f).name for f in views.image_filenames], cameras=views.cameras)
    os.utime(copied.image_filenames[0], ns=(1, 1))
    assert triangulate_views(copied, config).record["cache"] == "hit"
    monkeypatch.undo()
    Image.fromarray(255 - np.asarray(Image.open(copied.image_filenames[0]))).save(copied.image_filenames[0])
    assert triangulate_views(copied, config).record["cache"] == "miss"
    # Another setting is another cache entry.
    other = triangulate_views(views, TriangulationConfig(cache_dir=tmp_path / "cache", max_reprojection_px=1.0))
    assert other.record["cache"] == "miss"


def llff_plane_scene(root: Path, n: int = 12) -> Path:
    """An LLFF scene of the plane: n views on a small arc (poses_bounds.npy, images/)."""
    (root / "images").mkdir(parents=True)
    tex = texture()
    rows = []
    for i in range(n):
        c2w = camera_to_world([0.08 * i - 0.4, 0.03 * (i % 3), 0.0], yaw_deg=0.5 * i - 3.0)
        Image.fromarray(render_plane(c2w, tex)).save(root / "images" / f"img_{i:03d}.png")
        # LLFF axes (down, right, back) from OpenGL's (right, up, back).
        llff = np.stack([-c2w[:, 1], c2w[:, 0], c2w[:, 2], c2w[:, 3]], axis=1)
        pose = np.hstack([llff, np.array([[SIZE[1]], [SIZE[0]], [FOCAL]])])
        rows.append(np.concatenate([pose.ravel(), [4.0, 12.0]]))
    np.save(root / "poses_bounds.npy", np.array(rows))
    return root


def test_only_the_training_images_are_opened(tmp_path, monkeypatch):
    scene = llff_plane_scene(tmp_path / "scene")
    parser = LLFFDataParserConfig(data=scene, downscale_factor=1).setup()
    train = parser.get_dataparser_outputs("train")
    others = {Path(f).name for s in ("val", "test") for f in parser.get_dataparser_outputs(s).image_filenames}
    opened = []
    real_open = Image.open

    def spy(path, *args, **kwargs):
        opened.append(Path(path).name)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(triangulate.Image, "open", spy)
    views = train.metadata[SPLIT_VIEWS_KEY]
    found = triangulate_views(views, TriangulationConfig(cache_dir=tmp_path / "cache"))
    train_names = {Path(f).name for f in train.image_filenames}
    assert set(opened) == train_names and not set(opened) & others
    assert [Path(p).name for p in found.record["images"]] == sorted(train_names)
    assert len(found) > 0
    # The test and val splits' own views are theirs: the model is only ever given the train split's.
    assert {Path(f).name for f in parser.get_dataparser_outputs("test").metadata[SPLIT_VIEWS_KEY].image_filenames} <= others


def test_a_scene_without_texture_falls_back_to_random_points(tmp_path):
    root = tmp_path / "flat"
    root.mkdir()
    files = []
    for i in range(3):
        Image.fromarray(np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)).save(root / f"v{i}.png")
        files.append(root / f"v{i}.png")
    cameras = Cameras(camera_to_worlds=torch.from_numpy(np.stack(POSES)).float(), fx=FOCAL, fy=FOCAL,
                      cx=SIZE[0] / 2, cy=SIZE[1] / 2, width=SIZE[0], height=SIZE[1])
    views = SplitViews(image_filenames=files, cameras=cameras)
    aabb = torch.tensor([[-1.0, -1.0, -8.0], [1.0, 1.0, -4.0]])
    config = DualDiff3DModelConfig(rasterizer_backend="torch", init="triangulated", num_random=300,
                                   triangulation=TriangulationConfig(cache_dir=tmp_path / "cache"))
    model = config.setup(scene_box=SceneBox(aabb=aabb), num_train_data=3,
                         metadata={"init_aabb": aabb, SPLIT_VIEWS_KEY: views})
    assert model.num_points == 300
    assert model.init_record["used_points"] == 0 and model.init_record["random_points"] == 300
    means = model.means.detach()
    assert bool(((means >= aabb[0]) & (means <= aabb[1])).all())


def test_triangulated_points_come_first_and_are_capped_at_num_random(tmp_path):
    views = plane_views(tmp_path / "views")
    aabb = torch.tensor([[-4.0, -4.0, -8.0], [4.0, 4.0, -4.0]])
    config = DualDiff3DModelConfig(rasterizer_backend="torch", init="triangulated", num_random=40,
                                   triangulation=TriangulationConfig(cache_dir=tmp_path / "cache"))
    model = config.setup(scene_box=SceneBox(aabb=aabb), num_train_data=3,
                         metadata={"init_aabb": aabb, SPLIT_VIEWS_KEY: views})
    assert model.num_points == 40 and model.init_record["random_points"] == 0
    depth = (model.means.detach()[:, 2] - PLANE_Z).abs() / abs(PLANE_Z)
    assert float(torch.quantile(depth, 0.9)) <= 0.01


def test_init_triangulated_without_the_training_views_is_one_clear_error():
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    config = DualDiff3DModelConfig(rasterizer_backend="torch", init="triangulated")
    with pytest.raises(ValueError, match="init=triangulated needs a dataparser of this plugin"):
        config.setup(scene_box=SceneBox(aabb=aabb), num_train_data=3, metadata={"init_aabb": aabb})


def test_an_out_of_range_setting_is_one_line_naming_the_flag():
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    config = DualDiff3DModelConfig(rasterizer_backend="torch", init="triangulated",
                                   triangulation=TriangulationConfig(stereo_neighbors=1))
    with pytest.raises(ValueError, match=r"pipeline\.model\.triangulation\.stereo_neighbors=1: must be an integer "
                                         r">= 2 .*--pipeline\.model\.triangulation\.stereo-neighbors"):
        config.setup(scene_box=SceneBox(aabb=aabb), num_train_data=3, metadata={"init_aabb": aabb})


def test_the_deprecated_random_init_flag_still_chooses_the_init(tmp_path):
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    config = DualDiff3DModelConfig(rasterizer_backend="torch", random_init=True, num_random=50)  # init stays default
    model = config.setup(scene_box=SceneBox(aabb=aabb), num_train_data=3, metadata={"init_aabb": aabb})
    assert model.init_method() == "random" and model.num_points == 50 and model.init_record is None
    seeds = (torch.rand(6, 3), torch.full((6, 3), 200, dtype=torch.uint8))
    config = DualDiff3DModelConfig(rasterizer_backend="torch", random_init=False)
    model = config.setup(scene_box=SceneBox(aabb=aabb), num_train_data=3, metadata={"init_aabb": aabb},
                         seed_points=seeds)
    assert model.init_method() == "dataparser" and model.num_points == 6


def test_the_paper_random_init_preset_is_dualdiff3d_from_random_points():
    from dualdiff3d_ns.method_configs import build_trainer_config, load_preset

    assert build_trainer_config("dualdiff3d").pipeline.model.init == "triangulated"
    assert build_trainer_config("dualdiff3d-plain").pipeline.model.triangulation.method == "stereo"
    preset = load_preset("paper-random-init")
    assert preset.method_name == "dualdiff3d" and preset.pipeline.model.init == "random"


def test_distorted_or_fisheye_cameras_are_one_line_naming_the_image(tmp_path):
    views = plane_views(tmp_path / "views")
    distorted = SplitViews(image_filenames=views.image_filenames, cameras=Cameras(
        camera_to_worlds=views.cameras.camera_to_worlds, fx=FOCAL, fy=FOCAL, cx=SIZE[0] / 2, cy=SIZE[1] / 2,
        width=SIZE[0], height=SIZE[1], distortion_params=torch.tensor([0.1, 0, 0, 0, 0, 0]).expand(3, 6)))
    with pytest.raises(ValueError, match=r"view_0\.png has lens distortion; triangulation needs undistorted"):
        triangulate_views(distorted, TriangulationConfig(cache_dir=tmp_path / "cache"))
    fisheye = SplitViews(image_filenames=views.image_filenames, cameras=Cameras(
        camera_to_worlds=views.cameras.camera_to_worlds, fx=FOCAL, fy=FOCAL, cx=SIZE[0] / 2, cy=SIZE[1] / 2,
        width=SIZE[0], height=SIZE[1], camera_type=CameraType.FISHEYE))
    with pytest.raises(ValueError, match=r"view_0\.png has a fisheye camera"):
        triangulate_views(fisheye, TriangulationConfig(cache_dir=tmp_path / "cache"))
