"""Planning of the sparse-view benchmark (paper §Experiments): what one run of the matrix is (scene × views × method
× seed), the settings every run of an invocation shares, the paper-shaped schedule, and the plan that fixes a run's
config fields, its identity (config hash), its command line and its run folder; and which runs of the matrix are
still to do, in which order. Nothing here starts a process (supervise.py does)."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from dualdiff3d_ns.config_fields import get_field, has_field
from dualdiff3d_ns.data.sparse_split import SparseSplitConfig, sparse_split_indices, val_is_held_out
from dualdiff3d_ns.paper import PLAIN_ITERATIONS, REFINE_EVERY, TOTAL_ITERATIONS, VALIDATE_EVERY
from dualdiff3d_ns.presets import PRESET_DIR, find_preset

from .schema import (
    BASE_OF,
    INIT,
    INIT_LABEL,
    INIT_VARIANTS,
    METHODS,
    RRO,
    TEACHER,
    TRIANGULATION,
    TRIANGULATION_CACHE,
    BenchmarkError,
    BenchmarkMethod,
    init_variant,
    teacher_method,
    teacher_row,
)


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


STUDENT_SPLIT_FIELDS = ("num_train_views", "train_views", "test_every", "num_val_views", "validation", "val_views")
"""SparseSplitConfig fields of the student's split that a --set may change and the teacher's split must follow."""


def teacher_split(run: Run, overrides: Mapping[str, Any]) -> Dict[str, Any]:
    """The teacher run's split fields: every image that is neither a test view nor one of the student's validation
    views trains (the student's split from `overrides`, the run's fields so far; validation views that are the student's
    training views hide nothing and are not left out); the student's held-out validation views validate it too; the world frame is the student's (its training views), so the two share one frame. A teacher
    that trained on the validation views would hand the student their content through its pseudo-views, and the
    rollback and the final guard, which validate there, would favour the loop on views it was shown (the flower
    rows of the 2026-12-25 corruption study: better than plain on 8 validation views, worse on the 5 test views)."""
    num_images = int(np.load(run.scene / "poses_bounds.npy").shape[0])
    fields = {"num_train_views": run.views, **{name: overrides[f"{DATAPARSER}.split.{name}"]
                                               for name in STUDENT_SPLIT_FIELDS if f"{DATAPARSER}.split.{name}" in overrides}}
    student = sparse_split_indices(num_images, SparseSplitConfig(**fields))
    # Validation on the student's own training views (split.validation=train, or no image left) hides nothing: the
    # teacher then trains on every non-test view and validates as its own split says.
    held_out = val_is_held_out(student)
    seen = set(student["test"]) | (set(student["val"]) if held_out else set())
    train = [i for i in range(num_images) if i not in seen]
    out = {f"{DATAPARSER}.split.num_train_views": len(train), f"{DATAPARSER}.split.train_views": train,
           f"{DATAPARSER}.split.world_views": student["train"]}
    if held_out:
        out[f"{DATAPARSER}.split.val_views"] = list(student["val"])
    return out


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


NOT_IDENTITY = (TRIANGULATION_CACHE,)
"""Overrides that change no result and so not a run's id: where init=triangulated caches its points (the cache is
keyed by content), so that a run reading a carried cache on another machine (benchmarks/device_init_cache.py) keeps
the id it has here."""


def identity_overrides(overrides: Mapping[str, Any]) -> Dict[str, Any]:
    """The overrides that make a run what it is (all but NOT_IDENTITY)."""
    return {k: v for k, v in overrides.items() if k not in NOT_IDENTITY}


def teacher_spec_path(run: Run, teacher: "PlannedRun", overrides: Mapping[str, Any], settings: Settings) -> Path:
    """Where the teacher spec of a teacher-fed run is written (its quality log beside it). Named by the teacher's
    config hash and by the row's own overrides (all but this path), so that another teacher, or the same row with
    other settings (a second harness with another --set on the same runs folder), writes its own spec and log."""
    rest = {k: v for k, v in identity_overrides(overrides).items() if k != f"{RRO}.refiner_weights"}
    rest["--refiner-weights"] = settings.refiner_weights  # the spec holds it (the -refiner row's real refiner)
    row = hashlib.sha1(json.dumps(rest, sort_keys=True, default=str).encode()).hexdigest()[:8]
    return (settings.runs_dir / "teacher_specs" / f"{run.run_id}-{teacher.config_hash}-{row}.json").resolve()


def plan_run(run: Run, settings: Settings, config_cache: Dict[str, Any]) -> PlannedRun:
    method = resolve_method(run.method)
    if run.method not in config_cache:
        config_cache[run.method] = base_config(method)
    config = config_cache[run.method]
    has_rro = has_field(config, RRO)
    overrides: Dict[str, Any] = dict(method.overrides)
    overrides.update(settings.schedule.overrides(config))
    overrides[f"{DATAPARSER}.split.num_train_views"] = run.views
    teacher = None
    if teacher_row(run.method) is not None:
        teacher = plan_run(Run(run.scene, run.views, TEACHER, run.seed), settings, config_cache)
        overrides[f"{RRO}.refiner_weights"] = None  # the spec's path, once every other override is known (below)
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
    if run.method == TEACHER:  # after --set: the teacher's own split, length and densification window win
        overrides.update(teacher_split(run, overrides))
        overrides.update(teacher_schedule(config, settings.schedule, overrides))
    if teacher is not None:
        if f"{RRO}.refiner_weights" in settings.common:
            raise BenchmarkError(f"--set {RRO}.refiner_weights: a teacher-fed row ({run.method}) reads its teacher "
                                 "spec there; give the -refiner row's real refiner with --refiner-weights")
        overrides[f"{RRO}.refiner_weights"] = str(teacher_spec_path(run, teacher, overrides, settings))
    for dotted in overrides:
        if not has_field(config, dotted):
            hint = " (this build's dualdiff3d has no RRO loop)" if dotted.startswith(RRO + ".") else ""
            raise BenchmarkError(f"method {run.method!r} ({method.base}): no field {dotted!r}{hint}")
    identity: Dict[str, Any] = {"base": Path(method.base).name, "scene": run.scene_name,
                                "overrides": identity_overrides(overrides)}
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
