"""SIGTERM during ns-train: the iteration in progress finishes, a checkpoint of the last finished iteration is
written, the run ends with one line naming it, and --load-dir resumes from it."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from dualdiff3d_ns.checkpoints import checkpoint_file_name
from tests.conftest import BIN, PROGRESS_ROW as PROGRESS, SAMPLE_SCENE_DATA, digest, run_cli

pytestmark = pytest.mark.slow

FLAGS = ["--vis", "tensorboard", "--logging.steps-per-log", "1", "--steps-per-save", "100000",
         "--steps-per-eval-image", "100000", "--steps-per-eval-all-images", "100000",
         "--pipeline.datamanager.cache-images", "gpu", "--pipeline.model.rasterizer-backend", "torch",
         "--pipeline.model.num-downscales", "0", "--pipeline.model.num-random", "500"]
DATA = SAMPLE_SCENE_DATA


def test_sigterm_saves_the_last_finished_iteration_and_the_run_resumes_from_it(sample_scene, lpips_weights_dir,
                                                                               tmp_path):
    out = tmp_path / "outputs"
    cmd = [str(BIN / "ns-train"), "dualdiff3d-plain", "--data", str(sample_scene), "--output-dir", str(out),
           "--timestamp", "sig", "--max-num-iterations", "5000", *FLAGS, *DATA]
    log = tmp_path / "train.log"
    with open(log, "w") as stdout:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=stdout, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "DUALDIFF3D_DEBUG": ""})
        deadline = time.time() + 600
        while time.time() < deadline and proc.poll() is None:
            steps = [int(s) for s in PROGRESS.findall(log.read_text(errors="replace"))]
            if steps and max(steps) >= 10:
                break
            time.sleep(1)
        assert proc.poll() is None, f"training ended early:\n{log.read_text()[-3000:]}"
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=300)
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and "Traceback" not in stderr, stderr[-3000:]
    match = re.match(r"ns-train: error: SIGTERM at step (\d+): saved (\S+step-(\d+)\.ckpt); resume", lines[-1])
    assert match, lines[-1]
    step, path, saved = int(match.group(1)), Path(match.group(2)), int(match.group(3))
    assert saved == step - 1 and step >= 10 and path.is_file()
    state = torch.load(path, map_location="cpu", weights_only=False)
    assert state["step"] == saved and "_model.gauss_params.means" in state["pipeline"]

    # Resume: nerfstudio trains --max-num-iterations more steps after the loaded one.
    run_cli(cmd[:-len(FLAGS) - len(DATA)][:-2] + ["--max-num-iterations", "3", "--load-dir", str(path.parent),
                                                  *FLAGS, *DATA], timeout=600, cwd=tmp_path)
    final = sorted(path.parent.glob("step-*.ckpt"))[-1]
    assert final.name == checkpoint_file_name(saved + 3)


def _start(cmd, log: Path, cwd: Path, **env: str) -> subprocess.Popen:
    stdout = open(log, "w")
    return subprocess.Popen(cmd, cwd=cwd, stdout=stdout, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "DUALDIFF3D_DEBUG": "", **env})


def _wait_for(proc: subprocess.Popen, log: Path, ready, timeout: float = 600) -> None:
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
    _, stderr = proc.communicate(timeout=300)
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
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
        try:
            proc.send_signal(signal.SIGINT)
        except ProcessLookupError:
            break
    _, stderr = proc.communicate(timeout=300)
    lines = [line for line in stderr.splitlines() if line.strip()]
    # nerfstudio's launch() swallows KeyboardInterrupt and exits 0; here either signal ends the run with status 2.
    assert proc.returncode == 2 and "Traceback" not in stderr, stderr[-3000:]
    assert re.match(r"ns-train: error: (second SIGINT at step \d+: stopped at once|SIGINT at step \d+: saved)",
                    lines[-1]), lines[-1]
