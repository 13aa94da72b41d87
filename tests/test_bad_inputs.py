"""Bad inputs stop at start-up with ONE line naming the file or field, no traceback, and change nothing (issue 13).

Each case runs the real console script (ns-train, dualdiff3d-train, dualdiff3d-refine, dualdiff3d-sample,
dualdiff3d-seed-weights) on a damaged copy of the sample scene. Every case fails before the first iteration, so the
cost is the scripts' start-up (~25 s of imports on a busy core); the cases run a few at a time in one module
fixture and each test then reads its result.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import re
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import pytest
from PIL import Image

from dualdiff3d_ns.refiner import DEFAULT_WEIGHTS_DIR
from tests.conftest import BIN

pytestmark = pytest.mark.slow

PARALLEL = 3  # subprocesses at once: start-up is mostly imports, partly waiting on the disk
TIMEOUT_S = 300
NS_FLAGS = ["--vis", "tensorboard", "--max-num-iterations", "2", "--pipeline.model.rasterizer-backend", "torch"]
LLFF_TINY = ["llff-data", "--downscale-factor", "1"]  # the sample scene is written at its final size in images/


@dataclass
class Case:
    cmd: List[str]
    expect: List[str]
    """Substrings the last stderr line must hold (the file / field it names)."""
    watched: List[Path]
    """Folders or files that must be bit-identical after the run."""
    env: Dict[str, str] = field(default_factory=dict)
    cwd: Optional[Path] = None
    prog: str = ""
    """The script name the line starts with (`<prog>: error: `); default: the command's first word."""


def digest(path: Path) -> str:
    """Hash of a file or of a folder's every file (names and contents)."""
    sha = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        sha.update(str(file.relative_to(path.parent)).encode())
        sha.update(file.read_bytes())
    return sha.hexdigest()


def _copy(sample: Path, root: Path, name: str) -> Path:
    target = root / name
    shutil.copytree(sample, target)
    return target


def _first_image(scene: Path) -> Path:
    return sorted((scene / "images").iterdir())[0]


def _edit_poses(scene: Path, edit) -> None:
    rows = np.load(scene / "poses_bounds.npy")
    rows = edit(rows)
    np.save(scene / "poses_bounds.npy", rows)


def _build_cases(sample: Path, root: Path) -> Dict[str, Case]:
    out = root / "outputs"
    ns_train, dd_train = str(BIN / "ns-train"), str(BIN / "dualdiff3d-train")
    refine, make_sample = str(BIN / "dualdiff3d-refine"), str(BIN / "dualdiff3d-sample")
    cases: Dict[str, Case] = {}

    def train_case(name: str, scene: Path, expect: List[str], script: str = "dualdiff3d-train", extra=()) -> None:
        if script == "dualdiff3d-train":
            cmd = [dd_train, "sample-scene", "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, *extra]
        else:
            cmd = [ns_train, script, "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, *extra, *LLFF_TINY]
        cases[name] = Case(cmd, expect, [scene], prog="dualdiff3d-train" if script == "dualdiff3d-train" else "ns-train")

    # --- the scene folder
    train_case("missing data folder", root / "no-such-scene", ["no-such-scene: data directory not found"])
    scene = _copy(sample, root, "no-poses")
    (scene / "poses_bounds.npy").unlink()
    train_case("poses_bounds.npy missing", scene, ["poses_bounds.npy: not found"], script="dualdiff3d-plain")

    # --- images
    scene = _copy(sample, root, "truncated-png")
    victim = sorted((scene / "images").iterdir())[5]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # header intact: a verify() passes
    train_case("truncated PNG", scene, [f"images/{victim.name}: unreadable image"])

    scene = _copy(sample, root, "truncated-jpeg")
    for png in sorted((scene / "images").iterdir()):  # the same scene as JPEGs, one of them cut short
        with Image.open(png) as image:
            image.convert("RGB").save(png.with_suffix(".jpg"), quality=90)
        png.unlink()
    victim = sorted((scene / "images").iterdir())[7]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size * 2 // 3])
    train_case("truncated JPEG", scene, [f"images/{victim.name}: unreadable image"], script="dualdiff3d-plain")

    scene = _copy(sample, root, "sixteen-bit")
    victim = sorted((scene / "images").iterdir())[3]
    with Image.open(victim) as image:
        gray = np.asarray(image.convert("L"), dtype=np.uint16) * 257
    Image.fromarray(gray).save(victim)
    train_case("16-bit PNG", scene, [f"images/{victim.name}: 16-bit image"])

    scene = _copy(sample, root, "rgba")
    victim = sorted((scene / "images").iterdir())[2]
    with Image.open(victim) as image:
        rgba = np.asarray(image.convert("RGBA")).copy()
    rgba[:10, :10, 3] = 0
    Image.fromarray(rgba).save(victim)
    train_case("RGBA with transparent pixels", scene, [f"images/{victim.name}: RGBA image with transparent pixels"])

    scene = _copy(sample, root, "odd-first")
    victim = _first_image(scene)
    with Image.open(victim) as image:
        image.resize((image.width // 2, image.height // 2)).save(victim)
    train_case("only the first image of another size", scene, [f"images/{victim.name}: image is 80x60"])


    # --- poses
    def zero_rotation(rows):
        rows[4, :15] = np.concatenate([np.zeros((3, 3)), rows[4, :15].reshape(3, 5)[:, 3:]], axis=1).ravel()
        return rows

    scene = _copy(sample, root, "zero-rotation")
    _edit_poses(scene, zero_rotation)
    train_case("degenerate (all-zero) rotation", scene, ["poses_bounds.npy: the pose of image 4", "invalid rotation"])


    # --- config values
    scene = _copy(sample, root, "config-values")  # one valid scene shared by the config cases
    train_case("num_random 0 (ns-train dualdiff3d)", scene, ["pipeline.model.num_random=0"], script="dualdiff3d",
               extra=["--pipeline.model.num-random", "0"])
    cases["too many training views"] = Case(
        [ns_train, "dualdiff3d-plain", "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, *LLFF_TINY,
         "--split.num-train-views", "30"], ["split.num_train_views=30"], [scene], prog="ns-train")

    # --- refiner weights: loaded once at set-up (rro.check_refiner_at_setup), not first read at the first round
    scene = _copy(sample, root, "refiner-weights")
    weights = root / "refiner-truncated"
    shutil.copytree(DEFAULT_WEIGHTS_DIR, weights)
    tensors = weights / "model.safetensors"
    tensors.write_bytes(tensors.read_bytes()[: tensors.stat().st_size // 2])
    flag = "--pipeline.datamanager.rro.refiner-weights"
    cases["truncated refiner weights"] = Case(
        [dd_train, "sample-scene", "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, flag, str(weights)],
        ["refiner-truncated/model.safetensors: not a readable safetensors file"], [scene, weights])
    cases["refiner weights file given for its folder"] = Case(
        [dd_train, "sample-scene", "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, flag, str(tensors)],
        ["model.safetensors: this is one file of a weights folder; give the folder", "refiner-truncated"],
        [scene, weights])
    notes = root / "notes.pkl"
    notes.write_bytes(pickle.dumps({"notes": Case(["x"], [], [])}))
    cases["a .pkl that is not a Difix checkpoint"] = Case(
        [dd_train, "sample-scene", "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, flag, str(notes)],
        ["notes.pkl: not a readable Difix training checkpoint (torch's weights-only reader refused it"],
        [scene, notes])

    # --- the LPIPS backbone: neither cached nor convertible (offline) -> stopped at model set-up, not at the first eval
    scene = _copy(sample, root, "no-backbone")
    cases["LPIPS backbone missing"] = Case(
        [ns_train, "dualdiff3d-plain", "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, *LLFF_TINY],
        ["alexnet ImageNet weights for LPIPS are missing", "DUALDIFF3D_WEIGHTS_DIR"], [scene],
        env={"TORCH_HOME": str(root / "empty-torch-home-train"), "DUALDIFF3D_WEIGHTS_DIR": ""}, prog="ns-train")

    # --- nothing overwritten: a failing start in an existing run folder keeps that run's config.yml
    good_run = out / "demo" / "dualdiff3d-plain" / "demo"
    good_run.mkdir(parents=True)
    (good_run / "config.yml").write_text("# the good run's config\n")
    (good_run / "nerfstudio_models").mkdir()
    (good_run / "nerfstudio_models" / "step-000000299.ckpt").write_bytes(b"checkpoint")
    broken = _copy(sample, root, "reused-run")
    (_first_image(broken)).write_bytes(b"")
    cases["failing start reusing --timestamp"] = Case(
        [ns_train, "dualdiff3d-plain", "--data", str(broken), "--output-dir", str(out), "--experiment-name", "demo",
         "--timestamp", "demo", *NS_FLAGS, *LLFF_TINY],
        [f"images/{_first_image(broken).name}: unreadable image"], [broken, good_run], prog="ns-train")

    # --- --load-dir: a truncated checkpoint, or a folder without any, is one line naming the file / folder
    resume_scene = _copy(sample, root, "resume")
    bad_ckpts = root / "bad-checkpoints"
    bad_ckpts.mkdir()
    (bad_ckpts / "step-000000099.ckpt").write_bytes(b"PK\x03\x04 truncated")
    cases["truncated --load-dir checkpoint"] = Case(
        [ns_train, "dualdiff3d-plain", "--data", str(resume_scene), "--output-dir", str(out), *NS_FLAGS,
         "--load-dir", str(bad_ckpts), *LLFF_TINY],
        ["step-000000099.ckpt: unreadable checkpoint"], [resume_scene, bad_ckpts], prog="ns-train")
    cases["--load-step that is not in --load-dir"] = Case(
        [ns_train, "dualdiff3d-plain", "--data", str(resume_scene), "--output-dir", str(out), *NS_FLAGS,
         "--load-dir", str(bad_ckpts), "--load-step", "150", *LLFF_TINY],
        ["step-000000150.ckpt: no such checkpoint (steps there: 99)"], [resume_scene, bad_ckpts], prog="ns-train")
    no_ckpts = root / "no-checkpoints"
    no_ckpts.mkdir()
    (no_ckpts / "notes.txt").write_text("not a checkpoint\n")  # nerfstudio would fail parsing this file name
    cases["--load-dir without checkpoints"] = Case(
        [ns_train, "dualdiff3d-plain", "--data", str(resume_scene), "--output-dir", str(out), *NS_FLAGS,
         "--load-dir", str(no_ckpts), *LLFF_TINY],
        ["no-checkpoints: no step-NNNNNNNNN.ckpt checkpoint"], [resume_scene, no_ckpts], prog="ns-train")

    # --- dualdiff3d-refine never writes over its inputs
    refine_dir = _copy(sample, root, "refine")
    image = _first_image(refine_dir)
    cases["refine --out is --input"] = Case(
        [refine, "--input", str(image), "--ref", str(image), "--out", str(image), "--mode", "difix"],
        ["--out", "is the --input file", image.name], [refine_dir])
    cases["refine --out is --input spelled another way"] = Case(
        [refine, "--input", str(image), "--out", f"images/../images/{image.name}", "--mode", "difix"],
        ["is the --input file"], [refine_dir], cwd=refine_dir)
    cases["refine --out is --ref"] = Case(
        [refine, "--input", str(image), "--ref", str(sorted((refine_dir / "images").iterdir())[1]),
         "--out", str(sorted((refine_dir / "images").iterdir())[1])],
        ["is the --ref file"], [refine_dir])

    # --- the small scripts
    sample_out = root / "sample-out"
    cases["dualdiff3d-sample --num-views 1"] = Case([make_sample, str(sample_out), "--num-views", "1"],
                                                    ["--num-views must be >= 2"], [sample_out])
    empty = root / "no-weights"
    empty.mkdir()
    cases["dualdiff3d-seed-weights from an empty folder"] = Case(
        [str(BIN / "dualdiff3d-seed-weights"), "--weights-dir", str(empty), "--backbones", "alexnet"],
        ["lpips_alexnet"], [empty], env={"TORCH_HOME": str(root / "empty-torch-home")})
    return cases


def _run(case: Case) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DUALDIFF3D_DEBUG": "", **case.env}
    return subprocess.run(case.cmd, cwd=case.cwd, capture_output=True, text=True, timeout=TIMEOUT_S, env=env)


@pytest.fixture(scope="module")
def scenes(sample_scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("bad-inputs")
    os.environ.setdefault("XDG_CACHE_HOME", str(root / "cache"))  # llff-data's downscale cache, never the user's
    cases = _build_cases(sample_scene, root)
    before = {name: [digest(p) if p.exists() else None for p in case.watched] for name, case in cases.items()}
    with ThreadPoolExecutor(max_workers=PARALLEL) as pool:
        procs = dict(zip(cases, pool.map(_run, cases.values())))
    after = {name: [digest(p) if p.exists() else None for p in case.watched] for name, case in cases.items()}
    return {name: (cases[name], procs[name], before[name], after[name]) for name in cases}


CASE_NAMES = [
    "missing data folder", "poses_bounds.npy missing", "truncated PNG", "truncated JPEG", "16-bit PNG",
    "RGBA with transparent pixels", "only the first image of another size", "degenerate (all-zero) rotation",
    "num_random 0 (ns-train dualdiff3d)", "too many training views", "failing start reusing --timestamp",
    "refine --out is --input", "refine --out is --input spelled another way", "refine --out is --ref",
    "dualdiff3d-sample --num-views 1", "dualdiff3d-seed-weights from an empty folder", "LPIPS backbone missing",
    "truncated refiner weights", "refiner weights file given for its folder", "a .pkl that is not a Difix checkpoint",
    "truncated --load-dir checkpoint", "--load-dir without checkpoints", "--load-step that is not in --load-dir",
]


@pytest.mark.parametrize("name", CASE_NAMES)
def test_a_bad_input_stops_with_one_line_and_changes_nothing(scenes, name):
    case, proc, before, after = scenes[name]
    shown = f"{' '.join(case.cmd)}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"
    assert proc.returncode == 2, shown
    assert "Traceback (most recent call last)" not in proc.stderr + proc.stdout, shown
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    prog = case.prog or Path(case.cmd[0]).name
    assert lines and re.match(rf"^{re.escape(prog)}: error: \S", lines[-1]), shown
    for part in case.expect:
        assert part in lines[-1], shown
    assert before == after, f"inputs changed: {case.watched}"


def test_every_case_is_checked(scenes):
    assert sorted(scenes) == sorted(CASE_NAMES)


def test_the_good_run_folder_is_untouched_by_a_failing_start(scenes):
    case, proc, _, _ = scenes["failing start reusing --timestamp"]
    good_run = case.watched[1]
    assert (good_run / "config.yml").read_text() == "# the good run's config\n"
    assert sorted(p.name for p in good_run.iterdir()) == ["config.yml", "nerfstudio_models"]


def test_debug_shows_the_traceback(sample_scene, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DUALDIFF3D_DEBUG": "1"}
    proc = subprocess.run([str(BIN / "dualdiff3d-sample"), str(tmp_path / "s"), "--num-views", "1"],
                          capture_output=True, text=True, timeout=TIMEOUT_S, env=env)
    assert proc.returncode != 0
    assert "Traceback (most recent call last)" in proc.stderr and "--num-views must be >= 2" in proc.stderr
