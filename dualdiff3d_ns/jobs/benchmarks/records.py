"""The JSON line of one benchmark run (the schema of schema.py): a finished run's metrics, split, schedule, costs,
loop summary and saved PNGs, or a failed run's error; and the environment every line records (git commit, card, CPU,
threads, package versions)."""

from __future__ import annotations

import datetime
import importlib.metadata
import io
import json
import math
import platform
import subprocess
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

from dualdiff3d_ns.config_fields import RRO
from dualdiff3d_ns.jobs.run_files import RunFilesError, test_view_pair

from .events import read_events, read_rro_summary, teacher_candidates
from .plan import PlannedRun, Settings
from .schema import IMAGE_KEYS, METRIC_FIELDS, SCHEMA_VERSION, teacher_row
from .triage import read_segments


CODE_ROOT = Path(__file__).resolve().parents[3]
"""The folder holding the ``dualdiff3d_ns`` package: the git checkout when the code runs from one (editable install,
PYTHONPATH), site-packages after a plain install. The recorded commit is this folder's, when it is a checkout."""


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


NUMERIC_PACKAGES = ("torch", "torchvision", "numpy", "scipy", "pillow", "nerfstudio", "gsplat", "torchmetrics", "lpips",
                    "pytorch-msssim", "pycolmap", "opencv-python-headless", "diffusers", "peft")
"""Installed packages whose version can move a run's figures; every record names them. The same commands and training
code gave other figures in a freshly installed environment (docs/experiments/2026-12-24-teacher-test-seeds.md), and
without the versions nobody could say which package moved them."""


def package_versions() -> Dict[str, str]:
    """NUMERIC_PACKAGES' installed versions ("absent" where one is not installed)."""
    versions = {}
    for name in NUMERIC_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def cpu_name() -> str:
    """The CPU's model (Linux's /proc/cpuinfo, else the platform's word) and the vector instructions torch uses."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch

        return f"{model}, {torch.backends.cpu.get_cpu_capability()}"
    except Exception:  # noqa: BLE001 - informative only, as the card name
        return model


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
    segments = read_segments(run_dir)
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
