"""Shared test set-up: ../shared beside the checkout, and a private torch hub cache for the offline backbones."""

from __future__ import annotations

import functools
import hashlib
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import List, Optional, Sequence

# One intra-op thread per process, the tests' and the console scripts' they start (inherited), unless the caller says
# otherwise: pytest-xdist runs one worker per core, and a second thread per process on a shared core only spin-waits
# (in the first two-worker run the CLI and RRO e2e fixtures' trainings took 144 s each, against 57 s and 38 s serially).
# Set before torch is imported, so that this process's thread pool starts with it too.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

from dualdiff3d_ns.jobs.benchmarks.records import cpu_name
from dualdiff3d_ns.presets import cli_flags, preset_overrides

REPO = Path(__file__).resolve().parents[1]
PROGRESS_ROW = re.compile(r"^\s*(\d+) \(\d+\.\d+%\)", re.MULTILINE)
"""nerfstudio's progress rows (step, percent done): printed from the first iteration on."""
BIN = Path(sys.executable).parent  # the console scripts of this environment (ns-train, dualdiff3d-sample, ...)
SHARED = REPO.parent / "shared"
SAMPLE_SCENE_DATA = ["llff-data", *cli_flags(preset_overrides("sample-scene"), under="pipeline.datamanager.dataparser")]
"""ns-train's dataparser arguments for the sample scene, the sample-scene preset's (its size, its 6 training views)."""

HANG_S = 3600
"""Time limit of one console-script run or wait in the tests: it catches a hang and never measures speed (a 2-core
machine busy with other work runs these processes several times slower than an idle one)."""

# A private TORCH_HOME so tests prove the offline seeding works from nothing, and never touch the user's cache.
# Set at import time: subprocesses (ns-train, ns-eval) inherit it.
os.environ.setdefault("DUALDIFF3D_TEST_TORCH_HOME", tempfile.mkdtemp(prefix="dualdiff3d-torch-home-"))
os.environ["TORCH_HOME"] = os.environ["DUALDIFF3D_TEST_TORCH_HOME"]
os.environ.setdefault("PYTHONUNBUFFERED", "1")
# The offline LPIPS backbones (converted npz files) of ../shared, as a user without network provides them.
if (SHARED / "weights").is_dir():
    os.environ.setdefault("DUALDIFF3D_WEIGHTS_DIR", str(SHARED / "weights"))
# torch >= 2.6 refuses nerfstudio checkpoints without this (ns-eval, ns-viewer, --load-dir).
os.environ.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")


def pytest_terminal_summary(terminalreporter) -> None:
    """The machine the suite ran on, printed last (beside the slowest tests): a slow run can then be told from a slow
    or crowded machine. CI's run of b39f760 took 2,468 s where 5c00208's took 938 s, with little test work added, and
    nothing said which machine either had run on."""
    terminalreporter.write_line(
        f"machine: {os.cpu_count()} CPUs ({cpu_name()}), {len(os.sched_getaffinity(0))} usable, torch "
        f"{torch.__version__} on {torch.get_num_threads()} threads, OMP_NUM_THREADS="
        f"{os.environ.get('OMP_NUM_THREADS', 'unset')}, load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}, "
        f"pytest-xdist workers {getattr(terminalreporter.config.option, 'numprocesses', None) or 'none'}")


def digest(path: Path) -> str:
    """Hash of a file or of a folder's every file (names and contents)."""
    sha = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        sha.update(str(file.relative_to(path.parent)).encode())
        sha.update(file.read_bytes())
    return sha.hexdigest()


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or skip the test with the reason when it is absent (e.g. outside CI)."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (the read-only ../shared folder beside the checkout)")
    return path


OPEN3D_SYSTEM_PACKAGE = "libusb-1.0-0"
"""The Debian / Ubuntu package of the system library (libusb-1.0.so.0) that open3d's import needs; pip cannot
install it, .ci/run installs it with apt-get."""


@functools.lru_cache(maxsize=None)
def _open3d_import_error() -> Optional[str]:
    try:
        import open3d  # noqa: F401
    except ImportError as err:
        return str(err)
    return None


def constant_image_psnr(train: Sequence[Path], test: Sequence[Path]) -> float:
    """A trained model's baseline: the test images' PSNR (dB, the mean over the images, as ns-eval reports it) of one
    constant image, the mean colour of the training images, i.e. of a model that learned only the average colour."""
    import numpy as np
    from PIL import Image

    def pixels(path: Path):
        return np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255

    colour = np.mean([pixels(path).reshape(-1, 3).mean(axis=0) for path in train], axis=0)
    return float(np.mean([-10 * np.log10(np.mean((pixels(path) - colour) ** 2)) for path in test]))


def needs_open3d() -> None:
    """Skip the test, naming the system library and its package, where open3d does not import: nerfstudio reads SfM
    points and `ns-export` writes its files with open3d, whose import needs libusb-1.0 beside the pip packages."""
    error = _open3d_import_error()
    if error is not None:
        pytest.skip(f"open3d does not import ({error}): it needs the system library libusb-1.0, "
                    f"`apt-get install {OPEN3D_SYSTEM_PACKAGE}` (.ci/run installs it)")


@pytest.fixture(scope="session")
def lpips_weights_dir() -> Path:
    return shared_path("weights")


@pytest.fixture(scope="module")
def one_cpu_thread():
    """Tiny models on 2 shared cores: a second intra-op thread only adds spin-waiting (100x slower under load)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def seeded_generator(seed: int = 0):
    """A CPU torch.Generator with a fixed seed (reproducible sampling in tests)."""
    import torch

    return torch.Generator().manual_seed(seed)


def run_cli(cmd: List[str], cwd: Path, timeout: float = HANG_S) -> subprocess.CompletedProcess:
    """Run a console script; on failure the assertion shows the tail of its output."""
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=os.environ.copy())
    assert proc.returncode == 0, f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc


@pytest.fixture(scope="session")
def loop_refiner(tmp_path_factory) -> Path:
    """Refiner weights (a folder for rro.refiner_weights) for the tests that run the RRO loop end to end: they test
    the loop's mechanics, not refinement, so they use refiner/testing.py's fast tiny stand-in rather than the
    embedded refiner (whose TAEF2 decoding made them about 1.5x slower)."""
    from dualdiff3d_ns.refiner import save_refiner
    from dualdiff3d_ns.refiner.testing import loop_test_refiner

    return save_refiner(loop_test_refiner(), tmp_path_factory.mktemp("loop-refiner") / "tiny")


@pytest.fixture(scope="session")
def sample_scene(tmp_path_factory) -> Path:
    """The embedded sample scene (24 views, 160x120), written once per test session by its console script."""
    scene = tmp_path_factory.mktemp("sample-scene") / "sample"
    run_cli([str(BIN / "dualdiff3d-sample"), str(scene)], cwd=scene.parent)
    assert (scene / "poses_bounds.npy").is_file()
    return scene
