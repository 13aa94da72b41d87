"""Sparse-view benchmark harness (paper §Experiments, LLFF): plain 3DGS vs Difix-mode vs DualDiff3D with 3/6/9 views.

For every scene × number of training views × method × seed it trains through the real CLI (``ns-train METHOD`` or
``dualdiff3d-train PRESET``, run as ``python -m`` of their modules, so a GPU run takes gsplat's code path), with the
same sparse split, seed and schedule for every method, evaluates the test views with ``ns-eval`` (PSNR, SSIM,
LPIPS-alex: nerfstudio's own metric code) and appends one JSON line per run to ``--out``. ``dualdiff3d-report``
(``report.py`` beside this file) turns the lines into ``docs/results.md``.

    # every LLFF scene under ../shared/data/llff, 3/6/9 views, the three methods, seed 0, the paper's 60k schedule
    dualdiff3d-sparse-view --out bench/sparse_view.jsonl
    # GPU machine (10-minute commands): stop training cleanly after 7 minutes, bring everything back in one tar
    python3 -m dualdiff3d_ns.jobs.benchmarks.sparse_view --data-root .whl/data/llff --views 3 --deadline-minutes 7 \
        --out bench/sparse_view.jsonl --bundle $OUT/sparse_view.tar
    dualdiff3d-sparse-view --ablation --out bench/ablation.jsonl   # the paper's 3-view PSF x CDW ablation

Resumable: a run whose line is already in ``--out`` (same settings) is skipped; a training that was interrupted
(``--deadline-minutes``) continues from its last checkpoint (``--load-dir``), a finished training that was not
evaluated yet is only evaluated. Per run it also saves, next to ``--out``, a small PNG of one test view (and the
ground truth, and for RRO methods the CDW mask M and the refined image of one pseudo-view, read from the run's
tensorboard events), and records wall time, nerfstudio's train time, the time inside refinement rounds
(``rro_summary.json``), peak GPU memory (the trainer's "GPU Memory (MB)" scalar), the git commit and the card.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import hashlib
import io
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import tarfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from dualdiff3d_ns import checkpoints
from dualdiff3d_ns.data.sparse_split import SparseSplitConfig, sparse_split_indices
from dualdiff3d_ns.errors import DualDiff3DError, report_error
from dualdiff3d_ns.config_fields import get_field, has_field
from dualdiff3d_ns.paper import PLAIN_ITERATIONS, REFINE_EVERY, TOTAL_ITERATIONS, VALIDATE_EVERY
from dualdiff3d_ns.presets import PRESET_DIR, find_preset, preset_overrides
from dualdiff3d_ns.jobs.run_files import RunFilesError, latest_pseudo_view, pseudo_view_images, test_view_pair

from .report import summary_table
from .schema import (
    ABLATION,
    ABLATION_VIEWS,
    BASE_OF,
    INIT,
    INIT_LABEL,
    INIT_VARIANTS,
    IMAGE_KEYS,
    TRIANGULATION,
    init_variant,
    MAIN_METHODS,
    METHODS,
    METRIC_FIELDS,
    PAPER_VIEWS,
    RRO,
    SCHEMA_VERSION,
    TEACHER,
    teacher_method,
    teacher_row,
    BenchmarkError,
    BenchmarkMethod,
    append_record,
    read_records,
)

CODE_ROOT = Path(__file__).resolve().parents[3]
"""The folder holding the ``dualdiff3d_ns`` package: the git checkout when the code runs from one (editable install,
PYTHONPATH), site-packages after a plain install. The recorded commit is this folder's, when it is a checkout."""
DEFAULT_DATA_ROOT = Path("..") / "shared" / "data" / "llff"
"""LLFF scenes used when --data-root is not given and this folder exists (relative to the working directory: the
checkout's root in the documented commands)."""
DEFAULT_RUNS_DIR = Path("outputs") / "sparse_view"
"""nerfstudio output dir of the runs, relative to the working directory (as ns-train's ``outputs/``)."""

DATAPARSER = "pipeline.datamanager.dataparser"
DATAPARSER_COMMAND = "llff-data"
"""The dataparser subcommand every run is given (the benchmark is LLFF); its fields follow it on the command line."""


# -------------------------------------------------------------------------------------------------------------- methods
def resolve_method(name: str) -> BenchmarkMethod:
    """The benchmark method called `name`: an entry of METHODS, else a preset, else a registered nerfstudio method."""
    if name in METHODS:
        return METHODS[name]
    teacher = teacher_method(name)
    if teacher is not None:
        return teacher
    found = init_variant(name)
    if found is not None:  # <method>-init-<variant>: the same method from another initialisation
        inner_name, variant = found
        inner = resolve_method(inner_name)
        return BenchmarkMethod(inner.base, f"{inner.label}{INIT_LABEL}{variant}", {**inner.overrides, **INIT_VARIANTS[variant]})
    if find_preset(name) is not None:
        return BenchmarkMethod(name, name)
    return BenchmarkMethod(name, name)  # a registered method (splatfacto, ...): checked when its config is built


def base_config(method: BenchmarkMethod) -> Any:
    """A fresh TrainerConfig of the method's base as the harness launches it (with the llff-data dataparser)."""
    from dualdiff3d_ns import method_configs
    from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig

    preset = find_preset(method.base) if method.base not in ("dualdiff3d", "dualdiff3d-plain") else None
    if method.base in ("dualdiff3d", "dualdiff3d-plain"):
        config = method_configs.build_trainer_config(method.base)
    elif preset is not None:
        config = method_configs.load_preset(preset)
    else:
        from nerfstudio.configs.method_configs import all_methods

        if method.base not in all_methods:
            raise BenchmarkError(
                f"method {method.base!r}: not a benchmark method ({', '.join(METHODS)}), not a preset of "
                f"{PRESET_DIR} and not a registered nerfstudio method"
            )
        config = copy.deepcopy(all_methods[method.base])
    if not isinstance(config.pipeline.datamanager.dataparser, LLFFDataParserConfig):
        # The llff-data subcommand on the command line replaces another default dataparser (e.g. splatfacto's).
        config.pipeline.datamanager.dataparser = LLFFDataParserConfig()
    return config


def launcher(method: BenchmarkMethod) -> List[str]:
    """The console script (and its first argument) that trains the method."""
    preset = find_preset(method.base) if method.base not in ("dualdiff3d", "dualdiff3d-plain") else None
    if preset is not None:
        return [*tool("dualdiff3d-train"), str(preset)]
    return [*tool("ns-train"), method.base]


CLI_MODULES = {"ns-train": "nerfstudio.scripts.train", "ns-eval": "nerfstudio.scripts.eval",
               "dualdiff3d-train": "dualdiff3d_ns.train"}
"""The console scripts the harness drives and the modules they run (their ``__main__`` is the script's entry point)."""


def tool(name: str) -> List[str]:
    """The command of a console script, as ``python -m`` of its module with this interpreter: the same code as the
    script, found without PATH (the GPU machine's --target install, an install older than a script)."""
    return [sys.executable, "-m", CLI_MODULES[name]]


# ----------------------------------------------------------------------------------------------- dotted config fields
# get_field / has_field: dualdiff3d_ns.config_fields (one walker for presets, make-triplets overrides and the harness).


def flag_tokens(overrides: Mapping[str, Any]) -> Tuple[List[str], List[str]]:
    """ns-train flags of dotted overrides: (trainer flags, flags of the dataparser subcommand)."""
    top: List[str] = []
    dataparser: List[str] = []
    for dotted, value in overrides.items():
        if dotted.startswith(DATAPARSER + "."):
            target, name = dataparser, dotted[len(DATAPARSER) + 1 :]
        else:
            target, name = top, dotted
        values = value if isinstance(value, (list, tuple)) else [value]
        # nerfstudio's CLI (FlagConversionOff) takes booleans and None as values: --x True, --y None.
        target += [f"--{name}", *(str(v) for v in values)]
    return top, dataparser


# --------------------------------------------------------------------------------------------------------- schedule
# The paper's schedule: dualdiff3d_ns.paper (TOTAL_ITERATIONS, REFINE_EVERY, VALIDATE_EVERY).


@dataclass(frozen=True)
class Schedule:
    """Training length shared by every method (paper §Implementation Details: 30k plain iterations, then 30k with a
    refinement round every 2k and validation every 500). A shorter run keeps the paper's shape: half plain, the
    same number of rounds (15) and of validations per round (4)."""

    iterations: int = TOTAL_ITERATIONS
    """Total training iterations of every method (paper: 60k)."""
    plain_iterations: Optional[int] = None
    """Iterations before the first refinement round; also where the position learning rate has decayed and
    densification has stopped at the latest. None: iterations / 2 (paper: 30k)."""
    refine_every: Optional[int] = None
    """Iterations between refinement rounds. None: the RRO phase split into the paper's 15 rounds (60k: 2k)."""
    validate_every: Optional[int] = None
    """Iterations between rollback validations. None: a quarter of refine_every (paper: 500 = 2k / 4)."""

    def resolved(self) -> Dict[str, int]:
        n = self.iterations
        if n < 1:
            raise BenchmarkError(f"--iters must be >= 1, got {n}")
        plain = self.plain_iterations if self.plain_iterations is not None else n // 2
        # Rounded up, so the rounds fit: (n - plain) / every rounds, the paper's 15 when not given.
        paper_rounds = (TOTAL_ITERATIONS - PLAIN_ITERATIONS) // REFINE_EVERY
        every = self.refine_every if self.refine_every is not None else max(1, math.ceil((n - plain) / paper_rounds))
        per_round = REFINE_EVERY // VALIDATE_EVERY
        validate = self.validate_every if self.validate_every is not None else max(1, every // per_round)
        if not 0 <= plain <= n or every < 1 or validate < 1:
            raise BenchmarkError(
                f"schedule: need 0 <= plain iterations ({plain}) <= iterations ({n}), refine-every ({every}) >= 1 and "
                f"validate-every ({validate}) >= 1"
            )
        rounds = 0 if plain >= n else (n - plain + every - 1) // every
        return {"iterations": n, "plain_iterations": plain, "refine_every": every, "validate_every": validate,
                "rounds": rounds}

    def overrides(self, config: Any) -> Dict[str, Any]:
        """The fields of `config` (a TrainerConfig) this schedule sets; RRO fields only where the method has RRO."""
        s = self.resolved()
        out: Dict[str, Any] = {
            "max_num_iterations": s["iterations"],
            # ns-eval evaluates the test views afterwards; nerfstudio's periodic full eval (of the val views) would
            # only add the same cost to every method.
            "steps_per_eval_all_images": 0,
        }
        for group in ("means", "camera_opt"):
            if get_field(config, f"optimizers.{group}.scheduler", None) is not None:
                out[f"optimizers.{group}.scheduler.max_steps"] = s["plain_iterations"]
        stop_split = get_field(config, "pipeline.model.stop_split_at", None)
        if stop_split is not None:
            out["pipeline.model.stop_split_at"] = min(int(stop_split), s["plain_iterations"])
        if has_field(config, RRO):
            out[f"{RRO}.refine_start"] = s["plain_iterations"]
            out[f"{RRO}.refine_every"] = s["refine_every"]
            out[f"{RRO}.validate_every"] = s["validate_every"]
            out[f"{RRO}.refine_stop"] = None  # the trainer's last iteration
        return out


# ----------------------------------------------------------------------------------------------------------- scales
CPU_MODEL = preset_overrides("cpu-benchmark")
"""3DGS settings of the CPU scale: the cpu-benchmark preset (dualdiff3d_ns/configs/cpu-benchmark.yaml, the refiner
triplets' recipe with densification stopped earlier)."""


@dataclass(frozen=True)
class Scale:
    """Defaults of one benchmark size; an explicit command-line flag always wins over them."""

    description: str
    scene_names: Optional[Tuple[str, ...]] = None
    """Scenes of --data-root to run (None: every LLFF scene there)."""
    views: Tuple[int, ...] = PAPER_VIEWS
    methods: Tuple[str, ...] = MAIN_METHODS
    seeds_of: Mapping[str, Tuple[int, ...]] = field(default_factory=dict)
    """Per-method seeds (the others: seed 0)."""
    iterations: int = TOTAL_ITERATIONS
    downscale_factor: Optional[int] = None
    common: Mapping[str, Any] = field(default_factory=dict)
    """--set fields of the scale (a --set of the same field wins)."""
    jobs: int = 1


CPU_TABLE = ("dualdiff3d-plain", "dualdiff3d-difix", "dualdiff3d", "dualdiff3d-trainval", "dropgaussian",
             "dropgaussian-dualdiff3d")
"""Rows of the CPU benchmark (issue 12): plain, Difix-mode, DualDiff3D validated on held-out and on training views,
DropGaussian and DualDiff3D on DropGaussian."""
CPU_ITERATIONS = 600
"""The CPU table's run length: the whole table (16 runs, two at a time) must fit 60 min on a 2-core machine. At 1,000
iterations it took 65 min (2026-12-17, ac86f09), and the same runs went up to 1.7x slower on another day of this VM."""
SCALES: Dict[str, Scale] = {
    "paper": Scale("the paper's: every scene, 3/6/9 views, 60k iterations, images_8 (504x378), the CUDA rasterizer"),
    "cpu": Scale(
        "a 2-core CPU: fern and flower, 3 views, 600 iterations (the paper's shape: half plain, 15 rounds, 4 "
        "validations a round), images_8 read at a quarter (126x94), the torch rasterizer, two runs at once",
        scene_names=("fern", "flower"),
        views=(3,),
        methods=CPU_TABLE,
        seeds_of={"dualdiff3d-plain": (0, 1), "dualdiff3d": (0, 1)},
        iterations=CPU_ITERATIONS,
        downscale_factor=32,
        # DropGaussian's ramp r_t = 0.2 t / T over the whole run (its presets carry the paper's T = 10k).
        common={**CPU_MODEL, "pipeline.model.drop_rate_ramp": CPU_ITERATIONS},
        jobs=2,
    ),
}
"""Named benchmark sizes (--scale)."""


# ----------------------------------------------------------------------------------------------------------- scenes
def is_llff_scene(path: Path) -> bool:
    return (path / "poses_bounds.npy").is_file()


def find_scenes(
    data_root: Optional[Path], extra: Sequence[Path] = (), names: Optional[Sequence[str]] = None
) -> List[Path]:
    """Every LLFF scene (a folder with poses_bounds.npy) under `data_root` (or the root itself), plus `extra`;
    `names` keeps only scenes of those folder names."""
    scenes: List[Path] = []
    if data_root is not None:
        if not data_root.is_dir():
            raise BenchmarkError(f"--data-root {data_root}: not a directory")
        found = [data_root] if is_llff_scene(data_root) else sorted(p for p in data_root.iterdir() if is_llff_scene(p))
        scenes += found
    for path in extra:
        if not is_llff_scene(path):
            raise BenchmarkError(f"--scene {path}: not an LLFF scene (no poses_bounds.npy)")
        scenes.append(path)
    unique: Dict[str, Path] = {}
    for scene in scenes:
        if scene.name in unique and unique[scene.name].resolve() != scene.resolve():
            raise BenchmarkError(f"two scenes are named {scene.name!r}: {unique[scene.name]} and {scene}")
        unique[scene.name] = scene
    if names:
        missing = sorted(set(names) - set(unique))
        if missing:
            raise BenchmarkError(f"--scene-names {missing}: not among the scenes found ({sorted(unique)})")
        unique = {n: p for n, p in unique.items() if n in names}
    if not unique:
        raise BenchmarkError(f"no LLFF scene (folder with poses_bounds.npy) under {data_root} and no --scene given")
    return list(unique.values())


# ------------------------------------------------------------------------------------------------------ environment
def _git(repo: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=60)


def git_commit(repo: Path = CODE_ROOT) -> Tuple[str, Optional[bool]]:
    """(commit hash, working tree has uncommitted changes to tracked files) or ("unknown", None) outside a checkout."""
    try:
        top = _git(repo, "rev-parse", "--show-toplevel")
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() != repo.resolve():
            return "unknown", None
        head, dirty = _git(repo, "rev-parse", "HEAD"), _git(repo, "status", "--porcelain", "--untracked-files=no")
        if head.returncode != 0:
            return "unknown", None
        return head.stdout.strip(), bool(dirty.stdout.strip()) if dirty.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return "unknown", None


def card_name() -> str:
    try:
        import torch

        return torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    except Exception:  # noqa: BLE001 - the card name is informative only; a broken driver must not stop the runs
        return "unknown"


def child_env(jobs: int = 1) -> Dict[str, str]:
    env = os.environ.copy()
    if jobs > 1:
        # Runs side by side must not each start a thread per core (on 2 cores that slows both several times over).
        env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // jobs)))
    env.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")  # torch >= 2.6 refuses nerfstudio checkpoints otherwise
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


# ------------------------------------------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class Run:
    """One cell of the matrix."""

    scene: Path
    views: int
    method: str
    seed: int

    @property
    def scene_name(self) -> str:
        return self.scene.name

    @property
    def run_id(self) -> str:
        return f"{self.scene_name}-{self.views}v-{self.method}-s{self.seed}"


@dataclass
class Settings:
    """What every run of one harness invocation shares."""

    out: Path
    """JSON-lines results file; images go to <out dir>/<out stem>-images/."""
    runs_dir: Path = DEFAULT_RUNS_DIR
    """nerfstudio output dir of the runs (checkpoints, tensorboard events, ns-eval output)."""
    schedule: Schedule = field(default_factory=Schedule)
    common: Dict[str, Any] = field(default_factory=dict)
    """--set overrides, applied to every method that has the field."""
    refiner_weights: Optional[str] = None
    """rro.refiner_weights of every RRO method."""
    downscale_factor: Optional[int] = None
    """LLFF images_N of every run; None: the dataparser's default (8: the 504x378 the papers report on)."""
    grid_view: int = 0
    """Which test view (position in the test split) is saved as a PNG for the report's grid."""
    image_width: int = 256
    """Width of the saved PNGs (px); keeps the images of a whole matrix small enough to bring back."""
    deadline: Optional[float] = None
    """time.time() after which no training starts or continues (interrupted runs resume next time)."""
    git_commit: Optional[str] = None
    """Recorded commit; None: git rev-parse HEAD of the checkout the code runs from ("unknown" outside one)."""
    dry_run: bool = False
    scale: str = "paper"
    """--scale name, recorded in every line (the report keeps scales apart)."""
    jobs: int = 1
    """Runs trained at once (separate processes; each gets OMP_NUM_THREADS = cores / jobs unless it is set)."""

    @property
    def images_dir(self) -> Path:
        return self.out.parent / f"{self.out.stem}-images"

    @property
    def logs_dir(self) -> Path:
        return self.runs_dir / "logs"


@dataclass
class PlannedRun:
    """A run with everything its command line needs."""

    run: Run
    method: BenchmarkMethod
    overrides: Dict[str, Any]
    """Every dotted field the harness sets (method, schedule, views, seed, --set), in the order applied."""
    config_hash: str
    method_name: str = ""
    """The registered nerfstudio method the run trains as (ns-eval looks its datamanager up by this name): a preset's
    or a benchmark method's base, e.g. dualdiff3d for the Difix-mode row."""

    @property
    def iterations(self) -> int:
        """Training iterations of this run (the schedule's; a teacher run trains TEACHER_ITERATIONS_FACTOR times longer)."""
        return int(self.overrides["max_num_iterations"])

    @property
    def stamp(self) -> str:
        return f"{self.run.views}v-s{self.run.seed}-{self.config_hash}"


def teacher_split(run: Run) -> Dict[str, Any]:
    """The teacher run's split fields: every non-test image trains, the world frame is the student's (its `views`
    spaced training views), so the two share one frame."""
    num_images = int(np.load(run.scene / "poses_bounds.npy").shape[0])
    student = sparse_split_indices(num_images, SparseSplitConfig(num_train_views=run.views))
    non_test = num_images - len(student["test"])
    return {f"{DATAPARSER}.split.num_train_views": non_test, f"{DATAPARSER}.split.world_views": student["train"]}


TEACHER_ITERATIONS_FACTOR = 3
"""A teacher run trains this many times the schedule's iterations: its renders must be a clearly better source than
the student's own. At the CPU scale's 600 iterations a 17-view fern teacher reached
18.3 dB but LPIPS 0.53, blurrier than the 3-view student (0.35)."""


TEACHER_GRAD_FACTOR = 2.5
"""A teacher densifies twice as long as the student with a gradient threshold this many times higher: more Gaussians
for its many views without runaway growth (densifying a 17-view fern teacher to step 600 of the CPU scale at the
default threshold grew it past 1.5 s a step; with the student's window it stayed blurrier than the 3-view student,
LPIPS 0.409 vs 0.348 on fern's test views)."""


def teacher_schedule(config: Any, schedule: Schedule, overrides: Mapping[str, Any]) -> Dict[str, Any]:
    """The teacher run's schedule fields: TEACHER_ITERATIONS_FACTOR times the student's iterations with the position
    learning rate decaying over all of them, densification twice as long at TEACHER_GRAD_FACTOR times the gradient
    threshold (`overrides`: the run's fields so far)."""
    n = TEACHER_ITERATIONS_FACTOR * schedule.resolved()["iterations"]
    out: Dict[str, Any] = {"max_num_iterations": n}
    for group in ("means", "camera_opt"):
        if get_field(config, f"optimizers.{group}.scheduler", None) is not None:
            out[f"optimizers.{group}.scheduler.max_steps"] = n
    split = overrides.get("pipeline.model.stop_split_at", get_field(config, "pipeline.model.stop_split_at", None))
    if split is not None:
        out["pipeline.model.stop_split_at"] = min(2 * int(split), n)
        out["pipeline.model.densify_grad_thresh"] = TEACHER_GRAD_FACTOR * float(
            overrides.get("pipeline.model.densify_grad_thresh", get_field(config, "pipeline.model.densify_grad_thresh")))
    return out


def teacher_spec_path(run: Run, teacher: "PlannedRun", settings: Settings) -> Path:
    """Where the teacher spec of a teacher-fed run is written (its quality log beside it); named by the teacher's
    config hash too, so that another teacher makes another row."""
    return (settings.runs_dir / "teacher_specs" / f"{run.run_id}-{teacher.config_hash}.json").resolve()


def plan_run(run: Run, settings: Settings, config_cache: Dict[str, Any]) -> PlannedRun:
    method = resolve_method(run.method)
    if run.method not in config_cache:
        config_cache[run.method] = base_config(method)
    config = config_cache[run.method]
    has_rro = has_field(config, RRO)
    overrides: Dict[str, Any] = dict(method.overrides)
    overrides.update(settings.schedule.overrides(config))
    overrides[f"{DATAPARSER}.split.num_train_views"] = run.views
    if run.method == TEACHER:
        overrides.update(teacher_split(run))
    if teacher_row(run.method) is not None:
        teacher = plan_run(Run(run.scene, run.views, TEACHER, run.seed), settings, config_cache)
        overrides[f"{RRO}.refiner_weights"] = str(teacher_spec_path(run, teacher, settings))
    overrides["machine.seed"] = run.seed
    if has_rro:
        overrides[f"{RRO}.seed"] = run.seed
        if settings.refiner_weights is not None and teacher_row(run.method) is None:
            overrides[f"{RRO}.refiner_weights"] = settings.refiner_weights
    if settings.downscale_factor is not None:
        overrides[f"{DATAPARSER}.downscale_factor"] = settings.downscale_factor
    for dotted, value in settings.common.items():
        if has_field(config, dotted):
            overrides[dotted] = value
    if run.method == TEACHER:  # after --set: the teacher's own length and densification window win
        overrides.update(teacher_schedule(config, settings.schedule, overrides))
    for dotted in overrides:
        if not has_field(config, dotted):
            hint = " (this build's dualdiff3d has no RRO loop)" if dotted.startswith(RRO + ".") else ""
            raise BenchmarkError(f"method {run.method!r} ({method.base}): no field {dotted!r}{hint}")
    identity: Dict[str, Any] = {"base": Path(method.base).name, "scene": run.scene_name, "overrides": overrides}
    # A default that decides what a run is belongs to its identity too: the initialisation (random until issue 22,
    # so random runs keep their earlier ids and a run of the triangulated default is never taken for one of them).
    init = overrides.get(INIT, get_field(config, INIT, None))
    if init not in (None, "random"):
        how = f"{TRIANGULATION}.method"
        identity["init"] = [init, overrides.get(how, get_field(config, how, None))]
    digest = hashlib.sha1(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:8]
    return PlannedRun(run, method, overrides, digest, method_name=config.method_name)


def teacher_runs(planned: Sequence[PlannedRun], settings: Settings, configs: Dict[str, Any]) -> Dict[str, PlannedRun]:
    """The teacher run of every teacher-fed row, by the row's run_id (same scene, views, seed and settings)."""
    out = {}
    for p in planned:
        if teacher_row(p.run.method) is not None:
            out[p.run.run_id] = plan_run(Run(p.run.scene, p.run.views, TEACHER, p.run.seed), settings, configs)
    return out


def write_teacher_spec(planned: PlannedRun, teacher: PlannedRun, settings: Settings) -> Path:
    """The spec file a teacher-fed run's rro.refiner_weights names; a fresh training starts a fresh quality log."""
    from .teacher import TeacherSpec

    row = teacher_row(planned.run.method)
    path = Path(planned.overrides[f"{RRO}.refiner_weights"])
    quality = path.with_suffix(".quality.jsonl")
    if training_state(run_dir_of(planned, settings), planned.iterations - 1)[0] == "fresh":
        quality.unlink(missing_ok=True)
    spec = TeacherSpec(teacher_config=(run_dir_of(teacher, settings) / "config.yml").resolve(),
                       corruption=row.corruption, strength=row.strength, refiner_weights=settings.refiner_weights,
                       quality_log=quality)
    return spec.save(path)


def teacher_candidates(run_dir: Path, quality_log: Path) -> List[Dict[str, Any]]:
    """Every candidate view of a teacher-fed run: the loop's decision (rro_log.jsonl) joined by camera position with
    the teacher's score of it (PSNR of I_refine and of I_low against the teacher's render)."""
    from .teacher import read_quality

    scores: Dict[Tuple[float, ...], Dict[str, Any]] = {}
    for line in read_quality(quality_log):
        scores[tuple(line["position"])] = line  # a round repeated after a resume: its latest score
    out = []
    log = run_dir / "rro_log.jsonl"
    events = [json.loads(x) for x in log.read_text().splitlines() if x.strip()] if log.is_file() else []
    for e in events:
        if e.get("event") != "decision":
            continue
        score = scores.get(tuple(e.get("position", ())), {})
        out.append({"round": e["round"], "view": e["view"], "accepted": bool(e["accepted"]),
                    "mean_confidence": e["mean_confidence"], "kept_fraction": e["kept_fraction"],
                    "detail_ratio": e.get("detail_ratio"), "reprojection_ratio": e.get("reprojection_ratio"),
                    "refined_psnr": score.get("refined_psnr"), "low_psnr": score.get("low_psnr")})
    return out


def check_common_overrides(common: Mapping[str, Any], configs: Mapping[str, Any]) -> None:
    """A --set field must exist in at least one method (a typo would otherwise silently do nothing)."""
    for dotted in common:
        if not any(has_field(c, dotted) for c in configs.values()):
            raise BenchmarkError(f"--set {dotted}: no method of this matrix has that field ({', '.join(configs)})")


def run_dir_of(planned: PlannedRun, settings: Settings) -> Path:
    # ns-train writes to output_dir / experiment_name / method_name / timestamp.
    # The method folder is the registered method (the stamp's config hash keeps presets of one method apart).
    return settings.runs_dir / planned.run.scene_name / (planned.method_name or planned.run.method) / planned.stamp


def train_command(planned: PlannedRun, settings: Settings, resume_from: Optional[int] = None) -> List[str]:
    """The ns-train / dualdiff3d-train command of a run; resume_from: continue after that checkpoint step."""
    run = planned.run
    overrides = dict(planned.overrides)
    extra: List[str] = []
    if resume_from is not None:
        # nerfstudio trains max_num_iterations MORE steps after the loaded one: ask for what is left.
        overrides["max_num_iterations"] = planned.iterations - (resume_from + 1)
        extra = ["--load_dir", str(run_dir_of(planned, settings) / "nerfstudio_models")]
    top, dataparser = flag_tokens(overrides)
    return [
        *launcher(planned.method),
        "--data", str(run.scene),
        "--output_dir", str(settings.runs_dir),
        "--experiment_name", run.scene_name,
        "--method_name", planned.method_name or run.method,
        "--timestamp", planned.stamp,
        "--vis", "tensorboard",
        *top, *extra,
        DATAPARSER_COMMAND, *dataparser,
    ]


def checkpoint_steps(run_dir: Path) -> List[int]:
    """The steps checkpointed in a run folder (the trainer's rule for nerfstudio's step-N.ckpt names)."""
    return checkpoints.checkpoint_steps(run_dir / "nerfstudio_models")


def _loadable(ckpt: Path) -> bool:
    """A checkpoint written completely (nerfstudio's own Trainer, e.g. splatfacto's rows, writes in place: a command
    killed mid-save leaves a truncated file; ours write atomically)."""
    try:
        checkpoints.read_checkpoint(ckpt)
        return True
    except checkpoints.CheckpointError:
        return False


SEGMENTS_FILE = "benchmark_segments.json"
"""Per run dir: the ns-train processes that trained it (seconds, start step, interrupted)."""


def _segments(run_dir: Path) -> List[Dict[str, Any]]:
    path = run_dir / SEGMENTS_FILE
    return json.loads(path.read_text()) if path.exists() else []


def _run_process(cmd: List[str], log_path: Path, deadline: Optional[float], jobs: int = 1) -> Tuple[int, float, bool]:
    """Run a command into a log file; at the deadline interrupt it (SIGINT, then SIGTERM, then SIGKILL).
    Returns (exit code, seconds, interrupted)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    interrupted = False
    with open(log_path, "a", encoding="utf-8") as log:
        log.write(f"\n$ {' '.join(cmd)}\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=child_env(jobs))
        try:
            while True:
                timeout = None if deadline is None else max(0.0, deadline - time.time())
                try:
                    proc.wait(timeout=timeout)
                    break
                except subprocess.TimeoutExpired:
                    interrupted = True
                    for sig, grace in ((signal.SIGINT, 90), (signal.SIGTERM, 30), (signal.SIGKILL, 30)):
                        proc.send_signal(sig)
                        try:
                            proc.wait(timeout=grace)
                            break
                        except subprocess.TimeoutExpired:
                            continue
                    break
        except BaseException:
            proc.kill()
            proc.wait()
            raise
    return proc.returncode, time.time() - start, interrupted


def _tail(path: Path, lines: int = 25) -> str:
    try:
        return "\n".join(path.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


class Deadline(Exception):
    """The harness's time is up; the current run resumes next time."""


EVAL_GRACE_S = 90.0
"""A training that finished by the deadline is still evaluated up to this long after it (ns-eval takes well under a
minute on a GPU), so set --deadline-minutes about 3 minutes below the command's time limit."""


def training_state(run_dir: Path, last: int) -> Tuple[str, Optional[int]]:
    """("done", None) when the run dir holds the checkpoint of the last iteration, ("resume", step) when it holds an
    earlier readable one (truncated checkpoints of a killed command are deleted), else ("fresh", None)."""
    steps = checkpoint_steps(run_dir)
    while steps and steps[-1] != last and not _loadable(
            run_dir / "nerfstudio_models" / checkpoints.checkpoint_file_name(steps[-1])):
        (run_dir / "nerfstudio_models" / checkpoints.checkpoint_file_name(steps[-1])).unlink()
        steps = steps[:-1]
    if steps and steps[-1] == last and (run_dir / "config.yml").is_file():
        return "done", None
    if steps and steps[-1] < last:
        return "resume", steps[-1]
    return "fresh", None


def train(planned: PlannedRun, settings: Settings) -> Path:
    """Train a run to its last iteration (fresh, resumed from a checkpoint, or not at all if already done)."""
    run_dir = run_dir_of(planned, settings)
    last = planned.iterations - 1
    state, resume = training_state(run_dir, last)
    if state == "done":
        return run_dir
    if settings.deadline is not None and time.time() >= settings.deadline:
        raise Deadline()
    if state == "fresh" and run_dir.exists():
        shutil.rmtree(run_dir)  # a start that left no checkpoint: begin again
    cmd = train_command(planned, settings, resume_from=resume)
    log = settings.logs_dir / f"{planned.run.run_id}-{planned.config_hash}.train.log"
    rc, seconds, interrupted = _run_process(cmd, log, settings.deadline, settings.jobs)
    run_dir.mkdir(parents=True, exist_ok=True)
    segments = _segments(run_dir) + [{"seconds": round(seconds, 2), "start_step": 0 if resume is None else resume + 1,
                                      "interrupted": interrupted, "exit_code": rc}]
    (run_dir / SEGMENTS_FILE).write_text(json.dumps(segments, indent=1))
    if interrupted:
        raise Deadline()
    steps = checkpoint_steps(run_dir)
    if rc != 0 or not steps or steps[-1] != last:
        reached = steps[-1] if steps else None
        raise RuntimeError(f"training exited {rc} at checkpoint {reached} of {last}; log {log}:\n{_tail(log)}")
    return run_dir


def evaluate(planned: PlannedRun, run_dir: Path, settings: Settings) -> Dict[str, Any]:
    """ns-eval on the test views, with their renders (for the image grid)."""
    renders = run_dir / "eval_renders"
    shutil.rmtree(renders, ignore_errors=True)
    cmd = [*tool("ns-eval"), "--load-config", str(run_dir / "config.yml"), "--output-path", str(run_dir / "eval.json"),
           "--render-output-path", str(renders)]
    log = settings.logs_dir / f"{planned.run.run_id}-{planned.config_hash}.eval.log"
    rc, _, _ = _run_process(cmd, log, None, settings.jobs)
    if rc != 0 or not (run_dir / "eval.json").is_file():
        raise RuntimeError(f"ns-eval exited {rc}; log {log}:\n{_tail(log)}")
    return json.loads((run_dir / "eval.json").read_text())["results"]


# ------------------------------------------------------------------------------------------------ what a run leaves
def _save_png(image, path: Path, width: int) -> None:
    from PIL import Image

    if image.width > width:
        image = image.resize((width, max(1, round(image.height * width / image.width))), Image.LANCZOS)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path, optimize=True)


def save_test_view(run_dir: Path, view: int, images_dir: Path, render_name: str, gt_name: str, width: int) -> None:
    """Save ns-eval's ground truth and render of test view `view` as two small PNGs."""
    try:
        gt, render = test_view_pair(run_dir / "eval_renders", view)
    except RunFilesError as err:
        raise RuntimeError(f"{err} (--grid-view {view})") from err
    _save_png(gt, images_dir / gt_name, width)
    _save_png(render, images_dir / render_name, width)


def read_events(run_dir: Path) -> Dict[str, Any]:
    """From the run's tensorboard events (every segment): peak GPU memory, nerfstudio's train time, and the latest
    CDW mask M / refined image of the lowest-numbered logged pseudo-view."""
    out: Dict[str, Any] = dict.fromkeys(("peak_gpu_mb", "train_s", "cdw_mask", "pseudo_view", "cdw_step"))
    files = sorted(run_dir.glob("events.out.tfevents.*"))
    if not files:
        return out
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train_total: List[float] = []
    for events in files:
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0, "images": 1})
        acc.Reload()
        tags = acc.Tags()
        for tag in tags.get("scalars", []):
            values = [e.value for e in acc.Scalars(tag)]
            if "GPU Memory" in tag and values:
                out["peak_gpu_mb"] = max(values + ([out["peak_gpu_mb"]] if out["peak_gpu_mb"] is not None else []))
            if tag == "Train Total (time)" and values:
                train_total.append(values[-1])
    out["train_s"] = sum(train_total) if train_total else None
    logged = pseudo_view_images(run_dir)
    if logged:
        _, step, images = latest_pseudo_view(logged)
        out["cdw_mask"], out["pseudo_view"], out["cdw_step"] = images.get("M"), images.get("refined"), step
    return out


def read_rro_summary(run_dir: Path) -> Dict[str, Any]:
    """Round count, rollbacks and the seconds spent inside refinement rounds, from the loop's rro_summary.json."""
    path = run_dir / "rro_summary.json"
    if not path.is_file():
        return dict.fromkeys(("refine_s", "refine_rounds", "rollbacks", "accepted_views", "rejected_views",
                              "refiner_mode", "refiner_weights", "validation_views", "final_guard"))
    summary = json.loads(path.read_text())
    history = summary.get("history", [])
    return {
        "refine_s": round(sum(float(h.get("seconds", 0.0)) for h in history), 3),
        "refine_rounds": int(summary.get("rounds", len(history))),
        "rollbacks": int(summary.get("rollbacks", 0)),
        "accepted_views": int(summary.get("accepted_views", 0)),
        "rejected_views": int(summary.get("rejected_views", 0)),
        # Which real views the rollback (and the final guard) validated on: the table labels each row with it.
        "validation_views": summary.get("validation_views"),
        # What the final guard compared and kept ({"kept": "final" | "best", "final_score", "best_score", ...}).
        "final_guard": summary.get("final_guard"),
        "refiner_mode": summary.get("refiner_mode"),
        # None: the package's default weights (a tiny random-weight refiner until real DualDiff weights ship).
        "refiner_weights": summary.get("refiner_weights") or "default",
    }


def _png_from_bytes(data: bytes, path: Path, width: int) -> None:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as image:
        _save_png(image.convert("RGB"), path, width)


def collect(
    planned: PlannedRun, run_dir: Path, metrics: Dict[str, Any], settings: Settings, env: Dict[str, Any]
) -> Dict[str, Any]:
    """The JSON line of a finished, evaluated run; saves its PNGs into settings.images_dir."""
    run = planned.run
    split_record = json.loads((run_dir / "sparse_split.json").read_text())
    indices = split_record.get("indices", split_record)  # the split's image indices, nested or at the top level
    split = {k: list(indices[k]) for k in ("train", "val", "test") if k in indices}
    test_image = split["test"][settings.grid_view] if settings.grid_view < len(split["test"]) else None
    images: Dict[str, Optional[str]] = {k: None for k in IMAGE_KEYS}
    rel = lambda name: f"{settings.images_dir.name}/{name}"  # noqa: E731 - relative to the results file
    render_name = f"{run.run_id}-{planned.config_hash}.png"
    gt_name = f"{run.scene_name}-test{test_image}-gt.png"
    save_test_view(run_dir, settings.grid_view, settings.images_dir, render_name, gt_name, settings.image_width)
    images["render"], images["gt"] = rel(render_name), rel(gt_name)
    events = read_events(run_dir)
    for key in ("cdw_mask", "pseudo_view"):
        if events[key] is not None:
            name = f"{run.run_id}-{planned.config_hash}-{key.replace('_', '-')}.png"
            _png_from_bytes(events[key], settings.images_dir / name, settings.image_width)
            images[key] = rel(name)
    segments = _segments(run_dir)
    schedule = {**settings.schedule.resolved(), "iterations": planned.iterations}
    peak = events["peak_gpu_mb"]
    train_s = events["train_s"] if len(segments) <= 1 or not any(s["interrupted"] for s in segments) else None
    record: Dict[str, Any] = {
        "schema": SCHEMA_VERSION,
        "run_id": run.run_id,
        "status": "ok",
        "scene": run.scene_name,
        "data": str(run.scene),
        "views": run.views,
        "method": run.method,
        "label": planned.method.label,
        "base": planned.method.base,
        "scale": settings.scale,
        "seed": run.seed,
        "iterations": schedule["iterations"],
        "schedule": schedule,
        "overrides": planned.overrides,
        "config_hash": planned.config_hash,
        "split": split,
        # What the initialisation read and found (init=triangulated): method, points, seconds, images.
        "initialisation": split_record.get("initialisation"),
        "grid_test_image": test_image,
        "metrics": {
            **{k: metrics[k] for k in METRIC_FIELDS},
            **{f"{k}_std": metrics.get(f"{k}_std") for k in METRIC_FIELDS},
            "num_test_views": len(split["test"]),
            "fps": metrics.get("fps"),
        },
        "wall_s": round(sum(s["seconds"] for s in segments), 2),
        "segments": len(segments),
        "train_s": None if train_s is None else round(train_s, 2),
        "step_ms": None if train_s is None else round(1000 * train_s / schedule["iterations"], 3),
        # nerfstudio logs the scalar on a CPU too (as 0): only a CUDA card has a peak.
        "peak_gpu_mb": None if peak is None or env["card"] == "cpu" else round(peak, 1),
        **read_rro_summary(run_dir),
        **teacher_fields(planned, run_dir, settings),
        "cdw_step": events["cdw_step"],
        "images": images,
        **env,
        "finished_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    return record


def teacher_fields(planned: PlannedRun, run_dir: Path, settings: Settings) -> Dict[str, Any]:
    """A teacher-fed row's extra fields: what the teacher handed the loop and how CDW judged it."""
    row = teacher_row(planned.run.method)
    if row is None:
        return {}
    quality = Path(planned.overrides[f"{RRO}.refiner_weights"]).with_suffix(".quality.jsonl")
    candidates = teacher_candidates(run_dir, quality)
    scored = [c for c in candidates if c["refined_psnr"] is not None]
    accepted = [c for c in candidates if c["accepted"]]
    mean = lambda xs: round(sum(xs) / len(xs), 4) if xs else None  # noqa: E731
    return {"teacher": {
        "corruption": row.corruption, "strength": row.strength, "cdw": row.cdw,
        # inf (the teacher itself, s = 0) is recorded as None: JSON has no infinity
        "pseudo_psnr": mean([c["refined_psnr"] for c in scored]) if all(
            math.isfinite(c["refined_psnr"]) for c in scored) else None,
        "low_psnr": mean([c["low_psnr"] for c in scored]),
        "kept_fraction": mean([c["kept_fraction"] for c in accepted]),
        "candidates": [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in c.items()}
                       for c in candidates],
    }}


def error_record(planned: PlannedRun, settings: Settings, env: Dict[str, Any], message: str) -> Dict[str, Any]:
    run = planned.run
    return {
        "schema": SCHEMA_VERSION, "run_id": run.run_id, "status": "error", "scene": run.scene_name,
        "data": str(run.scene), "views": run.views, "method": run.method, "label": planned.method.label,
        "base": planned.method.base, "scale": settings.scale, "seed": run.seed,
        "iterations": settings.schedule.resolved()["iterations"],
        "schedule": settings.schedule.resolved(), "overrides": planned.overrides, "config_hash": planned.config_hash,
        "error": message[-4000:], **env,
        "finished_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


# ----------------------------------------------------------------------------------------------------------- matrix
def matrix(scenes: Sequence[Path], views: Sequence[int], methods: Sequence[str], seeds: Sequence[int],
           seeds_of: Optional[Mapping[str, Sequence[int]]] = None) -> List[Run]:
    """Scene, then views, then seed, then method: every method of a (scene, views, seed) finishes close together.
    seeds_of: per-method seeds instead of `seeds` (a scale's "2 seeds for plain and DualDiff3D, 1 for the rest")."""
    seeds_of = seeds_of or {}
    every = sorted({s for m in methods for s in seeds_of.get(m, seeds)})
    return [Run(scene, v, m, s) for scene in scenes for v in views for s in every for m in methods
            if s in seeds_of.get(m, seeds)]


def pending(planned: Sequence[PlannedRun], records: Iterable[Mapping[str, Any]]) -> List[PlannedRun]:
    """The planned runs without a finished line of the same settings (failed lines do not count)."""
    done = {(r["run_id"], r["config_hash"]) for r in records if r["status"] == "ok"}
    return [p for p in planned if (p.run.run_id, p.config_hash) not in done]


def longest_first(todo: Sequence[PlannedRun]) -> List[PlannedRun]:
    """For --jobs > 1: runs with refinement rounds (those with a base in BASE_OF; ~1.6x a base run on the CPU scale)
    first, the shorter base runs after them, each group in plan order. Longest-first packing keeps every worker busy
    to the end (plan order left one worker idle for minutes at the end of the CPU table)."""
    return sorted(todo, key=lambda p: p.run.method not in BASE_OF)


def run_matrix(runs: Sequence[Run], settings: Settings) -> Tuple[List[Dict[str, Any]], int, bool]:
    """Train, evaluate and record every run not yet in settings.out. Returns (new records, errors, out of time)."""
    previous = read_records(settings.out)
    configs: Dict[str, Any] = {}
    planned = [plan_run(r, settings, configs) for r in runs]
    check_common_overrides(settings.common, configs)
    commit, dirty = (settings.git_commit, None) if settings.git_commit else git_commit()
    env = {"git_commit": commit, "git_dirty": dirty, "card": card_name(), "host": platform.node(),
           "python": platform.python_version()}
    teachers = teacher_runs(planned, settings, configs)
    todo = pending(planned, previous)
    if settings.jobs > 1:
        todo = longest_first(todo)
    # The teacher runs the teacher-fed rows read train first (each once per scene, seed and schedule).
    needed = {t.run.run_id: t for p in todo if teacher_row(p.run.method) is not None
              for t in [teachers[p.run.run_id]]}
    todo = pending(list(needed.values()), previous) + todo  # teachers first: the first phase starts with them
    print(f"[sparse-view] {len(planned)} runs, {len(planned) + len(needed) - len(todo)} already in {settings.out}, "
          f"{len(todo)} to do; schedule {settings.schedule.resolved()}; card {env['card']}; commit {commit}", flush=True)
    if settings.dry_run:
        for i, p in enumerate(todo, start=1):
            print(f"[sparse-view] {i}/{len(todo)} {p.run.run_id} ({p.config_hash})\n  $ {' '.join(train_command(p, settings))}",
                  flush=True)
        return [], 0, False
    new: List[Dict[str, Any]] = []
    lock = threading.Lock()
    out_of_time = threading.Event()

    def one(i: int, p: PlannedRun) -> Optional[Dict[str, Any]]:
        """Train, evaluate and record one run; None when the deadline stopped it (it resumes next time)."""
        head = f"[sparse-view] {i}/{len(todo)} {p.run.run_id} ({p.config_hash})"
        if out_of_time.is_set():
            return None
        try:
            if teacher_row(p.run.method) is not None:
                teacher = teachers[p.run.run_id]
                if training_state(run_dir_of(teacher, settings), teacher.iterations - 1)[0] != "done":
                    raise RuntimeError(f"its teacher run {teacher.run.run_id} did not finish")
                write_teacher_spec(p, teacher, settings)
            print(f"{head}: training", flush=True)
            run_dir = train(p, settings)
            if settings.deadline is not None and time.time() >= settings.deadline + EVAL_GRACE_S:
                raise Deadline()
            print(f"{head}: evaluating", flush=True)
            metrics = evaluate(p, run_dir, settings)
            record = collect(p, run_dir, metrics, settings, env)
            print(f"{head}: PSNR {record['metrics']['psnr']:.2f} SSIM {record['metrics']['ssim']:.3f} LPIPS "
                  f"{record['metrics']['lpips']:.3f}, wall {record['wall_s']:.0f} s", flush=True)
        except Deadline:
            print(f"{head}: out of time (--deadline-minutes); resumes from its last checkpoint next time", flush=True)
            out_of_time.set()
            return None
        except (RuntimeError, OSError, KeyError, ValueError) as err:
            record = error_record(p, settings, env, f"{type(err).__name__}: {err}")
            print(f"{head}: FAILED: {record['error'][-1500:]}", flush=True)
        with lock:
            append_record(settings.out, record)
            new.append(record)
        return record

    # Runs are independent processes: --jobs of them at once (threads only wait on their subprocess); the teacher
    # runs and every row that needs no teacher first, so each teacher has finished before a row that reads it starts.
    first = [(i, p) for i, p in enumerate(todo, start=1) if teacher_row(p.run.method) is None]
    rest = [(i, p) for i, p in enumerate(todo, start=1) if teacher_row(p.run.method) is not None]
    for phase in (first, rest):
        with ThreadPoolExecutor(max_workers=settings.jobs) as pool:
            list(pool.map(lambda item: one(*item), phase))
    errors = sum(1 for r in new if r["status"] != "ok")
    return new, errors, out_of_time.is_set()


def bundle(out: Path, tar_path: Path) -> Path:
    """One tar with the results file and its images (what comes back from the GPU machine)."""
    tar_path.parent.mkdir(parents=True, exist_ok=True)
    images = out.parent / f"{out.stem}-images"
    with tarfile.open(tar_path, "w") as tar:
        if out.exists():
            tar.add(out, arcname=out.name)
        if images.is_dir():
            for png in sorted(images.glob("*.png")):
                tar.add(png, arcname=f"{images.name}/{png.name}")
    size = tar_path.stat().st_size
    if size > 15 * 2**20:
        print(f"[sparse-view] warning: {tar_path} is {size / 2**20:.1f} MiB (the GPU channel takes 16 MiB a file): "
              "lower --image-width", flush=True)
    return tar_path


# -------------------------------------------------------------------------------------------------------------- CLI
def _parse_set(items: Sequence[str]) -> Dict[str, Any]:
    import yaml

    out = {}
    for item in items:
        if "=" not in item:
            raise BenchmarkError(f"--set {item!r}: expected KEY=VALUE (e.g. {RRO}.refine_batch_size=2)")
        key, value = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dualdiff3d-sparse-view", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add = parser.add_argument
    add("--out", type=Path, required=True, help="JSON-lines results file (appended; finished runs are skipped)")
    add("--data-root", type=Path, default=None, help=f"folder of LLFF scenes (default {DEFAULT_DATA_ROOT} if present)")
    add("--scene", type=Path, action="append", default=[], help="an extra LLFF scene folder (repeatable)")
    add("--scene-names", nargs="+", default=None, help="keep only these scenes (folder names)")
    add("--views", type=int, nargs="+", default=None, help=f"training view counts (default {list(PAPER_VIEWS)})")
    add("--methods", nargs="+", default=None,
        help=f"benchmark methods ({', '.join(METHODS)}) or preset names (default: {' '.join(MAIN_METHODS)})")
    add("--scale", choices=sorted(SCALES), default="paper",
        help="defaults of one benchmark size: " + "; ".join(f"{k}: {v.description}" for k, v in SCALES.items()))
    add("--seeds", type=int, nargs="+", default=None, help="seeds of every method (default: the scale's; paper: 0)")
    add("--jobs", type=int, default=None, help="runs trained at once (default: the scale's; cpu: 2)")
    add("--ablation", action="store_true",
        help=f"the paper's ablation: {ABLATION_VIEWS} views, presets {ABLATION[0].preset} ... {ABLATION[-1].preset}")
    add("--iters", type=int, default=None, help="training iterations of every method (paper: 60000; cpu: 1000)")
    add("--plain-iters", type=int, default=None, help="iterations before the first round (default iters/2)")
    add("--refine-every", type=int, default=None, help="iterations between rounds (default: 15 rounds, 2000 at 60k)")
    add("--validate-every", type=int, default=None, help="iterations between validations (default refine-every/4)")
    add("--refiner-weights", default=None, help="rro.refiner_weights of the RRO methods")
    add("--downscale-factor", type=int, default=None,
        help="LLFF images_N, read at 8/N of images_8 past 8 (default: the scale's; paper: the dataparser's 8)")
    add("--set", dest="common", action="append", default=[], metavar="KEY=VALUE",
        help="a dotted config field (YAML value) for every method that has it, e.g. pipeline.model.num_random=5000")
    add("--runs-dir", type=Path, default=DEFAULT_RUNS_DIR, help="nerfstudio output dir of the runs")
    add("--grid-view", type=int, default=0, help="test view (position in the test split) saved for the grid")
    add("--image-width", type=int, default=256, help="width of the saved PNGs")
    add("--deadline-minutes", type=float, default=None,
        help="stop training after this long (a running training is interrupted and resumes next time)")
    add("--bundle", type=Path, default=None, help="also write the results file + images into this .tar")
    add("--git-commit", default=None, help="commit to record (default: git rev-parse HEAD; 'unknown' outside a checkout)")
    add("--dry-run", action="store_true", help="print the training commands and stop")
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    start = time.time()
    args = build_parser().parse_args(argv)
    try:
        data_root = args.data_root
        if data_root is None and DEFAULT_DATA_ROOT.is_dir():
            data_root = DEFAULT_DATA_ROOT
        scale = SCALES[args.scale]
        scenes = find_scenes(data_root, args.scene, args.scene_names or scale.scene_names)
        if args.ablation:
            methods = args.methods or [v.preset for v in ABLATION]
            views = args.views or [ABLATION_VIEWS]
        else:
            methods = args.methods or list(scale.methods)
            views = args.views or list(scale.views)
        jobs = args.jobs if args.jobs is not None else scale.jobs
        if jobs < 1:
            raise BenchmarkError(f"--jobs must be >= 1, got {jobs}")
        settings = Settings(
            out=args.out,
            runs_dir=args.runs_dir,
            schedule=Schedule(args.iters if args.iters is not None else scale.iterations, args.plain_iters,
                              args.refine_every, args.validate_every),
            common={**scale.common, **_parse_set(args.common)},
            refiner_weights=args.refiner_weights,
            downscale_factor=args.downscale_factor if args.downscale_factor is not None else scale.downscale_factor,
            jobs=jobs,
            scale=args.scale,
            grid_view=args.grid_view,
            image_width=args.image_width,
            deadline=None if args.deadline_minutes is None else start + 60 * args.deadline_minutes,
            git_commit=args.git_commit,
            dry_run=args.dry_run,
        )
        seeds = args.seeds if args.seeds is not None else [0]
        runs = matrix(scenes, views, methods, seeds, None if args.seeds is not None else scale.seeds_of)
        new, errors, out_of_time = run_matrix(runs, settings)
    except DualDiff3DError as err:
        return report_error(err, "dualdiff3d-sparse-view")
    if args.bundle is not None and not args.dry_run:
        print(f"[sparse-view] bundle: {bundle(args.out, args.bundle)}", flush=True)
    if new:
        print("\n" + summary_table(new))
    if out_of_time:
        print("[sparse-view] stopped at the deadline: run the same command again to continue", flush=True)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
