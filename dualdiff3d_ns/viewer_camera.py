"""The viewer opens on the scene (ns-viewer, ns-train --vis viewer).

nerfstudio 1.1.5's viewer starts every browser at a fixed camera that looks past a forward-facing LLFF scene, so a
new user sees an empty view until they find and click a training frustum (splatfacto behaves the same), and its
``ViewerControl.set_pose`` is not implemented. ``OpenOnTrainingCamera`` is a ``ViewerControl`` the model carries:
the viewer finds it on the pipeline and calls ``_setup``; from then on every browser that connects is put at the first
training camera (as a click on its frustum would) with that camera's field of view, and the accepted pseudo-view
cameras of the RRO pool are drawn as orange frustums beside the training ones.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Tuple

import numpy as np
import viser.transforms as vtf
from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO
from nerfstudio.viewer.viewer_elements import ViewerControl

POOL_FRUSTUM_COLOUR = (255, 140, 0)
"""RGB of the pseudo-view frustums (the training ones are nerfstudio's)."""


def viser_pose(camera_to_world: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(position, wxyz) in the viewer's frame of a nerfstudio (OpenGL) camera-to-world [3, 4], as the viewer places
    its training frustums (nerfstudio/viewer/viewer.py init_scene)."""
    c2w = np.asarray(camera_to_world, dtype=np.float64)
    rotation = vtf.SO3.from_matrix(c2w[:3, :3]) @ vtf.SO3.from_x_radians(np.pi)
    return c2w[:3, 3] * VISER_NERFSTUDIO_SCALE_RATIO, rotation.wxyz


class OpenOnTrainingCamera(ViewerControl):
    """Puts each connecting browser at training camera `index` and shows the RRO pool's cameras."""

    def __init__(self, index: int = 0, frustum_scale: float = 0.1):
        self.index = index
        self.frustum_scale = frustum_scale
        self.viewer: Optional[Any] = None

    def _setup(self, viewer) -> None:
        super()._setup(viewer)
        viewer.viser_server.on_client_connect(self.on_connect)

    def start_pose(self) -> Optional[Tuple[np.ndarray, np.ndarray, float]]:
        """(position, wxyz, vertical fov in radians) of the training camera, None without training cameras."""
        dataset = getattr(getattr(self.viewer.pipeline, "datamanager", None), "train_dataset", None)
        cameras = getattr(dataset, "cameras", None)
        if cameras is None or len(cameras) == 0:
            return None
        camera = cameras[min(self.index, len(cameras) - 1)]
        position, wxyz = viser_pose(camera.camera_to_worlds.cpu().numpy())
        fov = 2 * math.atan(float(camera.height) / (2 * float(camera.fy)))
        return position, wxyz, fov

    def on_connect(self, client) -> None:
        pose = self.start_pose()
        if pose is not None:
            position, wxyz, fov = pose
            with client.atomic():
                client.camera.fov = fov
                client.camera.position = position
                client.camera.wxyz = wxyz
        self.show_pool()

    def show_pool(self) -> int:
        """Draw (or redraw) the pool's pseudo-view cameras; returns how many."""
        pool = getattr(self.viewer.pipeline.datamanager, "pool", None)
        if pool is None or len(pool) == 0:
            return 0
        for i in range(len(pool)):
            view = pool.get(i)
            fx, fy, cx, cy = (float(v) for v in view["intrinsics"])
            height, width = view["image"].shape[:2]
            position, wxyz = viser_pose(view["camera_to_world"].cpu().numpy())
            self.viewer.viser_server.scene.add_camera_frustum(
                name=f"/pseudo_views/view_{i:05d}",
                fov=2 * math.atan(height / (2 * fy)),
                aspect=width / height,
                scale=self.frustum_scale,
                color=POOL_FRUSTUM_COLOUR,
                wxyz=wxyz,
                position=position,
            )
        return len(pool)
