"""Bad inputs stop at start-up with ONE line naming the file or field, no traceback, before the first iteration,
and change nothing (issues 13 and 24).

Each case runs a console script (ns-train, dualdiff3d-train, dualdiff3d-refine, dualdiff3d-sample,
dualdiff3d-seed-weights) on a damaged copy of the sample scene or a tiny scene of another layout. One case of each of
our own scripts runs as a process of its own (~25 s of imports on a busy core), so that its line is seen alone on a
fresh process's stderr, before any library warning has fired; every other case runs one after another in one more
process (tests/cli_batch.py: the entry-point function with sys.argv set, as the script runs it), so that each costs
its own start-up work only. Each test then reads its case's result.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import pytest
from PIL import Image

from dualdiff3d_ns.paper import DIFIX_HUB_ID
from dualdiff3d_ns.refiner import EMBEDDED_PURPOSE, EMBEDDED_WEIGHTS_DIR
from tests.conftest import BIN, HANG_S, PROGRESS_ROW, SHARED, digest
from tests.test_data_sparse_parsers import make_blender, make_nerfstudio

pytestmark = pytest.mark.slow

PARALLEL = 3  # subprocesses at once: start-up is mostly imports, partly waiting on the disk
OWN_PROCESS = ["missing data folder", "refine --out is --input", "dualdiff3d-sample --num-views 1",
               "dualdiff3d-seed-weights from an empty folder"]
"""The cases run as a process of their own: one per script of ours (dualdiff3d-train, -refine, -sample, -seed-weights)."""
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
    gone: List[Path] = field(default_factory=list)
    """Paths the failed start must not leave behind (the run folder it would have made)."""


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

    def train_case(name: str, scene: Path, expect: List[str], script: str = "dualdiff3d-train", extra=(),
                   env=None) -> None:
        if script == "dualdiff3d-train":
            cmd = [dd_train, "sample-scene", "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, *extra]
        else:
            cmd = [ns_train, script, "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, *extra, *LLFF_TINY]
        cases[name] = Case(cmd, expect, [scene], env=env or {},
                           prog="dualdiff3d-train" if script == "dualdiff3d-train" else "ns-train")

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
               extra=["--pipeline.model.num-random", "0", "--pipeline.datamanager.rro.refiner-weights", "embedded"])
    # The default weights (Difix by hub id) in no cache (XDG_CACHE_HOME is the suite's: HF_HOME under it) and offline.
    train_case("default Difix weights not in the Hugging Face cache, offline", scene,
               [f"rro.refiner_weights {DIFIX_HUB_ID}: not in the Hugging Face cache", "refiner-weights DIR",
                f"refiner-weights embedded: {EMBEDDED_PURPOSE}", "ns-train dualdiff3d-plain"], script="dualdiff3d",
               env={"HF_HUB_OFFLINE": "1"})
    cases["too many training views"] = Case(
        [ns_train, "dualdiff3d-plain", "--data", str(scene), "--output-dir", str(out), *NS_FLAGS, *LLFF_TINY,
         "--split.num-train-views", "30"], ["split.num_train_views=30"], [scene], prog="ns-train")

    # --- refiner weights: loaded once at set-up (rro.check_refiner_at_setup), not first read at the first round
    scene = _copy(sample, root, "refiner-weights")
    weights = root / "refiner-truncated"
    shutil.copytree(EMBEDDED_WEIGHTS_DIR, weights)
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


def _build_batch_cases(sample: Path, root: Path) -> Dict[str, Case]:
    """Issue 24's cases: camera sanity in every dataparser, late failures moved to set-up, refiner values, damaged
    LPIPS backbones and run configs, dualdiff3d-refine's output path, and interrupts' neighbours."""
    out = root / "outputs"
    cases: Dict[str, Case] = {}

    def slug(name: str) -> str:  # the case's experiment name: its run folder, which must not be left behind
        return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")

    def train(name: str, scene: Path, expect: List[str], parser: List[str], method: str = "dualdiff3d-plain",
              extra=(), env=None, watched=None) -> None:
        cmd = ["ns-train", method, "--data", str(scene), "--output-dir", str(out), "--experiment-name", slug(name),
               *NS_FLAGS, "--pipeline.model.init", "random", *extra, *parser]
        cases[name] = Case(cmd, expect, watched or [scene], env=env or {}, prog="ns-train",
                           gone=[out / slug(name)])

    def preset(name: str, scene: Path, expect: List[str], extra=(), env=None) -> None:
        cmd = ["dualdiff3d-train", "sample-scene", "--data", str(scene), "--output-dir", str(out),
               "--experiment-name", slug(name), *NS_FLAGS, *extra]
        cases[name] = Case(cmd, expect, [scene], env=env or {}, gone=[out / slug(name)])

    # --- camera sanity: LLFF (the sample scene's layout)
    scene = _copy(sample, root, "duplicated-pose")
    _edit_poses(scene, lambda rows: np.concatenate([rows[:3], rows[2:3], rows[4:]]))
    train("llff: two images with the same pose", scene, ["poses_bounds.npy: images 2", "and 3", "same position"],
          LLFF_TINY)
    scene = _copy(sample, root, "one-position")

    def one_position(rows):
        poses = rows[:, :15].reshape(-1, 3, 5)
        poses[:, :, 3] = poses[0, :, 3]
        rows[:, :15] = poses.reshape(-1, 15)
        return rows

    _edit_poses(scene, one_position)
    train("llff: every camera at one position", scene, ["poses_bounds.npy: all 24 cameras are at one position"],
          LLFF_TINY)
    scene = _copy(sample, root, "unpadded-names")
    for i, image in enumerate(sorted((scene / "images").iterdir())):
        image.rename(image.with_name(f"img{i + 1}.png"))
    train("llff: numbered names whose text order is not their numeric order", scene,
          ["images/: image names sort differently as text (img10.png before img2.png)", "zero-padded"], LLFF_TINY)

    # --- camera sanity: nerfstudio-sparse (transforms.json)
    def nerfstudio(name: str, edit=None, **meta) -> Path:
        scene = make_nerfstudio(root / name, **meta)
        if edit is not None:
            data = json.loads((scene / "transforms.json").read_text())
            edit(data)
            (scene / "transforms.json").write_text(json.dumps(data))
        return scene

    train("nerfstudio-sparse: zero focal length", nerfstudio("zero-focal", fl_x=0.0),
          ["transforms.json: the camera of image 0 (frame_000.png) has focal length fx = 0"], ["nerfstudio-sparse"])
    train("nerfstudio-sparse: NaN focal length", nerfstudio("nan-focal", fl_y=float("nan")),
          ["has focal length fy = nan"], ["nerfstudio-sparse"])
    train("nerfstudio-sparse: negative principal point", nerfstudio("negative-cx", cx=-8.0),
          ["has principal point cx = -8"], ["nerfstudio-sparse"])
    train("nerfstudio-sparse: images smaller than the intrinsics say", nerfstudio("wrong-size", w=32, h=24),
          ["images/frame_", "image is 16x12 but transforms.json gives its camera 32x24"], ["nerfstudio-sparse"])

    def duplicate(data):
        data["frames"][4]["transform_matrix"] = data["frames"][5]["transform_matrix"]

    train("nerfstudio-sparse: two frames with the same pose", nerfstudio("duplicated-frame", edit=duplicate),
          ["transforms.json: images 6 (frame_006.png) and 7 (frame_007.png) are taken from the same position"],
          ["nerfstudio-sparse"])

    # --- camera sanity: blender-sparse
    scene = make_blender(root / "zero-angle", {"train": 5})
    meta = json.loads((scene / "transforms_train.json").read_text())
    (scene / "transforms_train.json").write_text(json.dumps({**meta, "camera_angle_x": 0.0}))
    train("blender-sparse: zero field of view", scene, ["transforms_train.json: camera_angle_x = 0"],
          ["blender-sparse"])
    scene = make_blender(root / "odd-image", {"train": 5})
    Image.fromarray(np.full((16, 16, 4), 255, np.uint8), "RGBA").save(scene / "train" / "r_1.png")
    train("blender-sparse: an image of another size than the first", scene,
          ["train/r_1.png: image is 16x16 but transforms_*.json gives its camera 8x8"], ["blender-sparse"])

    # --- what used to fail in the first iteration fails in set-up, and the earlier run's folder stays as it was
    good_run = out / "earlier" / "dualdiff3d-plain" / "kept"
    (good_run / "nerfstudio_models").mkdir(parents=True)
    (good_run / "config.yml").write_text("# the earlier run's config\n")
    (good_run / "dataparser_transforms.json").write_text("{}\n")
    (good_run / "nerfstudio_models" / "step-000000299.ckpt").write_bytes(b"checkpoint")
    scene = _copy(sample, root, "backend")
    cases["rasterizer backend gsplat on a CPU machine, in an earlier run's folder"] = Case(
        ["ns-train", "dualdiff3d-plain", "--data", str(scene), "--output-dir", str(out), "--experiment-name",
         "earlier", "--timestamp", "kept", *NS_FLAGS, "--pipeline.model.init", "random",
         "--pipeline.model.rasterizer-backend", "gsplat", "--machine.device-type", "cpu", *LLFF_TINY],
        ["gsplat 1.4.0 runs on CUDA tensors only"], [scene, good_run], prog="ns-train")

    scene = _copy(sample, root, "output-dir")
    (root / "outputs-file").write_text("not a folder\n")
    cases["--output-dir is a file"] = Case(
        ["ns-train", "dualdiff3d-plain", "--data", str(scene), "--output-dir", str(root / "outputs-file"), *NS_FLAGS,
         "--pipeline.model.init", "random", *LLFF_TINY], ["--output-dir", "outputs-file is a file, not a folder"],
        [scene, root / "outputs-file"], prog="ns-train")

    # --- rro.refiner.* values no refiner accepts: one line at set-up, not a traceback at the first round
    scene = _copy(sample, root, "refiner-values")
    flag = "--pipeline.datamanager.rro.refiner."
    for field_name, value, expect in [("timestep", "1000", "rro.refiner.timestep must be an integer in [0, 999]"),
                                      ("gamma", "-1", "rro.refiner.gamma must be a finite number >= 0"),
                                      ("noise-strength", "1.5", "rro.refiner.noise_strength must be in [0, 1]"),
                                      ("pad-multiple", "0", "rro.refiner.pad_multiple must be >= 1"),
                                      ("sdpa-backends", "FAST", "rro.refiner.sdpa_backends: unknown SDPBackend")]:
        preset(f"rro.refiner.{field_name} {value}", scene, [expect], extra=[f"{flag}{field_name}", value])

    # --- damaged LPIPS backbones (model set-up reads them)
    weights = root / "truncated-npz"
    weights.mkdir()
    npz = SHARED / "weights" / "lpips_alexnet.npz"
    (weights / "lpips_alexnet.npz").write_bytes(npz.read_bytes()[:4096])
    scene = _copy(sample, root, "lpips")
    train("a truncated lpips_alexnet.npz", scene, ["lpips_alexnet.npz: unreadable npz"], LLFF_TINY,
          env={"TORCH_HOME": str(root / "empty-torch-home-npz"), "DUALDIFF3D_WEIGHTS_DIR": str(weights)},
          watched=[scene, weights])
    cache = root / "truncated-cache" / "hub" / "checkpoints"
    cache.mkdir(parents=True)
    (cache / "alexnet-owt-7be5be79.pth").write_bytes(b"PK\x03\x04" + b"\0" * 4096)
    train("a truncated cached AlexNet backbone", scene,
          ["alexnet-owt-7be5be79.pth: unreadable cached LPIPS backbone"], LLFF_TINY,
          env={"TORCH_HOME": str(root / "truncated-cache")}, watched=[scene, cache])
    seed = ["dualdiff3d-seed-weights", "--backbones", "alexnet"]
    cases["dualdiff3d-seed-weights from a truncated npz"] = Case(
        [*seed, "--weights-dir", str(weights)], ["lpips_alexnet.npz: unreadable npz"], [weights],
        env={"TORCH_HOME": str(root / "empty-torch-home-seed")})
    cases["dualdiff3d-seed-weights over a truncated cached file"] = Case(
        seed, ["unreadable cached LPIPS backbone", "delete it"], [cache],
        env={"TORCH_HOME": str(root / "truncated-cache")})

    # --- run configs given to dualdiff3d-train --load-config
    configs = root / "run-configs"
    configs.mkdir()
    (configs / "not-yaml.yml").write_text("pipeline: [unclosed\n")
    (configs / "other.yml").write_text("a: 1\n")
    for name, target, expect in [("not YAML", configs / "not-yaml.yml", "not-yaml.yml: unreadable run config"),
                                 ("a folder", configs, "run-configs: a folder; give the run's config.yml"),
                                 ("another YAML", configs / "other.yml", "other.yml: not a nerfstudio run config")]:
        cases[f"--load-config: {name}"] = Case(
            ["dualdiff3d-train", "sample-scene", "--data", str(sample), "--output-dir", str(out), *NS_FLAGS,
             "--load-config", str(target)], [expect], [configs])

    # --- dualdiff3d-refine checks its output before any work
    refine_dir = _copy(sample, root, "refine-out")
    image = _first_image(refine_dir)
    (root / "a-file").write_text("x")
    refine = ["dualdiff3d-refine", "--input", str(image), "--mode", "difix", "--out"]
    for name, target, expect in [
            ("--out without an image extension", root / "refined.txt", "must end in an image extension"),
            ("--out inside a file", root / "a-file" / "refined.png", "a-file is a file, not a folder"),
            ("--out is a folder", refine_dir, "is a folder; give an image file name")]:
        cases[f"refine {name}"] = Case([*refine, str(target)], [expect], [refine_dir, root / "a-file"])
    cases["refine --input is a folder"] = Case(
        ["dualdiff3d-refine", "--input", str(refine_dir / "images"), "--mode", "difix", "--out",
         str(root / "from-folder.png")], ["--input", "is a folder; give one image file"], [refine_dir],
        gone=[root / "from-folder.png"])
    return cases


def _run_batch(cases: Dict[str, Case], work: Path) -> Dict[str, subprocess.CompletedProcess]:
    """Every batch case in one interpreter (tests/cli_batch.py); results shaped like subprocess.run's."""
    names = list(cases)
    spec = [{"prog": Path(cases[n].cmd[0]).name, "args": cases[n].cmd[1:], "env": cases[n].env,
             "cwd": str(cases[n].cwd) if cases[n].cwd else None} for n in names]
    (work / "cases.json").write_text(json.dumps(spec))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DUALDIFF3D_DEBUG": ""}
    proc = subprocess.run(
        [sys.executable, "-m", "tests.cli_batch", str(work / "cases.json"), str(work / "results.json")],
        cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=HANG_S, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((work / "results.json").read_text())
    return {n: subprocess.CompletedProcess(cases[n].cmd, r["returncode"], r["stdout"], r["stderr"])
            for n, r in zip(names, results)}


def _run(case: Case) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DUALDIFF3D_DEBUG": "", **case.env}
    return subprocess.run(case.cmd, cwd=case.cwd, capture_output=True, text=True, timeout=HANG_S, env=env)


@pytest.fixture(scope="module")
def scenes(sample_scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("bad-inputs")
    os.environ.setdefault("XDG_CACHE_HOME", str(root / "cache"))  # llff-data's downscale cache, never the user's
    cases = {**_build_cases(sample_scene, root), **_build_batch_cases(sample_scene, root)}
    single = {name: case for name, case in cases.items() if name in OWN_PROCESS}
    batch = {name: case for name, case in cases.items() if name not in OWN_PROCESS}
    before = {name: [digest(p) if p.exists() else None for p in case.watched] for name, case in cases.items()}
    with ThreadPoolExecutor(max_workers=PARALLEL + 1) as pool:
        batched = pool.submit(_run_batch, batch, root)
        procs = dict(zip(single, pool.map(_run, single.values())))
        procs.update(batched.result())
    after = {name: [digest(p) if p.exists() else None for p in case.watched] for name, case in cases.items()}
    return {name: (cases[name], procs[name], before[name], after[name]) for name in cases}


CASE_NAMES = [
    "missing data folder", "poses_bounds.npy missing", "truncated PNG", "truncated JPEG", "16-bit PNG",
    "RGBA with transparent pixels", "only the first image of another size", "degenerate (all-zero) rotation",
    "num_random 0 (ns-train dualdiff3d)", "default Difix weights not in the Hugging Face cache, offline",
    "too many training views", "failing start reusing --timestamp",
    "refine --out is --input", "refine --out is --input spelled another way", "refine --out is --ref",
    "dualdiff3d-sample --num-views 1", "dualdiff3d-seed-weights from an empty folder", "LPIPS backbone missing",
    "truncated refiner weights", "refiner weights file given for its folder", "a .pkl that is not a Difix checkpoint",
    "truncated --load-dir checkpoint", "--load-dir without checkpoints", "--load-step that is not in --load-dir",
]
BATCH_CASE_NAMES = [  # issue 24
    "llff: two images with the same pose", "llff: every camera at one position",
    "llff: numbered names whose text order is not their numeric order",
    "nerfstudio-sparse: zero focal length", "nerfstudio-sparse: NaN focal length",
    "nerfstudio-sparse: negative principal point", "nerfstudio-sparse: images smaller than the intrinsics say",
    "nerfstudio-sparse: two frames with the same pose", "blender-sparse: zero field of view",
    "blender-sparse: an image of another size than the first",
    "rasterizer backend gsplat on a CPU machine, in an earlier run's folder", "--output-dir is a file",
    "rro.refiner.timestep 1000", "rro.refiner.gamma -1", "rro.refiner.noise-strength 1.5",
    "rro.refiner.pad-multiple 0", "rro.refiner.sdpa-backends FAST",
    "a truncated lpips_alexnet.npz", "a truncated cached AlexNet backbone",
    "dualdiff3d-seed-weights from a truncated npz", "dualdiff3d-seed-weights over a truncated cached file",
    "--load-config: not YAML", "--load-config: a folder", "--load-config: another YAML",
    "refine --out without an image extension", "refine --out inside a file", "refine --out is a folder",
    "refine --input is a folder",
]


@pytest.mark.parametrize("name", CASE_NAMES + BATCH_CASE_NAMES)
def test_a_bad_input_stops_with_one_line_before_training_and_changes_nothing(scenes, name):
    case, proc, before, after = scenes[name]
    shown = f"{' '.join(case.cmd)}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"
    assert proc.returncode == 2, shown
    assert "Traceback (most recent call last)" not in proc.stderr + proc.stdout, shown
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    prog = case.prog or Path(case.cmd[0]).name
    assert lines and re.match(rf"^{re.escape(prog)}: error: \S", lines[-1]), shown
    for part in case.expect:
        assert part in lines[-1], shown
    if prog.startswith("dualdiff3d-"):  # our own entry points: the line is alone on stderr (no library warnings)
        assert len(lines) == 1, shown
    assert not PROGRESS_ROW.search(proc.stdout), f"training began: {shown}"
    assert before == after, f"inputs changed: {case.watched}"
    for path in case.gone:
        assert not path.exists(), f"{path} left behind by the failed start"


def test_every_case_is_checked(scenes):
    assert sorted(scenes) == sorted(CASE_NAMES + BATCH_CASE_NAMES)


def test_the_good_run_folder_is_untouched_by_a_failing_start(scenes):
    case, proc, _, _ = scenes["failing start reusing --timestamp"]
    good_run = case.watched[1]
    assert (good_run / "config.yml").read_text() == "# the good run's config\n"
    assert sorted(p.name for p in good_run.iterdir()) == ["config.yml", "nerfstudio_models"]


def test_debug_shows_the_traceback(sample_scene, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DUALDIFF3D_DEBUG": "1"}
    proc = subprocess.run([str(BIN / "dualdiff3d-sample"), str(tmp_path / "s"), "--num-views", "1"],
                          capture_output=True, text=True, timeout=HANG_S, env=env)
    assert proc.returncode != 0
    assert "Traceback (most recent call last)" in proc.stderr and "--num-views must be >= 2" in proc.stderr
