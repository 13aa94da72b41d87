"""`blender-sparse`: nerfstudio's Blender (NeRF-synthetic) dataparser with the sparse-view split.

transforms_train.json and, when present, transforms_val.json and transforms_test.json are read by nerfstudio's
own Blender parser and pooled in that order (file order within each); the sparse split then picks the train /
val / test views from the pool. Alpha is composited on `alpha_color` (white) exactly as nerfstudio does.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import List, Optional, Type

import torch

from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.dataparsers.blender_dataparser import Blender, BlenderDataParserConfig

from dualdiff3d_ns.data.camera_checks import (
    check_camera_centres,
    check_image_sizes_match,
    check_intrinsics,
    check_rotations,
)
from dualdiff3d_ns.data.sparse_split import (
    SPLITS,
    DataError,
    SparseDataparserOutputs,
    SparseSplitConfig,
    camera_extent,
    check_images_readable,
    log_split,
    refuse_rgb_copies,
    select_views,
    shown_path,
    sparse_split_indices,
    sparse_split_record,
)


@dataclass
class BlenderSparseDataParserConfig(BlenderDataParserConfig):
    """Blender scene (transforms_{train,val,test}.json pooled) with the sparse-view split."""

    _target: Type = field(default_factory=lambda: BlenderSparse)
    """target class to instantiate"""
    split: SparseSplitConfig = field(default_factory=SparseSplitConfig)
    """Sparse-view split over the pooled images: which are train / val / test."""


@dataclass
class BlenderSparse(Blender):
    """nerfstudio's Blender parser over the pooled transforms files; each split returns only its own views."""

    config: BlenderSparseDataParserConfig

    def __init__(self, config: BlenderSparseDataParserConfig):
        super().__init__(config=config)
        self._pool: Optional[DataparserOutputs] = None
        self._indices: dict = {}
        self._record: dict = {}

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> SparseDataparserOutputs:
        if split not in SPLITS:
            raise DataError(f"blender-sparse: unknown split {split!r}, expected one of {SPLITS}")
        if self._pool is None:
            self._load_pool()
            log_split(self._record)
        train = self._indices["train"]
        return select_views(
            self._pool,
            self._indices[split],
            self._record,
            scene_scale=camera_extent(self._pool.cameras.camera_to_worlds[train]),
        )

    def _load_pool(self) -> None:
        data = self.config.data
        if not data.is_dir():
            raise DataError(f"{data}: data directory not found")
        files = [s for s in SPLITS if (data / f"transforms_{s}.json").is_file()]
        if "train" not in files:
            raise DataError(f"transforms_train.json: not found in {data}")
        parts: List[DataparserOutputs] = []
        names: List[str] = []  # every image as messages name it, in pool order
        for s in files:
            name = f"transforms_{s}.json"
            try:
                with open(data / name, encoding="UTF-8") as file:
                    meta = json.load(file)
                frames = meta.get("frames")
            except (OSError, ValueError) as err:
                raise DataError(f"{name}: unreadable ({type(err).__name__}: {err})") from None
            if not frames:
                raise DataError(f"{name}: no frames")
            angle = meta.get("camera_angle_x")
            if isinstance(angle, (int, float)) and not 0.0 < angle < math.pi:
                raise DataError(f"{name}: camera_angle_x = {angle:g}; the horizontal field of view must be in "
                                "(0, pi) radians")
            try:
                part = super()._generate_dataparser_outputs(split=s)
            except (OSError, KeyError, ValueError, TypeError) as err:  # a missing field or first image
                raise DataError(f"{name}: {type(err).__name__}: {err}") from None
            # Within one file: test views may share a training pose in some datasets (another light, another time).
            part_names = [str(shown_path(f, data)) for f in part.image_filenames]
            check_camera_centres(part.cameras.camera_to_worlds, part_names, name)
            parts.append(part)
            names += part_names

        cams = [p.cameras for p in parts]
        cameras = Cameras(
            camera_to_worlds=torch.cat([c.camera_to_worlds for c in cams]),
            fx=torch.cat([c.fx for c in cams]),
            fy=torch.cat([c.fy for c in cams]),
            cx=torch.cat([c.cx for c in cams]),
            cy=torch.cat([c.cy for c in cams]),
            width=torch.cat([c.width for c in cams]),
            height=torch.cat([c.height for c in cams]),
            camera_type=CameraType.PERSPECTIVE,
        )
        image_filenames = [f for p in parts for f in p.image_filenames]
        check_rotations(cameras.camera_to_worlds, names, "transforms_*.json")
        check_intrinsics(cameras, names, "transforms_*.json")
        indices = sparse_split_indices(len(image_filenames), self.config.split)
        # Only the images some split uses are opened here; nerfstudio reads just the first of each file.
        used = sorted({i for s in SPLITS for i in indices[s]})
        used_paths = [image_filenames[i] for i in used]
        infos = check_images_readable(used_paths, root=data, allow_alpha=True, source="blender-sparse")
        refuse_rgb_copies(infos, used_paths, data, "blender-sparse")
        check_image_sizes_match(cameras[torch.tensor(used)], [shown_path(p, data) for p in used_paths],
                                [info.size for info in infos], "transforms_*.json")

        self._pool = DataparserOutputs(
            image_filenames=image_filenames,
            cameras=cameras,
            alpha_color=parts[0].alpha_color,
            scene_box=parts[0].scene_box,
            dataparser_scale=parts[0].dataparser_scale,
            metadata=dict(parts[0].metadata),  # SfM-free; points3D_* only if ply_path is set (scene-wide)
        )
        self._indices = indices
        self._record = sparse_split_record(
            indices, image_filenames, data, self.config.split, dataparser="blender-sparse"
        )
        self._record["pooled_files"] = [f"transforms_{s}.json" for s in files]
