"""Stop signals during ns-train: SIGINT / SIGTERM in set-up exit 2 and leave the run folder as it was; a second
SIGINT in training stops at once with exit status 2. (SIGTERM in training, its checkpoint and the exact resume from
it: tests/test_trainer_resume.py.)"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.conftest import BIN, HANG_S, PROGRESS_ROW as PROGRESS, SAMPLE_SCENE_DATA, digest

pytestmark = pytest.mark.slow

FLAGS = ["--vis", "tensorboard", "--logging.steps-per-log", "1", "--steps-per-save", "100000",
         "--steps-per-eval-image", "100000", "--steps-per-eval-all-images", "100000",
         "--pipeline.datamanager.cache-images", "gpu", "--pipeline.model.rasterizer-backend", "torch",
         "--pipeline.model.num-downscales", "0", "--pipeline.model.num-random", "500"]
DATA = SAMPLE_SCENE_DATA


def _start(cmd, log: Path, cwd: Path, **env: str) -> subprocess.Popen:
    stdout = open(log, "w")
    return subprocess.Popen(cmd, cwd=cwd, stdout=stdout, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "DUALDIFF3D_DEBUG": "", **env})


def _wait_for(proc: subprocess.Popen, log: Path, ready, timeout: float = HANG_S) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if ready(log.read_text(errors="replace")):
            return
        time.sleep(0.2)
    raise AssertionError(f"never ready (exit {proc.poll()}):\n{log.read_text()[-3000:]}")


@pytest.mark.parametrize("sig,earlier", [(signal.SIGINT, False), (signal.SIGTERM, True)],
                         ids=["SIGINT, new run folder", "SIGTERM, an earlier run's folder"])
def test_a_stop_signal_during_set_up_exits_2_and_leaves_the_run_folder_as_it_was(sample_scene, lpips_weights_dir,
                                                                                 tmp_path, sig, earlier):
    out = tmp_path / "outputs"
    run = out / "demo" / "dualdiff3d-plain" / "kept"
    if earlier:
        (run / "nerfstudio_models").mkdir(parents=True)
        (run / "config.yml").write_text("# the earlier run's config\n")
        (run / "nerfstudio_models" / "step-000000099.ckpt").write_bytes(b"checkpoint")
    before = digest(run) if earlier else None
    cmd = [str(BIN / "ns-train"), "dualdiff3d-plain", "--data", str(sample_scene), "--output-dir", str(out),
           "--experiment-name", "demo", "--timestamp", "kept", "--max-num-iterations", "50", *FLAGS, *DATA]
    log = tmp_path / "train.log"
    proc = _start(cmd, log, tmp_path, XDG_CACHE_HOME=str(tmp_path / "cache"))  # no cached points: triangulated now
    # init=triangulated: the model's set-up matches features for seconds after this line
    _wait_for(proc, log, lambda text: "SIFT features per view" in text)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=HANG_S)
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and "Traceback" not in stderr, stderr[-3000:]
    assert lines[-1].startswith(f"ns-train: error: {sig.name} during set-up: stopped before the first iteration; "
                                "the run folder is as it was"), lines[-1]
    if earlier:
        assert digest(run) == before
    else:
        assert not out.exists(), sorted(out.rglob("*"))
    assert not PROGRESS.search(log.read_text(errors="replace"))


def test_a_second_sigint_during_training_stops_at_once_with_exit_status_2(sample_scene, lpips_weights_dir,
                                                                         tmp_path):
    cmd = [str(BIN / "ns-train"), "dualdiff3d-plain", "--data", str(sample_scene), "--output-dir",
           str(tmp_path / "outputs"), "--max-num-iterations", "5000", *FLAGS, "--pipeline.model.init", "random", *DATA]
    log = tmp_path / "train.log"
    proc = _start(cmd, log, tmp_path)
    _wait_for(proc, log, lambda text: any(int(s) >= 3 for s in PROGRESS.findall(text)))
    proc.send_signal(signal.SIGINT)
    # An impatient user: Ctrl-C again and again until the process has gone. Whichever moment a further signal hits
    # (the iteration, the checkpoint, the error line, the interpreter's exit hooks), no traceback may follow.
    deadline = time.time() + HANG_S
    while proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
        try:
            proc.send_signal(signal.SIGINT)
        except ProcessLookupError:
            break
    _, stderr = proc.communicate(timeout=HANG_S)
    lines = [line for line in stderr.splitlines() if line.strip()]
    # nerfstudio's launch() swallows KeyboardInterrupt and exits 0; here either signal ends the run with status 2.
    assert proc.returncode == 2 and "Traceback" not in stderr, stderr[-3000:]
    assert re.match(r"ns-train: error: (second SIGINT at step \d+: stopped at once|SIGINT at step \d+: saved)",
                    lines[-1]), lines[-1]
