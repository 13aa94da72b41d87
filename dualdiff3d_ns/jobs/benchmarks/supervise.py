"""Supervision of the benchmark's processes: trains a run (fresh, resumed from its last checkpoint, or not at all),
evaluates it with ns-eval, stops a training at the deadline (SIGINT, then SIGTERM, then SIGKILL; it resumes next
time), and runs the whole matrix ``--jobs`` at a time, teachers first, appending each run's record as it finishes."""

from __future__ import annotations

import json
import os
import platform
import shutil
import signal
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from dualdiff3d_ns.config_fields import RRO

from .plan import (
    PlannedRun,
    Run,
    Settings,
    check_common_overrides,
    longest_first,
    pending,
    plan_run,
    run_dir_of,
    teacher_runs,
    tool,
    train_command,
)
from .records import card_name, collect, cpu_name, error_record, git_commit, package_versions
from .schema import append_record, read_records, teacher_row
from .triage import append_segment, checkpoint_steps, training_state


# -------------------------------------------------------------------------------------------------------- processes
def child_env(jobs: int = 1) -> Dict[str, str]:
    env = os.environ.copy()
    if jobs > 1:
        # Runs side by side must not each start a thread per core (on 2 cores that slows both several times over).
        env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // jobs)))
    env.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")  # torch >= 2.6 refuses nerfstudio checkpoints otherwise
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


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


# ---------------------------------------------------------------------------------------------------------- one run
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
    append_segment(run_dir, {"seconds": round(seconds, 2), "start_step": 0 if resume is None else resume + 1,
                             "interrupted": interrupted, "exit_code": rc})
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


# ------------------------------------------------------------------------------------------------------- the matrix
def run_matrix(runs: Sequence[Run], settings: Settings) -> Tuple[List[Dict[str, Any]], int, bool]:
    """Train, evaluate and record every run not yet in settings.out. Returns (new records, errors, out of time)."""
    previous = read_records(settings.out)
    configs: Dict[str, Any] = {}
    planned = [plan_run(r, settings, configs) for r in runs]
    check_common_overrides(settings.common, configs)
    commit, dirty = (settings.git_commit, None) if settings.git_commit else git_commit()
    env = {"git_commit": commit, "git_dirty": dirty, "card": card_name(), "host": platform.node(),
           "python": platform.python_version(), "cpu": cpu_name(), "packages": package_versions(),
           # None: torch's default, a thread per core (2+ threads made CPU training differ to the digit before 39d7e1d)
           "omp_num_threads": child_env(settings.jobs).get("OMP_NUM_THREADS")}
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
