"""`dualdiff3d-make-triplets`: refiner training triplets from plain sparse-view 3DGS runs (paper §Implementation
Details). A job above both the refiner and the RRO loop: it trains our nerfstudio method in-process.

For each scene and each view count N (3, 6, 9, 24; fewer when the scene has fewer images), plain sparse-view 3DGS
(`dualdiff3d-plain`) is trained on N views; every view outside that run's training split is rendered, and stored
with its ground truth and its closest training view (position distance + viewing-direction angle,
`dualdiff3d_ns.geometry.closest_training_views`) as a triplet, in the format of `dualdiff3d_ns.refiner.train.triplets`.
With `--leave-one-out`, each training view is instead rendered by a run trained on the other training views (the
scene-adaptation data of the refiner). The manifest is rewritten after every run, so an interrupted job leaves
usable triplets; rerunning the same command reuses every finished run's file (made with the same iterations).
"""

from __future__ import annotations

import json
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
import tyro
import yaml
from nerfstudio.data.datasets.base_dataset import InputDataset
from nerfstudio.utils import writer

from dualdiff3d_ns.config_fields import RRO
from dualdiff3d_ns.data.blender_sparse_dataparser import BlenderSparseDataParserConfig
from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig
from dualdiff3d_ns.data.sample_scene import SampleSceneConfig, write_sample_scene
from dualdiff3d_ns.data.sparse_split import SparseSplitConfig, val_is_held_out
from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.geometry import closest_training_views
from dualdiff3d_ns.method_configs import apply_overrides, build_trainer_config
from dualdiff3d_ns.paper import TRIPLET_ITERATIONS, TRIPLET_VIEW_COUNTS
from dualdiff3d_ns.presets import preset_overrides
from dualdiff3d_ns.refiner.train.triplets import (
    ARRAYS,
    TripletsError,
    assign_splits,
    merge_triplets,
    reusable_triplets,
    triplets_file_name,
    write_manifest,
    write_triplets_file,
)


@dataclass
class TripletsConfig:
    """Make refiner training triplets from plain sparse-view 3DGS runs (`dualdiff3d-make-triplets`)."""

    scenes: List[Path] = field(default_factory=list)
    """Scene folders: LLFF (poses_bounds.npy + images/) or Blender/NeRF-synthetic (transforms_*.json)."""
    procedural_scenes: int = 0
    """Also generate this many procedural scenes (`dualdiff3d-sample`, seeds S..S+K-1, S = procedural_first_seed)
    into out_dir/procedural/."""
    procedural_first_seed: int = 0
    """Seed S of the first procedural scene (the README's sample scene is seed 0: start above it to keep it unseen)."""
    procedural_views: int = 24
    """Views (images) of each procedural scene."""
    procedural_size: List[int] = field(default_factory=lambda: [160, 120])
    """Width, height (px) of the procedural scenes' images."""
    out_dir: Path = Path("triplets")
    """Where the .npz files, manifest.json and the 3DGS runs (runs/) go."""
    view_counts: List[int] = field(default_factory=lambda: list(TRIPLET_VIEW_COUNTS))
    """Training-view counts N of the 3DGS runs (paper: 3, 6, 9, 24); counts above what a scene allows are dropped."""
    iterations: int = TRIPLET_ITERATIONS
    """3DGS iterations per run (paper: 30k)."""
    eval_scenes: Optional[List[str]] = None
    """Scene names (folder names) whose triplets are kept out of training; None = the last scene when there are
    several, else the scene's test views (every 8th image)."""
    downscale_factor: Optional[int] = None
    """LLFF: read images_{d}/ (None: images_8/ if present, else images/)."""
    rasterizer_backend: str = "auto"
    """`pipeline.model.rasterizer_backend`: auto (gsplat on CUDA), gsplat or torch."""
    model_preset: Optional[str] = None
    """Preset (a shipped name or a .yaml) whose overrides every run gets first, e.g. refiner-triplets (the refiner
    data's CPU recipe, docs/experiments/2026-12-15-taef2-loso.md); None: dualdiff3d-plain's defaults. Its method and
    RRO fields are ignored (runs are plain); this job's own fields (rasterizer_backend, iterations, the split) and
    model_overrides win over it."""
    model_overrides: Dict[str, str] = field(default_factory=dict)
    """Extra dotted TrainerConfig overrides of every run (after model_preset's), values in YAML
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
                train_views: Optional[List[int]] = None, val_views: Optional[List[int]] = None):
    # Every non-test, non-train view becomes a "val" view, so test + val = all held-out views of the run (a
    # leave-one-out run: its one left-out view only).
    split = SparseSplitConfig(num_train_views=num_views, num_val_views=max(1, num_images), train_views=train_views,
                              val_views=val_views)
    if scene_kind(scene) == "llff":
        return LLFFDataParserConfig(data=scene, downscale_factor=config.downscale_factor, split=split)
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
               train_views: Optional[List[int]] = None, timestamp: Optional[str] = None,
               val_views: Optional[List[int]] = None):
    """Train plain 3DGS on N views (or exactly `train_views`) in-process; returns the trained pipeline."""
    with _own_event_writers():
        trainer = _run_trainer(scene, num_views, config, num_images, run_dir, train_views, timestamp, val_views)
        trainer.train()
    return trainer.pipeline


@contextmanager
def _own_event_writers():
    """Every nerfstudio Trainer appends its event writers to one module-level list (`writer.EVENT_WRITERS`), made for
    one trainer per process. Runs made one after another in this process drop theirs when done, so a later run never
    writes into an earlier run's (or a deleted scratch) folder."""
    before = len(writer.EVENT_WRITERS)
    try:
        yield
    finally:
        for added in writer.EVENT_WRITERS[before:]:
            if getattr(added, "tb_writer", None) is not None:
                added.tb_writer.close()
        del writer.EVENT_WRITERS[before:]


def _run_timestamp(num_views: int, left_out: Optional[int] = None) -> str:
    return f"{num_views}views" if left_out is None else f"{num_views}views-loo{left_out}"


def load_run(entry: Dict, config: TripletsConfig, triplets_dir: Path, scratch_dir: Path):
    """The trained pipeline of one manifest entry's run (its checkpoint under `triplets_dir`/runs) and the
    dataparser config it was trained with; `config` must be the TripletsConfig the triplets were made with (the
    same model overrides). Nothing under `triplets_dir` is written: the loading trainer's folder is `scratch_dir`."""
    scene, n, left_out = Path(entry["scene_path"]), int(entry["num_train_views"]), entry.get("left_out_view")
    num_images = count_images(scene)
    train = list(entry["train_indices"]) if left_out is not None else None
    val = [int(left_out)] if left_out is not None else None
    views = len(train) if train is not None else n
    models = Path(triplets_dir) / "runs" / scene.name / "dualdiff3d-plain" / _run_timestamp(n, left_out) / "nerfstudio_models"
    if not any(models.glob("step-*.ckpt")):
        raise TripletsError(f"{models}: no checkpoint of the run that made {entry['file']}")
    with _own_event_writers():
        trainer = _run_trainer(scene, views, config, num_images, Path(scratch_dir), train, _run_timestamp(n, left_out),
                               val, load_dir=models)
    return trainer.pipeline, _dataparser(scene, views, config, num_images, train, val)


def plain_overrides(overrides: Dict[str, Any]) -> Dict[str, Any]:
    """A preset's overrides without its RRO loop's fields: the runs are plain 3DGS, which has no loop (so a
    DualDiff3D preset such as sample-scene gives its model and schedule, e.g. the embedded refiner's triplets)."""
    return {k: v for k, v in overrides.items() if k != RRO and not k.startswith(RRO + ".")}


def _run_trainer(scene: Path, num_views: int, config: TripletsConfig, num_images: int, run_dir: Path,
                 train_views: Optional[List[int]] = None, timestamp: Optional[str] = None,
                 val_views: Optional[List[int]] = None, load_dir: Optional[Path] = None):
    """The set-up nerfstudio trainer of one plain 3DGS run (from `load_dir`'s newest checkpoint if given)."""
    trainer_config = run_config(scene, num_views, config, num_images, run_dir, train_views, timestamp, val_views)
    trainer_config.load_dir = load_dir
    trainer = trainer_config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def run_config(scene: Path, num_views: int, config: TripletsConfig, num_images: int, run_dir: Path,
               train_views: Optional[List[int]] = None, timestamp: Optional[str] = None,
               val_views: Optional[List[int]] = None):
    """The TrainerConfig of one plain 3DGS run: dualdiff3d-plain, then model_preset, then this job's fields."""
    trainer_config = build_trainer_config("dualdiff3d-plain")
    if config.model_preset is not None:  # first: this job's own fields below (iterations, backend, ...) win over it
        apply_overrides(trainer_config, plain_overrides(preset_overrides(config.model_preset)),
                        source=str(config.model_preset))
    trainer_config.pipeline.datamanager.dataparser = _dataparser(scene, num_views, config, num_images, train_views,
                                                                 val_views)
    trainer_config.pipeline.datamanager.data = scene
    trainer_config.output_dir = run_dir
    trainer_config.experiment_name = scene.name
    trainer_config.timestamp = timestamp or _run_timestamp(num_views)
    trainer_config.max_num_iterations = config.iterations
    trainer_config.steps_per_save = config.iterations
    trainer_config.steps_per_eval_image = trainer_config.steps_per_eval_all_images = 10 ** 9
    trainer_config.optimizers["means"]["scheduler"].max_steps = config.iterations
    trainer_config.vis = "tensorboard"
    trainer_config.machine.seed = config.seed
    trainer_config.pipeline.model.rasterizer_backend = config.rasterizer_backend
    overrides = {k: yaml.safe_load(v) if isinstance(v, str) else v for k, v in config.model_overrides.items()}
    apply_overrides(trainer_config, overrides, source="TripletsConfig.model_overrides")
    return trainer_config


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


def procedural_scenes(config: TripletsConfig) -> List[Path]:
    """The procedural scenes of `config` (written once; an existing one is reused)."""
    width, height = config.procedural_size
    scenes = []
    for seed in range(config.procedural_first_seed, config.procedural_first_seed + config.procedural_scenes):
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
            arrays = reusable_triplets(out_dir / triplets_file_name(scene.name, n), config.iterations)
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
        arrays = reusable_triplets(out_dir / name, config.iterations)
        if arrays is not None:
            print(f"dualdiff3d-make-triplets: {scene.name}, {n} views without {view}: reusing {name}", flush=True)
        else:
            pipeline = _train_run(scene, len(rest), config, num_images, out_dir / "runs", train_views=rest,
                                  timestamp=_run_timestamp(n, view), val_views=[view])
            arrays, _ = render_triplets(pipeline, _dataparser(scene, len(rest), config, num_images, rest, [view]),
                                        [view])
            arrays["iterations"] = np.asarray(config.iterations, dtype=np.int64)
            del pipeline
        # Only training views of the N-view split are rendered and read: all are the scene's own training data.
        entries.append(write_triplets_file(out_dir, scene.name, n, arrays, ["train"] * len(arrays["rendered"]), rest,
                                           scene, left_out=view))
    return entries


def main(argv: Optional[List[str]] = None) -> int:
    """Console script `dualdiff3d-make-triplets`."""
    config = tyro.cli(TripletsConfig, args=argv)
    try:
        path = merge_triplets(config.merge, config.out_dir, config.eval_scenes) if config.merge else make_triplets(config)
    except DualDiff3DError as err:
        return report_error(err, "dualdiff3d-make-triplets")
    print(f"dualdiff3d-make-triplets: wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
