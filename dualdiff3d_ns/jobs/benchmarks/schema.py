"""What the sparse-view harness (``sparse_view``) and its report (``report``) share: the compared methods, the paper's
view counts and ablation grid (paper §Experiments), and the JSON line one run leaves (fields, validation, reading,
appending). Both import this module; the report never imports the harness, the harness imports the report (its
summary table), so the two files form no import cycle."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Tuple

from dualdiff3d_ns.config_fields import RRO
from dualdiff3d_ns.errors import DualDiff3DError

SCHEMA_VERSION = 1
"""Version of the JSON line; records of another version are refused."""
PAPER_VIEWS = (3, 6, 9)
"""Training view counts of the paper's LLFF table."""

class BenchmarkError(DualDiff3DError, ValueError):
    """A benchmark setting, scene or result file is unusable; the message names it."""


# ---------------------------------------------------------------------------------------------------------- methods
@dataclass(frozen=True)
class BenchmarkMethod:
    """One compared method: a registered nerfstudio method or a preset (presets.find_preset), plus dotted overrides."""

    base: str
    """ns-train method name (dualdiff3d, dualdiff3d-plain, splatfacto, ...) or a preset name / .yaml path."""
    label: str
    """Name in tables and plots."""
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """Dotted TrainerConfig fields set on top of the base (passed as ns-train flags)."""


METHODS: Dict[str, BenchmarkMethod] = {
    "dualdiff3d-plain": BenchmarkMethod("dualdiff3d-plain", "3DGS"),
    # The paper's DIFIX3D row is its ablation (a) with the DIFIX refiner (identical numbers): the same RRO loop with
    # the Difix-mode refiner, random poses instead of PSF and M = 1 instead of CDW.
    "dualdiff3d-difix": BenchmarkMethod(
        "dualdiff3d", "Difix-mode",
        {f"{RRO}.refiner_mode": "difix", f"{RRO}.psf.enabled": False, f"{RRO}.cdw.enabled": False},
    ),
    "dualdiff3d": BenchmarkMethod("dualdiff3d", "DualDiff3D", {f"{RRO}.refiner_mode": "dualdiff"}),
    # The same loop validated on its own 3 training views: no image beyond what the baselines see.
    "dualdiff3d-trainval": BenchmarkMethod(
        "dualdiff3d", "DualDiff3D (val: train)", {f"{RRO}.refiner_mode": "dualdiff", f"{RRO}.validation_views": "train"},
    ),
    "splatfacto": BenchmarkMethod("splatfacto", "splatfacto", {"pipeline.model.random_init": True}),
}
"""Methods by benchmark name. Any other name is looked up as a preset (e.g. the shipped ablation presets)."""

INIT = "pipeline.model.init"
"""The model's initialisation field (random | triangulated | dataparser)."""
TRIANGULATION = "pipeline.model.triangulation"
"""Where init=triangulated's settings (dualdiff3d_ns.data.triangulate.TriangulationConfig) sit."""
TRIANGULATION_CACHE = f"{TRIANGULATION}.cache_dir"
"""Where init=triangulated caches its points (keyed by the views' content, so a cache made elsewhere serves)."""
NUM_RANDOM = "pipeline.model.num_random"
"""How many initial Gaussians the model starts from (init=triangulated keeps that many of the points it finds)."""
RASTERIZER = "pipeline.model.rasterizer_backend"
"""The model's rasterizer (auto | gsplat | torch)."""
INIT_VARIANTS = {
    "random": {INIT: "random"},
    "sparse": {INIT: "triangulated", f"{TRIANGULATION}.method": "sparse"},
    "stereo": {INIT: "triangulated", f"{TRIANGULATION}.method": "stereo"},
}
"""Suffixes -init-<variant> of a method name: the same method from another initialisation (issue 22)."""
INIT_SEPARATOR = "-init-"
INIT_LABEL = ", init "
"""Label suffix of a -init- row (``3DGS, init stereo``)."""


def init_variant(name: str) -> "Tuple[str, str] | None":
    """(method, variant) of a ``<method>-init-<variant>`` row name, None for any other name."""
    method, sep, variant = name.rpartition(INIT_SEPARATOR)
    if not sep or not method:
        return None
    if variant not in INIT_VARIANTS:
        raise BenchmarkError(f"method {name!r}: init variant {variant!r} is not one of {sorted(INIT_VARIANTS)}")
    return method, variant

# ------------------------------------------------------------------------------------------- the teacher instrument
TEACHER = "teacher"
"""The teacher run of a scene and seed (teacher.py): plain 3DGS on every view the student is neither tested
nor validated on, in the student's world frame (plan.teacher_split)."""
TEACHER_PLUGIN = "dualdiff3d_ns.jobs.benchmarks.teacher:make_teacher_refiner"
TEACHER_PREFIX = "dualdiff3d-teacher"
"""Teacher-fed rows: dualdiff3d-teacher (s = 0), dualdiff3d-teacher-nocdw (s = 0, M = 1),
dualdiff3d-teacher-<corruption>-<s> (e.g. dualdiff3d-teacher-blend-0.5) and dualdiff3d-teacher-refiner (the default
refiner, scored against the teacher)."""
TEACHER_STRENGTHS = (0.25, 0.5, 1.0)
"""Corruption strengths of the teacher table (s = 0 is the dualdiff3d-teacher row)."""
TEACHER_CORRUPTIONS = ("blend", "colour", "noise", "patches")


@dataclass(frozen=True)
class TeacherRow:
    """What a teacher-fed row name means."""

    corruption: str
    strength: float
    cdw: bool = True


def teacher_row(name: str) -> "TeacherRow | None":
    """The TeacherRow of a dualdiff3d-teacher... method name, None for any other name."""
    if name == TEACHER_PREFIX:
        return TeacherRow("none", 0.0)
    if name == f"{TEACHER_PREFIX}-nocdw":
        return TeacherRow("none", 0.0, cdw=False)
    if name == f"{TEACHER_PREFIX}-refiner":
        return TeacherRow("refiner", 0.0)
    if not name.startswith(TEACHER_PREFIX + "-"):
        return None
    kind, _, strength = name[len(TEACHER_PREFIX) + 1:].rpartition("-")
    try:
        value = float(strength)
    except ValueError:
        value = -1.0
    if kind not in TEACHER_CORRUPTIONS or not 0.0 <= value <= 1.0:
        raise BenchmarkError(f"method {name!r}: expected {TEACHER_PREFIX}[-nocdw|-refiner|-<corruption>-<s>], "
                             f"corruption one of {TEACHER_CORRUPTIONS}, s in [0, 1]")
    return TeacherRow(kind, value)


def teacher_method(name: str) -> "BenchmarkMethod | None":
    """The benchmark method of a teacher-fed row or of the teacher run itself (None for other names)."""
    if name == TEACHER:
        return BenchmarkMethod("dualdiff3d-plain", "teacher (every view not tested or validated on)")
    row = teacher_row(name)
    if row is None:
        return None
    if row.corruption == "refiner":
        label = "default refiner (scored by the teacher)"
    elif row.corruption == "none":
        label = "teacher" + ("" if row.cdw else ", CDW off")
    else:
        label = f"teacher + {row.corruption} {row.strength:g}"
    return BenchmarkMethod("dualdiff3d", label, {f"{RRO}.refiner_mode": "dualdiff", f"{RRO}.refiner_plugin": TEACHER_PLUGIN,
                                                 f"{RRO}.cdw.enabled": row.cdw})


def teacher_table_methods() -> Tuple[str, ...]:
    """Every row of the teacher table, in order (issue 21): the teacher with CDW on and off, each corruption at each
    strength, the default refiner."""
    return (TEACHER_PREFIX, f"{TEACHER_PREFIX}-nocdw",
            *(f"{TEACHER_PREFIX}-{k}-{s:g}" for k in TEACHER_CORRUPTIONS for s in TEACHER_STRENGTHS),
            f"{TEACHER_PREFIX}-refiner")
MAIN_METHODS = ("dualdiff3d-plain", "dualdiff3d-difix", "dualdiff3d")
"""The three columns of the paper's main table, in its order."""
BASE_OF = {"dualdiff3d": "dualdiff3d-plain", "dualdiff3d-trainval": "dualdiff3d-plain",
           "dualdiff3d-difix": "dualdiff3d-plain", "dropgaussian-dualdiff3d": "dropgaussian"}
"""Each RRO row's base: the same model trained on the real views only (the "never below its base" check)."""


@dataclass(frozen=True)
class AblationVariant:
    """One cell of the paper's 3-view ablation (Table "Ablation results for key components")."""

    variant: str
    """The paper's row: (a) neither, (b) PSF, (c) CDW, (d) both."""
    psf: bool
    cdw: bool
    refiner: str
    """"dualdiff" or "difix" (the paper's two column groups)."""

    @property
    def preset(self) -> str:
        return f"ablation-{self.refiner}-{'psf' if self.psf else 'nopsf'}-{'cdw' if self.cdw else 'nocdw'}"


ABLATION: Tuple[AblationVariant, ...] = tuple(
    AblationVariant(variant, psf, cdw, refiner)
    for refiner in ("dualdiff", "difix")
    for variant, psf, cdw in (("a", False, False), ("b", True, False), ("c", False, True), ("d", True, True))
)
ABLATION_VIEWS = 3


# ---------------------------------------------------------------------------------------------------------- records
RECORD_FIELDS: Dict[str, Tuple[type, ...]] = {
    "schema": (int,),
    "run_id": (str,),
    "status": (str,),
    "scene": (str,),
    "views": (int,),
    "method": (str,),
    "label": (str,),
    "seed": (int,),
    "iterations": (int,),
    "schedule": (dict,),
    "overrides": (dict,),
    "config_hash": (str,),
    "git_commit": (str,),
    "card": (str,),
    "finished_at": (str,),
}
"""Fields of every JSON line (error lines too) and their types."""
OK_FIELDS: Dict[str, Tuple[type, ...]] = {
    "metrics": (dict,),
    "split": (dict,),
    "wall_s": (int, float),
    "train_s": (int, float, type(None)),
    "step_ms": (int, float, type(None)),
    "segments": (int,),
    "peak_gpu_mb": (int, float, type(None)),
    "refine_s": (int, float, type(None)),
    "refine_rounds": (int, type(None)),
    "rollbacks": (int, type(None)),
    "images": (dict,),
}
"""Further fields of a finished run."""
METRIC_FIELDS = ("psnr", "ssim", "lpips")
IMAGE_KEYS = ("render", "gt", "cdw_mask", "pseudo_view")


def validate_record(record: Mapping[str, Any], where: str = "record") -> None:
    """Raise BenchmarkError naming the first missing or mistyped field of a JSON line."""
    fields = dict(RECORD_FIELDS)
    if record.get("status") == "ok":
        fields.update(OK_FIELDS)
    for name, types in fields.items():
        if name not in record:
            raise BenchmarkError(f"{where}: missing field {name!r}")
        value = record[name]
        if (isinstance(value, bool) and bool not in types) or not isinstance(value, types):
            expected = "/".join(t.__name__ for t in types)
            raise BenchmarkError(f"{where}: field {name!r} is {type(value).__name__}, expected {expected}")
    if record["schema"] != SCHEMA_VERSION:
        raise BenchmarkError(f"{where}: schema {record['schema']}, this code reads {SCHEMA_VERSION}")
    if record["status"] not in ("ok", "error"):
        raise BenchmarkError(f"{where}: status must be 'ok' or 'error', got {record['status']!r}")
    if record["status"] == "ok":
        for name in METRIC_FIELDS:
            value = record["metrics"].get(name)
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise BenchmarkError(f"{where}: metrics.{name} missing or not a number")
        for key in IMAGE_KEYS:
            if key not in record["images"]:
                raise BenchmarkError(f"{where}: images.{key} missing (null when there is none)")
        for split in ("train", "test"):
            if not isinstance(record["split"].get(split), list):
                raise BenchmarkError(f"{where}: split.{split} missing")


def parse_records(text: str, where: str) -> List[Dict[str, Any]]:
    """Every JSON line of ``text``, validated (clear error naming where:line)."""
    records = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            raise BenchmarkError(f"{where}:{number}: not JSON ({err.msg})") from None
        validate_record(record, where=f"{where}:{number}")
        records.append(record)
    return records


def read_records(path: Path) -> List[Dict[str, Any]]:
    """Every JSON line of a results file (none if it does not exist yet), validated."""
    if not path.exists():
        return []
    return parse_records(path.read_text(encoding="utf-8"), str(path))


def append_record(path: Path, record: Mapping[str, Any]) -> None:
    validate_record(record, where="new record")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


BASE_OF.update({m: "dualdiff3d-plain" for m in teacher_table_methods()})

