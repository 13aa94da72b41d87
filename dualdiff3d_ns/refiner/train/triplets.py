"""Refiner training triplets on disk: the format `dualdiff3d-make-triplets` writes and the refiner trainer reads.

A triplet is (degraded render of a view, its ground truth, its closest training view as reference). On disk: one
``<scene>-<N>views.npz`` per 3DGS run (``-loo<v>`` for a leave-one-out run; uint8 images [M, H, W, 3]:
``rendered``, ``target``, ``reference``; float32 ``camera_to_worlds`` [M, 3, 4], ``intrinsics`` [M, 4] (fx, fy, cx,
cy), ``reference_camera_to_worlds``; int ``view_indices``, ``reference_indices``) and one ``manifest.json`` listing
the runs, their splits and which triplets are kept out of training for evaluation. Making them (training 3DGS)
is a job above this package: `dualdiff3d_ns.jobs.make_triplets`; this module knows nothing of nerfstudio.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch

from dualdiff3d_ns.errors import DualDiff3DError
from dualdiff3d_ns.torch_utils import psnr

MANIFEST_NAME = "manifest.json"
FORMAT_TAG = "dualdiff3d-triplets"
FORMAT_VERSION = 1
ARRAYS = ("rendered", "target", "reference", "camera_to_worlds", "intrinsics", "reference_camera_to_worlds",
          "view_indices", "reference_indices")


class TripletsError(DualDiff3DError, ValueError):
    """A scene, a triplet file or a manifest cannot be used (the message names it)."""


def write_npz(path: Path, arrays: Dict[str, np.ndarray]) -> None:
    """Atomic compressed .npz write (a crash never leaves half a file that the manifest points at)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    tmp.replace(path)


def assign_splits(scene: str, view_indices: List[int], test_indices: List[int], eval_scenes: List[str]) -> List[str]:
    """'train' / 'eval' per triplet: whole eval scenes are held out; without any, a scene's test views are."""
    if not eval_scenes:  # one scene: its test views (every 8th image) are the evaluation triplets
        return ["eval" if v in test_indices else "train" for v in view_indices]
    return ["eval" if scene in eval_scenes else "train"] * len(view_indices)


def merge_triplets(sources: List[Path], out_dir: Path, eval_scenes: Optional[List[str]]) -> Path:
    """Merge finished triplet folders into `out_dir` (files copied, splits recomputed); returns the manifest path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    entries: List[Dict[str, Any]] = []
    iterations = set()
    for source in sources:
        manifest = read_manifest(source)
        iterations.add(int(manifest.get("iterations", -1)))
        entries += [dict(e, _root=manifest["_root"]) for e in manifest["entries"]]
    names = sorted({e["scene"] for e in entries})
    files = [e["file"] for e in entries]
    if len(set(files)) != len(files):
        raise TripletsError(f"merge: the sources share triplet files {sorted(f for f in files if files.count(f) > 1)}")
    unknown = sorted(set(eval_scenes or []) - set(names))
    if unknown:
        raise TripletsError(f"merge: eval_scenes {unknown} are not among the merged scenes {names}")
    for entry in entries:
        root = Path(entry.pop("_root"))
        if root.resolve() != out_dir.resolve():
            shutil.copyfile(root / entry["file"], out_dir / entry["file"])
        if eval_scenes is not None:
            entry["splits"] = assign_splits(entry["scene"], entry["view_indices"], [], list(eval_scenes))
    # One iteration count when the sources agree; -1 marks a merge of runs of different lengths.
    return write_manifest(out_dir, entries, list(eval_scenes or []), iterations.pop() if len(iterations) == 1 else -1)


def triplets_file_name(scene: str, num_train_views: int, left_out: Optional[int] = None) -> str:
    return f"{scene}-{num_train_views}views.npz" if left_out is None else f"{scene}-{num_train_views}views-loo{left_out}.npz"


def reusable_triplets(path: Path, iterations: int) -> Optional[Dict[str, np.ndarray]]:
    """The arrays of a finished run's file when it was made with the same iterations (else None: rerun)."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError):
        return None  # unreadable (e.g. written by a crashed older version): make it again
    if any(k not in arrays for k in ARRAYS) or int(arrays.get("iterations", -1)) != iterations:
        return None
    return arrays


def write_triplets_file(out_dir: Path, scene: str, num_train_views: int, arrays: Dict[str, np.ndarray],
                        splits: List[str], train_indices: List[int], scene_path: Optional[Path] = None,
                        left_out: Optional[int] = None) -> Dict[str, Any]:
    """Write `<scene>-<N>views.npz` (`-loo<v>` for a leave-one-out run) into out_dir; returns its manifest entry."""
    missing = [k for k in ARRAYS if k not in arrays]
    if missing:
        raise TripletsError(f"triplets of {scene} ({num_train_views} views): missing arrays {missing}")
    if len(splits) != len(arrays["rendered"]) or set(splits) - {"train", "eval"}:
        raise TripletsError(f"triplets of {scene}: need one 'train'/'eval' split per triplet, got {splits}")
    file = triplets_file_name(scene, num_train_views, left_out)
    write_npz(Path(out_dir) / file, arrays)
    return {
        "scene": scene,
        "scene_path": str(scene_path) if scene_path is not None else None,
        "num_train_views": int(num_train_views),
        "left_out_view": left_out,
        "file": file,
        "num_triplets": int(len(splits)),
        "image_size": [int(arrays["rendered"].shape[1]), int(arrays["rendered"].shape[2])],
        "train_indices": [int(i) for i in train_indices],
        "view_indices": arrays["view_indices"].tolist(),
        "reference_indices": arrays["reference_indices"].tolist(),
        "splits": list(splits),
        "camera_to_worlds": np.asarray(arrays["camera_to_worlds"]).round(6).tolist(),
        "intrinsics": np.asarray(arrays["intrinsics"]).round(4).tolist(),
        "psnr_rendered": round(psnr(torch.from_numpy(arrays["rendered"]).double() / 255,
                                     torch.from_numpy(arrays["target"]).double() / 255), 3),
    }


def write_manifest(out_dir: Path, entries: List[Dict[str, Any]], eval_scenes: List[str], iterations: int) -> Path:
    """Write manifest.json atomically; returns its path."""
    manifest = {"format": FORMAT_TAG, "format_version": FORMAT_VERSION, "eval_scenes": list(eval_scenes),
                "iterations": int(iterations), "entries": entries}
    path = Path(out_dir) / MANIFEST_NAME
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    tmp.replace(path)
    return path


# ---------------------------------------------------------------------------------------------- reading
def read_manifest(path: Path) -> Dict[str, Any]:
    """The manifest (a manifest.json path or the folder holding it), checked; entries' files must exist."""
    path = Path(path)
    if path.is_dir():
        path = path / MANIFEST_NAME
    if not path.is_file():
        raise TripletsError(f"{path}: triplet manifest not found (run dualdiff3d-make-triplets first)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise TripletsError(f"{path}: not valid JSON ({err})") from None
    if manifest.get("format") != FORMAT_TAG:
        raise TripletsError(f"{path}: 'format' is {manifest.get('format')!r}, expected {FORMAT_TAG!r}")
    for i, entry in enumerate(manifest.get("entries", [])):
        for key in ("scene", "file", "num_triplets", "splits", "image_size"):
            if key not in entry:
                raise TripletsError(f"{path}: entries[{i}] lacks {key!r}")
        if not (path.parent / entry["file"]).is_file():
            raise TripletsError(f"{path}: entries[{i}].file {entry['file']} not found in {path.parent}")
        if len(entry["splits"]) != entry["num_triplets"]:
            raise TripletsError(f"{path}: entries[{i}]: {len(entry['splits'])} splits for {entry['num_triplets']} triplets")
    manifest["_root"] = str(path.parent)
    return manifest


class TripletDataset(torch.utils.data.Dataset):
    """The triplets of one split ("train" / "eval") of a manifest, in memory as uint8.

    Item i: dict of float [3, H, W] tensors in [0, 1] (`rendered`, `target`, `reference`) plus `scene`, `view`
    (image index in the scene), `num_train_views` (N of the 3DGS run that rendered it) and `index` (= i).
    """

    def __init__(self, manifest_path: Path, split: str = "train") -> None:
        manifest = read_manifest(manifest_path)
        root = Path(manifest["_root"])
        self.items: List[Tuple[np.ndarray, np.ndarray, np.ndarray, str, int, int]] = []
        for entry in manifest["entries"]:
            with np.load(root / entry["file"]) as data:
                missing = [k for k in ("rendered", "target", "reference") if k not in data]
                if missing:
                    raise TripletsError(f"{root / entry['file']}: missing arrays {missing}")
                rendered, target, reference = data["rendered"], data["target"], data["reference"]
                views = data["view_indices"] if "view_indices" in data else np.arange(len(rendered))
            for j, s in enumerate(entry["splits"]):
                if s == split:
                    self.items.append((rendered[j], target[j], reference[j], entry["scene"], int(views[j]),
                                       int(entry.get("num_train_views", 0))))
        if not self.items:
            raise TripletsError(f"{manifest_path}: no {split!r} triplets")

    def __len__(self) -> int:
        return len(self.items)

    @staticmethod
    def _tensor(image: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0

    def __getitem__(self, i: int) -> Dict[str, Any]:
        rendered, target, reference, scene, view, num_train_views = self.items[i]
        return {"rendered": self._tensor(rendered), "target": self._tensor(target),
                "reference": self._tensor(reference), "scene": scene, "view": view,
                "num_train_views": num_train_views, "index": i}

    @property
    def min_size(self) -> Tuple[int, int]:
        """Smallest (H, W) over the triplets: the largest crop every item allows."""
        return (min(it[0].shape[0] for it in self.items), min(it[0].shape[1] for it in self.items))
