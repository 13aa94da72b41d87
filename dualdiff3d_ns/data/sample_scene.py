"""`dualdiff3d-sample OUT_DIR`: a small synthetic forward-facing scene in LLFF layout, for smoke tests and demos.

A procedural Gaussian scene (textured back wall, floor, a few coloured objects at different depths; deterministic
from the seed) is rendered with this package's rasterizer (torch backend, CPU) from a grid of forward-looking
cameras like an LLFF hand-held capture, and written as `images/` PNGs + `poses_bounds.npy` (bounds = the scene's
true depth range per view) + README.txt, so `llff-data` reads it unchanged (with `--downscale-factor 1` or None).
"""

from __future__ import annotations

import math
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Tuple

from typing_extensions import Annotated

import numpy as np
import torch
import tyro
from PIL import Image

from dualdiff3d_ns.data.errors import DataError
from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.rasterize import rasterization


@dataclass
class SampleSceneConfig:
    """Write a small synthetic forward-facing scene (LLFF layout) to OUT_DIR."""

    out_dir: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="OUT_DIR")]
    """Directory to create (must not exist or be empty, unless --force)."""
    num_views: int = 24
    """Number of camera views, on a small grid of camera centres looking forward (LLFF-like capture)."""
    width: int = 160
    """Image width (px)."""
    height: int = 120
    """Image height (px)."""
    seed: int = 0
    """Seed of the scene's textures, object placement and camera jitter."""
    force: bool = False
    """Replace OUT_DIR if it exists and is not empty."""


FOV_X_DEG = 60.0  # horizontal field of view of every camera
BACKGROUND = (0.85, 0.9, 0.95)  # never visible in practice (the wall fills every view); a pale sky otherwise


def _texture(xy: np.ndarray, rng: np.random.Generator, base: np.ndarray, stripe: float) -> np.ndarray:
    """Smooth colourful texture at 2D surface coordinates `xy` [M, 2]: low-frequency colour waves around `base`
    plus soft stripes of period `stripe` (units) — structure a few training views can learn, not noise."""
    colours = np.empty((len(xy), 3))
    for c in range(3):
        freq = rng.uniform(0.35, 0.9, size=2) * rng.choice([-1, 1], size=2)
        colours[:, c] = base[c] + 0.25 * np.sin(xy @ freq + rng.uniform(0, 2 * np.pi))
    angle = rng.uniform(0, np.pi)
    u = xy @ np.array([np.cos(angle), np.sin(angle)])
    colours *= (0.8 + 0.2 * np.sin(2 * np.pi * u / stripe))[:, None]
    return np.clip(colours, 0.02, 0.98)


def _plane(centre, axis_u, axis_v, extent_u, extent_v, spacing, normal_scale, rng, base, stripe):
    """Flat Gaussians on a grid over a rectangle (centre + s*u + t*v), oriented in the plane."""
    us = np.arange(-extent_u, extent_u + 1e-9, spacing)
    vs = np.arange(-extent_v, extent_v + 1e-9, spacing)
    uu, vv = np.meshgrid(us, vs, indexing="xy")
    uv = np.stack([uu.ravel(), vv.ravel()], axis=-1)
    means = np.asarray(centre) + uv[:, :1] * np.asarray(axis_u) + uv[:, 1:] * np.asarray(axis_v)
    means += rng.normal(scale=0.1 * spacing, size=means.shape) * (np.asarray(axis_u) + np.asarray(axis_v))
    rotation = np.stack([axis_u, axis_v, np.cross(axis_u, axis_v)], axis=-1)  # columns: local x, y, z
    quats = np.repeat(rotation_to_quat(rotation)[None], len(means), axis=0)
    scales = np.tile([0.7 * spacing, 0.7 * spacing, normal_scale], (len(means), 1))
    return means, quats, scales, _texture(uv, rng, base, stripe)


def _sphere(centre, radius, count, rng, base, light):
    """Gaussians covering a sphere surface (Fibonacci lattice), Lambert-shaded with bands of colour."""
    k = np.arange(count) + 0.5
    polar, azimuth = np.arccos(1 - 2 * k / count), np.pi * (1 + 5**0.5) * k
    normals = np.stack(
        [np.sin(polar) * np.cos(azimuth), np.cos(polar), np.sin(polar) * np.sin(azimuth)], axis=-1
    )
    means = np.asarray(centre) + radius * normals
    spacing = radius * math.sqrt(4 * math.pi / count)
    scales = np.full((count, 3), 0.6 * spacing)
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (count, 1))
    shade = 0.45 + 0.55 * np.clip(normals @ light, 0.0, 1.0)
    bands = 0.8 + 0.2 * np.sign(np.sin(polar * rng.integers(3, 6)))
    colours = np.clip(np.asarray(base)[None] * (shade * bands)[:, None], 0.02, 0.98)
    return means, quats, scales, colours


def rotation_to_quat(rotation: np.ndarray) -> np.ndarray:
    """wxyz quaternion of a proper rotation matrix (Shepperd's method, trace branch is enough for our planes)."""
    m = rotation
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        return np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    i = int(np.argmax(np.diag(m)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
    q = np.empty(4)
    q[0] = (m[k, j] - m[j, k]) / s
    q[1 + i] = 0.25 * s
    q[1 + j] = (m[j, i] + m[i, j]) / s
    q[1 + k] = (m[k, i] + m[i, k]) / s
    return q


def build_gaussians(seed: int) -> Dict[str, torch.Tensor]:
    """The procedural scene in an OpenCV-style world (x right, y down, z forward; cameras near z = 0).

    Returns gsplat-ready tensors: means [N,3], quats [N,4] (wxyz), scales [N,3], opacities [N], colors [N,3].
    """
    rng = np.random.default_rng(seed)
    light = np.array([-0.4, -0.7, -0.6])
    light /= np.linalg.norm(light)
    parts = [
        # back wall at depth 8, wide enough for every view's frustum
        _plane((0, 0, 8.0), (1, 0, 0), (0, 1, 0), 6.6, 5.0, 0.25, 0.02, rng, np.array([0.55, 0.5, 0.45]), 1.6),
        # floor (y down: +y is below the cameras), from depth 1.5 to the wall
        _plane((0, 2.2, 4.75), (1, 0, 0), (0, 0, -1), 6.0, 3.25, 0.3, 0.02, rng, np.array([0.45, 0.4, 0.3]), 0.9),
    ]
    objects = [  # (centre, radius, colour): spread over depths 2.5-6 so the views see parallax
        ((-1.2, 0.5, 3.6), 0.6, (0.9, 0.25, 0.2)),
        ((1.4, 0.8, 4.8), 0.75, (0.2, 0.7, 0.3)),
        ((0.4, 1.05, 2.7), 0.4, (0.25, 0.35, 0.95)),
        ((2.6, -0.6, 6.2), 0.7, (0.95, 0.8, 0.2)),
    ]
    for centre, radius, colour in objects:
        jitter = rng.uniform(-0.15, 0.15, size=3)
        parts.append(_sphere(np.add(centre, jitter), radius, 240, rng, colour, light))
    means, quats, scales, colours = (np.concatenate([p[i] for p in parts]) for i in range(4))
    as_tensor = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    return {
        "means": as_tensor(means),
        "quats": as_tensor(quats),
        "scales": as_tensor(scales),
        "opacities": torch.full((len(means),), 0.97),
        "colors": as_tensor(colours),
    }


def build_cameras(num_views: int, seed: int) -> np.ndarray:
    """Camera-to-world [num_views, 4, 4] (OpenCV axes): centres on a small jittered grid at z ~ 0, traversed row
    by row in alternating direction like a hand-held LLFF capture, each looking forward at the scene's middle."""
    rng = np.random.default_rng(seed + 1)
    cols = max(1, math.ceil(math.sqrt(num_views * 4 / 3)))
    rows = math.ceil(num_views / cols)
    xs = np.linspace(-0.6, 0.6, cols) if cols > 1 else np.zeros(1)
    ys = np.linspace(-0.45, 0.45, rows) if rows > 1 else np.zeros(1)
    centres = []
    for r, y in enumerate(ys):
        for x in xs if r % 2 == 0 else xs[::-1]:
            centres.append([x, y, 0.0])
    centres = np.asarray(centres[:num_views]) + rng.normal(scale=0.03, size=(num_views, 3))
    focus = np.array([0.0, 0.3, 5.0])
    c2w = np.tile(np.eye(4), (num_views, 1, 1))
    for i, centre in enumerate(centres):
        forward = focus - centre
        forward /= np.linalg.norm(forward)
        right = np.cross([0.0, 1.0, 0.0], forward)  # world "down" is +y
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        c2w[i, :3, :3] = np.stack([right, down, forward], axis=-1)
        c2w[i, :3, 3] = centre
    return c2w


def intrinsics(width: int, height: int) -> Tuple[float, np.ndarray]:
    """Focal length (px) and K [3,3] of the sample cameras (square pixels, principal point at the centre)."""
    focal = 0.5 * width / math.tan(math.radians(FOV_X_DEG) / 2)
    K = np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])
    return focal, K


def depth_bounds(means: torch.Tensor, scales: torch.Tensor, c2w: np.ndarray, K: np.ndarray, width: int,
                 height: int) -> Tuple[float, float]:
    """The true depth range of what one camera sees: Gaussian centres projecting into the image, +-3 sigma."""
    w2c = np.linalg.inv(c2w)
    cam = means.double().numpy() @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uv[:, 0] / z, uv[:, 1] / z
    visible = (z > 1e-3) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    extent = 3.0 * scales.double().numpy().max(axis=1)
    return float((z - extent)[visible].min()), float((z + extent)[visible].max())


def opencv_to_llff_rows(c2w: np.ndarray, height: int, width: int, focal: float, bounds: np.ndarray) -> np.ndarray:
    """poses_bounds.npy rows [N, 17]: LLFF's 3x5 [R|t|hwf] with camera axes (down, right, back), then near, far."""
    right, down, forward = c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2]
    pose = np.stack([down, right, -forward, c2w[:, :3, 3]], axis=-1)  # [N, 3, 4]
    hwf = np.tile([height, width, focal], (len(c2w), 1))[..., None]
    return np.concatenate([np.concatenate([pose, hwf], axis=-1).reshape(-1, 15), bounds], axis=1)


def render_views(gaussians: Dict[str, torch.Tensor], c2w: np.ndarray, K: np.ndarray, width: int, height: int,
                 progress: bool = True) -> np.ndarray:
    """uint8 images [N, H, W, 3] of the scene from every camera, with our rasterizer's torch backend."""
    images = []
    Ks = torch.from_numpy(K).float()[None]
    for i, pose in enumerate(c2w):
        viewmat = torch.from_numpy(np.linalg.inv(pose)).float()[None]
        with torch.no_grad():
            colors, _, _ = rasterization(
                gaussians["means"], gaussians["quats"], gaussians["scales"], gaussians["opacities"],
                gaussians["colors"], viewmat, Ks, width, height,
                backgrounds=torch.tensor([BACKGROUND]), render_mode="RGB", backend="torch",
            )
        images.append((colors[0].clamp(0, 1) * 255).round().to(torch.uint8).numpy())
        if progress:
            print(f"\rdualdiff3d-sample: rendered view {i + 1}/{len(c2w)}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return np.stack(images)


README = """Synthetic forward-facing sample scene written by `dualdiff3d-sample` (dualdiff3d-ns), seed {seed}.

A procedural 3D Gaussian scene ({num_gaussians} Gaussians: a textured back wall at depth 8, a floor and four
coloured spheres at depths 2.5-6) rendered with dualdiff3d_ns.rasterize (torch backend) from {num_views} cameras
on a small grid looking forward, like an LLFF capture.

images/            {num_views} PNG views, {width}x{height}, sorted names = rows of poses_bounds.npy
poses_bounds.npy   [{num_views}, 17] in LLFF layout: 3x5 [R|t|hwf] (camera axes down, right, back; hwf = height,
                   width, focal {focal:.3f} px) followed by near, far = the true depth range each camera sees

Train on it with the llff-data dataparser at full resolution (images/), e.g.
    ns-train dualdiff3d-plain llff-data --data {out_dir} --downscale-factor 1
(the llff-data default, --downscale-factor 8, would downscale images/ by 8).
"""


def write_sample_scene(config: SampleSceneConfig, progress: bool = True) -> Path:
    """Render the scene and write it to config.out_dir atomically (temp dir + rename); returns the directory."""
    out_dir = Path(config.out_dir)
    if config.num_views < 2:
        raise DataError(f"--num-views must be >= 2, got {config.num_views}")
    if config.width < 8 or config.height < 8:
        raise DataError(f"--width and --height must be >= 8 px, got {config.width}x{config.height}")
    if out_dir.exists() and not out_dir.is_dir():
        raise DataError(f"{out_dir}: exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not config.force:
        raise DataError(f"{out_dir}: directory exists and is not empty (pass --force to replace it)")

    start = time.perf_counter()
    gaussians = build_gaussians(config.seed)
    c2w = build_cameras(config.num_views, config.seed)
    focal, K = intrinsics(config.width, config.height)
    bounds = np.array(
        [depth_bounds(gaussians["means"], gaussians["scales"], p, K, config.width, config.height) for p in c2w]
    )
    images = render_views(gaussians, c2w, K, config.width, config.height, progress=progress)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        (staging / "images").mkdir()
        for i, image in enumerate(images):
            Image.fromarray(image).save(staging / "images" / f"view_{i:03d}.png")
        np.save(staging / "poses_bounds.npy", opencv_to_llff_rows(c2w, config.height, config.width, focal, bounds))
        (staging / "README.txt").write_text(
            README.format(
                seed=config.seed, num_gaussians=len(gaussians["means"]), num_views=config.num_views,
                width=config.width, height=config.height, focal=focal, out_dir=out_dir,
            )
        )
        if out_dir.is_dir():
            # Swap the old directory out only once the new one is complete.
            old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
            old.rmdir()
            out_dir.rename(old)
            staging.rename(out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            staging.rename(out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if progress:
        print(
            f"dualdiff3d-sample: wrote {config.num_views} views ({config.width}x{config.height}) and "
            f"poses_bounds.npy to {out_dir} in {time.perf_counter() - start:.1f} s",
            file=sys.stderr,
        )
    return out_dir


def main() -> None:
    """Console script `dualdiff3d-sample`."""
    config = tyro.cli(SampleSceneConfig)
    # Each view is a tiny render: on a shared CPU, intra-op threads cost far more than they gain (~10x here).
    torch.set_num_threads(1)
    try:
        write_sample_scene(config)
    except DualDiff3DError as err:
        sys.exit(report_error(err, "dualdiff3d-sample"))
    except OSError as err:  # e.g. the target folder cannot be written
        print(f"dualdiff3d-sample: error: {' '.join(str(err).split())}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
