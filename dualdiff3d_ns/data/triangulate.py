"""Initial 3D points from the training views alone, with their known poses (`pipeline.model.init = triangulated`).

Two ways, both reading only the images they are given (the dataparser gives the training split's, `SplitViews`):

- ``sparse``: SIFT features of every image (pycolmap), matched between every pair of views along the epipolar lines
  that the known poses give (guided matching: a feature's candidates are those within `epipolar_px` of its line, so
  the ratio test compares few descriptors and repeated texture elsewhere in the image does not spoil it), linked into
  tracks and triangulated by pycolmap's multi-view LO-RANSAC, kept when every observation reprojects within
  `max_reprojection_px`, the track has `min_track_length` views and a triangulation angle of `min_angle_deg`.
- ``stereo``: the sparse points plus dense ones: a plane-sweep depth map of every view against each other view
  (OpenCV homography warps, ZNCC cost, planes spanning the sparse points' depths), kept where the maps from two other
  views agree (relative depth within `stereo_agreement`), i.e. a third view confirms the pair. Needs three or more
  views. (Rectification + SGBM was tried first: LLFF's training pairs are rotated and vertically displaced, and
  OpenCV's rectified frames of such pairs keep a few percent of the image.)

Points are in the dataparser's world frame (the cameras' frame), coloured from the images, and cached per views +
settings (`cache_dir`), so a resumed or repeated run does not compute them again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence, Tuple

import cv2
import numpy as np
import pycolmap
import torch
from PIL import Image

from nerfstudio.cameras.cameras import CameraType
from nerfstudio.utils.rich_utils import CONSOLE

from dualdiff3d_ns.data.errors import DataError
from dualdiff3d_ns.data.sparse_split import SplitViews

__all__ = ["TriangulationConfig", "TriangulatedPoints", "triangulate_views", "colmap_cam_from_world", "TriangulationError",
           "kept_subset"]

OPENGL_TO_COLMAP = np.diag([1.0, -1.0, -1.0])
"""Camera axes: nerfstudio's (OpenGL: x right, y up, looking down -z) to COLMAP's (x right, y down, looking down +z)."""
CACHE_VERSION = 4
"""Part of every cache key: bump it when what a setting computes changes."""
MATCH_CHUNK = 1024
"""Features of one view matched at a time (a [1024, N] float32 distance block)."""


class TriangulationError(DataError):
    """The initialisation cannot read its views (one line naming the file)."""


@dataclass
class TriangulationConfig:
    """Settings of `init = triangulated` (points from the training views and their known poses)."""

    method: Literal["sparse", "stereo"] = "stereo"
    """sparse: SIFT + pose-guided matching + pycolmap triangulation; stereo: those plus plane-sweep depth kept where a
    third view agrees (three or more views)."""
    max_image_size: int = 1024
    """Longer image side the views are read at (larger images are downscaled; smaller ones are read as they are)."""
    max_num_features: int = 8192
    """SIFT features per image at most (pycolmap's default)."""
    epipolar_px: float = 2.0
    """Guided matching: a match lies within this distance (pixels at the read size) of the other's epipolar line."""
    match_ratio: float = 0.85
    """Lowe's ratio among the candidates on the epipolar band (best / second-best descriptor distance)."""
    max_descriptor_distance: float = 0.7
    """A match's descriptors are at most this far apart (L2 of unit SIFT vectors; COLMAP's max_distance): with a
    single candidate on the band the ratio test cannot reject it, and on the epipolar line any match triangulates."""
    max_reprojection_px: float = 2.0
    """Every kept observation of a point reprojects within this (pixels at the read size)."""
    min_track_length: int = 2
    """Views that must see a point (2 = pairs count)."""
    min_angle_deg: float = 1.0
    """Smallest triangulation angle of a kept point (degrees): points with a shorter baseline have no usable depth."""
    stereo_neighbors: int = 4
    """stereo: each view is swept against this many other views, the closest first (3 views: both others)."""
    stereo_agreement: float = 0.02
    """stereo: relative depth difference within which a third view agrees with a pair's depth."""
    stereo_window: int = 7
    """stereo: window of the ZNCC matching cost (pixels at the read size)."""
    stereo_num_depths: int = 128
    """stereo: depth planes swept (uniform in inverse depth over the sparse points' depth range)."""
    stereo_min_zncc: float = 0.6
    """stereo: a pixel's best plane counts only at this ZNCC or more."""
    stereo_max_points_per_view: int = 200_000
    """stereo: at most this many points from each reference view (a uniform subset)."""
    cache_dir: Optional[Path] = None
    """Where points are cached (None: $XDG_CACHE_HOME or ~/.cache, under dualdiff3d_ns/init)."""

    def check(self, prefix: str = "pipeline.model.triangulation") -> None:
        """TriangulationError naming the first field out of its range and its flag."""
        ranges = (("max_image_size", 16, "an integer >= 16 (pixels)"), ("max_num_features", 1, "an integer >= 1"),
                  ("epipolar_px", 0.0, "> 0 (pixels)"), ("match_ratio", 0.0, "in (0, 1]"),
                  ("max_descriptor_distance", 0.0, "> 0 (L2 between unit SIFT descriptors)"),
                  ("max_reprojection_px", 0.0, "> 0 (pixels)"), ("min_track_length", 2, "an integer >= 2"),
                  ("min_angle_deg", -1e-9, ">= 0 (degrees)"), ("stereo_window", 3, "an odd integer >= 3"),
                  ("stereo_num_depths", 2, "an integer >= 2"), ("stereo_min_zncc", -1.0, "in (-1, 1]"),
                  ("stereo_neighbors", 2, "an integer >= 2 (two depth maps must agree)"),
                  ("stereo_agreement", 0.0, "> 0 (relative depth)"), ("stereo_max_points_per_view", 1, ">= 1"))
        for name, low, expected in ranges:
            value = getattr(self, name)
            strict = isinstance(low, float)
            bad = (not isinstance(value, (int, float)) or isinstance(value, bool)
                   or (not strict and not isinstance(value, int))
                   or (value <= low if strict else value < low)
                   or (name == "match_ratio" and value > 1) or (name == "stereo_min_zncc" and value > 1)
                   or (name == "stereo_window" and value % 2 == 0))
            if bad:
                flag = f"--{prefix}.{name}".replace("_", "-")
                raise TriangulationError(f"{prefix}.{name}={value!r}: must be {expected}; set {flag}")


@dataclass
class TriangulatedPoints:
    """Points [N, 3] (world frame), colours [N, 3] uint8, and what was done (written into the split record)."""

    xyz: np.ndarray
    rgb: np.ndarray
    record: Dict

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


# ------------------------------------------------------------------------------------------------- conventions
def colmap_cam_from_world(camera_to_world: np.ndarray) -> np.ndarray:
    """COLMAP's cam_from_world [3, 4] (x_cam = R x_world + t, camera looking down +z, y down) of a nerfstudio
    camera_to_world [3, 4] (OpenGL axes: looking down -z, y up)."""
    c2w = np.asarray(camera_to_world, dtype=np.float64)[:3, :4]
    rotation = c2w[:, :3] @ OPENGL_TO_COLMAP
    return np.hstack([rotation.T, -rotation.T @ c2w[:, 3:4]])


def _intrinsics(fx: float, fy: float, cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.array([[fx * sx, 0.0, cx * sx], [0.0, fy * sy, cy * sy], [0.0, 0.0, 1.0]])


@dataclass
class _View:
    name: str
    image: np.ndarray  # [H, W, 3] uint8
    K: np.ndarray  # [3, 3] at the read size
    cam_from_world: np.ndarray  # [3, 4] COLMAP

    @property
    def center(self) -> np.ndarray:
        return -self.cam_from_world[:, :3].T @ self.cam_from_world[:, 3]

    def project(self, xyz: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Pixels [N, 2] and depths [N] of world points."""
        cam = xyz @ self.cam_from_world[:, :3].T + self.cam_from_world[:, 3]
        z = cam[:, 2]
        uv = cam[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None] @ np.diag([self.K[0, 0], self.K[1, 1]])
        return uv + self.K[:2, 2], z


def _read_views(views: SplitViews, config: TriangulationConfig) -> List[_View]:
    out = []
    cams = views.cameras
    distortion = getattr(cams, "distortion_params", None)
    for i, path in enumerate(views.read_filenames):
        kind = CameraType(int(cams.camera_type[i]))
        distorted = distortion is not None and bool(torch.any(distortion[i] != 0))
        if kind != CameraType.PERSPECTIVE or distorted:
            what = "lens distortion" if kind == CameraType.PERSPECTIVE else f"a {kind.name.lower()} camera"
            raise TriangulationError(
                f"init=triangulated: {Path(path).name} has {what}; triangulation needs undistorted pinhole images "
                "(undistort them, or use --pipeline.model.init random)")
        try:
            with Image.open(path) as img:
                img.load()
                if img.mode in ("RGBA", "LA") or (img.mode == "P" and "transparency" in img.info):
                    rgba = np.asarray(img.convert("RGBA"), dtype=np.float32) / 255.0
                    bg = np.asarray(views.alpha_color if views.alpha_color is not None else (1.0, 1.0, 1.0))
                    rgb = rgba[..., :3] * rgba[..., 3:] + bg.reshape(1, 1, 3) * (1.0 - rgba[..., 3:])
                    pil = Image.fromarray((rgb * 255.0 + 0.5).astype(np.uint8))
                else:
                    pil = img.convert("RGB")
        except (OSError, ValueError) as err:
            raise TriangulationError(f"init=triangulated: cannot read {path}: {err}") from None
        scale = min(1.0, config.max_image_size / max(pil.size))
        if scale < 1.0:
            pil = pil.resize((max(1, round(pil.size[0] * scale)), max(1, round(pil.size[1] * scale))), Image.LANCZOS)
        w, h = pil.size
        K = _intrinsics(float(cams.fx[i]), float(cams.fy[i]), float(cams.cx[i]), float(cams.cy[i]),
                        w / float(cams.width[i]), h / float(cams.height[i]))
        c2w = cams.camera_to_worlds[i].detach().cpu().double().numpy()
        out.append(_View(Path(path).name, np.asarray(pil), K, colmap_cam_from_world(c2w)))
    return out


def _fundamental(a: _View, b: _View) -> np.ndarray:
    """F with x_b^T F x_a = 0 (pixels)."""
    Ra, ta = a.cam_from_world[:, :3], a.cam_from_world[:, 3]
    Rb, tb = b.cam_from_world[:, :3], b.cam_from_world[:, 3]
    R = Rb @ Ra.T
    t = tb - R @ ta
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.linalg.inv(b.K).T @ tx @ R @ np.linalg.inv(a.K)


# ------------------------------------------------------------------------------------------------------- sparse
def _features(views: List[_View], config: TriangulationConfig) -> List[Tuple[np.ndarray, np.ndarray]]:
    options = pycolmap.FeatureExtractionOptions()
    options.sift.max_num_features = config.max_num_features
    level, pycolmap.logging.minloglevel = pycolmap.logging.minloglevel, pycolmap.logging.WARNING  # no glog INFO
    try:
        with warnings.catch_warnings():  # pycolmap 4.2 marks Sift deprecated; its successor returns no arrays yet
            warnings.simplefilter("ignore", DeprecationWarning)
            sift = pycolmap.Sift(options, device=pycolmap.Device.cpu)
    finally:
        pycolmap.logging.minloglevel = level
    feats = []
    for view in views:
        gray = np.ascontiguousarray(cv2.cvtColor(view.image, cv2.COLOR_RGB2GRAY))
        keypoints, descriptors = sift.extract(gray)
        desc = descriptors.astype(np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True).clip(1e-12)
        feats.append((keypoints[:, :2].astype(np.float64), desc))
    return feats


def _epipolar_distance(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """[Na, Nb] larger of the two point-to-epipolar-line distances (pixels)."""
    ha = np.hstack([xa, np.ones((len(xa), 1))])
    hb = np.hstack([xb, np.ones((len(xb), 1))])
    lines_b = ha @ F.T  # lines in b of the points of a
    lines_a = hb @ F  # lines in a of the points of b
    d_b = np.abs(lines_b @ hb.T) / np.linalg.norm(lines_b[:, :2], axis=1, keepdims=True).clip(1e-12)
    d_a = np.abs(hb @ F @ ha.T).T / np.linalg.norm(lines_a[:, :2], axis=1)[None, :].clip(1e-12)
    return np.maximum(d_a, d_b)


def _guided_matches(fa, fb, F: np.ndarray, config: TriangulationConfig) -> np.ndarray:
    """[M, 2] indices (a, b): mutual best descriptor matches among the candidates on each other's epipolar band,
    passing the ratio test there."""
    (xa, da), (xb, db) = fa, fb
    if len(xa) < 1 or len(xb) < 1:
        return np.zeros((0, 2), dtype=np.int64)
    best_a = np.zeros(len(xa), np.int64)
    d1 = np.full(len(xa), np.inf, np.float32)
    d2 = np.full(len(xa), np.inf, np.float32)
    col_best = np.full(len(xb), np.inf, np.float32)
    col_arg = np.zeros(len(xb), np.int64)
    for start in range(0, len(xa), MATCH_CHUNK):  # [chunk, Nb] float32 blocks: bounded memory for 8k x 8k features
        rows = slice(start, min(start + MATCH_CHUNK, len(xa)))
        dist = np.sqrt(np.clip(2.0 - 2.0 * (da[rows] @ db.T), 0.0, None)).astype(np.float32)
        dist[_epipolar_distance(F, xa[rows], xb) > config.epipolar_px] = np.inf
        two = np.argpartition(dist, 1, axis=1)[:, :2] if dist.shape[1] > 1 else np.zeros((len(dist), 1), np.int64)
        pair = np.take_along_axis(dist, two, axis=1)
        first = np.argmin(pair, axis=1)
        best_a[rows] = two[np.arange(len(two)), first]
        d1[rows] = pair[np.arange(len(pair)), first]
        if pair.shape[1] > 1:
            d2[rows] = pair[np.arange(len(pair)), 1 - first]
        chunk_arg = np.argmin(dist, axis=0)
        chunk_min = dist[chunk_arg, np.arange(dist.shape[1])]
        better = chunk_min < col_best
        col_best[better], col_arg[better] = chunk_min[better], chunk_arg[better] + start
    idx = np.arange(len(xa))
    ok = (d1 <= config.max_descriptor_distance) & (d1 < config.match_ratio * d2) & (col_arg[best_a] == idx)
    return np.stack([idx[ok], best_a[ok]], axis=1)


def _tracks(feats, matches: Dict[Tuple[int, int], np.ndarray]) -> List[List[Tuple[int, int]]]:
    """Tracks [(view, keypoint), ...] from the pairwise matches: two tracks are joined only when they share no view
    (as COLMAP's track builder does), so a wrong match splits a track instead of spoiling it."""
    offsets = np.cumsum([0] + [len(f[0]) for f in feats])
    parent = list(range(int(offsets[-1])))
    views_of: Dict[int, set] = {}

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    def view_of(node: int) -> int:
        return int(np.searchsorted(offsets, node, side="right") - 1)

    members: Dict[int, List[int]] = {}
    for (a, b), m in sorted(matches.items()):
        for ia, ib in m:
            na, nb = int(offsets[a] + ia), int(offsets[b] + ib)
            ra, rb = find(na), find(nb)
            if ra == rb:
                continue
            va, vb = views_of.get(ra, {view_of(na)}), views_of.get(rb, {view_of(nb)})
            if va & vb:
                continue
            parent[ra] = rb
            views_of[rb] = va | vb
            members[rb] = members.pop(ra, [na]) + members.get(rb, [nb])
            views_of.pop(ra, None)
    return [sorted((view_of(n), int(n - offsets[view_of(n)])) for n in nodes) for nodes in members.values()]


def _sparse(views: List[_View], config: TriangulationConfig) -> Tuple[np.ndarray, np.ndarray, Dict]:
    feats = _features(views, config)
    CONSOLE.log(f"init=triangulated: SIFT features per view {[len(f[0]) for f in feats]}")
    matches = {}
    for a in range(len(views)):
        for b in range(a + 1, len(views)):
            matches[(a, b)] = _guided_matches(feats[a], feats[b], _fundamental(views[a], views[b]), config)
    CONSOLE.log("init=triangulated: pose-guided matches per pair "
                + ", ".join(f"{a}-{b}: {len(m)}" for (a, b), m in matches.items()))
    tracks = _tracks(feats, matches)
    cameras = [pycolmap.Camera(model="PINHOLE", width=v.image.shape[1], height=v.image.shape[0],
                               params=[v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2]]) for v in views]
    poses = [pycolmap.Rigid3d(v.cam_from_world) for v in views]
    options = pycolmap.EstimateTriangulationOptions()
    options.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    options.ransac.max_error = config.max_reprojection_px
    options.ransac.random_seed = 0
    options.min_tri_angle = np.deg2rad(config.min_angle_deg)
    xyz, rgb = [], []
    for track in tracks:
        if len(track) < config.min_track_length:
            continue
        pts = np.array([feats[v][0][k] for v, k in track])
        found = pycolmap.estimate_triangulation(pts, [poses[v] for v, _ in track], [cameras[v] for v, _ in track],
                                                options)
        if found is None:
            continue
        inl = np.asarray(found["inliers"], dtype=bool)
        if inl.sum() < config.min_track_length:
            continue
        point = np.asarray(found["xyz"], dtype=np.float64).reshape(3)
        kept = [track[i] for i in np.flatnonzero(inl)]
        if not _reprojects(point, [views[v] for v, _ in kept], pts[inl], config.max_reprojection_px):
            continue
        xyz.append(point)
        rgb.append(np.mean([_sample(views[v].image, feats[v][0][k]) for v, k in kept], axis=0))
    record = {"features": [len(f[0]) for f in feats], "matches": {f"{a}-{b}": len(m) for (a, b), m in matches.items()},
              "tracks": len(tracks)}
    return _as_arrays(xyz, rgb) + (record,)


def _reprojects(point: np.ndarray, views: Sequence[_View], pixels: np.ndarray, max_px: float) -> bool:
    for view, px in zip(views, pixels):
        uv, z = view.project(point[None])
        if z[0] <= 0 or np.linalg.norm(uv[0] - px) > max_px:
            return False
    return True


def _sample(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    x = int(np.clip(np.floor(xy[0]), 0, w - 1))
    y = int(np.clip(np.floor(xy[1]), 0, h - 1))
    return image[y, x].astype(np.float64)


def _as_arrays(xyz: List[np.ndarray], rgb: List[np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    if not xyz:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    return np.asarray(xyz, np.float32), np.clip(np.rint(np.asarray(rgb)), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------------------- stereo
def _gray(view: _View) -> np.ndarray:
    return cv2.cvtColor(view.image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


def _sweep_depth(ref: _View, src: _View, depths: np.ndarray, config: TriangulationConfig) -> np.ndarray:
    """Depth map [H, W] of `ref` from one other view by plane sweep: `src` warped onto each fronto-parallel plane of
    `ref` (homography K_s (R + t n^T / z) K_r^-1), the plane of best ZNCC over a window kept where ZNCC >=
    stereo_min_zncc; NaN elsewhere."""
    h, w = ref.image.shape[:2]
    shift = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])  # OpenCV: pixel centres at integers
    Kr, Ks = shift @ ref.K, shift @ src.K
    Rr, tr = ref.cam_from_world[:, :3], ref.cam_from_world[:, 3]
    Rs, ts = src.cam_from_world[:, :3], src.cam_from_world[:, 3]
    R = Rs @ Rr.T
    t = (ts - R @ tr)[:, None]
    n = np.array([[0.0, 0.0, 1.0]])
    win = (config.stereo_window, config.stereo_window)
    a = _gray(ref)
    mean_a = cv2.boxFilter(a, -1, win)
    var_a = cv2.boxFilter(a * a, -1, win) - mean_a ** 2
    b_img = _gray(src)
    ones = np.ones_like(b_img)
    best = np.full((h, w), -np.inf, np.float32)
    best_z = np.full((h, w), np.nan, np.float32)
    for z in depths:
        H = Ks @ (R + t @ n / z) @ np.linalg.inv(Kr)  # ref pixel -> src pixel
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        b = cv2.warpPerspective(b_img, H, (w, h), flags=flags, borderValue=0.0)
        valid = cv2.warpPerspective(ones, H, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0.0)
        mean_b = cv2.boxFilter(b, -1, win)
        var_b = cv2.boxFilter(b * b, -1, win) - mean_b ** 2
        cov = cv2.boxFilter(a * b, -1, win) - mean_a * mean_b
        zncc = cov / np.sqrt(np.clip(var_a * var_b, 1e-8, None))
        zncc[(valid < 1.0) | (var_a < 1e-5) | (var_b < 1e-5)] = -np.inf
        better = zncc > best
        best[better] = zncc[better]
        best_z[better] = z
    best_z[best < config.stereo_min_zncc] = np.nan
    return best_z


def _stereo(views: List[_View], config: TriangulationConfig) -> Tuple[np.ndarray, np.ndarray, Dict]:
    """Dense points from plane-sweep depth maps, each kept where the depth map from another pair agrees, plus the
    sparse points (which also give the depth range swept)."""
    sparse_xyz, sparse_rgb, sparse_record = _sparse(views, config)
    if len(views) < 3 or len(sparse_xyz) < 10:
        note = "stereo needs three or more views" if len(views) < 3 else "too few sparse points to bound the depths"
        return sparse_xyz, sparse_rgb, {**sparse_record, "stereo": note}
    rng = np.random.default_rng(0)
    xyz_all, rgb_all, kept = [sparse_xyz], [sparse_rgb], {}
    for i, ref in enumerate(views):
        _, z = ref.project(sparse_xyz.astype(np.float64))
        z = z[z > 0]
        if len(z) < 10:
            kept[ref.name] = 0
            continue
        near, far = np.percentile(z, 2) * 0.8, np.percentile(z, 98) * 1.25
        depths = 1.0 / np.linspace(1.0 / near, 1.0 / far, config.stereo_num_depths)  # uniform in inverse depth
        others = sorted((j for j in range(len(views)) if j != i),
                        key=lambda j: float(np.linalg.norm(views[j].center - ref.center)))[:config.stereo_neighbors]
        maps = np.stack([_sweep_depth(ref, views[j], depths, config) for j in others])
        agree = np.zeros(maps.shape[1:], dtype=bool)
        fused = np.full(maps.shape[1:], np.nan)
        for p in range(len(maps)):
            for q in range(p + 1, len(maps)):
                close = np.abs(maps[p] - maps[q]) <= config.stereo_agreement * maps[p]
                fused[close & ~agree] = (0.5 * (maps[p] + maps[q]))[close & ~agree]
                agree |= close
        ys, xs = np.nonzero(agree)
        if len(ys) > config.stereo_max_points_per_view:
            pick = rng.choice(len(ys), config.stereo_max_points_per_view, replace=False)
            ys, xs = ys[pick], xs[pick]
        depth = fused[ys, xs]
        rays = np.stack([(xs + 0.5 - ref.K[0, 2]) / ref.K[0, 0], (ys + 0.5 - ref.K[1, 2]) / ref.K[1, 1],
                         np.ones(len(xs))], axis=1)
        R, t = ref.cam_from_world[:, :3], ref.cam_from_world[:, 3]
        xyz_all.append(((rays * depth[:, None] - t) @ R).astype(np.float32))
        rgb_all.append(ref.image[ys, xs].astype(np.uint8))
        kept[ref.name] = int(len(ys))
    return (np.concatenate(xyz_all), np.concatenate(rgb_all),
            {**sparse_record, "sparse_points": int(len(sparse_xyz)), "dense_points_per_view": kept})


# ---------------------------------------------------------------------------------------------------- the entry
def _cache_key(views: SplitViews, config: TriangulationConfig) -> str:
    settings = {k: v for k, v in dataclasses.asdict(config).items() if k != "cache_dir"}
    parts = [f"v{CACHE_VERSION}", json.dumps(settings, sort_keys=True, default=str)]
    parts.append(f"background {None if views.alpha_color is None else views.alpha_color.tolist()}")
    for path in views.read_filenames:  # by content, not by place or file time: a copied scene reads the same entry
        parts.append(f"{Path(path).name}:{hashlib.sha1(Path(path).read_bytes()).hexdigest()}")
    cams = views.cameras
    for name in ("camera_to_worlds", "fx", "fy", "cx", "cy", "width", "height", "camera_type"):
        parts.append(np.round(getattr(cams, name).detach().cpu().double().numpy(), 6).tobytes().hex())
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


def kept_subset(found: int, keep: int) -> Optional[torch.Tensor]:
    """Which of `found` points a model that keeps `keep` of them uses (None: all): a seeded random subset, the same for
    every seed, since a scene's initial points do not vary by seed. benchmarks/device_init_cache.py cuts cache entries
    to it, so that a machine without pycolmap reads the very points the model would keep."""
    if found <= keep:
        return None
    return torch.randperm(found, generator=torch.Generator().manual_seed(0))[:keep]


def default_cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dualdiff3d_ns" / "init"


def triangulate_views(views: SplitViews, config: TriangulationConfig) -> TriangulatedPoints:
    """The points of `views` (cached: a second call with the same views, files and settings reads the cache)."""
    for path in views.read_filenames:
        if not Path(path).is_file():
            raise TriangulationError(f"init=triangulated: image not found: {path}")
    cache_dir = config.cache_dir or default_cache_dir()
    key = _cache_key(views, config)
    cached = cache_dir / f"{key}.npz"
    if cached.is_file():
        try:
            with np.load(cached, allow_pickle=False) as data:
                record = json.loads(str(data["record"]))
                record["cache"] = "hit"
                CONSOLE.log(f"init=triangulated: {len(data['xyz'])} points from the cache {cached}")
                return TriangulatedPoints(data["xyz"].astype(np.float32), data["rgb"].astype(np.uint8), record)
        except (OSError, ValueError, KeyError):  # a broken cache file is recomputed
            pass
    start = time.perf_counter()
    CONSOLE.log(f"init=triangulated ({config.method}): reading {len(views.read_filenames)} training views")
    loaded = _read_views(views, config)
    xyz, rgb, details = (_sparse if config.method == "sparse" else _stereo)(loaded, config)
    seconds = time.perf_counter() - start
    record = {"method": config.method, "points": int(len(xyz)), "seconds": round(seconds, 2),
              "images": [str(p) for p in views.read_filenames],
              "read_size": [list(v.image.shape[1::-1]) for v in loaded], **details}
    CONSOLE.log(f"init=triangulated ({config.method}): {len(xyz)} points in {seconds:.1f} s")
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = cache_dir / f".{key}.{os.getpid()}.npz"
        np.savez(tmp, xyz=xyz, rgb=rgb, record=json.dumps(record))
        tmp.replace(cached)
    except OSError as err:  # an unwritable cache costs the next run the same seconds, nothing more
        CONSOLE.log(f"[yellow]init=triangulated: cannot write the cache {cached}: {err}")
    record["cache"] = "miss"
    return TriangulatedPoints(xyz, rgb, record)
