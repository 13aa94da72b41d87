"""kill -9 in the middle of a refinement round, then --load-dir from the last periodic checkpoint: the resumed run
ends with exactly the scene, pool, loop state and optimizer state of an uninterrupted run of the same seed (issue 13).
A round skipped for a non-finite refinement is checkpointed and training goes on."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import torch

from dualdiff3d_ns.checkpoints import checkpoint_file_name, read_checkpoint
from tests.conftest import BIN, SAMPLE_SCENE_DATA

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
         # This early the default refiner's views keep 9-24% of their pixels: let CDW accept them so the pool fills.
         f"{RRO}.cdw.min-kept-fraction", "0.05", f"{RRO}.cdw.min-mean-confidence", "0.3"]
DATA = SAMPLE_SCENE_DATA
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "DUALDIFF3D_DEBUG": ""}


def _command(scene: Path, out: Path, iterations: int, *extra: str) -> list:
    return [str(BIN / "ns-train"), "dualdiff3d", "--data", str(scene), "--output-dir", str(out), "--timestamp", "run",
            "--machine.seed", "3", "--max-num-iterations", str(iterations), *extra, *FLAGS, *DATA]


def _run(cmd: list, cwd: Path) -> None:
    proc = subprocess.run(cmd, cwd=cwd, env=ENV, capture_output=True, text=True, timeout=900)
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


def test_a_run_killed_in_the_rro_phase_resumes_to_the_uninterrupted_result(sample_scene, lpips_weights_dir, tmp_path):
    whole = tmp_path / "whole"
    _run(_command(sample_scene, whole, ITERATIONS), tmp_path)
    expected = _final(whole)

    killed = tmp_path / "killed"
    ckpt_dir = killed / "sample" / "dualdiff3d" / "run" / "nerfstudio_models"
    log = tmp_path / "killed.log"
    with open(log, "w") as stdout:
        proc = subprocess.Popen(_command(sample_scene, killed, ITERATIONS), cwd=tmp_path, stdout=stdout,
                                stderr=subprocess.STDOUT, env={**ENV, "PYTHONUNBUFFERED": "1"})
        # Kill it in its third round (step 50), as soon as that round's first pseudo-view decision is logged.
        deadline = time.time() + 900
        while time.time() < deadline and proc.poll() is None and "round 2 view 0:" not in log.read_text(errors="replace"):
            time.sleep(0.02)
        assert proc.poll() is None, f"the run ended before it could be killed:\n{log.read_text()[-3000:]}"
        proc.send_signal(signal.SIGKILL)  # no handler, no final checkpoint: only what was on disk survives
        proc.wait(timeout=60)
    saved = sorted(p.name for p in ckpt_dir.glob("step-*.ckpt"))
    assert saved == [checkpoint_file_name(3 * SAVE_EVERY)] and not list(ckpt_dir.glob(".*partial")), saved
    last = 3 * SAVE_EVERY
    # nerfstudio trains --max-num-iterations MORE steps after the loaded one.
    _run(_command(sample_scene, killed, ITERATIONS - (last + 1), "--load-dir", str(ckpt_dir)), tmp_path)
    resumed = _final(killed)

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
    cmd = _command(sample_scene, out, 25, f"{RRO}.refiner-weights", str(weights), "--steps-per-save", "100000",
                   "--save-only-latest-checkpoint", "False")
    proc = subprocess.run(cmd, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=900)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-3000:]
    ckpt_dir = out / "sample" / "dualdiff3d" / "run" / "nerfstudio_models"
    flat = "".join(text.split())  # rich wraps long console lines
    assert "round1atstep10skipped(NonFiniteRefinement:non-finiterefineroutput):saved" in flat, text[-3000:]
    assert "step-000000010.ckpt;traininggoeson" in flat and (ckpt_dir / "step-000000010.ckpt").is_file()
    state = read_checkpoint(ckpt_dir / "step-000000024.ckpt")
    history = state["pipeline"]["datamanager._extra_state"]["loop"]["history"]
    assert [h["status"].split(" ")[0] for h in history] == ["skipped"] and history[0]["step"] == 10
