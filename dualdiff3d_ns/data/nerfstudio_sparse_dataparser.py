"""`nerfstudio-sparse`: nerfstudio's own dataparser (nerfstudio-data / COLMAP transforms.json) with the sparse split.

nerfstudio's parser reads every frame (sorted by file name, as it always does) with its own split and world
normalisation switched off; the sparse split then picks the views, and the world is oriented / centred / scaled
with nerfstudio's method and this config's settings, fitted to the training views. SfM points (load_3D_points)
are nerfstudio's, moved into the same world.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Type

import torch
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.dataparsers.nerfstudio_dataparser import Nerfstudio, NerfstudioDataParserConfig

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
    apply_world_fit,
    camera_extent,
    check_images_readable,
    compose_world_fit,
    fit_world_to_views,
    world_fit_indices,
    log_split,
    refuse_rgb_copies,
    select_views,
    shown_path,
    sparse_split_indices,
    sparse_split_record,
)


@dataclass
class NerfstudioSparseDataParserConfig(NerfstudioDataParserConfig):
    """nerfstudio-data scene with the sparse-view split (eval_mode, train_split_fraction, eval_interval: unused)."""

    _target: Type = field(default_factory=lambda: NerfstudioSparse)
    """target class to instantiate"""
    split: SparseSplitConfig = field(default_factory=SparseSplitConfig)
    """Sparse-view split over all frames (sorted by file name): which are train / val / test."""


@dataclass
class NerfstudioSparse(Nerfstudio):
    """nerfstudio's parser over every frame; each split returns only its own views."""

    config: NerfstudioSparseDataParserConfig

    def __init__(self, config: NerfstudioSparseDataParserConfig):
        super().__init__(config=config)
        self._scene: Optional[DataparserOutputs] = None
        self._indices: dict = {}
        self._record: dict = {}
        self._scene_scale = 1.0

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> SparseDataparserOutputs:
        if split not in SPLITS:
            raise DataError(f"nerfstudio-sparse: unknown split {split!r}, expected one of {SPLITS}")
        if self._scene is None:
            self._load_scene()
            log_split(self._record)
        return select_views(self._scene, self._indices[split], self._record, scene_scale=self._scene_scale)

    def _transforms_path(self) -> Path:
        data = self.config.data
        path = data if data.suffix == ".json" else data / "transforms.json"
        if not data.exists():
            raise DataError(f"{data}: data directory not found")
        if not path.is_file():
            raise DataError(f"{path.name}: not found in {path.parent}")
        try:
            with open(path, encoding="UTF-8") as file:
                meta = json.load(file)
        except (OSError, ValueError) as err:
            raise DataError(f"{path.name}: unreadable ({type(err).__name__}: {err})") from None
        if not meta.get("frames"):
            raise DataError(f"{path.name}: no frames")
        own_split = [k for k in ("train_filenames", "val_filenames", "test_filenames") if k in meta]
        if own_split:
            raise DataError(
                f"{path.name}: defines its own split ({', '.join(own_split)}); nerfstudio-sparse chooses views with "
                "--split.*: use nerfstudio-data for this dataset's split"
            )
        return path

    def _load_scene(self) -> None:
        path = self._transforms_path()
        # nerfstudio's parsing, every frame, in the file's world: its split and normalisation off (fraction 1.0
        # puts every frame in "train"; the world is fitted below, to the training views only).
        plain = dataclasses.replace(
            self.config,
            eval_mode="fraction",
            train_split_fraction=1.0,
            orientation_method="none",
            center_method="none",
            auto_scale_poses=False,
            scale_factor=1.0,
        )
        parser = Nerfstudio(plain)
        try:
            full = parser.get_dataparser_outputs("train")
        except (OSError, KeyError, ValueError, TypeError, AssertionError) as err:
            raise DataError(f"{path.name}: {type(err).__name__}: {err}") from None
        self.downscale_factor = parser.downscale_factor
        names = [Path(f).name for f in full.image_filenames]
        check_rotations(full.cameras.camera_to_worlds, names, path.name)
        check_camera_centres(full.cameras.camera_to_worlds, names, path.name)
        check_intrinsics(full.cameras, names, path.name)

        indices = sparse_split_indices(len(full.image_filenames), self.config.split)
        used = sorted({i for s in SPLITS for i in indices[s]})
        used_paths = [full.image_filenames[i] for i in used]
        # RGBA captures (masked objects) are nerfstudio-data's own case: splatfacto composites them on its background.
        infos = check_images_readable(used_paths, root=path.parent, allow_alpha=True, source="nerfstudio-sparse")
        refuse_rgb_copies(infos, used_paths, path.parent, "nerfstudio-sparse")
        check_image_sizes_match(full.cameras[torch.tensor(used)], [shown_path(p, path.parent) for p in used_paths],
                                [info.size for info in infos], path.name)

        poses, transform, scale = fit_world_to_views(
            full.cameras.camera_to_worlds,
            world_fit_indices(indices, self.config.split, len(full.image_filenames)),
            orientation_method=self.config.orientation_method,
            center_method=self.config.center_method,
            auto_scale_poses=self.config.auto_scale_poses,
            scale_factor=self.config.scale_factor,
        )
        cameras = copy.copy(full.cameras)
        cameras.camera_to_worlds = poses[:, :3, :4]
        metadata = dict(full.metadata)
        if metadata.get("points3D_xyz") is not None:
            metadata["points3D_xyz"] = apply_world_fit(metadata["points3D_xyz"], transform, scale)
        dataparser_transform, dataparser_scale = compose_world_fit(
            full.dataparser_transform, full.dataparser_scale, transform, scale
        )
        self._scene = dataclasses.replace(
            full,
            cameras=cameras,
            metadata=metadata,
            dataparser_transform=dataparser_transform,
            dataparser_scale=dataparser_scale,
        )
        self._indices = indices
        self._scene_scale = camera_extent(poses[indices["train"], :3, :4])
        self._record = sparse_split_record(
            indices, full.image_filenames, path.parent, self.config.split, dataparser="nerfstudio-sparse"
        )
