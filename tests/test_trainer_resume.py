"""Resuming is exact: a run stopped by SIGTERM in a refinement round (the checkpoint of the last finished iteration,
one line naming it, exit status 2), resumed with --load-dir from that checkpoint, killed with kill -9 in a later round
and resumed from the last periodic checkpoint ends with exactly the scene, pool, loop state and optimizer state of an
uninterrupted run of the same seed (issue 13). A round skipped for a non-finite refinement is checkpointed and
training goes on."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import torch

from dualdiff3d_ns.checkpoints import checkpoint_file_name, read_checkpoint
from tests.conftest import BIN, HANG_S, SAMPLE_SCENE_DATA

pytestmark = pytest.mark.slow

ITERATIONS = 60
SAVE_EVERY = 15  # nerfstudio saves at steps 15, 30, 45 and at the end (59)
RRO = "--pipeline.datamanager.rro"
FLAGS = ["--vis", "tensorboard", "--steps-per-save", str(SAVE_EVERY), "--steps-per-eval-image", "25",
         "--steps-per-eval-all-images", "100000", "--pipeline.datamanager.cache-images", "gpu",
         "--pipeline.model.rasterizer-backend", "torch", "--pipeline.model.num-downscales", "0",
         "--pipeline.model.num-random", "500", "--pipeline.model.warmup-length", "5",
         "--pipeline.model.refine-every", "10", "--pipeline.model.stop-split-at", "50",
         # Rounds at 10, 30, 50 with validations (and rollbacks) every 5 steps; densification continues to 50.
         f"{RRO}.refine-start", "10", f"{RRO}.refine-every", "20", f"{RRO}.validate-every", "5",
         f"{RRO}.psf.num-candidates", "2",
         # This early (a few dozen iterations) CDW keeps few pixels of any view: let it accept them so the pool fills.
         f"{RRO}.cdw.min-kept-fraction", "0.05", f"{RRO}.cdw.min-mean-confidence", "0.3"]
DATA = SAMPLE_SCENE_DATA
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "DUALDIFF3D_DEBUG": ""}


def _command(scene: Path, out: Path, iterations: int, refiner: Path, *extra: str) -> list:
    return [str(BIN / "ns-train"), "dualdiff3d", "--data", str(scene), "--output-dir", str(out), "--timestamp", "run",
            "--machine.seed", "3", "--max-num-iterations", str(iterations),
            "--pipeline.datamanager.rro.refiner-weights", str(refiner), *extra, *FLAGS, *DATA]


def _run(cmd: list, cwd: Path) -> None:
    proc = subprocess.run(cmd, cwd=cwd, env=ENV, capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"


def _final(out: Path) -> dict:
    ckpts = sorted((out / "sample" / "dualdiff3d" / "run" / "nerfstudio_models").glob("step-*.ckpt"))
    assert ckpts and ckpts[-1].name == checkpoint_file_name(ITERATIONS - 1), ckpts
    return read_checkpoint(ckpts[-1])  # torch's weights-only loader, as ns-train --load-dir reads it


def _same(a: Any, b: Any, where: str) -> None:
    """Bit-identical nested state; per-round wall times are the only entries allowed to differ."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        keys = {k for k in a if k != "seconds"}
        assert keys == {k for k in b if k != "seconds"}, where
        for k in keys:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    else:
        assert a == b or (a != a and b != b), f"{where}: {a!r} != {b!r}"  # NaN == NaN (no projected pixels)


def _stopped(cmd: list, cwd: Path, log: Path, ready: str, sig: signal.Signals) -> subprocess.CompletedProcess:
    """Run `cmd` until `ready` is in its output, then send it `sig`; its stderr apart (the run's last line)."""
    with open(log, "w") as stdout:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=stdout, stderr=subprocess.PIPE, text=True,
                                env={**ENV, "PYTHONUNBUFFERED": "1"})
        deadline = time.time() + HANG_S
        while time.time() < deadline and proc.poll() is None and ready not in log.read_text(errors="replace"):
            time.sleep(0.02)
        assert proc.poll() is None, f"the run ended before {sig.name}:\n{log.read_text()[-3000:]}"
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=HANG_S)
    return subprocess.CompletedProcess(cmd, proc.returncode, log.read_text(errors="replace"), stderr)


def test_a_run_stopped_then_killed_in_the_rro_phase_resumes_to_the_uninterrupted_result(sample_scene, loop_refiner,
                                                                                         lpips_weights_dir, tmp_path):
    whole = tmp_path / "whole"
    _run(_command(sample_scene, whole, ITERATIONS, loop_refiner), tmp_path)
    expected = _final(whole)

    stopped = tmp_path / "stopped"
    ckpt_dir = stopped / "sample" / "dualdiff3d" / "run" / "nerfstudio_models"
    # SIGTERM in the first round (step 10): the iteration in progress finishes, the last finished one is saved, and
    # the run ends with exit status 2 and one line naming the checkpoint.
    proc = _stopped(_command(sample_scene, stopped, ITERATIONS, loop_refiner), tmp_path, tmp_path / "stopped.log",
                    "round 0 view 0:", signal.SIGTERM)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    match = re.match(r"ns-train: error: SIGTERM at step (\d+): saved (\S+step-(\d+)\.ckpt); resume", lines[-1])
    assert match, lines[-1]
    step, path, saved = int(match.group(1)), Path(match.group(2)), int(match.group(3))
    assert saved == step - 1 and 10 <= saved < 3 * SAVE_EVERY and path.is_file(), lines[-1]
    assert sorted(ckpt_dir.glob("step-*.ckpt"))[-1] == path  # what --load-dir loads next
    state = read_checkpoint(path)
    assert state["step"] == saved and "_model.gauss_params.means" in state["pipeline"]

    # Resumed from the SIGTERM checkpoint (nerfstudio trains --max-num-iterations MORE steps after the loaded one),
    # then killed in its third round (step 50), as soon as that round's first pseudo-view decision is logged: no
    # handler, no final checkpoint, only what was on disk survives.
    resume = _command(sample_scene, stopped, ITERATIONS - (saved + 1), loop_refiner, "--load-dir", str(ckpt_dir))
    proc = _stopped(resume, tmp_path, tmp_path / "killed.log", "round 2 view 0:", signal.SIGKILL)
    loaded = f"Done loading Nerfstudio checkpoint from {path}"  # (from scratch, steps 0-45 would match too)
    assert "".join(loaded.split()) in "".join(proc.stdout.split()), proc.stdout[-3000:]  # rich wraps long lines
    last = 3 * SAVE_EVERY
    assert sorted(p.name for p in ckpt_dir.glob("step-*.ckpt")) == [checkpoint_file_name(last)]
    assert not list(ckpt_dir.glob(".*partial"))
    _run(_command(sample_scene, stopped, ITERATIONS - (last + 1), loop_refiner, "--load-dir", str(ckpt_dir)), tmp_path)
    resumed = _final(stopped)

    loop = expected["pipeline"]["datamanager._extra_state"]["loop"]
    assert loop["rounds_done"] == [0, 1, 2] and loop["validation_curve"]  # the window crossed rounds and validations
    assert len(expected["pipeline"]["datamanager._extra_state"]["pool"]["images"]) > 0
    _same(expected["pipeline"], resumed["pipeline"], "pipeline")
    _same(expected["optimizers"], resumed["optimizers"], "optimizers")
    _same(expected["resume"]["torch"], resumed["resume"]["torch"], "torch random state")


def test_a_round_skipped_for_a_non_finite_refinement_is_checkpointed_and_training_goes_on(sample_scene,
                                                                                          lpips_weights_dir, tmp_path):
    from dualdiff3d_ns.refiner import save_refiner
    from dualdiff3d_ns.refiner.testing import tiny_refiner

    refiner = tiny_refiner()
    with torch.no_grad():
        for p in refiner.parameters():
            p.fill_(float("nan"))  # loads fine (the set-up check passes), refines to NaN
    weights = save_refiner(refiner, tmp_path / "nan-refiner")
    out = tmp_path / "out"
    cmd = _command(sample_scene, out, 25, weights, "--steps-per-save", "100000",
                   "--save-only-latest-checkpoint", "False")
    proc = subprocess.run(cmd, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=HANG_S)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-3000:]
    ckpt_dir = out / "sample" / "dualdiff3d" / "run" / "nerfstudio_models"
    flat = "".join(text.split())  # rich wraps long console lines
    assert "round1atstep10skipped(NonFiniteRefinement:non-finiterefineroutput):saved" in flat, text[-3000:]
    assert "step-000000010.ckpt;traininggoeson" in flat and (ckpt_dir / "step-000000010.ckpt").is_file()
    state = read_checkpoint(ckpt_dir / "step-000000024.ckpt")
    history = state["pipeline"]["datamanager._extra_state"]["loop"]["history"]
    assert [h["status"].split(" ")[0] for h in history] == ["skipped"] and history[0]["step"] == 10
