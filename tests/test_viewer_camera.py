"""The viewer opens on the scene: a connecting browser is put at the first training camera (the pose nerfstudio's
viewer gives that camera's frustum) with its field of view, and the RRO pool's cameras are drawn as frustums."""

from __future__ import annotations

import contextlib
import math
from types import SimpleNamespace

import numpy as np
import torch
import viser.transforms as vtf
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.viewer.utils import parse_object
from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO
from nerfstudio.viewer.viewer_elements import ViewerControl

from dualdiff3d_ns.rro.pool import PseudoViewPool
from dualdiff3d_ns.viewer_camera import OpenOnTrainingCamera, viser_pose


class _Server:
    def __init__(self):
        self.connect_callbacks, self.frustums = [], {}
        self.scene = SimpleNamespace(add_camera_frustum=lambda name, **kw: self.frustums.__setitem__(name, kw))

    def on_client_connect(self, callback):
        self.connect_callbacks.append(callback)


def _viewer(pool=None):
    c2w = torch.eye(4)[:3][None].repeat(2, 1, 1)
    c2w[0, :, 3] = torch.tensor([0.3, -0.2, 0.5])
    angle = 0.4
    c2w[0, :3, :3] = torch.tensor([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])
    cameras = Cameras(camera_to_worlds=c2w, fx=100.0, fy=120.0, cx=63.0, cy=47.0, width=126, height=94,
                      camera_type=CameraType.PERSPECTIVE)
    datamanager = SimpleNamespace(train_dataset=SimpleNamespace(cameras=cameras), pool=pool)
    return SimpleNamespace(viser_server=_Server(), pipeline=SimpleNamespace(datamanager=datamanager)), c2w


def test_a_connecting_browser_starts_at_the_first_training_camera():
    viewer, c2w = _viewer()
    control = OpenOnTrainingCamera()
    assert isinstance(control, ViewerControl)
    control._setup(viewer)
    client = SimpleNamespace(camera=SimpleNamespace(), atomic=contextlib.nullcontext)
    for callback in viewer.viser_server.connect_callbacks:
        callback(client)
    # The pose nerfstudio's viewer gives that camera's frustum (init_scene: R @ rot_x(pi), position x scale ratio).
    expected = vtf.SO3.from_matrix(c2w[0, :3, :3].numpy()) @ vtf.SO3.from_x_radians(np.pi)
    np.testing.assert_allclose(client.camera.position, c2w[0, :3, 3].numpy() * VISER_NERFSTUDIO_SCALE_RATIO, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.dot(client.camera.wxyz, expected.wxyz)), 1.0, atol=1e-6)
    assert client.camera.fov == math.atan(94 / 240) * 2
    assert viewer.viser_server.frustums == {}  # no pool (plain 3DGS): nothing else drawn


def test_the_pools_pseudo_view_cameras_are_drawn_as_frustums():
    pool = PseudoViewPool()
    for i in range(3):
        c2w = torch.eye(4)[:3].clone()
        c2w[0, 3] = 0.1 * i
        pool.add(c2w, torch.tensor([100.0, 120.0, 63.0, 47.0]), torch.zeros(94, 126, 3, dtype=torch.uint8),
                 torch.ones(94, 126), 0)
    viewer, _ = _viewer(pool)
    control = OpenOnTrainingCamera()
    control._setup(viewer)
    assert control.show_pool() == 3
    frustums = viewer.viser_server.frustums
    assert sorted(frustums) == [f"/pseudo_views/view_{i:05d}" for i in range(3)]
    position, _ = viser_pose(pool.get(2)["camera_to_world"].numpy())
    np.testing.assert_allclose(frustums["/pseudo_views/view_00002"]["position"], position)
    assert abs(frustums["/pseudo_views/view_00000"]["aspect"] - 126 / 94) < 1e-9


def test_the_viewer_finds_the_control_on_a_dualdiff3d_pipeline():
    """nerfstudio's viewer scrapes the pipeline for ViewerControls (parse_object): ours hangs on the model."""
    from nerfstudio.data.scene_box import SceneBox

    from dualdiff3d_ns.model import DualDiff3DModelConfig

    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    model = DualDiff3DModelConfig(rasterizer_backend="torch", init="random", num_random=10, viewer_start_camera=1).setup(
        scene_box=SceneBox(aabb=aabb), num_train_data=2, metadata={"init_aabb": aabb})
    pipeline = torch.nn.Module()
    pipeline.model = model
    found = [control for _, control in parse_object(pipeline, ViewerControl, "Custom Elements")]
    assert len(found) == 1 and isinstance(found[0], OpenOnTrainingCamera) and found[0].index == 1
