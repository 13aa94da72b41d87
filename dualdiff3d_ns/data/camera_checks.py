"""Camera sanity at set-up, shared by every dataparser of the plugin: a scene whose cameras cannot be right stops
with ONE line naming the file, the image and the value, instead of training a wrong scene without a word.

- rotations: finite, orthonormal, det = +1 (`check_rotations`);
- positions: finite, and no two cameras at the same place (`check_camera_centres`): a duplicated pose, or every
  camera at one point, gives 3DGS nothing to triangulate from;
- intrinsics: focal lengths, principal point and image size positive and finite (`check_intrinsics`);
- image files: their pixel size is the one the intrinsics were written for (`check_image_sizes_match`);
- file names of layouts whose poses are matched to images by sort order (LLFF's ``poses_bounds.npy``): the text order
  and the numeric order of numbered names agree (`check_numbered_order`).
"""

from __future__ import annotations

import re
from typing import List, Sequence, Tuple, Union

import torch
from nerfstudio.cameras.cameras import Cameras
from torch import Tensor

from dualdiff3d_ns.data.errors import DataError

ROTATION_TOLERANCE = 1e-2
"""Largest |R^T R - I| entry and |det R - 1| a camera rotation may have (float32 poses are ~1e-6 off)."""
COINCIDENT_CENTRES = 1e-5
"""Two camera centres closer than this fraction of the cameras' spread (the diagonal of their bounding box) are one
position: a duplicated pose. Chosen far below any real capture: 1,000 video frames along one path are ~1e-3 of the
spread apart; float32 poses round at ~1e-7."""
_DISTANCE_ROWS = 1024
"""Rows of the pairwise-distance matrix computed at once (memory stays ~O(N) for scenes of many thousand views)."""
SIZE_TOLERANCE_PX = 1
"""An image may differ from its camera's width / height by this many pixels (rounding of a downscaled copy)."""


def check_rotations(camera_to_worlds: Tensor, names: Sequence[str], source: str) -> None:
    """Every camera's rotation [N, 3, :3] is a rotation: finite, orthonormal and det = +1 within
    ROTATION_TOLERANCE; DataError naming the first bad image index (and file) otherwise."""
    rotations = torch.as_tensor(camera_to_worlds)[:, :3, :3].double()
    eye = torch.eye(3, dtype=torch.float64)
    for i, rotation in enumerate(rotations):
        problem = None
        if not torch.isfinite(rotation).all():
            problem = "non-finite values"
        else:
            off = float((rotation.T @ rotation - eye).abs().max())
            det = float(torch.linalg.det(rotation))
            if off > ROTATION_TOLERANCE:
                problem = f"not orthonormal (|R^T R - I| up to {off:.3g})"
            elif abs(det - 1.0) > ROTATION_TOLERANCE:
                problem = f"a reflection, not a rotation (det = {det:.3g})"
        if problem is not None:
            raise DataError(
                f"{source}: the pose of image {i} ({names[i]}) has an invalid rotation: {problem}; "
                "re-run the pose estimation (e.g. COLMAP) or drop the image"
            )


def check_camera_centres(camera_to_worlds: Tensor, names: Sequence[str], source: str) -> None:
    """Camera positions [N, 3, 4] are finite and pairwise distinct (closer than COINCIDENT_CENTRES x the spread is
    the same position); DataError naming the first image (pair) otherwise."""
    centres = torch.as_tensor(camera_to_worlds)[:, :3, 3].double()
    for i, centre in enumerate(centres):
        if not torch.isfinite(centre).all():
            raise DataError(f"{source}: the pose of image {i} ({names[i]}) has a non-finite position "
                            f"{[float(v) for v in centre]}; re-run the pose estimation or drop the image")
    if len(centres) < 2:
        return
    spread = float(torch.linalg.norm(centres.max(dim=0).values - centres.min(dim=0).values))
    if spread == 0.0:
        raise DataError(f"{source}: all {len(centres)} cameras are at one position {[float(v) for v in centres[0]]}; "
                        "3D reconstruction needs views taken from different places")
    for start in range(0, len(centres), _DISTANCE_ROWS):
        distances = torch.cdist(centres[start:start + _DISTANCE_ROWS], centres)
        rows = torch.arange(len(distances))
        distances[rows, rows + start] = float("inf")  # a camera and itself
        close = (distances < COINCIDENT_CENTRES * spread).nonzero()
        if len(close):
            i, j = sorted((int(close[0, 0]) + start, int(close[0, 1])))
            raise DataError(
                f"{source}: images {i} ({names[i]}) and {j} ({names[j]}) are taken from the same position (centres "
                f"{float(torch.linalg.norm(centres[i] - centres[j])):.3g} apart, the cameras spread over "
                f"{spread:.3g}): a duplicated pose? remove one of them or re-run the pose estimation"
            )


def check_intrinsics(cameras: Cameras, names: Sequence[str], source: str) -> None:
    """Focal lengths, principal point and image size of every camera are positive and finite; DataError naming the
    first bad image and value otherwise."""
    fields = (("fx", "focal length fx"), ("fy", "focal length fy"), ("cx", "principal point cx"),
              ("cy", "principal point cy"), ("width", "width"), ("height", "height"))
    for attr, label in fields:
        values = getattr(cameras, attr).reshape(-1).double()
        bad = (~torch.isfinite(values)) | (values <= 0)
        if bad.any():
            i = int(bad.nonzero()[0])
            raise DataError(f"{source}: the camera of image {i} ({names[i]}) has {label} = {float(values[i]):g}; "
                            "intrinsics must be positive finite numbers (pixels)")


def check_image_sizes_match(cameras: Cameras, names: Sequence[str], sizes: Sequence[Tuple[int, int]],
                            source: str) -> None:
    """Each image file's (width, height) `sizes[k]` is its camera's within SIZE_TOLERANCE_PX (`cameras[k]`, `names[k]`
    its file); DataError naming the first that is not."""
    widths, heights = cameras.width.reshape(-1).tolist(), cameras.height.reshape(-1).tolist()
    for name, (w, h), cw, ch in zip(names, sizes, widths, heights):
        if abs(w - cw) > SIZE_TOLERANCE_PX or abs(h - ch) > SIZE_TOLERANCE_PX:
            raise DataError(f"{name}: image is {w}x{h} but {source} gives its camera {int(cw)}x{int(ch)} pixels: "
                            "the wrong image file, or intrinsics written for another resolution")


def _natural_key(name: str) -> List[Union[int, str]]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def check_numbered_order(names: Sequence[str], folder: str, pose_file: str) -> None:
    """`names` (in text order) are in the same order when their numbers are read as numbers; DataError naming the
    first pair that is not. For layouts whose poses are matched to images by sort order: LLFF's convention (its
    loader and COLMAP's imgs2poses) is the text order, so ``img10`` comes before ``img2`` there, and a pose file
    written in numeric order would silently give images the wrong poses. Refusing is the only safe choice: a natural
    sort would be equally wrong for a pose file written in text order."""
    text = sorted(names)
    natural = sorted(names, key=_natural_key)
    for a, b in zip(text, natural):
        if a != b:
            padded = re.sub(r"(\d+)", lambda m: m.group(1).zfill(4), b)
            raise DataError(
                f"{folder}/: image names sort differently as text ({a} before {b}) than by their numbers; "
                f"{pose_file}'s rows follow the text order: rename the files with zero-padded numbers (e.g. "
                f"{padded}) in the order the poses were written"
            )
