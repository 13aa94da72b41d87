"""Training triplets for the refiner (paper §Implementation Details): `dualdiff3d-make-triplets`.

For each scene and each view count N (3, 6, 9, 24; fewer when the scene has fewer images), plain sparse-view 3DGS
(`dualdiff3d-plain`, our nerfstudio method, in-process) is trained on N views; every view outside that run's
training split is rendered, and stored with its ground truth and its closest training view (position distance +
viewing-direction angle, `dualdiff3d_ns.geometry.closest_training_views`) as a triplet.

On disk: one ``<scene>-<N>views.npz`` per run (uint8 images [M, H, W, 3]: ``rendered``, ``target``, ``reference``;
float32 ``camera_to_worlds`` [M, 3, 4], ``intrinsics`` [M, 4] (fx, fy, cx, cy), ``reference_camera_to_worlds``;
int ``view_indices``, ``reference_indices``) and one ``manifest.json`` listing the runs, their splits and which
triplets are kept out of training for evaluation (whole scenes, see `TripletsConfig.eval_scenes`).
The manifest is rewritten after every run, so an interrupted job leaves usable triplets; rerunning the same command
reuses every finished run's file (made with the same iterations) instead of training it again.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
import yaml

MANIFEST_NAME = "manifest.json"
FORMAT_TAG = "dualdiff3d-triplets"
FORMAT_VERSION = 1
ARRAYS = ("rendered", "target", "reference", "camera_to_worlds", "intrinsics", "reference_camera_to_worlds",
          "view_indices", "reference_indices")


class TripletsError(ValueError):
    """A scene, a triplet file or a manifest cannot be used (the message names it)."""


@dataclass
class TripletsConfig:
    """Make refiner training triplets from plain sparse-view 3DGS runs (`dualdiff3d-make-triplets`)."""

    scenes: List[Path] = field(default_factory=list)
    """Scene folders: LLFF (poses_bounds.npy + images/) or Blender/NeRF-synthetic (transforms_*.json)."""
    procedural_scenes: int = 0
    """Also generate this many procedural scenes (`dualdiff3d-sample`, seeds 0..K-1) into out_dir/procedural/."""
    procedural_views: int = 24
    """Views (images) of each procedural scene."""
    procedural_size: List[int] = field(default_factory=lambda: [160, 120])
    """Width, height (px) of the procedural scenes' images."""
    out_dir: Path = Path("triplets")
    """Where the .npz files, manifest.json and the 3DGS runs (runs/) go."""
    view_counts: List[int] = field(default_factory=lambda: [3, 6, 9, 24])
    """Training-view counts N of the 3DGS runs (paper: 3, 6, 9, 24); counts above what a scene allows are dropped."""
    iterations: int = 30_000
    """3DGS iterations per run (paper: 30k)."""
    eval_scenes: Optional[List[str]] = None
    """Scene names (folder names) whose triplets are kept out of training; None = the last scene when there are
    several, else the scene's test views (every 8th image)."""
    downscale_factor: Optional[int] = None
    """LLFF: read images_{d}/ (None: images_8/ if present, else images/)."""
    rasterizer_backend: str = "auto"
    """`pipeline.model.rasterizer_backend`: auto (gsplat on CUDA), gsplat or torch."""
    model_overrides: Dict[str, str] = field(default_factory=dict)
    """Extra dotted TrainerConfig overrides of every run, values in YAML
    (e.g. --model-overrides pipeline.model.num_random 5000)."""
    seed: int = 0
    """machine.seed of the runs."""
    leave_one_out: bool = False
    """Scene-adaptation triplets instead (issue 11's adaptation): for each N and each training view v of the
    N-view split, train on the other N - 1 views and render v alone; its ground truth is the real image v, its
    reference the closest remaining training view. Only training views are ever rendered or read as targets, so
    these triplets are legal training data for the scene itself (all marked "train"); one file per left-out view,
    `<scene>-<N>views-loo<v>.npz`."""
    merge: List[Path] = field(default_factory=list)
    """Instead of training: merge these finished triplet folders into out_dir (their .npz files are copied), with
    the whole scenes named by eval_scenes held out for evaluation (None: each folder's own splits are kept). One
    make-triplets job per scene can so run side by side, and leave-one-scene-out folds reuse the same renders."""


def scene_kind(scene: Path) -> str:
    """'llff' or 'blender', from the files the scene folder holds."""
    if (scene / "poses_bounds.npy").is_file():
        return "llff"
    if (scene / "transforms_train.json").is_file():
        return "blender"
    raise TripletsError(f"{scene}: not a scene folder (expected poses_bounds.npy or transforms_train.json)")


def _dataparser(scene: Path, num_views: int, config: TripletsConfig, num_images: int,
                train_views: Optional[List[int]] = None):
    from dualdiff3d_ns.data.sparse_split import SparseSplitConfig

    # Every non-test, non-train view becomes a "val" view, so test + val = all held-out views of the run.
    split = SparseSplitConfig(num_train_views=num_views, num_val_views=max(1, num_images), train_views=train_views)
    if scene_kind(scene) == "llff":
        from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig

        return LLFFDataParserConfig(data=scene, downscale_factor=config.downscale_factor, split=split)
    from dualdiff3d_ns.data.blender_sparse_dataparser import BlenderSparseDataParserConfig

    return BlenderSparseDataParserConfig(data=scene, split=split)


def count_images(scene: Path) -> int:
    if scene_kind(scene) == "llff":
        return int(np.load(scene / "poses_bounds.npy").shape[0])
    total = 0
    for part in ("train", "val", "test"):
        path = scene / f"transforms_{part}.json"
        if path.is_file():
            total += len(json.loads(path.read_text()).get("frames", []))
    return total


def usable_view_counts(num_images: int, view_counts: List[int], test_every: int = 8) -> List[int]:
    """The requested counts a scene allows: N must leave at least one held-out non-test view or test view."""
    non_test = num_images - len(range(0, num_images, test_every))
    return sorted({n for n in view_counts if 1 <= n <= non_test and n < num_images})


def _train_run(scene: Path, num_views: int, config: TripletsConfig, num_images: int, run_dir: Path,
               train_views: Optional[List[int]] = None, timestamp: Optional[str] = None):
    """Train plain 3DGS on N views (or exactly `train_views`) in-process; returns the trained pipeline."""
    from dualdiff3d_ns.method_configs import apply_overrides, build_trainer_config

    trainer_config = build_trainer_config("dualdiff3d-plain")
    trainer_config.pipeline.datamanager.dataparser = _dataparser(scene, num_views, config, num_images, train_views)
    trainer_config.pipeline.datamanager.data = scene
    trainer_config.output_dir = run_dir
    trainer_config.experiment_name = scene.name
    trainer_config.timestamp = timestamp or f"{num_views}views"
    trainer_config.max_num_iterations = config.iterations
    trainer_config.steps_per_save = config.iterations
    trainer_config.steps_per_eval_image = trainer_config.steps_per_eval_all_images = 10 ** 9
    trainer_config.optimizers["means"]["scheduler"].max_steps = config.iterations
    trainer_config.vis = "tensorboard"
    trainer_config.machine.seed = config.seed
    trainer_config.pipeline.model.rasterizer_backend = config.rasterizer_backend
    overrides = {k: yaml.safe_load(v) if isinstance(v, str) else v for k, v in config.model_overrides.items()}
    apply_overrides(trainer_config, overrides, source="TripletsConfig.model_overrides")
    trainer = trainer_config.setup(local_rank=0, world_size=1)
    trainer.setup()
    trainer.train()
    return trainer.pipeline


def _to_uint8(image: torch.Tensor) -> np.ndarray:
    return (image[..., :3].clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()


def _intrinsics(cameras) -> np.ndarray:
    return torch.cat([cameras.fx, cameras.fy, cameras.cx, cameras.cy], dim=-1).float().cpu().numpy()


def _indices(train_outputs) -> Dict[str, List[int]]:
    return {k: list(v) for k, v in train_outputs.sparse_split.items() if k in ("train", "val", "test")}


def split_indices(dataparser_config) -> Dict[str, List[int]]:
    """Image indices of the run's train / val / test splits (what `render_triplets` also returns)."""
    return _indices(dataparser_config.setup().get_dataparser_outputs("train"))


def render_triplets(pipeline, dataparser_config, only_views: Optional[List[int]] = None
                    ) -> Tuple[Dict[str, np.ndarray], Dict[str, List[int]]]:
    """Render every held-out view (test + val splits) of a trained run, or only the image indices `only_views`;
    pair each with its closest training view."""
    from nerfstudio.data.datasets.base_dataset import InputDataset

    from dualdiff3d_ns.data.sparse_split import val_is_held_out
    from dualdiff3d_ns.geometry import closest_training_views

    parser = dataparser_config.setup()
    train_out = parser.get_dataparser_outputs("train")
    indices = _indices(train_out)
    held = [("test", parser.get_dataparser_outputs("test"), indices["test"])]
    if val_is_held_out(indices):
        held.append(("val", parser.get_dataparser_outputs("val"), indices["val"]))
    # The run's datamanager may train at a reduced resolution (camera_res_scale_factor): render and compare there.
    scale = float(getattr(pipeline.datamanager.config, "camera_res_scale_factor", 1.0))
    train_set = InputDataset(train_out, scale_factor=scale)
    train_c2w = train_out.cameras.camera_to_worlds
    model = pipeline.model
    model.eval()
    arrays: Dict[str, list] = {k: [] for k in ARRAYS}
    device = model.device
    for _, outputs, view_ids in held:
        dataset = InputDataset(outputs, scale_factor=scale)
        cameras = dataset.cameras
        closest = closest_training_views(cameras.camera_to_worlds, train_c2w)
        for j in range(len(dataset)):
            if only_views is not None and view_ids[j] not in only_views:
                continue
            camera = cameras[j : j + 1].to(device)
            with torch.no_grad():
                rendered = model.get_outputs_for_camera(camera)["rgb"]
            ref = int(closest[j])
            arrays["rendered"].append(_to_uint8(rendered))
            arrays["target"].append(_to_uint8(dataset.get_image_float32(j)))
            arrays["reference"].append(_to_uint8(train_set.get_image_float32(ref)))
            arrays["camera_to_worlds"].append(cameras.camera_to_worlds[j].float().numpy())
            arrays["intrinsics"].append(_intrinsics(cameras[j : j + 1])[0])
            arrays["reference_camera_to_worlds"].append(train_c2w[ref].float().numpy())
            arrays["view_indices"].append(view_ids[j])
            arrays["reference_indices"].append(indices["train"][ref])
    if not arrays["rendered"]:
        raise TripletsError(f"render_triplets: none of the views {only_views} is held out of the run ({indices})")
    stacked = {k: np.stack(v) for k, v in arrays.items()}
    stacked["view_indices"] = stacked["view_indices"].astype(np.int64)
    stacked["reference_indices"] = stacked["reference_indices"].astype(np.int64)
    return stacked, indices


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)) / 255.0 ** 2
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def write_npz(path: Path, arrays: Dict[str, np.ndarray]) -> None:
    """Atomic compressed .npz write (a crash never leaves half a file that the manifest points at)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    tmp.replace(path)


def procedural_scenes(config: TripletsConfig) -> List[Path]:
    """The procedural scenes of `config` (written once; an existing one is reused)."""
    from dualdiff3d_ns.data.sample_scene import SampleSceneConfig, write_sample_scene

    width, height = config.procedural_size
    scenes = []
    for seed in range(config.procedural_scenes):
        folder = Path(config.out_dir) / "procedural" / f"procedural-{seed:03d}"
        if not (folder / "poses_bounds.npy").is_file():
            write_sample_scene(SampleSceneConfig(out_dir=folder, num_views=config.procedural_views, width=width,
                                                 height=height, seed=seed, force=True), progress=False)
        scenes.append(folder)
    return scenes


def make_triplets(config: TripletsConfig) -> Path:
    """Run every (scene, N) and write the .npz files and manifest.json; returns the manifest path."""
    out_dir = Path(config.out_dir)
    scenes = [Path(s) for s in config.scenes] + procedural_scenes(config)
    if not scenes:
        raise TripletsError("no scenes given (--scenes and/or --procedural-scenes)")
    for scene in scenes:
        if not scene.is_dir():
            raise TripletsError(f"{scene}: scene folder not found")
        scene_kind(scene)
    names = [s.name for s in scenes]
    if len(set(names)) != len(names):
        raise TripletsError(f"scene folder names must be unique (they name the triplets): {names}")
    eval_scenes = config.eval_scenes if config.eval_scenes is not None else (names[-1:] if len(names) > 1 else [])
    unknown = sorted(set(eval_scenes) - set(names))
    if unknown:
        raise TripletsError(f"eval_scenes {unknown} are not among the scenes {names}")
    out_dir.mkdir(parents=True, exist_ok=True)
    entries = []
    for scene in scenes:
        num_images = count_images(scene)
        counts = usable_view_counts(num_images, config.view_counts)
        if not counts:
            raise TripletsError(f"{scene}: {num_images} images allow none of the view counts {config.view_counts}")
        for n in counts:
            if config.leave_one_out:
                entries += _leave_one_out_runs(scene, n, config, num_images, out_dir)
                manifest = write_manifest(out_dir, entries, eval_scenes, config.iterations)
                continue
            dp_config = _dataparser(scene, n, config, num_images)
            arrays = _reusable_triplets(out_dir / triplets_file_name(scene.name, n), config.iterations)
            if arrays is not None:
                print(f"dualdiff3d-make-triplets: {scene.name}, {n} views: reusing {triplets_file_name(scene.name, n)}",
                      flush=True)
                indices = split_indices(dp_config)
            else:
                pipeline = _train_run(scene, n, config, num_images, out_dir / "runs")
                arrays, indices = render_triplets(pipeline, dp_config)
                arrays["iterations"] = np.asarray(config.iterations, dtype=np.int64)
                del pipeline
            splits = assign_splits(scene.name, arrays["view_indices"].tolist(), indices["test"], eval_scenes)
            entries.append(write_triplets_file(out_dir, scene.name, n, arrays, splits, indices["train"], scene))
            # After every run: an interrupted job leaves a usable manifest, and a rerun skips the finished runs.
            manifest = write_manifest(out_dir, entries, eval_scenes, config.iterations)
    return manifest


def _leave_one_out_runs(scene: Path, n: int, config: TripletsConfig, num_images: int, out_dir: Path) -> List[Dict]:
    """`TripletsConfig.leave_one_out` for one (scene, N): one run per training view; returns the manifest entries."""
    train = split_indices(_dataparser(scene, n, config, num_images))["train"]
    if len(train) < 2:
        raise TripletsError(f"{scene}: leave-one-out needs >= 2 training views, the {n}-view split has {train}")
    entries = []
    for view in train:
        rest = [i for i in train if i != view]
        name = triplets_file_name(scene.name, n, left_out=view)
        arrays = _reusable_triplets(out_dir / name, config.iterations)
        if arrays is not None:
            print(f"dualdiff3d-make-triplets: {scene.name}, {n} views without {view}: reusing {name}", flush=True)
        else:
            pipeline = _train_run(scene, len(rest), config, num_images, out_dir / "runs", train_views=rest,
                                  timestamp=f"{n}views-loo{view}")
            arrays, _ = render_triplets(pipeline, _dataparser(scene, len(rest), config, num_images, rest), [view])
            arrays["iterations"] = np.asarray(config.iterations, dtype=np.int64)
            del pipeline
        # Only training views of the N-view split are rendered and read: all are the scene's own training data.
        entries.append(write_triplets_file(out_dir, scene.name, n, arrays, ["train"] * len(arrays["rendered"]), rest,
                                           scene, left_out=view))
    return entries


def assign_splits(scene: str, view_indices: List[int], test_indices: List[int], eval_scenes: List[str]) -> List[str]:
    """'train' / 'eval' per triplet: whole eval scenes are held out; without any, a scene's test views are."""
    if not eval_scenes:  # one scene: its test views (every 8th image) are the evaluation triplets
        return ["eval" if v in test_indices else "train" for v in view_indices]
    return ["eval" if scene in eval_scenes else "train"] * len(view_indices)


def merge_triplets(sources: List[Path], out_dir: Path, eval_scenes: Optional[List[str]]) -> Path:
    """Merge finished triplet folders into `out_dir` (files copied, splits recomputed); returns the manifest path."""
    import shutil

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


def _reusable_triplets(path: Path, iterations: int) -> Optional[Dict[str, np.ndarray]]:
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
        "psnr_rendered": round(_psnr(arrays["rendered"], arrays["target"]), 3),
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


def main(argv: Optional[List[str]] = None) -> int:
    """Console script `dualdiff3d-make-triplets`."""
    import tyro

    config = tyro.cli(TripletsConfig, args=argv)
    try:
        path = merge_triplets(config.merge, config.out_dir, config.eval_scenes) if config.merge else make_triplets(config)
    except (ValueError, FileNotFoundError) as err:  # TripletsError, DataError / PresetError of dataparsers, overrides
        print(f"dualdiff3d-make-triplets: error: {err}", file=sys.stderr)
        return 2
    print(f"dualdiff3d-make-triplets: wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
