"""LLFF dataparser (`llff-data`): forward-facing scenes stored as `poses_bounds.npy` + `images/` or `images_N/`.

These are the paper's LLFF benchmark scenes. Poses come in LLFF's camera axes (down, right, back) and are turned
into nerfstudio's OpenGL axes (right, up, back); the world is oriented, centred and scaled like nerfstudio-data,
fitted to the training views of the sparse split. There are no SfM points: the metadata carries the scene's
depth range instead (`near`, `far` in dataparser units, and `init_aabb`, the training frustums' box) for
initialisation.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Type

import numpy as np
import torch
from PIL import Image

from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataParserConfig, DataparserOutputs
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.utils.rich_utils import CONSOLE

from dualdiff3d_ns.data.camera_checks import check_camera_centres, check_numbered_order, check_rotations
from dualdiff3d_ns.data.sparse_split import (
    SPLITS,
    DataError,
    SparseDataparserOutputs,
    SparseSplitConfig,
    camera_extent,
    check_image_sizes,
    check_images_readable,
    fit_world_to_views,
    world_fit_indices,
    log_split,
    select_views,
    SOURCE_FILENAMES_KEY,
    sparse_split_indices,
    sparse_split_record,
)

POSES_FILE = "poses_bounds.npy"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
AUTO_DOWNSCALE = 8  # LLFF's released images_8/ is the resolution the sparse-view papers report on (504x378)


@dataclass
class LLFFDataParserConfig(DataParserConfig):
    """LLFF scene (poses_bounds.npy + images) with the sparse-view split."""

    _target: Type = field(default_factory=lambda: LLFF)
    """target class to instantiate"""
    data: Path = Path("data/llff/fern")
    """Scene directory holding poses_bounds.npy and images/ or images_N/."""
    downscale_factor: Optional[int] = 8
    """Read images_{d}/ (d=1: images/). If images_{d}/ is missing but images/ exists, images/ is downscaled by d
    once into downscale_cache_dir and read from there. None: images_8/ if present, else images/."""
    downscale_cache_dir: Optional[Path] = None
    """Where images/ downscaled on load are kept (None: $XDG_CACHE_HOME or ~/.cache, under dualdiff3d_ns/llff)."""
    orientation_method: Literal["pca", "up", "vertical", "none"] = "up"
    """How to orient the world (nerfstudio's auto_orient_and_center_poses), fitted to the training cameras."""
    center_method: Literal["poses", "focus", "none"] = "poses"
    """How to centre the world, fitted to the training cameras."""
    auto_scale_poses: bool = True
    """Scale the world so the training cameras fit in [-1, 1] (before scale_factor)."""
    scale_factor: float = 1.0
    """Extra scale of the world (camera positions, near/far) after auto scaling."""
    split: SparseSplitConfig = field(default_factory=SparseSplitConfig)
    """Sparse-view split: which images are train / val / test."""


def llff_to_opengl(c2w_llff: np.ndarray) -> np.ndarray:
    """Camera-to-world [..., 3, 4]: LLFF's camera axes (down, right, back) -> nerfstudio/OpenGL (right, up, back)."""
    down, right, back, centre = (c2w_llff[..., i : i + 1] for i in range(4))
    return np.concatenate([right, -down, back, centre], axis=-1)


@dataclass
class _Scene:
    """Every image of the scene, normalised to the training views, with its split (parsed once per dataparser)."""

    outputs: DataparserOutputs
    indices: Dict[str, List[int]]
    record: Dict
    near: float
    far: float
    scene_scale: float
    init_aabb: torch.Tensor


@dataclass
class LLFF(DataParser):
    """Parses an LLFF scene; each split returns only its own views (train never sees a test image or pose)."""

    config: LLFFDataParserConfig

    def __init__(self, config: LLFFDataParserConfig):
        super().__init__(config=config)
        self._scene: Optional[_Scene] = None

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> SparseDataparserOutputs:
        if split not in SPLITS:
            raise DataError(f"llff-data: unknown split {split!r}, expected one of {SPLITS}")
        if self._scene is None:
            self._scene = self._load_scene()
            log_split(self._scene.record)
        scene = self._scene
        return select_views(
            scene.outputs,
            scene.indices[split],
            scene.record,
            near=scene.near,
            far=scene.far,
            scene_scale=scene.scene_scale,
            init_aabb=scene.init_aabb.clone(),
        )

    def _image_dir(self, data: Path) -> Path:
        """The folder to read: images_{d}/ (images/ for d=1), or else the finest-but-one source it can be made from:
        images_{k}/ with k dividing d (largest k first), then images/ (downscaled later by d/k, by
        `_downscaled_copy`, once the whole scene has been validated). E.g. d=16 reads images_8/ at half size."""
        factor = self.config.downscale_factor
        if factor is None:
            factor = AUTO_DOWNSCALE if (data / f"images_{AUTO_DOWNSCALE}").is_dir() else 1
        if factor < 1:
            raise DataError(f"downscale_factor must be >= 1 or None, got {factor}")
        folder = data / ("images" if factor == 1 else f"images_{factor}")
        if folder.is_dir():
            return folder
        for k in range(factor - 1, 1, -1):
            if factor % k == 0 and (data / f"images_{k}").is_dir():
                return data / f"images_{k}"
        if (data / "images").is_dir():
            return data / "images"
        found = ", ".join(sorted(p.name + "/" for p in data.iterdir() if p.is_dir())) or "no folders"
        wanted = "images/" if factor == 1 else f"{folder.name}/, images/ or images_k/ with k dividing {factor}"
        raise DataError(f"{data}: no {wanted} folder (found {found})")

    @staticmethod
    def _folder_factor(image_dir: Path) -> int:
        """d of an images_{d}/ folder (1 for images/)."""
        match = re.fullmatch(r"images_(\d+)", image_dir.name)
        return int(match.group(1)) if match else 1

    def _load_scene(self) -> _Scene:
        data = self.config.data
        if not data.is_dir():
            raise DataError(f"{data}: data directory not found")
        if not any(data.iterdir()):
            raise DataError(f"{data}: empty directory (expected {POSES_FILE} and images/ or images_N/)")
        poses_path = data / POSES_FILE
        if not poses_path.is_file():
            raise DataError(f"{POSES_FILE}: not found in {data}")

        image_dir = self._image_dir(data)
        names = sorted(
            p.name for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
        )
        if not names:
            raise DataError(f"{image_dir.name}/: no images ({'/'.join(IMAGE_SUFFIXES)}) in {data}")
        check_numbered_order(names, image_dir.name, POSES_FILE)
        poses_bounds = _load_poses_bounds(poses_path, len(names), image_dir.name)

        # One full decode of every image (mode, bit depth, alpha); LLFF photos have no background for alpha.
        infos = check_images_readable([image_dir / n for n in names], root=data, allow_alpha=False, source="llff-data")
        width, height = check_image_sizes(names, [info.size for info in infos], image_dir.name)
        hwf = poses_bounds[:, :15].reshape(-1, 3, 5)[:, :, 4]  # per image: full-resolution H, W, focal (pixels)
        file_h, file_w = hwf[0, 0], hwf[0, 1]
        if abs(width / file_w - height / file_h) > 0.01 * width / file_w:
            raise DataError(
                f"{image_dir.name}/: images are {width}x{height} but {POSES_FILE}'s hwf says {file_w:g}x{file_h:g} "
                "(different aspect ratio: wrong image folder?)"
            )
        indices = sparse_split_indices(len(names), self.config.split)

        c2w = llff_to_opengl(poses_bounds[:, :15].reshape(-1, 3, 5)[:, :, :4])
        shown = [f"{image_dir.name}/{n}" for n in names]
        check_rotations(torch.from_numpy(c2w), shown, POSES_FILE)
        check_camera_centres(torch.from_numpy(c2w), shown, POSES_FILE)

        # Only now that the whole scene is known to be usable: make the missing images_{d}/ from images/, or an RGB
        # copy of a folder holding images nerfstudio would misread (palette, 1-bit, LA, CMYK).
        factor = self.config.downscale_factor or self._folder_factor(image_dir)
        to_convert = [n for n, info in zip(names, infos) if info.needs_rgb_copy]
        # The finer files a downscaled copy comes from: an initialisation that triangulates reads those.
        sources = [image_dir / n for n in names] if factor != self._folder_factor(image_dir) else None
        if factor != self._folder_factor(image_dir) or to_convert:
            if to_convert:
                CONSOLE.log(f"[yellow]llff-data: {len(to_convert)} image(s) are not RGB (first: {image_dir.name}/"
                            f"{to_convert[0]}, {infos[names.index(to_convert[0])].mode}): training reads an RGB copy")
            image_dir, names, (width, height) = self._downscaled_copy(
                image_dir, names, factor // self._folder_factor(image_dir), (width, height), factor)
        poses, transform, scale = fit_world_to_views(
            torch.from_numpy(c2w).float(),
            world_fit_indices(indices, self.config.split, len(names)),
            orientation_method=self.config.orientation_method,
            center_method=self.config.center_method,
            auto_scale_poses=self.config.auto_scale_poses,
            scale_factor=self.config.scale_factor,
        )
        focal = torch.from_numpy(hwf[:, 2] * width / hwf[:, 1]).float()[:, None]
        cameras = Cameras(
            camera_to_worlds=poses[:, :3, :4],
            fx=focal,
            fy=focal.clone(),
            cx=width / 2.0,
            cy=height / 2.0,
            width=width,
            height=height,
            camera_type=CameraType.PERSPECTIVE,
        )
        image_filenames = [image_dir / n for n in names]
        # The depth range the model may initialise in: LLFF's per-view bounds, training views only, in world units
        # scaled like the camera positions (rotation and centring do not change depths).
        train_bounds = poses_bounds[indices["train"], 15:17]
        outputs = DataparserOutputs(
            image_filenames=image_filenames,
            cameras=cameras,
            # nerfstudio-data's default box: the cameras fit in [-1, 1]; the content's depth is in near/far.
            scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])),
            dataparser_transform=transform,
            dataparser_scale=scale,
            metadata={SOURCE_FILENAMES_KEY: sources} if sources is not None else {},
        )
        record = sparse_split_record(indices, image_filenames, data, self.config.split, dataparser="llff-data")
        return _Scene(
            outputs=outputs,
            indices=indices,
            record=record,
            near=float(train_bounds[:, 0].min() * scale),
            far=float(train_bounds[:, 1].max() * scale),
            scene_scale=camera_extent(poses[indices["train"], :3, :4]),
            init_aabb=frustum_aabb(cameras[torch.tensor(indices["train"])], torch.from_numpy(train_bounds) * scale),
        )

    def _downscaled_copy(self, source: Path, names: List[str], factor: int, size, target_factor: int):
        """`source` (images/ or images_k/) downscaled by `factor` (Lanczos; 1: only converted) into RGB PNGs in
        images_{target_factor}/, built once and atomically in the cache directory, keyed by the source files' names,
        sizes and modification times (an edited image makes a new copy)."""
        width, height = max(1, round(size[0] / factor)), max(1, round(size[1] / factor))
        cache_root = self.config.downscale_cache_dir or (
            Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dualdiff3d_ns" / "llff"
        )
        stamp = [str(source.resolve())] + [f"{n}:{(source / n).stat().st_size}:{(source / n).stat().st_mtime_ns}" for n in names]
        key = hashlib.sha1("\n".join(stamp).encode()).hexdigest()[:12]
        target = cache_root / f"{source.parent.name}-{key}" / f"images_{target_factor}"
        out_names = [Path(n).stem + ".png" for n in names]
        if not (target.is_dir() and all((target / n).is_file() for n in out_names)):
            what = f"downscaling {source.name}/ by {factor}" if factor != 1 else f"converting {source.name}/ to RGB"
            CONSOLE.log(
                f"[yellow]llff-data: {source.parent / f'images_{target_factor}'} not found or not RGB: {what} "
                f"({size[0]}x{size[1]} -> {width}x{height}) into {target}"
            )
            target.parent.mkdir(parents=True, exist_ok=True)
            staging = Path(tempfile.mkdtemp(prefix=".images-", dir=target.parent))
            try:
                for name, out_name in zip(names, out_names):
                    with Image.open(source / name) as image:
                        image.convert("RGB").resize((width, height), Image.LANCZOS).save(staging / out_name)
                if target.exists():  # an incomplete earlier copy (e.g. images added since): replace it
                    shutil.rmtree(target)
                staging.rename(target)
            finally:
                shutil.rmtree(staging, ignore_errors=True)
        else:
            CONSOLE.log(f"llff-data: using {source.name}/ downscaled by {factor} from {target}")
        return target, out_names, (width, height)


def frustum_aabb(cameras: Cameras, bounds: torch.Tensor) -> torch.Tensor:
    """Axis-aligned box [2, 3] (min, max) around the frustums of `cameras` cut at their own (near, far) [C, 2]:
    where the scene the cameras see can be (random initialisation when there are no SfM points)."""
    corners = []
    for i in range(len(cameras)):
        w, h = float(cameras.width[i]), float(cameras.height[i])
        fx, fy, cx, cy = (float(v[i]) for v in (cameras.fx, cameras.fy, cameras.cx, cameras.cy))
        # image corners as OpenGL camera-space directions (x right, y up, looking down -z) at unit depth
        uv = torch.tensor([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]])
        dirs = torch.stack([(uv[:, 0] - cx) / fx, -(uv[:, 1] - cy) / fy, -torch.ones(4)], dim=-1)
        c2w = cameras.camera_to_worlds[i].float()
        for depth in bounds[i]:
            corners.append((dirs * float(depth)) @ c2w[:, :3].T + c2w[:, 3])
    points = torch.cat(corners)
    return torch.stack([points.min(dim=0).values, points.max(dim=0).values])


def _load_poses_bounds(path: Path, num_images: int, image_dir_name: str) -> np.ndarray:
    """poses_bounds.npy as float64 [N, 17], checked against the image count; DataError naming the file otherwise."""
    try:
        poses_bounds = np.load(path, allow_pickle=False)
    except Exception as err:  # numpy raises ValueError / OSError / UnpicklingError depending on the damage
        raise DataError(f"{POSES_FILE}: unreadable ({type(err).__name__}: {err})") from None
    if poses_bounds.ndim != 2 or poses_bounds.shape[1] != 17:
        raise DataError(
            f"{POSES_FILE}: expected shape (N, 17) (3x5 pose [R|t|hwf] + near, far per image), "
            f"found {poses_bounds.shape}"
        )
    if len(poses_bounds) != num_images:
        raise DataError(
            f"{POSES_FILE}: expected {num_images} rows (one per image in {image_dir_name}/), found {len(poses_bounds)}"
        )
    poses_bounds = poses_bounds.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(poses_bounds).all(axis=1))
    if len(bad):
        raise DataError(f"{POSES_FILE}: non-finite values (NaN/inf) in row(s) {bad.tolist()}")
    hwf = poses_bounds[:, :15].reshape(-1, 3, 5)[:, :, 4]
    bad = np.flatnonzero(~(hwf > 0).all(axis=1))
    if len(bad):
        raise DataError(f"{POSES_FILE}: height, width and focal must be > 0, not in row(s) {bad.tolist()}")
    near, far = poses_bounds[:, 15], poses_bounds[:, 16]
    bad = np.flatnonzero(~((near > 0) & (far > near)))
    if len(bad):
        raise DataError(f"{POSES_FILE}: bounds must satisfy 0 < near < far, not in row(s) {bad.tolist()}")
    return poses_bounds
