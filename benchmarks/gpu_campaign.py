"""The GPU campaign (issue 15): every GPU figure of the project from whatever device calls can be had, resumable.

One device call runs `python3 benchmarks/gpu_campaign.py --out $OUT --deadline-minutes 8.5`; the steps run in a fixed
order, most valuable first, each skipped when its result is already committed under --state-dir (default
benchmarks/gpu_results/, which travels with the working tree). A step is a sequence of stages; a stage's commands run
side by side, and the next stage starts when they have all ended. After every stage the step's folder is packed into
$OUT/<step>.tar (plus $OUT/campaign.json, the status of all steps), so a call cut short still brings back what it
finished. Back on the dev machine `--unpack DIR` extracts the tars into the state dir (less the command logs, which
stay in the tars); commit it at once.

    a  refiner latency: SD-Turbo size, random weights, bf16; DualDiff vs Difix-mode, K = 1 / 3, 512² and 504x378,
       peak VRAM, eager / CUDA graph / torch.compile (benchmarks/refiner_latency.py)
    s  3DGS step time, each run alone on the GPU: dualdiff3d-plain vs splatfacto (benchmarks/train_compare.py)
    b  fern, 3 views: dualdiff3d-plain (triangulated init) / the same from random points / Difix-mode / DualDiff3D /
       splatfacto at a 10k-iteration schedule, the runs sharing the GPU at once (their step times are marked shared)
    c  the same on flower
    d  DropGaussian and DualDiff3D + DropGaussian on fern and flower
    e  fern at the paper's 60k schedule (resumes from the checkpoint the harness keeps, when one comes back)
    f  the refiner leave-one-scene-out (issue 26 item 4): triplets of fern, flower (126x94) and lego (100x100) from
       plain 3DGS on 3 / 6 / 9 views, seeds 0 and 1; the image-residual TAEF2 refiner trained on two scenes and
       scored on the third (DualDiff and Difix-mode), and on all three (the candidate default); stages triplets,
       train, eval (refiner_loso_step)
    g  the scene-adaptation timing (issue 26 item 4): the image-residual variant of dualdiff3d-adapt-refiner's recipe
       (adaptation_recipe) on fern and flower at the CPU study's size (126x94, 800-iteration leave-one-out 3DGS, 200 steps) and at a GPU size (252x189, 3000
       iterations, 500 steps, 128 px crops), scored on the 3-view runs' held-out renders (adaptation_step)
    p  rasterizer parity and speed, torch backend vs gsplat, with absgrad (benchmarks/raster_parity.py; measured in
       the first GPU call, so last)

Harness steps (b-e) are resumable within a call through the harness's own results file and deadline; a run not
finished when the call ends starts again in the next call (the machine starts bare). Steps f and g need the refiner
files in .whl/ (`REFINER=1 bash benchmarks/device_prep.sh`: packed LPIPS backbones, downscaled scenes, TAEF2) and
start from nothing in each call; their large files (f: the held-out triplets, the all-scenes refiner's checkpoints
in float16) come back in $OUT/<step>-files/, not unpacked: give f a call of its own (at most 8 files come back).
`--tiny` is the CPU dry run of the whole script (tests/test_gpu_campaign.py): the sample scene, tiny refiner sizes,
a few iterations and refiner steps (step g: the CPU size only). Step b trains DualDiff3D alone there, and steps c,
d and e only plan their runs (the harness's --dry-run: scenes, methods and schedule resolved, nothing trained): their
training is step b's code path with another scene, method or iteration count, every harness run costs a training
and an evaluation process, and tests/test_benchmarks_e2e trains the harness's runs themselves.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
import traceback
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Callable, Dict, List, Optional, Union

from safetensors.torch import load_file, save_file

from dualdiff3d_ns.jobs.adapt_refiner import AdaptRefinerConfig
from dualdiff3d_ns.jobs.make_triplets import TripletsConfig
from dualdiff3d_ns.refiner.config import EMBEDDED
from dualdiff3d_ns.refiner.loading import CONFIG_FILE, WEIGHTS_FILE
from dualdiff3d_ns.refiner.train.evaluate import RefinerEvalConfig
from dualdiff3d_ns.refiner.train.losses import RefinerLossConfig
from dualdiff3d_ns.presets import preset_overrides
from dualdiff3d_ns.refiner.train.trainer import CHECKPOINTS_DIR, REFINER_DIR, STATE_FILE, RefinerTrainConfig, RefinerTrainer
from dualdiff3d_ns.refiner.train.triplets import merge_triplets

REPO = Path(__file__).resolve().parents[1]
DEFAULT_STATE_DIR = REPO / "benchmarks" / "gpu_results"
HARNESS = "dualdiff3d_ns.jobs.benchmarks.sparse_view"
"""The harness (dualdiff3d-sparse-view), run as ``python -m`` from the checkout: the package's code, found without
PATH (the GPU machine's --target install has no console scripts on it)."""
TINY_HARNESS = ["--downscale-factor", "1", "--refine-every", "20", "--validate-every", "10",
                "--set", "pipeline.model.rasterizer_backend=torch", "--set", "pipeline.model.num_downscales=0",
                "--set", "pipeline.model.num_random=500", "--set", "pipeline.model.warmup_length=5",
                "--set", "pipeline.model.refine_every=5"]
"""--tiny: the harness on the 80x60 sample scene with one refinement round (as tests/test_benchmarks_e2e)."""
DONE = "DONE"
"""Marker file of a finished step (written only when every command of the step exited 0 within the deadline)."""
MIN_STAGE_S = 20.0
"""A stage is started only with this much time left before its stop time."""
LOGS = "logs"
"""The step folder's command logs: packed into the step's tar for the call's reader, never unpacked into the state
dir (the committed results hold no raw logs)."""


Argv = List[str]


@dataclass
class Stage:
    """Commands run side by side (label -> argv, each logged to logs/<stage>-<label>.log of the step folder); the
    step's next stage starts when all of them have ended."""

    name: str
    commands: Union[Dict[str, Argv], Callable[[], Dict[str, Argv]]]
    """Or a function that builds them when the stage starts (and does the in-process set-up they need, such as
    merging triplet folders), from what the stages before it left."""
    after: Optional[Callable[[], None]] = None
    """In-process work once the commands have ended: collect results into the step folder, write its large files."""
    reserve_s: float = 0.0
    """The commands are stopped this long before the call's deadline: the time kept for the stages after them."""


@dataclass
class Step:
    """One campaign step: its stages run in order, their results in the step folder, packed after every stage."""

    name: str
    what: str
    stages: List[Stage] = field(default_factory=list)
    est_s: float = 60.0
    """Rough wall time on an H100 (a step is started only when this fits the time left)."""
    shared_gpu: bool = False
    """The commands share the GPU: their step times are not those of a run alone."""
    needs: List[Path] = field(default_factory=list)
    """Inputs that must exist (e.g. .whl/taef2): without them the step is not started."""
    env: Dict[str, str] = field(default_factory=dict)
    """Extra environment of the step's commands."""


def side_by_side(commands: List[Argv]) -> List[Stage]:
    """The one stage of a step whose commands all run at once (labels cmd0, cmd1, ...)."""
    return [Stage("run", {f"cmd{i}": c for i, c in enumerate(commands)})]


def _py() -> str:
    return sys.executable


def _harness(out: Path, scene: str, methods: List[str], iters: int, args: argparse.Namespace,
             plan_only: bool = False) -> List[str]:
    """The harness on one scene; plan_only: its --dry-run (--tiny's steps c, d and e, see the module docstring)."""
    cmd = [_py(), "-m", HARNESS, "--out", str(out), "--data-root", str(args.data_root),
           "--scene-names", scene, "--views", "3", "--methods", *methods, "--iters", str(iters),
           "--runs-dir", str(args.runs_dir / out.stem), "--deadline-minutes", "0",  # set when the step starts
           "--refiner-weights", str(args.refiner_weights)]
    if args.tiny:
        cmd += TINY_HARNESS
    return cmd + (["--dry-run"] if plan_only else [])


def plan(args: argparse.Namespace, work: Path) -> List[Step]:
    """The campaign's steps; commands write into work/<step>/."""
    tiny = args.tiny
    iters = 40 if tiny else 10_000
    latency = [_py(), str(REPO / "benchmarks" / "refiner_latency.py"), "--out", str(work / "a" / "refiner_latency.json"),
               "--md", str(work / "a" / "refiner_latency.md"), "--budget-s", "60" if tiny else str(args.latency_budget_s)]
    if tiny:
        latency += ["--tiny", "--cpu", "--sections", "E"]
    # dualdiff3d-plain starts from triangulated points (the default init); -init-random is the paper's setting.
    main = ["dualdiff3d-plain", "dualdiff3d-plain-init-random", "dualdiff3d-difix", "dualdiff3d", "splatfacto"]
    drop = [(scene, m) for scene in ("fern", "flower") for m in ("dropgaussian", "dropgaussian-dualdiff3d")]
    scenes = {"b": "fern", "c": "flower"}
    if tiny:  # the CPU dry run: every step, one run each (splatfacto calls .cuda(): GPU only)
        main, drop = ["dualdiff3d"], [("fern", "dropgaussian-dualdiff3d")]
    scene_of = (lambda s: args.tiny_scene) if tiny else (lambda s: s)  # noqa: E731
    compare = [_py(), str(REPO / "benchmarks" / "train_compare.py"), "--data", str(args.data_root / scene_of("fern")),
               "--views", "3", "--iters", "20" if tiny else "3000", "--output-dir", str(args.runs_dir / "s"),
               "--out", str(work / "s" / "train_compare.json"),
               "--methods", *(["dualdiff3d-plain"] if tiny else ["dualdiff3d-plain", "splatfacto"])]
    steps = [Step("a", "refiner latency table", side_by_side([latency]), est_s=30 if tiny else 360),
             Step("s", "3DGS step time alone on the GPU: dualdiff3d-plain vs splatfacto, fern 3 views, 3k iterations",
                  side_by_side([compare]), est_s=30 if tiny else 150)]
    for name, scene in scenes.items():
        methods = main if name == "b" or not tiny else main[:1]
        cmds = [_harness(work / name / f"{scene}-{m}.jsonl", scene_of(scene), [m], iters, args,
                         plan_only=tiny and name == "c") for m in methods]
        steps.append(Step(name, f"{scene}: {', '.join(methods)} at {iters} iterations", side_by_side(cmds),
                          est_s=30 if tiny else 420, shared_gpu=True))
    cmds = [_harness(work / "d" / f"{scene}-{m}.jsonl", scene_of(scene), [m], iters, args, plan_only=tiny)
            for scene, m in drop]
    steps.append(Step("d", "DropGaussian and DualDiff3D + DropGaussian, fern and flower", side_by_side(cmds),
                      est_s=30 if tiny else 450, shared_gpu=True))
    steps.append(Step("e", "fern at the paper's 60k schedule", side_by_side([_harness(
        work / "e" / "fern-dualdiff3d-60k.jsonl", scene_of("fern"), ["dualdiff3d"], 80 if tiny else 60_000, args,
        plan_only=tiny)]),
        est_s=30 if tiny else 600))
    steps += [refiner_loso_step(args, work / "f", args.runs_dir / "f"),
              adaptation_step(args, work / "g", args.runs_dir / "g")]
    parity = [_py(), str(REPO / "benchmarks" / "raster_parity.py"), "--out", str(work / "p" / "raster_parity.json"),
              "--absgrad", *(["--device", "cpu", "--n", "1000", "--width", "80", "--height", "60", "--repeats", "1"]
                             if tiny else [])]
    steps.append(Step("p", "rasterizer parity and speed: torch backend vs gsplat (already measured: last)",
                      side_by_side([parity]), est_s=30 if tiny else 90))
    if args.methods:  # keep only the named methods' runs (harness steps); a step left with none is dropped
        for step in steps:
            for stage in step.stages:
                if isinstance(stage.commands, dict):
                    stage.commands = {k: c for k, c in stage.commands.items()
                                      if HARNESS not in c or c[c.index("--methods") + 1] in args.methods}
            step.stages = [s for s in step.stages if not isinstance(s.commands, dict) or s.commands]
        steps = [s for s in steps if s.stages]
    if args.only:  # the named steps, in the order named (most valuable first for this call)
        return sorted((s for s in steps if s.name in args.only), key=lambda s: args.only.index(s.name))
    return steps


# ------------------------------------------------------------------------------------ the refiner steps (f, g)
MAKE_TRIPLETS = "dualdiff3d_ns.jobs.make_triplets"
TRAIN_REFINER = "dualdiff3d_ns.refiner.train.trainer"
EVAL_REFINER = "dualdiff3d_ns.refiner.train.evaluate"
"""The package's CLIs (dualdiff3d-make-triplets, -train-refiner, -eval-refiner), run as ``python -m``."""
TRIPLET_3DGS = preset_overrides("refiner-triplets")
"""The refiner triplets' 3DGS recipe: the package's refiner-triplets preset (dualdiff3d_ns/configs/), run for
AdaptRefinerConfig.iterations = 800 iterations."""
GPU_3DGS = {**TRIPLET_3DGS, "pipeline.model.warmup_length": 300, "pipeline.model.refine_every": 100,
            "pipeline.model.sh_degree_interval": 500, "pipeline.model.stop_split_at": 2500}
"""Step g's GPU size: the same at 3,000 iterations on 252x189 (densification from 300 to 2,500)."""
TINY_3DGS = {**TRIPLET_3DGS, "pipeline.model.num_random": 300, "pipeline.model.sh_degree": 0}
"""--tiny: a few hundred Gaussians, no view dependence (the sample scene, 10 iterations)."""
TINY_ITERATIONS = 10
LOSO_SCENES = ("fern", "flower", "lego")
"""Step f's scenes: LLFF fern and flower at 126x94 (images_32/), NeRF-synthetic lego at 100x100 (as packed)."""


@dataclass(frozen=True)
class AdaptSize:
    """One size of step g's adaptation: its leave-one-out 3DGS and fine-tuning length."""

    tag: str
    """Prefix of the size's folders and results ("" = the CPU recipe's size)."""
    downscale: Optional[int]
    """LLFF images_{d}/ read by the 3DGS runs (None: the scene's images/)."""
    iterations: int
    """3DGS iterations of each leave-one-out (and 3-view eval) run."""
    overrides: Dict[str, object]
    """3DGS overrides of those runs."""
    steps: int
    """Fine-tuning steps."""
    crop: int
    """Fine-tuning crop (px)."""
    save_every: int
    """Checkpoint interval: every checkpoint is scored."""


def adapt_sizes(tiny: bool) -> List[AdaptSize]:
    """The CPU size of the image-residual study (126x94, 200 steps: docs/experiments/2026-12-17-image-residual-
    adaptation.md) and a GPU-sized one (252x189); --tiny: one tiny."""
    if tiny:
        return [AdaptSize("", None, TINY_ITERATIONS, TINY_3DGS, 4, 32, 2)]
    return [AdaptSize("", 32, AdaptRefinerConfig().iterations, TRIPLET_3DGS, 200, 64, 50),
            AdaptSize("g", 16, 3000, GPU_3DGS, 500, 128, 100)]


def cli_flags(config, default=None, prefix: str = "") -> Argv:
    """The tyro flags that turn `default` (the dataclass's defaults) into `config`: the package's recipe objects
    become command lines without restating their values."""
    default = type(config)() if default is None else default
    flags: Argv = []
    for f in dataclasses.fields(config):
        value, base = getattr(config, f.name), getattr(default, f.name)
        name = f.name.replace("_", "-")
        if dataclasses.is_dataclass(value):
            flags += cli_flags(value, base, f"{prefix}{name}.")
        elif value == base:
            continue
        elif isinstance(value, bool) and isinstance(base, bool):
            flags.append(f"--{prefix}{name}" if value else f"--{prefix}no-{name}")
        elif isinstance(value, dict):
            flags += [f"--{prefix}{name}", *(str(x) for kv in value.items() for x in kv)]
        elif isinstance(value, (list, tuple)):
            flags += [f"--{prefix}{name}", *map(str, value)]
        else:
            flags += [f"--{prefix}{name}", str(value)]
    return flags


def _cli(module: str, config) -> Argv:
    return [_py(), "-m", module, *cli_flags(config)]


def _triplets(args: argparse.Namespace, scene: Path, out: Path, views: List[int], iterations: int,
              downscale: Optional[int], overrides: Dict[str, object], **fields) -> Argv:
    """dualdiff3d-make-triplets of one scene (plain 3DGS on gsplat; --tiny: the torch rasterizer)."""
    return _cli(MAKE_TRIPLETS, TripletsConfig(
        scenes=[scene], out_dir=out, view_counts=views, iterations=iterations, downscale_factor=downscale,
        rasterizer_backend="torch" if args.tiny else "gsplat",
        model_overrides={k: str(v) for k, v in overrides.items()},
        **fields))


def _tiny_training(config: RefinerTrainConfig, tiny: bool) -> RefinerTrainConfig:
    """--tiny: a few steps of 2 crops of 32 px on the CPU, pixel loss only (no VGG16 to load)."""
    if not tiny:
        return dataclasses.replace(config, device="cuda")
    return dataclasses.replace(config, batch_size=2, crop_size=32, device=None,
                               loss=dataclasses.replace(config.loss, lambda_lpips=0.0, lambda_gram=0.0))


def _untrained_taef2(triplets: Path, out: Path, taef2: Path) -> Path:
    """The untrained TAEF2 layout (its pretrained autoencoder) in out/final, built in this process on the CPU: the
    base both refiner steps train from and the evaluations' "autoencoder" row (0 steps read no triplet)."""
    RefinerTrainer(RefinerTrainConfig(triplets=triplets, output_dir=out, size="taef2", autoencoder_weights=taef2,
                                      max_steps=0, device="cpu", steps_per_image=0,
                                      loss=RefinerLossConfig(lambda_lpips=0.0, lambda_gram=0.0))).train()
    return out / "final"


def complete_checkpoints(run: Path) -> Dict[int, Path]:
    """step -> refiner folder of every complete checkpoint of a training run (its state file is written last): a
    training stopped at the stage's end leaves fewer."""
    found = {}
    for folder in sorted((run / CHECKPOINTS_DIR).glob("step-*")):
        if (folder / STATE_FILE).is_file() and (folder / REFINER_DIR).is_dir():
            found[int(folder.name.split("-")[-1])] = folder / REFINER_DIR
    return found


def _evaluate(args: argparse.Namespace, triplets: Path, refiners: Dict[str, Path], results: Path, tag: str) -> Argv:
    """dualdiff3d-eval-refiner on the held-out triplets: JSON, markdown table and example grid into results/."""
    return _cli(EVAL_REFINER, RefinerEvalConfig(
        triplets=triplets, refiners=[f"{name}={path}" for name, path in refiners.items()],
        out_json=results / f"{tag}.json", out_md=results / f"{tag}.md", grid=results / f"grid_{tag}.jpg",
        num_samples=1 if args.tiny else RefinerEvalConfig().num_samples, device=None if args.tiny else "cuda"))


def _link(link: Path, target: Path) -> Path:
    """link -> target (a scene read under another folder name, which names its triplets), made afresh."""
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(target.resolve(), target_is_directory=True)
    return link


def _copy_manifests(folders: Dict[str, Path], results: Path) -> None:
    for name, folder in folders.items():
        if (folder / "manifest.json").is_file():
            shutil.copy2(folder / "manifest.json", results / f"manifest_{name}.json")


def _training_rates(logs: Path, stage: str, results: Path) -> None:
    """The last steps/s line of each training of a stage (its log) into results/rates_<stage>.json."""
    rates = {}
    for log in sorted(logs.glob(f"{stage}-*.log")):
        lines = [line for line in log.read_text(errors="replace").splitlines() if "steps/s" in line]
        rates[log.stem[len(stage) + 1:]] = lines[-1].strip() if lines else None
    (results / f"rates_{stage}.json").write_text(json.dumps(rates, indent=1) + "\n")


def _tar_folder(tar_path: Path, root: Path, names: List[str]) -> None:
    """tar_path of the paths `names` under root, written beside and renamed (a cut call leaves no half tar)."""
    tar_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tar_path.with_name(f".{tar_path.name}.tmp")
    with tarfile.open(tmp, "w") as tar:
        for name in names:
            tar.add(root / name, arcname=name)
    tmp.replace(tar_path)


def export_half(folders: Dict[str, Path], scratch: Path, files: Path, prefix: str) -> None:
    """Each refiner folder (our format) in float16, one tar each in files/ (the TAEF2 layout is 8.7 MB so: a file
    that comes back from $OUT may hold 16 MiB)."""
    for name, folder in folders.items():
        half = scratch / name
        half.mkdir(parents=True, exist_ok=True)
        shutil.copy2(folder / CONFIG_FILE, half / CONFIG_FILE)
        save_file({k: v.half() if v.is_floating_point() else v for k, v in load_file(folder / WEIGHTS_FILE).items()},
                  half / WEIGHTS_FILE)
        _tar_folder(files / f"{prefix}{name}.tar", scratch, [name])


def refiner_loso_step(args: argparse.Namespace, results: Path, scratch: Path) -> Step:
    """f: can a scene-independent refiner beat the renders on a scene it never saw, at a GPU's budget?

    Stages: (1) triplets of fern, flower, lego on 3 / 6 / 9 views, seeds 0 and 1 (the triplet recipe, 800
    iterations), the held-out scenes' seed-0 triplets brought back in $OUT/f-files/; (2) the folds merged (a held-out
    scene: its seed-0 triplets only, never trained on; the others: both seeds), the untrained image-residual TAEF2
    base, and the trainings side by side: each fold in DualDiff and Difix mode, and DualDiff on all three scenes
    (the candidate default), stopped 90 s before the deadline; (3) every complete checkpoint scored on its fold's
    held-out scene, and the all-scenes checkpoints brought back in float16."""
    tiny = args.tiny
    scenes = {s: (args.blender_root / s if s == "lego" else args.data_root / s) for s in LOSO_SCENES}
    seeds, views, modes = (0, 1), [3, 6, 9], ("dualdiff", "difix")
    if tiny:  # two names for the sample scene, one seed, one view count, DualDiff alone
        scenes, seeds, views, modes = {s: args.data_root / args.tiny_scene for s in ("fern", "flower")}, (0,), [3], \
            ("dualdiff",)
    held_out = list(scenes)[:1] if tiny else list(scenes)  # --tiny: one fold (besides the all-scenes training)
    # The leave-one-scene-out training: the adaptation recipe's fine-tuning rates (dualdiff3d-adapt-refiner's) on
    # the image-residual TAEF2 base (the identity at step 0), batch 16, colour jitter 0.2, 1,500 steps.
    recipe = _tiny_training(dataclasses.replace(
        AdaptRefinerConfig().train, image_residual=True, mixed_precision=False, batch_size=16, color_jitter=0.2,
        max_steps=4 if tiny else 1500, steps_per_save=2 if tiny else 500), tiny)
    files = args.out / "f-files"
    t = {f"{s}-{seed}": scratch / f"t-{s}-{seed}" for s in scenes for seed in seeds}

    def triplets() -> Dict[str, Argv]:
        cmds = {}
        for s, path in scenes.items():
            for seed in seeds:
                # Seed 1 reads the scene through a link named <scene>_s1: its triplet files (named after the scene
                # folder) then do not collide with seed 0's in the merged folds.
                link = _link(scratch / "scenes" / (s if seed == 0 else f"{s}_s1"), path)
                downscale = None if tiny or s == "lego" else 32
                cmds[f"{s}-{seed}"] = _triplets(args, link, t[f"{s}-{seed}"], views,
                                                TINY_ITERATIONS if tiny else AdaptRefinerConfig().iterations,
                                                downscale, TINY_3DGS if tiny else TRIPLET_3DGS, seed=seed)
        return cmds

    def keep_triplets() -> None:
        _copy_manifests(t, results)
        for s in held_out:  # their seed-0 triplets, one tar each: together they pass a returned file's 16 MiB
            held = t[f"{s}-0"]
            _tar_folder(files / f"triplets_{s}.tar", scratch,
                        [f"{held.name}/manifest.json", *(f"{held.name}/{p.name}" for p in sorted(held.glob("*.npz")))])

    def train() -> Dict[str, Argv]:
        for h in held_out:
            sources = [t[f"{s}-{seed}"] for s in scenes for seed in seeds if s != h or seed == 0]
            merge_triplets(sources, scratch / f"fold-{h}", [h])
        merge_triplets(list(t.values()), scratch / "fold-all", None)
        base = _untrained_taef2(t[f"{next(iter(scenes))}-0"], scratch / "ae", args.taef2_dir)
        runs = {f"{h}-{m}": (scratch / f"fold-{h}", m) for h in held_out for m in modes}
        runs["all-dualdiff"] = (scratch / "fold-all", "dualdiff")
        return {label: _cli(TRAIN_REFINER, dataclasses.replace(recipe, triplets=fold, output_dir=scratch / f"r-{label}",
                                                               init_weights=base, mode=mode))
                for label, (fold, mode) in runs.items()}

    def evaluate() -> Dict[str, Argv]:
        cmds = {}
        for h in held_out:
            refs = {"autoencoder": scratch / "ae" / "final"}
            for m in modes:
                done = complete_checkpoints(scratch / f"r-{h}-{m}")
                refs.update({f"{m}-{step}": path for step, path in done.items()})
            cmds[h] = _evaluate(args, scratch / f"fold-{h}", refs, results, f"loso_{h}")
        return cmds

    def keep_weights() -> None:
        checkpoints = complete_checkpoints(scratch / "r-all-dualdiff")
        export_half({f"step-{s}": p for s, p in checkpoints.items()}, scratch / "fp16", files, "all_")

    return Step("f", "refiner leave-one-scene-out: image-residual TAEF2, " + ", ".join(scenes), [
        Stage("triplets", triplets, after=keep_triplets),
        Stage("train", train, after=lambda: _training_rates(results / LOGS, "train", results),
              reserve_s=0 if tiny else 90),
        Stage("eval", evaluate, after=keep_weights)],
        est_s=30 if tiny else 500, needs=[args.taef2_dir, *set(scenes.values())],
        env={"OMP_NUM_THREADS": "1" if tiny else "2"})


def adaptation_step(args: argparse.Namespace, results: Path, scratch: Path) -> Step:
    """g: dualdiff3d-adapt-refiner's recipe timed on a GPU, on fern and flower: the leave-one-out triplets of the
    3 training views and the 3-view run's held-out renders (to score on), the untrained TAEF2 base, the DualDiff
    fine-tuning of fern alone on the GPU (the recipe's timing), then the others (fern Difix-mode, flower both) side
    by side, every checkpoint scored; then the same at the GPU size (DualDiff). --tiny: the CPU size only, fern."""
    tiny = args.tiny
    scene_names = ("fern",) if tiny else ("fern", "flower")
    scenes = {s: args.data_root / (args.tiny_scene if tiny else s) for s in scene_names}
    stages: List[Stage] = []
    base = scratch / "ae" / "final"
    for size in adapt_sizes(tiny):
        tags = {s: size.tag + s for s in scenes}
        folders = {f"{tags[s]}-{kind}": scratch / f"{tags[s]}-{kind}" for s in scenes for kind in ("loo", "eval")}

        def triplets(size=size, tags=tags) -> Dict[str, Argv]:
            cmds = {}
            for s, path in scenes.items():  # a link named after the scene (--tiny: the sample scene is "fern")
                link = _link(scratch / "scenes" / s, path)
                run = dict(views=[3], iterations=size.iterations, downscale=size.downscale, overrides=size.overrides)
                cmds[f"{tags[s]}-loo"] = _triplets(args, link, scratch / f"{tags[s]}-loo", leave_one_out=True, **run)
                cmds[f"{tags[s]}-eval"] = _triplets(args, link, scratch / f"{tags[s]}-eval", eval_scenes=[s], **run)
            return cmds

        def adapt(pairs, size=size, tags=tags) -> Callable[[], Dict[str, Argv]]:
            def commands() -> Dict[str, Argv]:
                if not base.is_dir():
                    _untrained_taef2(scratch / f"{tags[scene_names[0]]}-loo", scratch / "ae", args.taef2_dir)
                recipe = _tiny_training(adaptation_recipe(size), tiny)
                return {f"{tags[s]}-{m}": _cli(TRAIN_REFINER, dataclasses.replace(
                    recipe, triplets=scratch / f"{tags[s]}-loo", output_dir=scratch / f"res-{tags[s]}-{m}",
                    init_weights=base, mode=m)) for s, m in pairs}
            return commands

        def evaluate(tags=tags) -> Dict[str, Argv]:
            cmds = {}
            for s in scenes:
                refs = {"autoencoder": base}
                dualdiff = complete_checkpoints(scratch / f"res-{tags[s]}-dualdiff")
                refs.update({f"dualdiff-{k}": p for k, p in dualdiff.items()})
                difix = complete_checkpoints(scratch / f"res-{tags[s]}-difix")
                if difix:
                    refs[f"difix-{max(difix)}"] = difix[max(difix)]
                cmds[tags[s]] = _evaluate(args, scratch / f"{tags[s]}-eval", refs, results, f"eval_{tags[s]}")
            return cmds

        first = scene_names[0]
        stages.append(Stage(f"{size.tag}triplets", triplets, after=partial(_copy_manifests, folders, results)))
        if size.tag:  # the GPU size: DualDiff on both scenes side by side
            stages.append(Stage(f"{size.tag}adapt", adapt([(s, "dualdiff") for s in scenes])))
        else:  # the recipe's timing: fern's DualDiff fine-tuning alone on the GPU, then the rest side by side
            stages.append(Stage("adapt", adapt([(first, "dualdiff")])))
            rest = [(first, "difix")] + [(s, m) for s in scene_names[1:] for m in ("dualdiff", "difix")]
            stages.append(Stage("adapt-rest", adapt(rest)))
        stages.append(Stage(f"{size.tag}eval", evaluate))
    return Step("g", "scene-adaptation timing: dualdiff3d-adapt-refiner's recipe, " + ", ".join(scene_names), stages,
                est_s=30 if tiny else 500, needs=[args.taef2_dir, *scenes.values()],
                env={"OMP_NUM_THREADS": "1" if tiny else "2"})


def adaptation_recipe(size: AdaptSize) -> RefinerTrainConfig:
    """The image-residual VARIANT of dualdiff3d-adapt-refiner's recipe, the one step g times: the job's fine-tuning
    settings (AdaptRefinerConfig.train, the adapt-refiner preset) on the untrained image-residual TAEF2 base in full
    precision, for `size`'s steps and crop (the CPU size: the 200 steps of
    docs/experiments/2026-12-17-image-residual-adaptation.md). The job's own default (100 steps, the shipped base,
    residual left to the weights) is what users run; this variant measures the GPU cost of the residual study."""
    return dataclasses.replace(AdaptRefinerConfig().train, image_residual=True, mixed_precision=False,
                               max_steps=size.steps, crop_size=size.crop, steps_per_save=size.save_every)


def _pack(step_dir: Path, out: Path) -> None:
    """<step>.tar of the step folder, written next to its final name and renamed (a cut call leaves no half tar)."""
    tmp = out / f".{step_dir.name}.tar.tmp"
    with tarfile.open(tmp, "w") as tar:
        tar.add(step_dir, arcname=step_dir.name)
    tmp.replace(out / f"{step_dir.name}.tar")


def run(args: argparse.Namespace) -> Dict[str, Dict]:
    start = time.time()
    deadline = start + 60 * args.deadline_minutes
    work = args.work_dir
    work.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    status: Dict[str, Dict] = {}
    steps = plan(args, work)
    meta = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "tiny": args.tiny,
            "card": _card(), "commit": _commit()}

    def write_status() -> None:
        (args.out / "campaign.json").write_text(json.dumps({"meta": meta, "steps": status}, indent=1) + "\n")

    for step in steps:
        committed = args.state_dir / step.name
        step_dir = work / step.name
        if (committed / DONE).is_file():
            status[step.name] = {"what": step.what, "status": "done earlier (committed)"}
            print(f"[campaign] {step.name}: done earlier, skipped", flush=True)
            continue
        missing = [str(p) for p in step.needs if not p.exists()]
        if missing:
            status[step.name] = {"what": step.what, "status": f"not started (missing {', '.join(missing)})"}
            print(f"[campaign] {step.name}: missing {', '.join(missing)}, not started", flush=True)
            continue
        if committed.is_dir() and not step_dir.exists():  # a partial earlier result: the harness resumes from it
            shutil.copytree(committed, step_dir)
        step_dir.mkdir(parents=True, exist_ok=True)
        left = deadline - time.time()
        if left < min(step.est_s, 120.0):
            status[step.name] = {"what": step.what, "status": f"not started ({left:.0f} s left)"}
            print(f"[campaign] {step.name}: {left:.0f} s left, not started", flush=True)
            continue
        print(f"[campaign] {step.name}: {step.what} ({len(step.stages)} stage(s), ~{step.est_s:.0f} s)", flush=True)
        t0 = time.time()
        record: Dict = {"what": step.what, "shared_gpu": step.shared_gpu, **meta, "stages": {}}
        for stage in step.stages:
            result = _run_stage(stage, step, step_dir, deadline)
            record["stages"][stage.name] = result
            record["exit_codes"] = [c for r in record["stages"].values() for c in r.get("exit_codes", {}).values()]
            record.update(seconds=round(time.time() - t0, 1), status="partial")
            print(f"[campaign] {step.name}/{stage.name}: {result['status']}"
                  + (f" in {result['seconds']:.0f} s" if "seconds" in result else ""), flush=True)
            if stage is not step.stages[-1]:  # a cut call keeps the stages that finished
                (step_dir / "step.json").write_text(json.dumps(record, indent=1) + "\n")
                _pack(step_dir, args.out)
                status[step.name] = record
                write_status()
        finished = all(r["status"] == "done" for r in record["stages"].values())
        if finished and not args.methods:  # a filtered step is not the whole step: no DONE, the next call resumes it
            (step_dir / DONE).write_text(json.dumps({**record, "status": "done"}, indent=1) + "\n")
        record["status"] = "done" if finished else "partial"
        (step_dir / "step.json").write_text(json.dumps(record, indent=1) + "\n")
        status[step.name] = record
        _pack(step_dir, args.out)
        write_status()
        print(f"[campaign] {step.name}: {record['status']} in {record['seconds']:.0f} s (exit {record['exit_codes']})",
              flush=True)
    write_status()
    return status


def _run_stage(stage: Stage, step: Step, step_dir: Path, deadline: float) -> Dict:
    """Build the stage's commands, run them side by side until they end or the stage's stop time, then its `after`."""
    stop_at = deadline - stage.reserve_s
    left = stop_at - time.time()
    if left < MIN_STAGE_S:
        return {"status": f"not started ({left:.0f} s left)"}
    logs = step_dir / LOGS
    logs.mkdir(exist_ok=True)
    t0 = time.time()
    try:
        commands = stage.commands() if callable(stage.commands) else stage.commands
    except Exception:  # noqa: BLE001 - in-process set-up: the step fails, the campaign goes on to the next
        (logs / f"{stage.name}-setup.log").write_text(traceback.format_exc())
        return {"status": "set-up failed (see its log)", "seconds": round(time.time() - t0, 1)}
    procs = []
    for label, cmd in commands.items():
        if "--deadline-minutes" in cmd:  # the harness stops cleanly before the call's end
            cmd[cmd.index("--deadline-minutes") + 1] = f"{max(left / 60 - 2.0, 0.5):.2f}"  # eval + pack after
        log_path = logs / f"{stage.name}-{label}.log"
        log = open(log_path, "w")
        env = {**_env(), **step.env}
        if "splatfacto" in cmd:  # its device-side assert (issue 26 item 5): synchronous launches name the kernel
            env.update(CUDA_LAUNCH_BLOCKING="1", TORCH_SHOW_CPP_STACKTRACES="1")
        procs.append((label, log_path, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=env),
                      log))
    codes: Dict[str, Union[int, str]] = {}
    for label, log_path, proc, log in procs:
        try:
            codes[label] = proc.wait(timeout=max(stop_at - time.time(), 1))
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            codes[label] = "stopped at the deadline"
        log.close()
        if _stopped_at_deadline(log_path):
            codes[label] = "stopped at the deadline"
    status = "done" if all(c == 0 for c in codes.values()) else "partial"
    if stage.after is not None:
        try:
            stage.after()
        except Exception:  # noqa: BLE001 - as the set-up
            (logs / f"{stage.name}-after.log").write_text(traceback.format_exc())
            status = "partial"
    return {"status": status, "seconds": round(time.time() - t0, 1), "exit_codes": codes}


def _stopped_at_deadline(log: Path) -> bool:
    """The harness's own deadline stop (it exits 0): the run is not finished."""
    return log.is_file() and "stopped at the deadline" in log.read_text(errors="replace")


def _env() -> Dict[str, str]:
    env = os.environ.copy()
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    return env


def _card() -> str:
    try:
        import torch

        return torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    except Exception:  # noqa: BLE001 - informative only
        return "unknown"


def _commit() -> str:
    proc = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    return proc.stdout.strip() or "unknown"


def unpack(tars: Path, state_dir: Path) -> List[str]:
    """Extract every <step>.tar of `tars` (what a device call brought back) into the state dir, less the command logs
(they stay in the tar); returns the steps. The large files of a step (`tars`/<step>-files/) are not unpacked."""
    state_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for tar_path in sorted(Path(tars).glob("*.tar")):
        with tarfile.open(tar_path) as tar:
            members = [m for m in tar.getmembers() if m.isfile() or m.isdir()]
            if any(Path(m.name).is_absolute() or ".." in Path(m.name).parts for m in members):
                raise SystemExit(f"{tar_path}: unsafe member paths")
            members = [m for m in members if Path(m.name).parts[1:2] != (LOGS,)]  # the logs stay in the tar
            target = state_dir / tar_path.stem
            if target.exists():
                shutil.rmtree(target)
            tar.extractall(state_dir, members=members)
        names.append(tar_path.stem)
    return names


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, help="where each step's tar and campaign.json go ($OUT on the device)")
    p.add_argument("--state-dir", type=Path, default=DEFAULT_STATE_DIR, help="committed results: finished steps skip")
    p.add_argument("--work-dir", type=Path, default=Path("/tmp/gpu_campaign"), help="scratch folder of the steps")
    p.add_argument("--runs-dir", type=Path, default=Path("/tmp/gpu_campaign_runs"), help="nerfstudio run folders")
    p.add_argument("--data-root", type=Path, default=REPO / ".whl" / "data" / "llff", help="LLFF scenes (fern, flower)")
    p.add_argument("--blender-root", type=Path, default=REPO / ".whl" / "data" / "nerf_synthetic",
                   help="step f: NeRF-synthetic scenes (lego)")
    p.add_argument("--taef2-dir", type=Path, default=REPO / ".whl" / "taef2",
                   help="steps f, g: TAEF2 autoencoder files (taef2_encoder.pth, taef2_decoder.pth)")
    p.add_argument("--refiner-weights", default=EMBEDDED,
                   help="rro.refiner_weights of the harness steps' DualDiff3D runs (default: the embedded refiner; "
                        "the device machine has no network, so no Difix download)")
    p.add_argument("--deadline-minutes", type=float, default=8.5, help="stop starting work after this long")
    p.add_argument("--latency-budget-s", type=int, default=330, help="time budget of step a (refiner_latency.py)")
    p.add_argument("--only", nargs="+", default=None, help="run only these steps (a s b c d e f g p), in this order")
    p.add_argument("--methods", nargs="+", default=None, help="harness steps: run only these methods' rows")
    p.add_argument("--tiny", action="store_true", help="CPU dry run: tiny sizes, the sample scene")
    p.add_argument("--tiny-scene", default="sample", help="--tiny: scene folder name under --data-root")
    p.add_argument("--unpack", type=Path, default=None, help="extract the tars of this folder into --state-dir")
    args = p.parse_args(argv)
    if args.unpack is not None:
        print("unpacked:", ", ".join(unpack(args.unpack, args.state_dir)) or "nothing")
        return 0
    if args.out is None:
        p.error("--out is required")
    status = run(args)
    return 0 if all(s["status"] in ("done", "done earlier (committed)") or s["status"].startswith("not started")
                    for s in status.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
