"""Sparse-view protocol shared by every dataparser: which images are train / val / test, and the world frame.

The split follows the LLFF convention used by FSGS and DNGaussian: test = every `test_every`-th image
(0, 8, 16, ...), train = `num_train_views` images spaced uniformly over the remaining ones. The world frame
(orientation, centre, scale) is fitted to the training cameras only, so no test pose shapes what training sees.
The chosen views are recorded in the outputs' metadata and written as `sparse_split.json` into the run directory.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional, Sequence, Tuple

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from nerfstudio.cameras import camera_utils
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.utils.rich_utils import CONSOLE

from dualdiff3d_ns.data.errors import DataError

__all__ = [
    "DataError",
    "SparseSplitConfig",
    "sparse_split_indices",
    "sparse_split_record",
    "SparseDataparserOutputs",
    "select_views",
    "fit_world_to_views",
    "apply_world_fit",
    "compose_world_fit",
    "camera_extent",
    "check_images_readable",
    "shown_path",
    "check_image_sizes",
    "refuse_rgb_copies",
    "ImageInfo",
    "log_split",
    "val_is_held_out",
    "world_fit_indices",
    "SplitViews",
    "SPLIT_VIEWS_KEY",
    "SOURCE_FILENAMES_KEY",
]

SPLITS = ("train", "val", "test")
SPLIT_FILE_NAME = "sparse_split.json"
SPLIT_VIEWS_KEY = "split_views"
"""Metadata key of a split's `SplitViews` (what the model's init may read: the training split's own views)."""
SOURCE_FILENAMES_KEY = "source_image_filenames"
"""Metadata key (every image of the scene, file order) of the files the training images were downscaled from, when a
dataparser made them; `select_views` keeps the split's."""


@dataclass
class SparseSplitConfig:
    """Which images of a scene are training, validation and test views (LLFF / FSGS sparse-view protocol)."""

    num_train_views: int = 3
    """Number of training views (the paper's 3-9 input photos), spaced uniformly over the non-test images."""
    test_every: int = 8
    """Test views are images 0, test_every, 2*test_every, ... (the LLFF convention: every 8th image)."""
    num_val_views: int = 2
    """Number of views nerfstudio evaluates during training (split "val"), spaced uniformly over their pool."""
    validation: Literal["held-out", "train"] = "held-out"
    """Pool of the validation views. held-out: images that are neither test nor train (falls back to the training
    views, with a warning, when the scene has none left); train: the training views themselves."""
    train_views: Optional[List[int]] = None
    """Explicit training views (image indices, file order; none may be a test view) instead of `num_train_views`
    spaced ones, e.g. a leave-one-out run on all training views but one (`dualdiff3d-make-triplets
    --leave-one-out`). None = the protocol's uniformly spaced views."""
    val_views: Optional[List[int]] = None
    """Explicit validation views (non-test, non-train image indices) instead of `num_val_views` spaced ones from
    the `validation` pool; e.g. the one view a leave-one-out run renders, so that it loads no other image."""
    world_views: Optional[List[int]] = None
    """Images whose cameras the world frame (orientation, centre, scale) is fitted to, instead of the training views
    (non-test image indices). A benchmark teacher trained on many views sets the student's training views here, so
    that both share one frame and a pose of the student is a pose of the teacher. None = the training views."""


def _spaced(pool: Sequence[int], n: int) -> List[int]:
    """`n` entries of `pool` spaced uniformly, ends included (FSGS: round(np.linspace(0, len(pool) - 1, n)))."""
    positions = np.round(np.linspace(0, len(pool) - 1, n)).astype(int)
    return [int(pool[p]) for p in positions]


def _explicit_views(name: str, views: Sequence[int], allowed: Sequence[int], what: str) -> List[int]:
    """Sorted explicit split views (`split.train_views` / `split.val_views`), each required to be in `allowed`."""
    chosen = sorted({int(i) for i in views})
    bad = [i for i in chosen if i not in set(allowed)]
    if not chosen or bad:
        raise DataError(f"split.{name}={list(views)}: need at least one view, each {what}; bad: {bad}")
    return chosen


def sparse_split_indices(num_images: int, config: SparseSplitConfig) -> Dict[str, List[int]]:
    """Sorted image indices of each split, for a scene of `num_images` images in file order.

    Test, train and val are disjoint, except when val falls back to the training views (`validation="train"`, or
    "held-out" on a scene with no image left); `val_is_held_out` tells which happened.
    """
    if num_images < 1:
        raise DataError(f"sparse split: the scene has no images (num_images={num_images})")
    if config.test_every < 1:
        raise DataError(f"split.test_every must be >= 1, got {config.test_every}")
    if config.num_val_views < 1:
        raise DataError(f"split.num_val_views must be >= 1, got {config.num_val_views}")
    if config.validation not in ("held-out", "train"):
        raise DataError(f"split.validation must be 'held-out' or 'train', got {config.validation!r}")

    test = list(range(0, num_images, config.test_every))
    pool = [i for i in range(num_images) if i % config.test_every != 0]
    if not 1 <= config.num_train_views <= len(pool):
        raise DataError(
            f"split.num_train_views={config.num_train_views}: must be between 1 and the {len(pool)} non-test images "
            f"available ({num_images} images, test = every {config.test_every}th)"
        )
    if config.train_views is not None:
        train = _explicit_views("train_views", config.train_views, pool,
                                f"an image index in [0, {num_images}) that is not a test view (every {config.test_every}th)")
    else:
        train = _spaced(pool, config.num_train_views)
    held_out = [i for i in pool if i not in set(train)]
    if config.val_views is not None:
        val = _explicit_views("val_views", config.val_views, held_out, "a non-test, non-train image index")
        return {"train": sorted(train), "val": val, "test": test}
    val_pool = held_out if (config.validation == "held-out" and held_out) else train
    val = _spaced(val_pool, min(config.num_val_views, len(val_pool)))
    return {"train": sorted(train), "val": sorted(val), "test": test}


def world_fit_indices(indices: Dict[str, List[int]], config: SparseSplitConfig, num_images: int) -> List[int]:
    """The images the world frame is fitted to: `split.world_views` (checked: non-test indices) or the training views."""
    if config.world_views is None:
        return list(indices["train"])
    allowed = [i for i in range(num_images) if i not in set(indices["test"])]
    return _explicit_views("world_views", config.world_views, allowed,
                           f"an image index in [0, {num_images}) that is not a test view")


def val_is_held_out(indices: Dict[str, List[int]]) -> bool:
    """Whether the validation views of a split are held-out views (not training views)."""
    return not set(indices["val"]) & set(indices["train"])


def sparse_split_record(
    indices: Dict[str, List[int]],
    image_filenames: Sequence[Path],
    data_dir: Path,
    config: SparseSplitConfig,
    dataparser: str,
) -> Dict[str, Any]:
    """JSON-ready description of a split: what `sparse_split.json` holds and `metadata["sparse_split"]` carries.

    Keys: "train", "val", "test" (sorted image indices, file order), "image_filenames" (per split, relative to the
    data directory), "val_source" ("held-out", "train" or the fallback), "num_images", "config", "dataparser",
    "data".
    """

    def name(path: Path) -> str:
        try:
            return Path(path).resolve().relative_to(Path(data_dir).resolve()).as_posix()
        except ValueError:  # e.g. a downscaled copy in the cache: its file name is what identifies the view
            return Path(path).name

    if config.validation == "train":
        val_source = "train"
    elif val_is_held_out(indices):
        val_source = "held-out"
    else:
        val_source = "train (fallback: no held-out image left)"
    return {
        **{s: list(indices[s]) for s in SPLITS},
        "image_filenames": {s: [name(image_filenames[i]) for i in indices[s]] for s in SPLITS},
        "val_source": val_source,
        "num_images": len(image_filenames),
        "config": dataclasses.asdict(config),
        "dataparser": dataparser,
        "data": str(data_dir),
    }


def log_split(record: Dict[str, Any]) -> None:
    """One line per split on nerfstudio's console, plus a clear warning if val fell back to training views."""
    for s in SPLITS:
        CONSOLE.log(f"[{record['dataparser']}] {s}: images {record[s]}")
    if record["val_source"].startswith("train (fallback"):
        CONSOLE.log(
            f"[bold yellow]Warning: [{record['dataparser']}] no image is left that is neither test nor train: "
            "the validation views are TRAINING views (split.validation='held-out' fell back to 'train')"
        )


@dataclass
class SparseDataparserOutputs(DataparserOutputs):
    """nerfstudio's dataparser outputs for one split, plus the record of the sparse-view split they come from."""

    sparse_split: Dict[str, Any] = field(default_factory=dict)
    """The split record (see `sparse_split_record`); also in `metadata["sparse_split"]`."""

    def save_dataparser_transform(self, path: Path):
        """Write nerfstudio's dataparser_transforms.json and, next to it, sparse_split.json (Trainer passes the run
        directory's dataparser_transforms.json here)."""
        super().save_dataparser_transform(path)
        with open(Path(path).parent / SPLIT_FILE_NAME, "w", encoding="UTF-8") as file:
            json.dump(self.sparse_split, file, indent=4)


@dataclass
class SplitViews:
    """The views of one split, as the model's initialisation may read them: nothing of another split is here."""

    image_filenames: List[Path]
    """The images as training reads them."""
    cameras: Cameras
    """Their cameras (dataparser world frame; intrinsics at the training images' size)."""
    source_filenames: Optional[List[Path]] = None
    """The same images at the resolution they were downscaled from (when a dataparser made a smaller copy)."""
    alpha_color: Optional[Tensor] = None
    """Background that transparent images are composited onto (as training does)."""

    @property
    def read_filenames(self) -> List[Path]:
        """What an initialisation reads: the finer source when there is one (intrinsics scale with the file size)."""
        return list(self.source_filenames or self.image_filenames)


def select_views(
    outputs: DataparserOutputs, indices: Sequence[int], record: Dict[str, Any], **metadata: Any
) -> SparseDataparserOutputs:
    """The views `indices` of `outputs` (which hold every image of the scene), with the split record attached.

    Per-image metadata nerfstudio knows of (depth_filenames) is subselected too; `metadata` entries are added.
    """
    idx = torch.tensor(list(indices), dtype=torch.long)
    meta = dict(outputs.metadata)
    if meta.get("depth_filenames") is not None:
        meta["depth_filenames"] = [meta["depth_filenames"][i] for i in indices]
    sources = meta.pop(SOURCE_FILENAMES_KEY, None)
    meta.update(metadata)
    meta["sparse_split"] = record
    image_filenames = [outputs.image_filenames[i] for i in indices]
    cameras = outputs.cameras[idx]
    meta[SPLIT_VIEWS_KEY] = SplitViews(
        image_filenames=[Path(f) for f in image_filenames],
        cameras=cameras,
        source_filenames=[Path(sources[i]) for i in indices] if sources is not None else None,
        alpha_color=outputs.alpha_color,
    )
    return SparseDataparserOutputs(
        image_filenames=image_filenames,
        cameras=cameras,
        alpha_color=outputs.alpha_color,
        scene_box=outputs.scene_box,
        mask_filenames=[outputs.mask_filenames[i] for i in indices] if outputs.mask_filenames else None,
        metadata=meta,
        dataparser_transform=outputs.dataparser_transform,
        dataparser_scale=outputs.dataparser_scale,
        sparse_split=record,
    )


def fit_world_to_views(
    camera_to_worlds: Tensor,
    fit_indices: Sequence[int],
    orientation_method: Literal["pca", "up", "vertical", "none"] = "up",
    center_method: Literal["poses", "focus", "none"] = "poses",
    auto_scale_poses: bool = True,
    scale_factor: float = 1.0,
) -> Tuple[Tensor, Tensor, float]:
    """nerfstudio's scene normalisation (orient, centre, scale the cameras into [-1, 1]), fitted to the cameras
    `fit_indices` (the training views) and applied to all of `camera_to_worlds` [N, 3, 4] (OpenGL axes).

    Returns (normalised camera_to_worlds [N, 3, 4], transform [3, 4], scale): x_new = scale * (transform @ x).
    """
    c2w = camera_to_worlds[:, :3, :4].float()
    c2w = torch.cat([c2w, torch.tensor([[[0.0, 0.0, 0.0, 1.0]]]).expand(len(c2w), 1, 4)], dim=1)
    fit = torch.tensor(list(fit_indices), dtype=torch.long)
    _, transform = camera_utils.auto_orient_and_center_poses(
        c2w[fit], method=orientation_method, center_method=center_method
    )
    poses = transform @ c2w
    scale = float(scale_factor)
    if auto_scale_poses:
        extent = float(torch.max(torch.abs(poses[fit, :3, 3])))
        if extent > 1e-8:
            scale /= extent
        else:  # a single training view sits at the origin after centring: nothing to fit the scale to
            CONSOLE.log("[yellow]auto_scale_poses: the training cameras coincide, poses are not rescaled")
    poses[:, :3, 3] *= scale
    return poses, transform, scale


def apply_world_fit(points: Tensor, transform: Tensor, scale: float) -> Tensor:
    """Points [M, 3] moved like the cameras by a world fit: scale * (transform @ x)."""
    return scale * (points.float() @ transform[:, :3].T.float() + transform[:, 3].float())


def compose_world_fit(
    transform_before: Tensor, scale_before: float, transform: Tensor, scale: float
) -> Tuple[Tensor, float]:
    """(transform, scale) of applying x1 = scale_before * (transform_before @ x) then x2 = scale * (transform @ x1),
    in nerfstudio's dataparser_transform / dataparser_scale convention."""
    r1, t1 = transform_before[:, :3].float(), transform_before[:, 3:].float()
    r2, t2 = transform[:, :3].float(), transform[:, 3:].float()
    combined = torch.cat([r2 @ r1, r2 @ t1 + t2 / scale_before], dim=1)
    return combined, scale_before * scale


def camera_extent(camera_to_worlds: Tensor) -> float:
    """gsplat's `scene_scale`: 1.1 x the largest distance of a camera centre from their mean (1.0 if one camera)."""
    centres = camera_to_worlds[:, :3, 3]
    radius = float(torch.linalg.norm(centres - centres.mean(dim=0), dim=-1).max())
    return 1.1 * radius if radius > 1e-8 else 1.0


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
DIRECT_MODES = ("RGB", "RGBA", "L")
"""8-bit modes nerfstudio's loader (np.array of the PIL image) reads right. Any other (palette indices, 1-bit, LA,
CMYK, ...) it would misread; they are usable once converted to RGB (llff-data keeps such a copy in its cache)."""


@dataclass
class ImageInfo:
    """What a full decode of one image found: its size and whether it needs an RGB copy."""

    size: Tuple[int, int]
    """(width, height) in pixels."""
    mode: str
    """PIL mode of the file ("RGB", "L", "P", ...)."""
    needs_rgb_copy: bool = False
    """True for modes not in DIRECT_MODES (after the alpha check): nerfstudio can read it only as an RGB copy."""


def shown_path(path: Path, root: Optional[Path]) -> Path:
    """`path` as a message names it: relative to `root` when inside it."""
    path = Path(path)
    return path.relative_to(root) if root is not None and path.is_relative_to(root) else path


def _png_bit_depth(path: Path) -> Optional[int]:
    """Bit depth per channel from a PNG's IHDR (PIL reads 16-bit RGB PNGs as 8-bit "RGB"), None if not a PNG."""
    with open(path, "rb") as file:
        header = file.read(25)
    if len(header) == 25 and header[:8] == PNG_SIGNATURE and header[12:16] == b"IHDR":
        return header[24]
    return None


def check_images_readable(
    paths: Sequence[Path], root: Optional[Path] = None, allow_alpha: bool = False, source: str = "images"
) -> List[ImageInfo]:
    """Decode every image fully, once, and apply the one rule of what training can use; return what each holds.

    The rule (the same for every dataparser):
    - missing, unreadable or truncated file: refused, the file named;
    - more than 8 bits per channel (16-bit PNG, modes I;16, I, F): refused (nerfstudio keeps only the low byte);
    - 8-bit RGB: used as is; 8-bit grayscale (L): used, nerfstudio repeats it to gray RGB (one logged note);
    - an alpha channel (RGBA, LA, PA, or a palette's transparency) with any pixel not fully opaque: refused unless
      `allow_alpha` (the dataparser composites alpha, e.g. blender-sparse on its alpha_color); fully opaque alpha
      is ignored;
    - palette, 1-bit, LA/PA, CMYK and other 8-bit modes: `needs_rgb_copy` is set; the caller either converts them
      (llff-data: an RGB PNG copy in its cache, one logged note) or refuses them.
    Raises DataError naming the first bad file (relative to `root` when given).
    """
    infos = []
    gray = []
    for path in paths:
        shown = shown_path(path, root)
        if not path.is_file():
            raise DataError(f"{shown}: image file not found")
        try:
            bit_depth = _png_bit_depth(path)
            with Image.open(path) as image:
                image.load()  # the full decode: a truncated JPEG/PNG fails here, not in nerfstudio's caching thread
                mode, size = image.mode, image.size
                alpha = None
                if mode in ("RGBA", "LA", "PA"):
                    alpha = image.getchannel("A")
                elif mode == "P" and image.info.get("transparency") is not None:
                    alpha = image.convert("RGBA").getchannel("A")
                min_alpha = alpha.getextrema()[0] if alpha is not None else 255
        except Exception as err:  # PIL raises many types (UnidentifiedImageError, SyntaxError, OSError, ...)
            raise DataError(f"{shown}: unreadable image ({type(err).__name__}: {err}); re-export or remove it") from None
        if (bit_depth is not None and bit_depth > 8) or mode.startswith("I") or mode == "F":
            depth = f"{bit_depth}-bit" if bit_depth and bit_depth > 8 else f"mode {mode}"
            raise DataError(f"{shown}: {depth} image; training reads 8 bits per channel: save it as 8-bit RGB")
        if min_alpha < 255 and not allow_alpha:
            raise DataError(
                f"{shown}: {mode} image with transparent pixels (alpha down to {min_alpha}); {source} has no "
                "background to composite them on: save it as RGB (flattened) or use a dataparser that handles alpha"
            )
        if mode == "L":
            gray.append(shown)
        infos.append(ImageInfo(size=size, mode=mode, needs_rgb_copy=mode not in DIRECT_MODES))
    if gray:
        CONSOLE.log(f"[yellow]{source}: {len(gray)} grayscale image(s) (first: {gray[0]}) are trained as gray RGB")
    return infos


def refuse_rgb_copies(infos: Sequence[ImageInfo], paths: Sequence[Path], root: Optional[Path], source: str) -> None:
    """For dataparsers that read the files in place: DataError naming the first image that would need an RGB copy."""
    for info, path in zip(infos, paths):
        if info.needs_rgb_copy:
            shown = shown_path(path, root)
            raise DataError(
                f"{shown}: {info.mode} image; {source} reads 8-bit RGB, RGBA or grayscale files as they are: "
                "save it as 8-bit RGB"
            )


def check_image_sizes(names: Sequence[str], sizes: Sequence[Tuple[int, int]], folder: str) -> Tuple[int, int]:
    """The scene's one image size: the most common one; DataError naming the first image of another size (so an odd
    first image is blamed, not the second)."""
    counts: Dict[Tuple[int, int], int] = {}
    for size in sizes:
        counts[tuple(size)] = counts.get(tuple(size), 0) + 1
    common = max(counts, key=lambda s: counts[s])  # ties: the size met first
    for name, size in zip(names, sizes):
        if tuple(size) != common:
            raise DataError(
                f"{folder}/{name}: image is {size[0]}x{size[1]}, expected {common[0]}x{common[1]} like "
                f"{counts[common]} of the {len(sizes)} images: resize or remove it"
            )
    return common
